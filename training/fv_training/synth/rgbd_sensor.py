"""A simulated consumer structured-light RGB-D sensor (the coarse capture of paper §3.1).

One camera centre carries a depth camera and a colour camera (a registered RGB-D frame); both
use the runtime's camera convention (:mod:`fv_runtime.camera`: looking down -z, y up,
``u = cx + f X / d``, ``v = cy - f Y / d``, depth ``d = -Z``). Units are centimetres.

Depth (Kinect-v1-like at QVGA, tuned to the better short-range structured-light sensors that
the paper prefers below 1 m):

- resolution ``depth_width x depth_height`` at focal ``depth_focal`` (320 x 240 at 290 px is
  Kinect v1's 57.8 degrees horizontal field of view): at 70 cm a pixel covers 2.4 mm;
- disparity quantization: a structured-light sensor measures disparity ``u = K / z`` in
  sub-pixel steps, so the depth step grows as ``z^2``; ``step_mm`` is the step at 1 m
  (Kinect v1: about 3 mm at 1 m and 7 cm at 5 m, Khoshelham & Elberink 2012; default 2 mm,
  i.e. 1 mm at 70 cm);
- noise: Gaussian in disparity, hence ``sigma_z(z) = noise_mm * (z / 1 m)^2`` (Khoshelham &
  Elberink 2012: random error growing quadratically to about 4 cm at 5 m, i.e. about 1.4 mm
  at 1 m; Nguyen et al. 2012: about 1.9 mm at 1 m; default 1.5 mm, i.e. 0.74 mm at 70 cm);
- holes: (a) grazing angles: the projected pattern is stretched where the surface turns away
  from the camera or the projector, so pixels whose angle (normal vs. ray, the larger of the
  camera's and the projector's) exceeds a threshold drawn per pixel from a smooth random field
  between ``grazing_start_deg`` and ``grazing_end_deg`` get no depth (this is what leaves the
  cheeks' sides barely visible in frontal views); (b) projector shadows: the projector sits
  ``baseline_cm`` to the camera's +x, and pixels it cannot see (beside the nose) get none;
  (c) speckle: random blobs of lost matches (``speckle`` = fraction of seed pixels, each
  dilated to a 3 x 3 blob); (d) edges: pixels next to a depth jump of more than ``jump_cm``
  or to a hole or the silhouette (mixed pixels), eroded ``edge_px`` pixels; (e) range: only
  ``min_range_cm .. max_range_cm``. The frame holds the face only (the background is
  segmented away, as a depth threshold does), 0 where there is no depth.

Colour: the mesh's per-vertex albedo lit by second-order spherical harmonics at the
camera-space normals (:func:`fv_runtime.sh.shade`, as :mod:`fv_training.synth.synthetic_faces`),
rendered over a background with eyes and mouth interior painted behind the mesh's holes,
plus Gaussian sensor noise of ``rgb_noise`` 8-bit levels.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
from fv_runtime.camera import camera_to_screen
from fv_runtime.raster import barycentrics, rasterize
from fv_runtime.render import vertex_normals
from fv_runtime.sh import shade

from .synthetic_faces import _paint_holes


@dataclass(frozen=True)
class SensorConfig:
    """The simulated sensor (see the module docstring for the models).

    Attributes:
        depth_width, depth_height: depth image size, pixels.
        depth_focal: depth camera focal length, pixels (principal point at the centre).
        rgb_width, rgb_height: colour image size, pixels.
        rgb_focal: colour camera focal length, pixels (principal point at the centre).
        noise_mm: depth noise standard deviation at 1 m, mm (grows as z^2).
        step_mm: disparity quantization step expressed as depth at 1 m, mm (grows as z^2).
        baseline_cm: projector offset along the camera's +x, cm (projector shadows).
        grazing_start_deg, grazing_end_deg: range of the per-pixel grazing-angle threshold.
        speckle: fraction of pixels that seed a 3 x 3 dropout blob.
        edge_px: erosion of the valid region at silhouettes, holes and depth jumps, pixels.
        jump_cm: a depth difference to a 4-neighbour above this is a discontinuity.
        min_range_cm, max_range_cm: working range of the sensor.
        rgb_noise: colour noise standard deviation, 8-bit levels.
    """

    depth_width: int = 320
    depth_height: int = 240
    depth_focal: float = 290.0
    rgb_width: int = 640
    rgb_height: int = 480
    rgb_focal: float = 525.0
    noise_mm: float = 1.5
    step_mm: float = 2.0
    baseline_cm: float = 7.5
    grazing_start_deg: float = 60.0
    grazing_end_deg: float = 78.0
    speckle: float = 0.002
    edge_px: int = 1
    jump_cm: float = 1.0
    min_range_cm: float = 40.0
    max_range_cm: float = 300.0
    rgb_noise: float = 2.0

    def __post_init__(self) -> None:
        for name in ("depth_width", "depth_height", "rgb_width", "rgb_height"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not 16 <= v <= 8192:
                raise ValueError(f"{name} must be an integer in [16, 8192], got {v!r}")
        if not isinstance(self.edge_px, (int, np.integer)) or not 0 <= self.edge_px <= 10:
            raise ValueError(f"edge_px must be an integer in [0, 10], got {self.edge_px!r}")
        for name in ("depth_focal", "rgb_focal", "step_mm", "jump_cm", "min_range_cm", "max_range_cm"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        for name in ("noise_mm", "baseline_cm", "rgb_noise"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a non-negative number, got {v!r}")
        if not 0 <= self.speckle < 1:
            raise ValueError(f"speckle must be in [0, 1), got {self.speckle!r}")
        if not 0 < self.grazing_start_deg <= self.grazing_end_deg <= 90:
            raise ValueError("grazing angles must satisfy 0 < start <= end <= 90 degrees, got "
                             f"{self.grazing_start_deg!r}, {self.grazing_end_deg!r}")
        if self.min_range_cm >= self.max_range_cm:
            raise ValueError("min_range_cm must be below max_range_cm")

    @property
    def depth_intrinsics(self) -> np.ndarray:
        """``[3] float64`` (f, cx, cy) of the depth camera."""
        return np.array([self.depth_focal, self.depth_width / 2, self.depth_height / 2])

    @property
    def rgb_intrinsics(self) -> np.ndarray:
        """``[3] float64`` (f, cx, cy) of the colour camera."""
        return np.array([self.rgb_focal, self.rgb_width / 2, self.rgb_height / 2])

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Frame:
    """One simulated RGB-D frame.

    Attributes:
        depth: ``[h, w] float32`` depth along the view axis, cm, 0 = no data.
        rgb: ``[H, W, 3] uint8`` colour image.
        clean_depth: ``[h, w] float32`` the exact depth of the surface at every covered pixel
            (0 elsewhere), before holes, noise and quantization.
    """

    depth: np.ndarray
    rgb: np.ndarray
    clean_depth: np.ndarray


# --------------------------------------------------------------------------- depth model


def _disparity_scale(sensor: SensorConfig) -> float:
    """``K`` of ``u = K / z`` (z in cm, u in quantization steps): ``dz/du = z^2 / K``, so the
    step at 100 cm is ``1e4 / K`` cm = ``step_mm`` mm."""
    return 1e4 / (sensor.step_mm / 10.0)


def depth_noise_sigma(z: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """Standard deviation of the depth noise at depth ``z`` (cm): same shape, cm."""
    return (sensor.noise_mm / 10.0) * (np.asarray(z, np.float64) / 100.0) ** 2


def quantize_depth(z: np.ndarray, sensor: SensorConfig, rng: np.random.Generator | None = None) -> np.ndarray:
    """Noise (when ``rng`` is given) and disparity quantization of depths ``z`` (cm, > 0).

    Returns an array of ``z``'s shape, float64: ``K / round(K / z + n)`` with ``n`` Gaussian
    of ``noise_mm / step_mm`` steps, i.e. depth noise of :func:`depth_noise_sigma`.
    """
    k = _disparity_scale(sensor)
    u = k / np.asarray(z, np.float64)
    if rng is not None and sensor.noise_mm > 0:
        u = u + rng.standard_normal(u.shape) * (sensor.noise_mm / sensor.step_mm)
    return k / np.maximum(np.round(u), 1.0)


def _smooth_field(rng: np.random.Generator, height: int, width: int, cell: int = 8) -> np.ndarray:
    """``[h, w] float32`` smooth random field, roughly uniform in [0, 1]."""
    small = rng.random((height // cell + 3, width // cell + 3)).astype(np.float32)
    big = cv2.resize(small, ((width // cell + 3) * cell, (height // cell + 3) * cell),
                     interpolation=cv2.INTER_CUBIC)
    f = big[cell:cell + height, cell:cell + width]
    lo, hi = np.percentile(f, [1, 99])
    return np.clip((f - lo) / max(hi - lo, 1e-6), 0.0, 1.0)


def render_depth(vertices: np.ndarray, triangles: np.ndarray, sensor: SensorConfig,
                 impl: str = "numpy") -> tuple[np.ndarray, np.ndarray]:
    """Exact depth and per-pixel surface normal of a mesh seen by the depth camera.

    Args:
        vertices: ``[n, 3]`` camera-frame vertices, cm.
        triangles: ``[t, 3] int32``, counter-clockwise seen from outside.
        impl: rasterizer, ``"numpy"`` or ``"egl"`` (:func:`fv_runtime.raster.rasterize`).

    Returns:
        ``(depth [h, w] float32`` (0 = background), ``normals [h, w, 3] float32`` unit outward
        normals of the visible triangles, camera frame (zeros in the background)).
    """
    v = np.asarray(vertices, np.float64)
    screen = camera_to_screen(v, sensor.depth_intrinsics)
    r = rasterize(screen, triangles, sensor.depth_width, sensor.depth_height, impl=impl)
    hit = r.tri_id >= 0
    depth = np.where(hit, r.depth, 0.0).astype(np.float32)
    tri = np.asarray(triangles)[r.tri_id[hit]]
    fn = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    normals = np.zeros(depth.shape + (3,), np.float32)
    normals[hit] = fn
    return depth, normals


def degrade_depth(depth: np.ndarray, normals: np.ndarray, sensor: SensorConfig,
                  rng: np.random.Generator) -> np.ndarray:
    """Turn an exact depth image into a sensor frame (holes, noise, quantization).

    Args:
        depth: ``[h, w]`` exact depth, cm, 0 = background.
        normals: ``[h, w, 3]`` unit outward surface normals, camera frame.
        rng: source of every random draw.

    Returns:
        ``[h, w] float32`` depth, cm, 0 = no data.
    """
    h, w = depth.shape
    out = np.zeros((h, w), np.float32)
    rows, cols = np.nonzero(depth > 0)
    if not len(rows):
        return out
    # work on the bounding box of the surface (plus a margin for the neighbourhood operations)
    m = sensor.edge_px + 2
    r0, r1 = max(rows.min() - m, 0), min(rows.max() + m + 1, h)
    c0, c1 = max(cols.min() - m, 0), min(cols.max() + m + 1, w)
    d, nrm = depth[r0:r1, c0:c1].astype(np.float64), normals[r0:r1, c0:c1]
    hh, ww = d.shape
    f, cx, cy = (float(c) for c in sensor.depth_intrinsics)
    jj, ii = np.meshgrid(np.arange(c0, c1) + 0.5, np.arange(r0, r1) + 0.5)
    points = np.stack([(jj - cx) / f * d, -(ii - cy) / f * d, -d], -1)
    valid = (d >= sensor.min_range_cm) & (d <= sensor.max_range_cm)
    # grazing angles, seen from the camera and from the projector
    to_cam = -points / np.maximum(np.linalg.norm(points, axis=-1, keepdims=True), 1e-9)
    to_proj = np.array([sensor.baseline_cm, 0.0, 0.0]) - points
    to_proj /= np.maximum(np.linalg.norm(to_proj, axis=-1, keepdims=True), 1e-9)
    cos = np.minimum((nrm * to_cam).sum(-1), (nrm * to_proj).sum(-1))
    threshold = sensor.grazing_start_deg + (sensor.grazing_end_deg - sensor.grazing_start_deg) * \
        _smooth_field(rng, hh, ww)
    valid &= cos > np.cos(np.radians(threshold))  # also drops back faces (cos < 0)
    valid &= ~_projector_shadow(points, valid, sensor, (h, w))
    # depth jumps and mixed pixels at every border of the valid region
    dv = np.where(valid, d, 0.0)
    pad = np.pad(dv, 1, mode="constant")
    jump = np.zeros((hh, ww), bool)
    for di, dj in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[di:di + hh, dj:dj + ww]
        jump |= (nb > 0) & (np.abs(nb - dv) > sensor.jump_cm)
    valid &= ~jump
    if sensor.edge_px > 0:
        k = 2 * sensor.edge_px + 1
        valid = cv2.erode(valid.astype(np.uint8), np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT,
                          borderValue=0) > 0
    # speckle: small blobs of lost matches
    if sensor.speckle > 0:
        seeds = (rng.random((hh, ww)) < sensor.speckle).astype(np.uint8)
        valid &= cv2.dilate(seeds, np.ones((3, 3), np.uint8)) == 0
    crop = np.zeros((hh, ww), np.float32)
    crop[valid] = quantize_depth(d[valid], sensor, rng)
    out[r0:r1, c0:c1] = crop
    return out


def _projector_shadow(points: np.ndarray, valid: np.ndarray, sensor: SensorConfig, size: tuple[int, int],
                      tolerance_cm: float = 1.0) -> np.ndarray:
    """``valid.shape bool``: valid pixels hidden from the projector by a nearer surface.

    ``points [..., 3]`` are the camera-frame points of the pixels of ``valid``. They are
    splatted into a projector image of the depth camera's intrinsics and ``size`` (h, w)
    (z-buffer of the nearest depth, closed by a 3 x 3 minimum against splatting gaps); a point
    farther than the nearest there by ``tolerance_cm`` is in shadow.
    """
    h, w = size
    if sensor.baseline_cm == 0 or not valid.any():
        return np.zeros(valid.shape, bool)
    p = points[valid] - np.array([sensor.baseline_cm, 0.0, 0.0])
    scr = camera_to_screen(p, sensor.depth_intrinsics).astype(np.float64)
    j = np.floor(scr[:, 0]).astype(np.int64)
    i = np.floor(scr[:, 1]).astype(np.int64)
    inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    zbuf = np.full(h * w, np.inf, np.float32)
    np.minimum.at(zbuf, (i * w + j)[inside], scr[inside, 2].astype(np.float32))
    zbuf = cv2.erode(zbuf.reshape(h, w), np.ones((3, 3), np.uint8))
    hidden = np.zeros(len(p), bool)
    hidden[inside] = scr[inside, 2] > zbuf[i[inside], j[inside]] + tolerance_cm
    out = np.zeros(valid.shape, bool)
    out[valid] = hidden
    return out


# --------------------------------------------------------------------------- colour


def sample_room_background(rng: np.random.Generator, sensor: SensorConfig) -> np.ndarray:
    """``[H, W, 3] uint8`` background of the colour camera: the procedural background of
    :func:`fv_training.synth.synthetic_faces.sample_background`, drawn at 128 pixels and resized (it
    is smooth, and one room serves every frame of a capture)."""
    from .synthetic_faces import sample_background

    small = sample_background(rng, 128)
    return cv2.resize(small, (sensor.rgb_width, sensor.rgb_height), interpolation=cv2.INTER_LINEAR)


def render_rgb(vertices: np.ndarray, triangles: np.ndarray, albedo: np.ndarray, light: np.ndarray,
               background: np.ndarray, sensor: SensorConfig, rng: np.random.Generator,
               landmarks_68: np.ndarray | None = None, eyes_seed: int = 0, normals: np.ndarray | None = None,
               impl: str = "numpy") -> np.ndarray:
    """The colour frame of a lit mesh (per-vertex shading interpolated over the triangles,
    nearest surface per pixel centre, no antialiasing).

    Args:
        vertices: ``[n, 3]`` camera-frame vertices, cm.
        triangles: ``[t, 3] int32``.
        albedo: ``[n, 3]`` per-vertex albedo, sRGB in [0, 1].
        light: ``[27]`` SH light in the camera frame (:mod:`fv_runtime.sh`).
        background: ``[H, W, 3] uint8``.
        rng: the colour noise.
        landmarks_68: ``[68]`` vertex indices of the Multi-PIE landmarks; when given, eyes and a
            mouth interior are painted behind the mesh's holes.
        eyes_seed: seed of the painted eyes' colours (the same for every frame of a person).
        normals: ``[n, 3]`` unit camera-frame vertex normals (computed from the mesh when None).
        impl: rasterizer, ``"numpy"`` or ``"egl"`` (:func:`fv_runtime.raster.rasterize`).

    Returns:
        ``[H, W, 3] uint8``.
    """
    v = np.asarray(vertices, np.float64)
    screen = camera_to_screen(v, sensor.rgb_intrinsics)
    normals = vertex_normals(v, triangles) if normals is None else normals
    colours = np.clip(shade(albedo, normals, light), 0.0, 1.0)
    img = background
    if landmarks_68 is not None:
        img = _paint_holes(background, screen[np.asarray(landmarks_68), :2], np.random.default_rng(eyes_seed))
    img = np.array(img, np.uint8, copy=True)
    r = rasterize(screen, triangles, sensor.rgb_width, sensor.rgb_height, impl=impl)
    ii, jj = np.nonzero(r.tri_id >= 0)
    if not len(ii):
        return img
    i0, j0 = ii.min(), jj.min()
    crop = r.tri_id[i0:ii.max() + 1, j0:jj.max() + 1]
    # barycentrics of the crop: shift the screen so that the crop's corner is the origin
    bary = barycentrics(screen - np.array([j0, i0, 0], np.float32), triangles, crop)[ii - i0, jj - j0]
    tri = np.asarray(triangles)[r.tri_id[ii, jj]]
    c = np.einsum("pk,pkc->pc", bary.astype(np.float64), colours[tri]) * 255.0
    if sensor.rgb_noise > 0:  # sensor noise on the face (the background is a stand-in anyway)
        c += rng.standard_normal(c.shape) * sensor.rgb_noise
    img[ii, jj] = np.clip(np.round(c), 0, 255).astype(np.uint8)
    return img


def capture_frame(vertices: np.ndarray, triangles: np.ndarray, albedo: np.ndarray, light: np.ndarray,
                  background: np.ndarray, sensor: SensorConfig, rng: np.random.Generator,
                  landmarks_68: np.ndarray | None = None, eyes_seed: int = 0, normals: np.ndarray | None = None,
                  impl: str = "numpy") -> Frame:
    """Capture one RGB-D frame of a mesh placed in the camera frame.

    Args are those of :func:`render_rgb` (``vertices [n, 3]`` cm in the camera frame, the face
    in front of the camera at negative z); ``rng`` drives the depth holes and noise and then
    the colour noise.

    Returns:
        :class:`Frame` (``depth [h, w] float32`` cm with 0 = hole, ``rgb [H, W, 3] uint8``,
        ``clean_depth [h, w] float32``).
    """
    clean, pixel_normals = render_depth(vertices, triangles, sensor, impl=impl)
    depth = degrade_depth(clean, pixel_normals, sensor, rng)
    rgb = render_rgb(vertices, triangles, albedo, light, background, sensor, rng, landmarks_68, eyes_seed, normals,
                     impl=impl)
    return Frame(depth=depth, rgb=rgb, clean_depth=clean)


__all__ = ["Frame", "SensorConfig", "capture_frame", "degrade_depth", "depth_noise_sigma", "quantize_depth",
           "render_depth", "render_rgb", "sample_room_background"]
