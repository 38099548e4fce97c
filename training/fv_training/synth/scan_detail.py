"""Fine geometric detail of a detailed scan: pores and wrinkles as a displacement along the normal.

The detail is defined in the template's UV space (ICT face UVs, v up), so one person's pores and
wrinkle lines sit at the same place of the face in all 21 expressions. Positions inside UV space
are measured in a metric frame: ``X = (u - u_mid) * side * cm_per_uv`` (cm, positive towards the
subject's left, ``u_mid`` the nose bridge) and ``Y = v * cm_per_uv`` (cm, up), with ``cm_per_uv``
the mean scale of the UV map (about 30 cm per unit on ICT). Displacements are in cm; negative
means into the skin. Typical magnitudes (the defaults of :func:`sample_detail_params`):

- pores: pits about 0.05 mm deep, 0.5-0.8 mm apart (band-limited noise: a difference of
  Gaussians of white noise, thresholded into sparse pits), denser and deeper on the nose and
  cheeks, none on the lips, few on the eyelids; stored as a UV map (:func:`pore_map`);
- expression wrinkles, each a family of furrows with a Ricker ("Mexican hat") profile, a
  furrow with a slight bulge on both sides: forehead lines (horizontal, brows raised), glabella
  lines (vertical between the brows, brows lowered, nose wrinkled), crow's feet (rays from the
  outer eye corners, smiling / squinting / eyes closed), nasolabial folds (from the nose wing
  past the mouth corner, smiling / sneering). Depths 0.2-0.5 mm at full activation;
- static wrinkles: the same lines at a fraction of their depth growing with age (none below
  25 years), as expression lines become permanent.

Activations come from the expression's ICT blendshape weights (:func:`wrinkle_activations`);
the scan synthesis can scale the dynamic part per point by a *gate*, the local compression of
the surface against the neutral face, so that wrinkles deepen where the skin is compressed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from .albedo import UVLayout, polyline_distance
from ..models.ict_prior import FacePrior

WRINKLE_TYPES = ("forehead", "glabella", "crow", "nasolabial")
"""The expression wrinkle families, in the order of :func:`wrinkle_activations`."""
# depth of each family relative to the person's wrinkle depth, and its static (aged) fraction
_TYPE_DEPTH = {"forehead": 1.0, "glabella": 0.9, "crow": 0.6, "nasolabial": 1.25}
_STATIC = {"forehead": 0.3, "glabella": 0.25, "crow": 0.35, "nasolabial": 0.5}
STATIC_AGE = (25.0, 70.0)
"""Static wrinkles are absent below the first age and reach their full fraction at the second."""


def uv_scale(prior: FacePrior) -> float:
    """Mean centimetres per UV unit of the prior's face: ``sqrt(3-D area / UV area)``."""
    v = prior.neutral.astype(np.float64)[prior.triangles]
    uv = prior.uv.astype(np.float64)[prior.tri_uv]
    a3 = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum()
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    a2 = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    return float(np.sqrt(a3 / max(a2, 1e-12)))


