"""Photometric refinement of the gaze after the iris step (docs/eyes.md, "Photometric refinement").

Per eye, the eyeball placed on the fitted identity (:mod:`fv_runtime.eyes`) is rendered with the
bundle's eyeball texture at the current ``(yaw, pitch)`` into a window of the photo around the
eye, and compared with the photo inside the eye opening: the window's pixels where the eyeball is
nearer than the fitted face mesh (the face occludes the eyeball everywhere else), found once at
the iris step's angles. The predicted colour of opening pixel ``p`` in channel ``c`` is

    pred = shade_p,c * T_c(uv_p(a)) * (g_sclera,c (1 - m_p(a)) + g_iris,c m_p(a))

with ``T`` the texture sampled bilinearly at the pixel's interpolated UV in the eyeball's
triangle under the pixel (the runtime's rasterizer, :func:`fv_runtime.raster.rasterize`), ``m``
the iris mask (a soft step at the texture's limbus angle, from a per-vertex angle off the eye's
axis), ``shade`` the fitted SH light (:mod:`fv_runtime.sh`) on the eyeball's normals normalised to
mean 1 over the opening (the sphere's shading does not change as it turns about its centre), and
six gains per eye (sclera and iris, RGB): the texture's iris is not the person's, so the iris gain
takes the person's iris colour and the sclera gain the exposure. The energy per eye over
``x = (yaw, pitch, g_sclera [3], g_iris [3])`` is

    E = w_photo / N sum_p,c (pred - I)^2 / sigma_photo^2 + w_iris |iris residual|^2 / sigma_px^2
        + |(yaw, pitch)|^2 / sigma_deg^2 + |g_iris - g_sclera|^2 / sigma_gain^2

(the iris and the prior terms of :mod:`fv_runtime.gaze`), minimised by Levenberg-Marquardt with
the analytic Jacobian (:func:`eye_residuals`: the screen-space barycentrics' derivative by the
projected vertices, the texture's bilinear gradient; a test checks it against finite
differences). The triangle under each pixel is held within one evaluation (the rendered colour is
continuous in the angles across triangle edges). The iris edge is about a pixel wide, so a
Gauss-Newton step sees only a pixel or two around it: the fit runs coarse to fine
(:attr:`PhotoGazeConfig.coarse_blur`), first with the photo and the texture blurred (a wider basin),
then as they are.

With :attr:`PhotoGazeConfig.binocular` both open eyes are refined in one Levenberg-Marquardt
over their 16 unknowns, the energy the two eyes' sum plus the binocular prior of
:func:`fv_runtime.gaze.binocular_residuals` (:func:`joint_residuals`); an eye whose opening shows
too little keeps the iris step's angles and enters the prior as a constant.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from .camera import euler_to_matrix
from .config import ConfigError
from .eyes import N_EYES, PlacedEyes, eye_model_of, gaze_rotation, gaze_rotation_and_derivatives
from .gaze import (BINOCULAR, GAZE_LIMIT_DEG, PIXEL_SIGMA_IRIS, PRIOR_DEG, SIGMA_DISPARITY_DEG, SIGMA_VERGENCE_DEG,
                   GazeFit, binocular_residuals, fixation_angles, iris_residuals)
from .iris import ROI_SCALE
from .raster import rasterize
from .render import vertex_normals
from .sh import sh_basis

log = logging.getLogger(__name__)

IRIS_EDGE_DEG = 33.0  # the texture's limbus where the provenance lacks eyes.texture_angles_deg
TEXELS_PER_PX = 3.0  # texture texels per window pixel of a 48-pixel eye (the coarse stages' blur)
IRIS_SOFT_DEG = 4.0  # width of the iris mask's soft step (the vertices are ~7 deg apart)


@dataclass(frozen=True)
class PhotoGazeConfig:
    """Settings of the photometric gaze refinement (the energy of the module docstring).

    Attributes:
        iterations: Levenberg-Marquardt steps per eye.
        w_photo: weight of the photometric term (it counts as this many pixels at ``sigma_photo``).
        sigma_photo: colour error scale, [0, 1] units.
        w_iris: weight of the iris model's centre (1: as in :func:`fv_runtime.gaze.fit_gaze`).
        sigma_gain: scale of the iris gains' difference from the sclera's.
        window: side of the eye window as a multiple of the eye corners' distance.
        max_eye_px: the eye corners' distance in the window at most this (larger eyes are downsampled).
        erode: pixels taken off the eye opening's edge (the fitted eyelid is not the photo's).
        shading: light the texture with the fit's SH light (else unlit).
        coarse_blur: coarse stages before the final one: the photo blurred by a Gaussian of
            this many window pixels and the texture by as much (:data:`TEXELS_PER_PX`).
        binocular: refine both eyes jointly with the binocular prior (:func:`joint_residuals`).
        sigma_vergence, sigma_disparity: its scales, degrees (:func:`fv_runtime.gaze.binocular_residuals`;
            the iris step's: weaker ones (3 / 1) scored better on the renders' tuning seeds
            5000-5023, whose truth is parallel eyes, but crossed the real photos' eyes by 9-23
            degrees: docs/eyes.md).
    """

    iterations: int = 10
    w_photo: float = 30.0
    sigma_photo: float = 0.05
    w_iris: float = 1.0
    sigma_gain: float = 0.5
    window: float = 1.3
    max_eye_px: int = 48
    erode: int = 1
    shading: bool = True
    coarse_blur: tuple[float, ...] = (1.5,)
    binocular: bool = BINOCULAR
    sigma_vergence: float = SIGMA_VERGENCE_DEG
    sigma_disparity: float = SIGMA_DISPARITY_DEG

    def __post_init__(self) -> None:
        for name in ("iterations", "max_eye_px", "erode"):
            v = getattr(self, name)
            lo = 0 if name == "erode" else 1
            if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= 10000:
                raise ConfigError(f"gaze photometric {name} must be an integer in [{lo}, 10000], got {v!r}")
        for name in ("w_photo", "sigma_photo", "w_iris", "sigma_gain", "window", "sigma_vergence", "sigma_disparity"):
            v = getattr(self, name)
            may_be_zero = name in ("w_photo", "w_iris")
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0 or (
                    v == 0 and not may_be_zero):
                need = "a non-negative" if may_be_zero else "a positive"
                raise ConfigError(f"gaze photometric {name} must be {need} number, got {v!r}")
        if not isinstance(self.coarse_blur, tuple) or len(self.coarse_blur) > 8 or not all(
                isinstance(b, (int, float)) and not isinstance(b, bool) and math.isfinite(b) and 0 <= b <= 20
                for b in self.coarse_blur):
            raise ConfigError(f"gaze photometric coarse_blur must be a tuple of at most 8 numbers in [0, 20], "
                              f"got {self.coarse_blur!r}")
        for name in ("shading", "binocular"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"gaze photometric {name} must be true or false, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class EyeGeometry:
    """One placed eyeball and its view: what :func:`eye_residuals` renders.

    Attributes:
        centre: ``[3]`` the eyeball's centre (model frame); scale: its scale about it.
        rest: ``[n, 3]`` its vertices less its rest centre, at rest gaze.
        triangles: ``[T, 3] int`` (outward winding); tri_uv: ``[T, 3] int`` into ``uv [m, 2]``.
        vertex_angle: ``[n]`` each rest vertex's angle from the eye's axis (degrees).
        texture: ``[S, S, 3] float64`` in [0, 1] (row 0 at v = 1).
        iris_edge_deg: the texture's limbus, degrees off the axis.
        lever: ``[3]`` the rest iris point less the rest centre (what the gaze turns).
        pose: ``[6]`` head pose; camera: ``[3]`` ``(f, cx, cy)`` of the window (continuous pixels).
    """

    centre: np.ndarray
    scale: float
    rest: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray
    tri_uv: np.ndarray
    vertex_angle: np.ndarray
    texture: np.ndarray
    iris_edge_deg: float
    lever: np.ndarray
    pose: np.ndarray
    camera: np.ndarray


@dataclass(frozen=True)
class EyeObservation:
    """The photo inside one eye opening: ``xy [P, 2]`` window pixel centres (continuous),
    ``rgb [P, 3] float64`` in [0, 1], ``shade [P, 3]`` the SH shading (mean 1), ``iris_target [2]``
    and ``sigma_px`` (window pixels) of the iris model's centre, ``window_size (w, h)``."""

    xy: np.ndarray
    rgb: np.ndarray
    shade: np.ndarray
    iris_target: np.ndarray
    sigma_px: float
    window_size: tuple[int, int]