@dataclass(frozen=True)
class DetailParams:
    """One person's fine detail (JSON-friendly through ``dataclasses.asdict``); lengths in cm.

    Attributes:
        age: years (shared with the albedo; drives the static wrinkles and pore size).
        pore_seed: seed of the pore noise.
        pore_depth: depth of a typical pore pit, cm.
        pore_spacing: typical distance between pores, cm.
        wrinkle_depth: depth of a fully activated forehead line, cm (other families scale it).
        forehead_offset: height of the lowest forehead line above the brows' top.
        forehead_spacing: distance between forehead lines.
        forehead_curve: upward bend of the lines towards the temples (cm per cm^2 of X).
        forehead_wobble: amplitude of the lines' waviness; ``forehead_phase`` its phases.
        forehead_lengths: half-length of each line (one entry per line).
        forehead_amps: relative depth of each line.
        glabella_x: lateral position of each glabella line (signed, cm from the midline).
        glabella_tilt: outward lean of the glabella lines (cm of X per cm of Y).
        crow_angles: angles (degrees, 0 = outward horizontal, positive up) of the crow's-feet rays.
        crow_lengths: length of each ray.
        nasolabial_bulge: outward bow of the nasolabial fold.
        nasolabial_width: width (Ricker sigma) of the nasolabial fold.
    """

    age: float
    pore_seed: int
    pore_depth: float
    pore_spacing: float
    wrinkle_depth: float
    forehead_offset: float
    forehead_spacing: float
    forehead_curve: float
    forehead_wobble: float
    forehead_phase: tuple[float, ...]
    forehead_lengths: tuple[float, ...]
    forehead_amps: tuple[float, ...]
    glabella_x: tuple[float, ...]
    glabella_tilt: float
    crow_angles: tuple[float, ...]
    crow_lengths: tuple[float, ...]
    nasolabial_bulge: float
    nasolabial_width: float

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def sample_detail_params(rng: np.random.Generator, age: float, pore_depth_mm: float = 0.05,
                         wrinkle_depth_mm: float = 0.4) -> DetailParams:
    """Draw one person's detail; ``pore_depth_mm`` and ``wrinkle_depth_mm`` are the population
    means (each person varies by about +-30 %, and older skin has deeper lines)."""
    age_f = float(np.clip((age - 20.0) / 50.0, 0.0, 1.0))
    n_fh = int(rng.integers(3, 7))
    n_gl = int(rng.integers(1, 4))
    n_crow = int(rng.integers(3, 6))
    gl = rng.uniform(0.25, 0.75, n_gl) * rng.choice([-1.0, 1.0], n_gl)
    t = lambda a: tuple(float(x) for x in a)
    return DetailParams(
        age=float(age),
        pore_seed=int(rng.integers(0, 2**62)),
        pore_depth=float(0.1 * pore_depth_mm * rng.uniform(0.7, 1.3) * (1.0 + 0.3 * age_f)),
        pore_spacing=float(rng.uniform(0.05, 0.08) * (1.0 + 0.15 * age_f)),
        wrinkle_depth=float(0.1 * wrinkle_depth_mm * rng.uniform(0.7, 1.3) * (0.8 + 0.4 * age_f)),
        forehead_offset=float(rng.uniform(0.9, 1.5)),
        forehead_spacing=float(rng.uniform(0.8, 1.2)),
        forehead_curve=float(rng.uniform(0.0, 0.03)),
        forehead_wobble=float(rng.uniform(0.03, 0.12)),
        forehead_phase=t(rng.uniform(0, 2 * np.pi, n_fh)),
        forehead_lengths=t(rng.uniform(2.5, 5.5, n_fh)),
        forehead_amps=t(rng.uniform(0.55, 1.0, n_fh)),
        glabella_x=t(gl),
        glabella_tilt=float(rng.uniform(0.0, 0.25)),
        crow_angles=t(np.sort(rng.uniform(-45.0, 40.0, n_crow))),
        crow_lengths=t(rng.uniform(1.0, 1.9, n_crow)),
        nasolabial_bulge=float(rng.uniform(0.15, 0.45)),
        nasolabial_width=float(rng.uniform(0.12, 0.2)),
    )


# --------------------------------------------------------------------------- activations


def wrinkle_activations(weights: dict[str, float]) -> dict[str, tuple[float, float]]:
    """Dynamic activation in [0, 1] of each wrinkle family, ``{type: (left, right)}`` (the
    subject's sides), from ICT blendshape weights ``{name: weight}`` (missing names are 0)."""
    def w(name: str, side: str) -> float:
        return float(weights.get(f"{name}_{side}", 0.0))

    def side(s: str) -> tuple[float, ...]:
        return (
            w("browInnerUp", s) + 0.6 * w("browOuterUp", s),
            w("browDown", s) + 0.5 * w("noseSneer", s),
            w("eyeSquint", s) + w("cheekSquint", s) + 0.5 * w("eyeBlink", s) + 0.5 * w("mouthSmile", s)
            + 0.5 * w("cheekRaiser", s),
            w("mouthSmile", s) + 0.5 * w("cheekRaiser", s) + 0.6 * w("noseSneer", s)
            + 0.5 * w("mouthUpperUp", s) + 0.3 * w("cheekSquint", s),
        )

    left, right = side("L"), side("R")
    return {t: (float(np.clip(a, 0, 1)), float(np.clip(b, 0, 1))) for t, a, b in zip(WRINKLE_TYPES, left, right)}


# --------------------------------------------------------------------------- geometry helpers


def _ricker(delta: np.ndarray, sigma: float) -> np.ndarray:
    """Furrow profile: 1 at the centre line, -0.45 at +-sqrt(3) sigma, zero integral."""
    q = (delta / sigma) ** 2
    return (1.0 - q) * np.exp(-0.5 * q)


def _segment_distance(px: np.ndarray, py: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of points to segment ``a``-``b`` and the segment parameter in [0, 1]."""
    d = b - a
    t = np.clip(((px - a[0]) * d[0] + (py - a[1]) * d[1]) / max(float(d @ d), 1e-12), 0.0, 1.0)
    return np.hypot(px - a[0] - t * d[0], py - a[1] - t * d[1]), t


def _taper(x: np.ndarray, half: float, soft: float) -> np.ndarray:
    """1 inside ``|x| < half - soft``, smoothly 0 beyond ``half``."""
    t = np.clip((half - np.abs(x)) / soft, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class PersonDetail:
    """Everything needed to evaluate one person's detail at any UV point.

    Attributes:
        params: the :class:`DetailParams`.
        layout: the template's :class:`~fv_training.synth.albedo.UVLayout` (landmarks in UV).
        cm_per_uv: the UV map's scale (:func:`uv_scale`).
        pores: ``[R, R] float32`` pore displacement in cm (<= 0), row 0 at v = 1 (:func:`pore_map`).
    """

    params: DetailParams
    layout: UVLayout
    cm_per_uv: float
    pores: np.ndarray

    # -- metric frame ------------------------------------------------------------------
    @property
    def _side(self) -> float:
        lm = self.layout.landmarks
        return 1.0 if lm[45, 0] > lm[36, 0] else -1.0  # landmark 45: the subject's left eye

    def uv_to_metric(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``uv [..., 2]`` -> ``(X, Y)`` cm (see the module docstring)."""
        uv = np.asarray(uv, np.float64)
        u_mid = float(self.layout.landmarks[27, 0])
        return (uv[..., 0] - u_mid) * self._side * self.cm_per_uv, uv[..., 1] * self.cm_per_uv

    def _lm(self, i: int) -> np.ndarray:
        x, y = self.uv_to_metric(self.layout.landmarks[i])
        return np.array([float(x), float(y)])

    # -- families ----------------------------------------------------------------------
    def _forehead(self, x, y) -> np.ndarray:
        p = self.params
        top = max(float(self.uv_to_metric(self.layout.landmarks[17:27])[1].max()), 0.0)
        out = np.zeros_like(x)
        for k, (ph, half, amp) in enumerate(zip(p.forehead_phase, p.forehead_lengths, p.forehead_amps)):
            yk = top + p.forehead_offset + k * p.forehead_spacing + p.forehead_curve * x * x \
                + p.forehead_wobble * np.sin(2 * np.pi * x / 3.0 + ph)
            out += amp * _ricker(y - yk, 0.1 + 0.01 * k) * _taper(x, half, 1.2)
        return out

    def _glabella(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        p = self.params
        y0 = 0.5 * (self._lm(21)[1] + self._lm(22)[1]) - 0.4
        along = y - y0
        left, right = np.zeros_like(x), np.zeros_like(x)
        for gx in p.glabella_x:
            line_x = gx + np.sign(gx) * p.glabella_tilt * along
            f = _ricker(x - line_x, 0.09) * _taper(along - 0.9, 1.0, 0.5)
            if gx > 0:
                left += f
            else:
                right += f
        return left, right

    def _crow(self, x, y, corner: np.ndarray, outward: float) -> np.ndarray:
        p = self.params
        out = np.zeros_like(x)
        for ang, length in zip(p.crow_angles, p.crow_lengths):
            d = np.array([outward * np.cos(np.radians(ang)), np.sin(np.radians(ang))])
            a = corner + np.array([outward * 0.3, 0.0]) + 0.15 * d
            dist, t = _segment_distance(x, y, a, a + length * d)
            out += _ricker(dist, 0.07) * _taper(t - 0.5, 0.5, 0.35)
        return out

    def _nasolabial(self, x, y, wing: np.ndarray, corner: np.ndarray, outward: float) -> np.ndarray:
        p = self.params
        a = wing + np.array([outward * 0.45, 0.35])
        b = corner + np.array([outward * 0.6, -0.9])
        c = 0.5 * (a + b) + np.array([outward * p.nasolabial_bulge, 0.0])  # bows outward
        s = np.linspace(0.0, 1.0, 12)[:, None]
        pts = (1 - s) ** 2 * a + 2 * s * (1 - s) * c + s ** 2 * b  # quadratic Bezier
        dist, arc = polyline_distance(x, y, pts)
        return _ricker(dist, p.nasolabial_width) * _taper(arc - 0.5, 0.5, 0.25)

    def wrinkle_fields(self, uv: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Unit-depth furrow fields ``{type: (left [n], right [n])}`` at ``uv [n, 2]``: each
        family's shape, before activation and depth (1 = a furrow's centre line)."""
        x, y = self.uv_to_metric(uv)
        fh = self._forehead(x, y)
        lside = 1.0 / (1.0 + np.exp(-x / 0.6))  # smooth left/right split at the midline
        gl_l, gl_r = self._glabella(x, y)
        return {
            "forehead": (fh * lside, fh * (1.0 - lside)),
            "glabella": (gl_l, gl_r),
            "crow": (self._crow(x, y, self._lm(45), 1.0), self._crow(x, y, self._lm(36), -1.0)),
            "nasolabial": (self._nasolabial(x, y, self._lm(35), self._lm(54), 1.0),
                           self._nasolabial(x, y, self._lm(31), self._lm(48), -1.0)),
        }

    def static_level(self) -> float:
        """0 .. 1: how far this person's age has made the expression lines permanent."""
        return float(np.clip((self.params.age - STATIC_AGE[0]) / (STATIC_AGE[1] - STATIC_AGE[0]), 0.0, 1.0))

    def wrinkles(self, uv: np.ndarray, activations: dict[str, tuple[float, float]] | None = None,
                 gate: np.ndarray | None = None, static: bool = True) -> np.ndarray:
        """Wrinkle displacement ``[n] float32`` cm at ``uv [n, 2]``.

        Args:
            activations: ``{type: (left, right)}`` dynamic activations (:func:`wrinkle_activations`);
                ``None`` = none (neutral).
            gate: ``[n]`` per-point factor on the dynamic part (e.g. the local compression);
                ``None`` = 1.
            static: include the age-dependent permanent part.
        """
        fields = self.wrinkle_fields(uv)
        level = self.static_level() if static else 0.0
        g = 1.0 if gate is None else np.asarray(gate, np.float64)
        out = np.zeros(len(uv))
        for t in WRINKLE_TYPES:
            act = (activations or {}).get(t, (0.0, 0.0))
            s = _STATIC[t] * level
            for field, a in zip(fields[t], act):
                out -= _TYPE_DEPTH[t] * self.params.wrinkle_depth * (s + (1.0 - s) * a * g) * field
        return out.astype(np.float32)

    def pore_depth_at(self, uv: np.ndarray) -> np.ndarray:
        """Pore displacement ``[n] float32`` cm at ``uv [n, 2]`` (bilinear in :attr:`pores`)."""
        return sample_map(self.pores, uv)

    def displacement(self, uv: np.ndarray, activations: dict[str, tuple[float, float]] | None = None,
                     gate: np.ndarray | None = None) -> np.ndarray:
        """Total detail (pores + static and expression wrinkles) ``[n] float32`` cm at ``uv [n, 2]``."""
        return (self.pore_depth_at(uv) + self.wrinkles(uv, activations, gate)).astype(np.float32)


def sample_map(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinearly sample a one-channel UV map ``[R, R]`` (row 0 = v = 1) at ``uv [n, 2]``: ``[n]``."""
    img = np.asarray(image, np.float32)
    uv = np.asarray(uv, np.float64)
    h, w = img.shape
    x = np.clip(uv[:, 0] * w - 0.5, 0.0, w - 1)
    y = np.clip((1.0 - uv[:, 1]) * h - 0.5, 0.0, h - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bot = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return (top * (1 - fy) + bot * fy).astype(np.float32)


def _pixel_uv(res: int) -> np.ndarray:
    c = (np.arange(res) + 0.5) / res
    u, v = np.meshgrid(c, 1.0 - c)
    return np.stack([u.ravel(), v.ravel()], 1)


def pore_density(layout: UVLayout, res: int = 128) -> np.ndarray:
    """Relative pore depth ``[res, res] float32`` over UV: 1 on the cheeks, more on the nose,
    less on the forehead, eyelids, neck and ears, none on the lips."""
    uv = _pixel_uv(res).reshape(res, res, 2)
    u, v = uv[..., 0], uv[..., 1]
    lm, s = layout.landmarks, layout.scale

    def g(c, sx, sy=None):
        sy = sx if sy is None else sy
        return np.exp(-0.5 * (((u - c[0]) / sx) ** 2 + ((v - c[1]) / sy) ** 2))

    dens = 0.75 + 0.55 * (g(lm[30], 0.1 * s, 0.12 * s) + g(lm[33], 0.08 * s)) \
        + 0.25 * (g(layout.cheeks[0], 0.2 * s) + g(layout.cheeks[1], 0.2 * s))
    eyes = g(layout.eye_l.mean(0), 0.12 * s, 0.06 * s) + g(layout.eye_r.mean(0), 0.12 * s, 0.06 * s)
    jaw_v = np.interp(u, layout.jaw[:, 0], layout.jaw[:, 1])
    inside = (u > layout.jaw[0, 0]) & (u < layout.jaw[-1, 0])
    below = np.clip((jaw_v - v) / (0.1 * s), 0.0, 1.0) * inside + (~inside) * 0.7
    dens = dens * (1.0 - 0.75 * np.clip(eyes, 0, 1)) * (1.0 - 0.55 * below)
    lips = np.zeros((res, res), np.float32)
    px = np.stack([layout.lip_outer[:, 0] * res - 0.5, (1.0 - layout.lip_outer[:, 1]) * res - 0.5], 1)
    cv2.fillPoly(lips, [np.round(px * 16).astype(np.int32)], 1.0, cv2.LINE_AA, shift=4)
    lips = cv2.GaussianBlur(lips, (0, 0), max(0.01 * s * res, 0.3))
    return np.clip(dens * (1.0 - lips), 0.0, None).astype(np.float32)


def pore_map(params: DetailParams, layout: UVLayout, cm_per_uv: float, resolution: int = 2048) -> np.ndarray:
    """The person's pores as a UV displacement map ``[R, R] float32`` cm (<= 0, row 0 at v = 1).

    White noise is band-passed around the pore spacing (difference of Gaussians), normalised,
    and only its strongest troughs are kept as pits (so pores are sparse dots, not a ripple),
    scaled by :func:`pore_density` and ``params.pore_depth``.
    """
    res = int(resolution)
    rng = np.random.default_rng(params.pore_seed)
    px_cm = cm_per_uv / res
    sigma = max(0.2 * params.pore_spacing / px_cm, 0.35)
    white = rng.standard_normal((res, res)).astype(np.float32)
    band = cv2.GaussianBlur(white, (0, 0), sigma) - cv2.GaussianBlur(white, (0, 0), 2.5 * sigma)
    band /= max(float(band.std()), 1e-12)
    pits = np.clip(-band - 1.0, 0.0, None)
    pits /= max(float(np.quantile(pits[::7, ::7], 0.995)), 1e-12)
    dens = cv2.resize(pore_density(layout), (res, res), interpolation=cv2.INTER_LINEAR)
    return (-params.pore_depth * np.clip(pits, 0.0, 1.5) * dens).astype(np.float32)


def darken_pores(albedo: np.ndarray, pores: np.ndarray, depth: float, strength: float = 0.25) -> np.ndarray:
    """Darken an sRGB albedo ``[T, T, 3] float32`` in the pores: each pixel is multiplied by
    ``1 - strength * pit`` with ``pit = -pores / depth`` (a typical pore = 1), the pore map
    ``[R, R]`` being area-resampled to the albedo's size. Returns ``[T, T, 3] float32``."""
    size = albedo.shape[:2][::-1]
    p = cv2.resize(pores, size, interpolation=cv2.INTER_AREA) if pores.shape[::-1] != size else pores
    pit = np.clip(-p / max(depth, 1e-12), 0.0, 1.5)
    return np.clip(albedo * (1.0 - strength * pit)[..., None], 0.0, 1.0).astype(np.float32)


def render_detail_uv(person: PersonDetail, resolution: int,
                     activations: dict[str, tuple[float, float]] | None = None,
                     pores: bool = True, static: bool = True) -> np.ndarray:
    """The displacement over the whole UV square, ``[R, R] float32`` cm (row 0 = v = 1), for
    previews and tests."""
    uv = _pixel_uv(int(resolution))
    d = person.wrinkles(uv, activations, static=static)
    if pores:
        d = d + person.pore_depth_at(uv)
    return d.reshape(int(resolution), int(resolution))