def eye_screen(geom: EyeGeometry, angles_deg) -> tuple[np.ndarray, np.ndarray]:
    """The eyeball turned by ``angles_deg [2]`` projected into the window: ``(screen [n, 3]``
    (x, y continuous pixels, positive depth), ``d_xy [n, 2, 2]`` the derivative of x, y by yaw and
    pitch in degrees)."""
    r, dr_yaw, dr_pitch = gaze_rotation_and_derivatives(angles_deg)
    head = euler_to_matrix(geom.pose[:3])
    rest = geom.rest
    p = (geom.centre + geom.scale * rest @ r.T) @ head.T + np.asarray(geom.pose[3:], np.float64)
    dp = np.stack([geom.scale * rest @ dr_yaw.T @ head.T, geom.scale * rest @ dr_pitch.T @ head.T], 2)  # [n, 3, 2]
    f, cx, cy = (float(c) for c in geom.camera)
    d = -p[:, 2]
    screen = np.stack([cx + f * p[:, 0] / d, cy - f * p[:, 1] / d, d], 1)
    dx = f / d[:, None] * dp[:, 0] + f * p[:, 0, None] / d[:, None] ** 2 * dp[:, 2]
    dy = -f / d[:, None] * dp[:, 1] - f * p[:, 1, None] / d[:, None] ** 2 * dp[:, 2]
    return screen, np.stack([dx, dy], 1)


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _barycentrics_and_derivatives(corners, d_corners, xy):
    """Screen-space barycentrics ``[P, 3]`` of points ``xy [P, 2]`` in triangles ``corners [P, 3,
    2]`` and their derivatives ``[P, 3, 2]`` by the parameters that move the corners (``d_corners
    [P, 3, 2, 2]``: corner, x/y, parameter)."""
    u, v, w = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0], xy - corners[:, 0]
    du, dv, dw = (d_corners[:, 1] - d_corners[:, 0], d_corners[:, 2] - d_corners[:, 0], -d_corners[:, 0])
    area = _cross(u, v)
    area = np.where(np.abs(area) < 1e-12, 1e-12, area)
    n1, n2 = _cross(w, v), _cross(u, w)
    # derivatives of the cross products, per parameter: cross(da, b) + cross(a, db)
    dcross = lambda a, da, b, db: (da[:, 0] * b[:, 1, None] - da[:, 1] * b[:, 0, None]  # noqa: E731
                                   + a[:, 0, None] * db[:, 1] - a[:, 1, None] * db[:, 0])
    d_area, d_n1, d_n2 = dcross(u, du, v, dv), dcross(w, dw, v, dv), dcross(u, du, w, dw)
    b1, b2 = n1 / area, n2 / area
    db1 = (d_n1 - b1[:, None] * d_area) / area[:, None]
    db2 = (d_n2 - b2[:, None] * d_area) / area[:, None]
    bary = np.stack([1 - b1 - b2, b1, b2], 1)
    return bary, np.stack([-db1 - db2, db1, db2], 1)


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``texture [Ht, Wt, 3] float64`` sampled bilinearly at ``uv [P, 2]`` (v up, clamped at the
    edges as :func:`fv_runtime.render.sample_bilinear`): ``(colour [P, 3], d colour / d uv [P, 3, 2])``."""
    ht, wt = texture.shape[:2]
    x = uv[:, 0] * wt - 0.5
    y = (1.0 - uv[:, 1]) * ht - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    xa, xb = (np.clip(x0 + d, 0, wt - 1).astype(np.int64) for d in (0, 1))
    ya, yb = (np.clip(y0 + d, 0, ht - 1).astype(np.int64) for d in (0, 1))
    t00, t01, t10, t11 = texture[ya, xa], texture[ya, xb], texture[yb, xa], texture[yb, xb]
    colour = (t00 * (1 - fx) + t01 * fx) * (1 - fy) + (t10 * (1 - fx) + t11 * fx) * fy
    d_x = (t01 - t00) * (1 - fy) + (t11 - t10) * fy
    d_y = (t10 - t00) * (1 - fx) + (t11 - t01) * fx
    return colour, np.stack([d_x * wt, -d_y * ht], 2)


def rasterize_eye(geom: EyeGeometry, angles_deg, width: int, height: int, impl: str = "egl") -> np.ndarray:
    """``[height, width] int32`` the eyeball's triangle at each window pixel (-1: none)."""
    screen, _ = eye_screen(geom, angles_deg)
    return rasterize(screen.astype(np.float32), geom.triangles, width, height, impl=impl).tri_id


def eye_appearance(geom: EyeGeometry, angles_deg, xy: np.ndarray, tri: np.ndarray):
    """At points ``xy [P, 2]`` in triangles ``tri [P]`` of the eyeball turned by ``angles_deg``:
    ``(texture colour [P, 3], its derivative by (yaw, pitch) [P, 3, 2], iris mask [P], its
    derivative [P, 2])``."""
    screen, d_xy = eye_screen(geom, angles_deg)
    t = np.asarray(geom.triangles)[tri]
    bary, d_bary = _barycentrics_and_derivatives(screen[t][..., :2], d_xy[t], np.asarray(xy, np.float64))
    corner_uv = np.asarray(geom.uv, np.float64)[np.asarray(geom.tri_uv)[tri]]  # [P, 3, 2]
    uv = np.einsum("pk,pkc->pc", bary, corner_uv)
    d_uv = np.einsum("pka,pkc->pca", d_bary, corner_uv)  # [P, 2 (u, v), 2 (angles)]
    colour, d_colour_uv = sample_texture(geom.texture, uv)
    d_colour = np.einsum("pcu,pua->pca", d_colour_uv, d_uv)
    ang = np.einsum("pk,pk->p", bary, geom.vertex_angle[t])
    d_ang = np.einsum("pka,pk->pa", d_bary, geom.vertex_angle[t])
    s = (geom.iris_edge_deg - ang) / IRIS_SOFT_DEG + 0.5
    inside = (s > 0) & (s < 1)
    mask = np.clip(s, 0, 1)
    d_mask = np.where(inside[:, None], -d_ang / IRIS_SOFT_DEG, 0.0)
    return colour, d_colour, mask, d_mask


def eye_residuals(x: np.ndarray, geom: EyeGeometry, obs: EyeObservation, tri: np.ndarray,
                  config: PhotoGazeConfig) -> tuple[np.ndarray, np.ndarray]:
    """The weighted residuals of one eye's energy (module docstring) at ``x [8]`` = (yaw, pitch
    degrees, sclera gains [3], iris gains [3]) with the triangle under each observed pixel ``tri
    [P]`` (-1: the eyeball does not cover it now; left out): ``(r [3 P + 7], J [3 P + 7, 8])``."""
    x = np.asarray(x, np.float64)
    a, gs, gi = x[:2], x[2:5], x[5:8]
    n = len(obs.xy)
    on = tri >= 0
    r_photo = np.zeros((n, 3))
    j_photo = np.zeros((n, 3, 8))
    if on.any():
        colour, d_colour, mask, d_mask = eye_appearance(geom, a, obs.xy[on], tri[on])
        gain = gs * (1 - mask[:, None]) + gi * mask[:, None]  # [p, 3]
        shade = obs.shade[on]
        r_photo[on] = shade * colour * gain - obs.rgb[on]
        j_photo[on, :, :2] = shade[..., None] * (d_colour * gain[..., None]
                                                 + colour[..., None] * (gi - gs)[:, None] * d_mask[:, None, :])
        for c in range(3):
            j_photo[on, c, 2 + c] = shade[:, c] * colour[:, c] * (1 - mask)
            j_photo[on, c, 5 + c] = shade[:, c] * colour[:, c] * mask
    k = math.sqrt(config.w_photo / max(n, 1)) / config.sigma_photo
    r_iris, j_iris = iris_residuals(a, geom.centre, geom.scale, geom.lever, geom.pose, geom.camera, obs.iris_target)
    ki = math.sqrt(config.w_iris) / obs.sigma_px
    j_gain = np.zeros((3, 8))
    j_gain[:, 2:5], j_gain[:, 5:8] = -np.eye(3) / config.sigma_gain, np.eye(3) / config.sigma_gain
    j_prior = np.zeros((2, 8))
    j_prior[:, :2] = np.eye(2) / PRIOR_DEG
    r = np.concatenate([k * r_photo.ravel(), ki * r_iris, a / PRIOR_DEG, (gi - gs) / config.sigma_gain])
    j_ang = np.zeros((2, 8))
    j_ang[:, :2] = ki * j_iris
    return r, np.concatenate([k * j_photo.reshape(-1, 8), j_ang, j_prior, j_gain])


def joint_residuals(x: np.ndarray, geoms: list, obss: list, tris: list, config: PhotoGazeConfig,
                    fixation: np.ndarray, held: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both eyes' weighted residuals with the binocular prior, ``x [8 k]`` the :func:`eye_residuals`
    unknowns of the ``k`` open eyes (those whose ``geoms[e]`` is not ``None``, in eye order) and
    ``held [2, 2]`` the angles of the others; ``fixation [2, 2]`` :func:`fv_runtime.gaze.fixation_angles`.
    Returns ``(r, J [len(r), 8 k])``: the open eyes' :func:`eye_residuals` stacked, then the prior's 2."""
    x = np.asarray(x, np.float64)
    open_eyes = [e for e in range(N_EYES) if geoms[e] is not None]
    angles = np.array(held, np.float64)
    rs, js = [], []
    for k, e in enumerate(open_eyes):
        xe = x[8 * k:8 * k + 8]
        angles[e] = xe[:2]
        r, j = eye_residuals(xe, geoms[e], obss[e], tris[e], config)
        block = np.zeros((len(r), len(x)))
        block[:, 8 * k:8 * k + 8] = j
        rs.append(r)
        js.append(block)
    rb, jb = binocular_residuals(angles, fixation, config.sigma_vergence, config.sigma_disparity)
    j_bin = np.zeros((2, len(x)))
    for k, e in enumerate(open_eyes):
        j_bin[:, 8 * k:8 * k + 2] = jb[:, 2 * e:2 * e + 2]
    return np.concatenate(rs + [rb]), np.concatenate(js + [j_bin])


def refine_eyes(geoms: list, obss: list, start_deg: np.ndarray, config: PhotoGazeConfig, fixation: np.ndarray,
                impl: str = "egl") -> np.ndarray:
    """``[2, 2]`` both eyes' angles by one Levenberg-Marquardt on :func:`joint_residuals` from
    ``start_deg [2, 2]`` (an eye whose ``geoms[e]`` is ``None`` held at its start)."""
    start = np.array(start_deg, np.float64)
    open_eyes = [e for e in range(N_EYES) if geoms[e] is not None]
    if not open_eyes:
        return start
    ijs = [None if geoms[e] is None else np.floor(obss[e].xy).astype(np.int64) for e in range(N_EYES)]

    def triangles_at(x):
        tris = [None] * N_EYES
        for k, e in enumerate(open_eyes):
            w, h = obss[e].window_size
            tris[e] = rasterize_eye(geoms[e], x[8 * k:8 * k + 2], w, h, impl)[ijs[e][:, 1], ijs[e][:, 0]]
        return tris

    x = np.concatenate([np.r_[start[e], np.ones(6)] for e in open_eyes])
    tris = triangles_at(x)
    for k, e in enumerate(open_eyes):
        x[8 * k + 2:8 * k + 8] = initial_gains(geoms[e], obss[e], start[e], tris[e])
    angle_idx = np.concatenate([[8 * k, 8 * k + 1] for k in range(len(open_eyes))])
    x = levenberg_marquardt(x, joint_residuals(x, geoms, obss, tris, config, fixation, start),
                            lambda x_new: joint_residuals(x_new, geoms, obss, triangles_at(x_new), config, fixation,
                                                          start),
                            angle_idx, config.iterations)
    out = start.copy()
    for k, e in enumerate(open_eyes):
        out[e] = x[8 * k:8 * k + 2]
    return out


def initial_gains(geom: EyeGeometry, obs: EyeObservation, angles_deg, tri: np.ndarray) -> np.ndarray:
    """``[6]`` (sclera, iris) gains per channel by linear least squares at ``angles_deg``
    (ones where the opening shows too little to fit them)."""
    on = tri >= 0
    if on.sum() < 4:
        return np.ones(6)
    colour, _, mask, _ = eye_appearance(geom, angles_deg, obs.xy[on], tri[on])
    out = np.ones(6)
    for c in range(3):
        base = obs.shade[on, c] * colour[:, c]
        a = np.stack([base * (1 - mask), base * mask], 1)
        h = a.T @ a + 1e-3 * np.eye(2) * max(np.trace(a.T @ a), 1e-9)
        g = np.linalg.solve(h, a.T @ obs.rgb[on, c] + 1e-3 * max(np.trace(a.T @ a), 1e-9) * np.ones(2))
        out[c], out[3 + c] = g
    return out


def refine_eye(geom: EyeGeometry, obs: EyeObservation, start_deg, config: PhotoGazeConfig,
               impl: str = "egl") -> tuple[np.ndarray, np.ndarray]:
    """``(angles [2] degrees, gains [6])`` of one eye by Levenberg-Marquardt from ``start_deg``."""
    w, h = obs.window_size
    ij = np.floor(obs.xy).astype(np.int64)

    def triangles_at(a):
        return rasterize_eye(geom, a, w, h, impl)[ij[:, 1], ij[:, 0]]

    x = np.r_[np.asarray(start_deg, np.float64), np.ones(6)]
    tri = triangles_at(x[:2])
    x[2:] = initial_gains(geom, obs, x[:2], tri)
    x = levenberg_marquardt(x, eye_residuals(x, geom, obs, tri, config),
                            lambda x_new: eye_residuals(x_new, geom, obs, triangles_at(x_new[:2]), config),
                            np.arange(2), config.iterations)
    return x[:2], x[2:]


def levenberg_marquardt(x: np.ndarray, first, residuals, angle_idx: np.ndarray, iterations: int) -> np.ndarray:
    """Levenberg-Marquardt from ``x [n]`` (``first = (r, J)`` its residuals and Jacobian) with
    ``residuals(x) -> (r, J)``; the entries ``angle_idx`` (gaze angles, degrees) are clipped to
    +-:data:`~fv_runtime.gaze.GAZE_LIMIT_DEG` after each step. Stops after ``iterations``, when no
    damping lowers the cost, or when the angles move less than 1e-3 degrees. Returns the ``x``."""
    r, j = first
    cost, lam = r @ r, 1e-3
    for _ in range(iterations):
        hess, grad = j.T @ j, j.T @ r
        improved = False
        for _ in range(6):
            step = np.linalg.solve(hess + lam * np.diag(np.diag(hess) + 1e-9), -grad)
            x_new = x + step
            x_new[angle_idx] = np.clip(x_new[angle_idx], -GAZE_LIMIT_DEG, GAZE_LIMIT_DEG)
            r_new, j_new = residuals(x_new)
            if r_new @ r_new < cost:
                x, r, j, cost = x_new, r_new, j_new, r_new @ r_new
                lam = max(lam / 10, 1e-7)
                improved = True
                break
            lam *= 10
        if not improved or np.abs(step[angle_idx]).max() < 1e-3:
            break
    return x


def _window(image_rgb: np.ndarray, centre_px: np.ndarray, eye_px: float, config: PhotoGazeConfig):
    """The photo around one eye: ``(rgb [h, w, 3] float64 in [0, 1], valid [h, w] bool, x0, y0,
    scale)``; window pixel centre ``(j + 0.5, i + 0.5)`` is image point ``(x0, y0) + (j + 0.5, i + 0.5) / scale``."""
    side = max(int(round(config.window * eye_px)), 8)
    scale = min(1.0, config.max_eye_px / max(eye_px, 1e-9))
    x0, y0 = int(round(centre_px[0] - side / 2)), int(round(centre_px[1] - side / 2))
    h_img, w_img = image_rgb.shape[:2]
    canvas = np.zeros((side, side, 3), np.uint8)
    valid = np.zeros((side, side), np.uint8)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + side, w_img), min(y0 + side, h_img)
    if sx1 > sx0 and sy1 > sy0:
        canvas[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = image_rgb[sy0:sy1, sx0:sx1]
        valid[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = 1
    out = max(int(round(side * scale)), 4)
    if out != side:
        canvas = cv2.resize(canvas, (out, out), interpolation=cv2.INTER_AREA)
        valid = cv2.resize(valid, (out, out), interpolation=cv2.INTER_NEAREST)
    return canvas.astype(np.float64) / 255.0, valid.astype(bool), x0, y0, out / side


def eye_geometry(placed: PlacedEyes, e: int, model, pose: np.ndarray, camera: np.ndarray) -> EyeGeometry:
    """Eye ``e`` of ``placed`` (the bundle's :class:`~fv_runtime.eyes.EyeModel` ``model``) seen
    by ``camera [3]`` at head ``pose [6]``."""
    rest = np.asarray(placed.rest[e], np.float64)
    axis = placed.iris[e] / np.linalg.norm(placed.iris[e])
    angle = np.degrees(np.arccos(np.clip(rest @ axis / np.maximum(np.linalg.norm(rest, axis=1), 1e-12), -1, 1)))
    geom = EyeGeometry(centre=np.asarray(placed.centres[e], np.float64), scale=float(placed.scales[e]), rest=rest,
                       triangles=np.asarray(model.triangles[e], np.int32), uv=model.uv,
                       tri_uv=model.tri_uv if e == 0 else model.tri_uv[:, ::-1], vertex_angle=angle,
                       texture=np.asarray(model.texture, np.float64) / 255.0,
                       iris_edge_deg=float(model.bundle.manifest.provenance.get("eyes", {}).get(
                           "texture_angles_deg", {}).get("iris", IRIS_EDGE_DEG)),
                       lever=np.asarray(placed.iris[e], np.float64), pose=np.asarray(pose, np.float64),
                       camera=np.asarray(camera, np.float64))
    return geom


def observe_eye(image_rgb: np.ndarray, geom: EyeGeometry, face_camera: np.ndarray, face_triangles: np.ndarray,
                start_deg, iris_target: np.ndarray, iris_radius: float, eye_px: float, light: np.ndarray | None,
                config: PhotoGazeConfig, impl: str = "egl") -> tuple[EyeGeometry, EyeObservation, np.ndarray] | None:
    """One eye's window of ``image_rgb [H, W, 3] uint8`` and what the photo shows in its opening.

    Args:
        image_rgb: the photo; geom: the eye seen by the photo's camera (:func:`eye_geometry`).
        face_camera: ``[n, 3]`` the fitted face's vertices in the camera frame; face_triangles: ``[t, 3]``.
        start_deg: ``[2]`` the angles the opening is found at (the iris step's).
        iris_target: ``[2]`` the iris model's centre (continuous image pixels); iris_radius: its radius.
        eye_px: the eye corners' distance in the photo (pixels; sizes the window).
        light: ``[27]`` the fit's SH light (camera-space normals), or ``None`` (unlit).

    Returns:
        ``(geom in the window's camera, observation, the window [h, w, 3] float64)``, or ``None``
        where the opening shows fewer than 12 pixels of eyeball (a closed eye: the iris step's
        angles stand).
    """
    f, cx, cy = (float(c) for c in geom.camera)
    r = gaze_rotation(*start_deg)
    head = euler_to_matrix(geom.pose[:3])
    p = head @ (geom.centre + geom.scale * r @ geom.lever) + geom.pose[3:]
    centre_px = np.array([cx + f * p[0] / -p[2], cy - f * p[1] / -p[2]])  # the window is centred on the iris point
    rgb, valid, x0, y0, s = _window(image_rgb, centre_px, eye_px, config)
    size = rgb.shape[0]
    geom = replace(geom, camera=np.array([f * s, (cx - x0) * s, (cy - y0) * s]))
    fw, cxw, cyw = geom.camera
    fc = np.asarray(face_camera, np.float64)
    face_screen = np.stack([cxw + fw * fc[:, 0] / -fc[:, 2], cyw - fw * fc[:, 1] / -fc[:, 2], -fc[:, 2]], 1)
    face_depth = rasterize(face_screen.astype(np.float32), face_triangles, size, size, impl=impl).depth
    screen, _ = eye_screen(geom, start_deg)
    eye = rasterize(screen.astype(np.float32), geom.triangles, size, size, impl=impl)
    opening = ((eye.tri_id >= 0) & (eye.depth < face_depth) & valid).astype(np.uint8)
    if config.erode:
        opening = cv2.erode(opening, np.ones((3, 3), np.uint8), iterations=config.erode)
    ii, jj = np.nonzero(opening)
    if len(ii) < 12:
        return None
    xy = np.stack([jj + 0.5, ii + 0.5], 1)
    if config.shading and light is not None:
        t = eye.tri_id[ii, jj]
        bary, _ = _barycentrics_and_derivatives(screen[geom.triangles[t]][..., :2], np.zeros((len(t), 3, 2, 2)), xy)
        turned = geom.centre + geom.scale * geom.rest @ r.T
        normals = vertex_normals(turned, geom.triangles, np.float64) @ head.T
        n = np.einsum("pk,pkc->pc", bary, normals[geom.triangles[t]])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        irr = np.maximum(sh_basis(n) @ np.asarray(light, np.float64).reshape(3, 9).T, 1e-3)
        shade = irr / irr.mean(0)
    else:
        shade = np.ones((len(xy), 3))
    obs = EyeObservation(xy=xy, rgb=rgb[ii, jj], shade=shade, iris_target=(np.asarray(iris_target) - [x0, y0]) * s,
                         sigma_px=PIXEL_SIGMA_IRIS * max(iris_radius, 0.5) * s, window_size=(size, size))
    return geom, obs, rgb


def _blurred(geom: EyeGeometry, obs: EyeObservation, window: np.ndarray, blur: float):
    """``(geom, obs)`` with the texture and the photo blurred by ``blur`` window pixels (as they are for 0)."""
    if blur <= 0:
        return geom, obs
    ij = np.floor(obs.xy).astype(np.int64)
    rgb = cv2.GaussianBlur(window, (0, 0), blur)[ij[:, 1], ij[:, 0]]
    return replace(geom, texture=cv2.GaussianBlur(geom.texture, (0, 0), blur * TEXELS_PER_PX)), replace(obs, rgb=rgb)


def refine_gaze(bundle, image_rgb: np.ndarray, gaze: GazeFit, face_vertices: np.ndarray, face_triangles: np.ndarray,
                pose: np.ndarray, camera: np.ndarray, light: np.ndarray | None = None,
                config: PhotoGazeConfig | None = None, impl: str = "egl") -> GazeFit:
    """``gaze`` (the iris step's, :func:`fv_runtime.gaze.fit_gaze`) refined photometrically.

    Args:
        bundle: the bundle with eyes; image_rgb: ``[H, W, 3] uint8`` the photo.
        gaze: the iris step's fit (its placed eyeballs, iris targets and radii are used).
        face_vertices: ``[n, 3]`` the fitted face (with expression, model frame); face_triangles: ``[t, 3]``.
        pose: ``[6]`` head pose; camera: ``[3]`` the photo's ``(f, cx, cy)``.
        light: ``[27]`` the fit's SH light, or ``None`` (the texture unlit).
        config: :class:`PhotoGazeConfig` (``None``: the defaults).

    Returns:
        A :class:`~fv_runtime.gaze.GazeFit` with the refined angles and the iris points they
        project to; an eye whose opening shows too little keeps the iris step's angles.
    """
    config = config or PhotoGazeConfig()
    model = eye_model_of(bundle)
    if model is None:
        return gaze
    pose = np.asarray(pose, np.float64)
    face_camera = np.asarray(face_vertices, np.float64) @ euler_to_matrix(pose[:3]).T + pose[3:]
    angles = np.array(gaze.angles, np.float64)
    blurs = (*config.coarse_blur, 0.0)  # coarse to fine
    stages = [[None] * N_EYES for _ in blurs]  # per stage, per eye: (geom, obs) or None
    for e in range(N_EYES):
        geom = eye_geometry(gaze.placed, e, model, pose, camera)
        eye = None if gaze.eyes is None else gaze.eyes[e]  # a replayed track's fit has no eye points
        eye_px = eye.crop_side / ROI_SCALE if eye is not None else 8 * float(gaze.iris_radius[e])
        seen = observe_eye(image_rgb, geom, face_camera, np.asarray(face_triangles, np.int32), angles[e],
                           gaze.iris_target[e], float(gaze.iris_radius[e]), eye_px, light, config, impl)
        if seen is None:
            log.debug("eye %d: the opening shows too little eyeball; the iris step's gaze stands", e)
            continue
        for k, blur in enumerate(blurs):
            stages[k][e] = _blurred(*seen, blur)
    if config.binocular:
        fixation = fixation_angles(gaze.placed.centres, pose)
        for stage in stages:
            angles = refine_eyes([s and s[0] for s in stage], [s and s[1] for s in stage], angles, config, fixation,
                                 impl)
    else:
        for e in range(N_EYES):
            for stage in stages:
                if stage[e] is not None:
                    angles[e], _ = refine_eye(*stage[e], angles[e], config, impl)
    fitted = np.array([iris_residuals(angles[e], gaze.placed.centres[e], gaze.placed.scales[e], gaze.placed.iris[e],
                                      pose, camera, gaze.iris_target[e])[0] for e in range(N_EYES)]) + gaze.iris_target
    return replace(gaze, angles=angles, iris_fitted=fitted)


__all__ = ["EyeGeometry", "EyeObservation", "PhotoGazeConfig", "eye_appearance", "eye_geometry", "eye_residuals",
           "eye_screen", "joint_residuals", "observe_eye", "refine_eye", "refine_eyes", "refine_gaze", "sample_texture"]
