"""Procedural facial albedo in UV space, for building a texture PCA basis.

A face is described by :class:`AlbedoParams` (skin pigments, age, beard, lips, brows,
freckles, moles, and a seed for everything stochastic) and the positions of its features
in UV space by :class:`UVLayout` (built from the 68 Multi-PIE landmarks). The renderer
works with per-pixel *chromophore maps* (epidermal melanin, oxygenated blood, venous /
deoxygenated blood, carotene) which are turned into linear reflectance by a
Beer-Lambert model in log-RGB space, then hair (brows, beard shadow) and pore-scale
noise are applied and the result is encoded as sRGB.

Skin colour model. Following Tsumura et al., "Image-based skin color and texture
analysis/synthesis by extracting hemoglobin and melanin information in the skin"
(SIGGRAPH 2003), skin colour is modelled in log-RGB as a bias plus a linear combination
of a melanin and a haemoglobin absorbance vector::

    linear_rgb = BASE * exp(-(m * EPS_MEL + h * EPS_HB + c * EPS_CAR + d * EPS_VEN))

The melanin vector is calibrated so that m = 0 and m = 1 reproduce measured-like skin
anchors at the two ends of the range (a very light skin of about sRGB (230, 189, 166),
in the range of Fitzpatrick type I/II colorimetry, and a very dark skin of about
sRGB (69, 45, 32), close to the darkest swatches of the Monk Skin Tone scale, Monk 2019).
Haemoglobin absorbs mainly green and blue (oxy-Hb Q bands at 542/576 nm and the Soret
tail), carotene mainly blue, deoxygenated blood also red (Prahl's Hb/HbO2 tables), which
fixes the signs and rough ratios of the other vectors.

The UV convention is OBJ's (v points up); images have row 0 at v = 1 and pixel (r, c) has
its centre at ``u = (c + 0.5) / W``, ``v = 1 - (r + 0.5) / H``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

log = logging.getLogger(__name__)

MIN_RESOLUTION = 16


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1 / 2.4) - 0.055).astype(np.float32)


# --- skin reflectance model (see the module docstring) ---------------------------------
_LIGHT_ANCHOR = _srgb_to_linear([0.90, 0.74, 0.65])  # m = 0 at the reference h, c
_DARK_ANCHOR = _srgb_to_linear([0.27, 0.175, 0.125])  # m = 1 at the reference h, c
EPS_MEL = np.log(_LIGHT_ANCHOR / _DARK_ANCHOR).astype(np.float32)  # ~ (2.58, 2.96, 3.27)
EPS_HB = np.array([0.04, 0.50, 0.35], np.float32)  # oxy-haemoglobin: green >> red
EPS_CAR = np.array([0.00, 0.06, 0.40], np.float32)  # carotene (beta-carotene): blue
EPS_VEN = np.array([0.30, 0.34, 0.16], np.float32)  # deoxy blood / venous: bluish-dark
_REF_HB, _REF_CAR = 0.6, 0.5
BASE_REFLECTANCE = (_LIGHT_ANCHOR * np.exp(_REF_HB * EPS_HB + _REF_CAR * EPS_CAR)).astype(np.float32)

# Hair colour anchors, sRGB (black, dark brown, brown, light brown, blond, auburn/red).
_HAIR_SRGB = np.array(
    [[0.06, 0.05, 0.05], [0.16, 0.11, 0.08], [0.30, 0.20, 0.13],
     [0.45, 0.33, 0.22], [0.64, 0.52, 0.35], [0.50, 0.23, 0.12]], np.float32)
_GREY_HAIR_SRGB = np.array([0.58, 0.54, 0.47], np.float32)


@dataclass(frozen=True)
class AlbedoParams:
    """Parameters of one procedural face albedo.

    Attributes:
        melanin: epidermal melanin, 0 (very light skin) .. 1 (very dark skin).
        haemoglobin: dermal blood (oxy-haemoglobin), about 0.3 .. 1.0 (0.6 typical).
        undertone: -1 (cool, pink) .. +1 (warm, olive/yellow, more carotene).
        age: age in years, 18 .. 80 (unevenness, age spots, redness, brow greying, lip pallor).
        beard: beard-shadow amount, 0 (none, typical female) .. 1 (dense dark stubble).
        lip_redness: extra blood in the lips, 0 (pale) .. 1 (red).
        lip_darkness: extra melanin of the lips relative to the skin, -0.3 .. 0.6.
        brow_colour: ``[3] float32`` sRGB colour of the brow hair before greying (age greys it).
        brow_density: 0 (sparse) .. 1 (dense) brow hair.
        brow_thickness: brow height multiplier, about 0.6 .. 1.4.
        cheek_redness: 0 .. 1 flush of the cheeks and nose.
        freckles: 0 (none) .. 1 (dense) freckles on nose and cheeks.
        moles: number of moles (0 .. ~10).
        seed: seed of the stochastic layers (noise, spots, hair strokes).
    """

    melanin: float
    haemoglobin: float
    undertone: float
    age: float
    beard: float
    lip_redness: float
    lip_darkness: float
    brow_colour: np.ndarray
    brow_density: float
    brow_thickness: float
    cheek_redness: float
    freckles: float
    moles: int
    seed: int


def sample_albedo_params(rng: np.random.Generator) -> AlbedoParams:
    """Draw the parameters of one plausible face from ``rng``."""
    mel = float(rng.beta(1.1, 1.3))
    age = float(rng.uniform(18.0, 80.0))
    male = rng.random() < 0.5
    beard = float(rng.uniform(0.25, 1.0) if male else rng.uniform(0.0, 0.06))
    # hair colour: mostly dark; blond / red only plausible on light skin
    light = (1.0 - mel) ** 2
    p = np.array([0.30 + 0.5 * mel, 0.30, 0.20, 0.10 * light, 0.12 * light, 0.06 * light ** 2])
    k = int(rng.choice(len(p), p=p / p.sum()))
    hair = _HAIR_SRGB[k] * rng.uniform(0.85, 1.15)
    hair = np.clip(hair, 0.0, 1.0).astype(np.float32)
    fr_p = 0.6 * light + (0.25 if k == 5 else 0.0)
    freckles = float(rng.beta(1.2, 2.5) * light) if rng.random() < fr_p else 0.0
    return AlbedoParams(
        melanin=mel,
        haemoglobin=float(rng.uniform(0.35, 0.95)),
        undertone=float(rng.uniform(-1.0, 1.0)),
        age=age,
        beard=beard,
        lip_redness=float(rng.beta(2.0, 2.0)),
        lip_darkness=float(rng.uniform(-0.2, 0.15) + 0.35 * mel),
        brow_colour=hair,
        brow_density=float(rng.beta(2.5, 1.8)),
        brow_thickness=float(rng.uniform(0.65, 1.35) * (1.1 if male else 0.9)),
        cheek_redness=float(rng.beta(1.5, 3.0)),
        freckles=freckles,
        moles=int(rng.poisson(2.5)),
        seed=int(rng.integers(0, 2**63 - 1)),
    )


@dataclass(frozen=True)
class UVLayout:
    """Where the facial features lie in UV space (OBJ convention, v up).

    All arrays are ``float32`` UV coordinates. "l"/"r" mean image left/right (small/large u),
    i.e. the subject's right/left.

    Attributes:
        landmarks: ``[68, 2]`` the Multi-PIE landmarks.
        lip_outer: ``[12, 2]`` outer lip polygon (landmarks 48-59).
        lip_inner: ``[8, 2]`` inner lip polygon (landmarks 60-67).
        brow_l, brow_r: ``[5, 2]`` brow polylines ordered medial -> lateral (21..17, 22..26).
        eye_l, eye_r: ``[6, 2]`` eye contours (36-41, 42-47).
        nose: ``[9, 2]`` bridge and base (27-35).
        jaw: ``[17, 2]`` jaw line (0-16), from image left to right.
        cheeks: ``[2, 2]`` cheek (malar) centres.
        chin: ``[2]`` chin centre, above landmark 8.
        forehead_v: v above which the skin is forehead (brow top plus a margin).
        scale: outer-eye-corner distance (36-45); all feature sizes are relative to it.
    """

    landmarks: np.ndarray
    lip_outer: np.ndarray
    lip_inner: np.ndarray
    brow_l: np.ndarray
    brow_r: np.ndarray
    eye_l: np.ndarray
    eye_r: np.ndarray
    nose: np.ndarray
    jaw: np.ndarray
    cheeks: np.ndarray
    chin: np.ndarray
    forehead_v: float
    scale: float


def layout_from_landmarks(landmarks_uv: np.ndarray) -> UVLayout:
    """Build a :class:`UVLayout` from ``landmarks_uv [68, 2]`` (UV, v up)."""
    lm = np.asarray(landmarks_uv, np.float64)
    if lm.shape != (68, 2) or not np.isfinite(lm).all():
        raise ValueError(f"landmarks_uv must be a finite [68, 2] array, got shape {lm.shape}")
    scale = float(np.linalg.norm(lm[45] - lm[36]))
    if scale < 1e-3 or lm[45, 0] <= lm[36, 0]:
        raise ValueError("landmarks_uv: outer eye corners 36/45 must be apart, 36 left of 45")
    f = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    cheeks = np.stack([lm[[1, 2, 31, 41]].mean(0), lm[[15, 14, 35, 46]].mean(0)])
    chin = lm[8] + np.array([0.0, 0.2 * scale])
    return UVLayout(
        landmarks=f(lm), lip_outer=f(lm[48:60]), lip_inner=f(lm[60:68]),
        brow_l=f(lm[21:16:-1]), brow_r=f(lm[22:27]), eye_l=f(lm[36:42]), eye_r=f(lm[42:48]),
        nose=f(lm[27:36]), jaw=f(lm[0:17]), cheeks=f(cheeks), chin=f(chin),
        forehead_v=float(lm[17:27, 1].max() + 0.08 * scale), scale=scale,
    )


# --- helpers -----------------------------------------------------------------------------
def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


class _Canvas:
    """The UV grid of one texture and cheap vectorised primitives on it."""

    def __init__(self, res: int):
        self.res = res
        c = (np.arange(res, dtype=np.float32) + 0.5) / res
        self.u = c[None, :]  # [1, W]
        self.v = (1.0 - c)[:, None]  # [H, 1], row 0 = v = 1

    def to_px(self, uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv, np.float32)
        return np.stack([uv[..., 0] * self.res - 0.5, (1.0 - uv[..., 1]) * self.res - 0.5], -1)

    def gauss(self, c, sx: float, sy: float | None = None) -> np.ndarray:
        sy = sx if sy is None else sy
        gu = np.exp(-0.5 * ((self.u - c[0]) / sx) ** 2)
        gv = np.exp(-0.5 * ((self.v - c[1]) / sy) ** 2)
        return gv * gu  # separable: [H, W]

    def noise(self, rng: np.random.Generator, cells: int) -> np.ndarray:
        """Smooth zero-mean, unit-ish noise with ``cells`` features across the texture."""
        cells = max(2, min(cells, self.res))
        n = rng.standard_normal((cells + 3, cells + 3)).astype(np.float32)
        big = cv2.resize(n, (self.res * (cells + 3) // cells,) * 2, interpolation=cv2.INTER_CUBIC)
        o = (big.shape[0] - self.res) // 2
        return big[o:o + self.res, o:o + self.res]

    def polygon(self, pts: np.ndarray, blur_uv: float) -> np.ndarray:
        img = np.zeros((self.res, self.res), np.float32)
        cv2.fillPoly(img, [np.round(self.to_px(pts) * 16).astype(np.int32)], 1.0, cv2.LINE_AA, shift=4)
        return self.blur(img, blur_uv)

    def blur(self, img: np.ndarray, sigma_uv: float) -> np.ndarray:
        s = sigma_uv * self.res
        return cv2.GaussianBlur(img, (0, 0), s) if s > 0.25 else img

    def splat(self, uv: np.ndarray, w: np.ndarray, sigma_uv: float) -> np.ndarray:
        """Sum of Gaussian dots of weight ``w`` at ``uv`` (bilinear splat, then blur)."""
        img = np.zeros(self.res * self.res, np.float32)
        if len(uv):
            px = self.to_px(uv)
            x0, y0 = np.floor(px[:, 0]), np.floor(px[:, 1])
            fx, fy = px[:, 0] - x0, px[:, 1] - y0
            for dx, dy, ww in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                               (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
                xi, yi = (x0 + dx).astype(np.int64), (y0 + dy).astype(np.int64)
                ok = (xi >= 0) & (xi < self.res) & (yi >= 0) & (yi < self.res)
                img += np.bincount(yi[ok] * self.res + xi[ok], (w * ww)[ok], self.res * self.res).astype(np.float32)
        img = img.reshape(self.res, self.res)
        # normalise so a dot's peak is ~w whatever the resolution
        s = max(sigma_uv * self.res, 0.3)
        return self.blur(img, sigma_uv) * np.float32(2 * np.pi * s * s if s > 0.25 else 1.0)

    def polyline_dist(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance to a polyline and the arc-length fraction (0..1) of the nearest point."""
        best_d, best_s = polyline_distance(self.u, self.v, pts)
        return best_d.astype(np.float32), best_s.astype(np.float32)


def polyline_distance(u: np.ndarray, v: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of the points ``(u, v)`` (arrays of one shape) to the polyline ``pts [k, 2]``, and
    the arc-length fraction (0..1) of the nearest polyline point: two arrays of that shape."""
    seg = np.diff(pts, axis=0)
    lens = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lens)]) / max(lens.sum(), 1e-9)
    best_d = best_s = None
    for i in range(len(seg)):
        du, dv = u - pts[i, 0], v - pts[i, 1]
        t = np.clip((du * seg[i, 0] + dv * seg[i, 1]) / max(lens[i] ** 2, 1e-12), 0.0, 1.0)
        d = np.hypot(du - t * seg[i, 0], dv - t * seg[i, 1])
        s = cum[i] + t * (cum[i + 1] - cum[i])
        if best_d is None:
            best_d, best_s = d, s
        else:
            closer = d < best_d
            best_d, best_s = np.where(closer, d, best_d), np.where(closer, s, best_s)
    return best_d, best_s


def _sample_points(rng, n: int, centres: np.ndarray, sigmas: np.ndarray, probs) -> np.ndarray:
    """``n`` UV points from a mixture of axis-aligned Gaussians ``[k,2]`` centres/sigmas."""
    k = rng.choice(len(centres), size=n, p=np.asarray(probs) / np.sum(probs))
    return (centres[k] + rng.standard_normal((n, 2)) * sigmas[k]).astype(np.float32)


def _brow_layer(cv: _Canvas, brow: np.ndarray, p: AlbedoParams, rng, s: float) -> np.ndarray:
    """Brow hair coverage ``[H, W]`` in 0..1: a soft density band plus hair strokes."""
    brow = brow - np.array([0.0, 0.025 * s], np.float32)  # landmarks trace the upper edge
    half = lambda t: s * p.brow_thickness * (0.065 * (1 - t) + 0.028 * t)  # noqa: E731
    d, t = cv.polyline_dist(brow)
    w = half(t)
    band = (1.0 - _smoothstep(0.45, 1.05, d / w)) * (0.25 + 0.35 * p.brow_density)
    # hair strokes: more at the medial head, growing up at the head, laterally along the body
    n = int(60 + 260 * p.brow_density)
    ts = rng.beta(1.0, 1.3, n)
    seg = np.diff(brow, axis=0)
    lens = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lens)]) / lens.sum()
    base = np.stack([np.interp(ts, cum, brow[:, 0]), np.interp(ts, cum, brow[:, 1])], 1)
    tan = seg[np.clip(np.searchsorted(cum, ts) - 1, 0, len(seg) - 1)] / lens.max()
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    up = np.stack([-tan[:, 1], tan[:, 0]], 1)
    up *= np.sign(up[:, 1:2] + 1e-9)
    ang = np.interp(ts, [0.0, 0.25, 1.0], [1.25, 0.35, -0.15]) + rng.normal(0, 0.15, n)
    dirv = np.cos(ang)[:, None] * tan + np.sin(ang)[:, None] * up
    length = s * rng.uniform(0.035, 0.07, n) * (1.0 - 0.4 * ts)
    off = rng.uniform(-0.85, 0.85, n) * half(ts)
    start = base + off[:, None] * up - 0.5 * length[:, None] * dirv
    end = start + length[:, None] * dirv
    segs = np.round(np.stack([cv.to_px(start), cv.to_px(end)], 1) * 16).astype(np.int32)
    canvas = np.zeros((cv.res, cv.res), np.uint8)
    cv2.polylines(canvas, list(segs), False, 255, 1, cv2.LINE_AA, shift=4)
    strokes = cv.blur(canvas.astype(np.float32) / 255.0, 0.6 / 256) * (0.55 + 0.4 * p.brow_density)
    return 1.0 - (1.0 - band) * (1.0 - np.clip(strokes, 0.0, 1.0))


def render_albedo_uv(params: AlbedoParams, layout: UVLayout, resolution: int = 256) -> np.ndarray:
    """Render the albedo texture of one face.

    Returns ``[resolution, resolution, 3] float32`` sRGB in [0, 1], row 0 at v = 1.
    Deterministic for given ``params`` (including ``params.seed``), layout and resolution.
    """
    if not isinstance(resolution, (int, np.integer)) or resolution < MIN_RESOLUTION:
        raise ValueError(f"resolution must be an integer >= {MIN_RESOLUTION}, got {resolution!r}")
    if not isinstance(layout, UVLayout):
        raise ValueError("layout must be a UVLayout (see layout_from_landmarks)")
    p, L, s = params, layout, layout.scale
    # one independent stream per stochastic layer, so that changing one layer's parameters
    # (e.g. freckles or beard) leaves the other layers exactly as they were
    (r_noise, r_freckle, r_spot, r_mole, r_beard, r_brow_l, r_brow_r, r_pore, r_grey) = (
        np.random.default_rng(c) for c in np.random.SeedSequence(int(p.seed)).spawn(9))
    cv = _Canvas(int(resolution))
    res = cv.res
    age_f = float(np.clip((p.age - 18.0) / 62.0, 0.0, 1.0))
    old_f = float(np.clip((p.age - 40.0) / 40.0, 0.0, 1.0))
    grey = float(np.clip((p.age - 45.0) / 35.0, 0.0, 1.0) ** 1.5 * r_grey.uniform(0.25, 0.75))  # brows grey late
    lm = L.landmarks

    # region masks ------------------------------------------------------------------------
    cheeks = cv.gauss(L.cheeks[0], 0.17 * s, 0.15 * s) + cv.gauss(L.cheeks[1], 0.17 * s, 0.15 * s)
    nose_tip = cv.gauss(lm[30], 0.06 * s, 0.05 * s) + 0.6 * (cv.gauss(lm[31], 0.04 * s) + cv.gauss(lm[35], 0.04 * s))
    nose_bridge = cv.gauss((lm[27] + lm[30]) / 2, 0.06 * s, 0.16 * s)
    eye_c = [L.eye_l.mean(0), L.eye_r.mean(0)]
    under_eye = sum(cv.gauss(c - [0.0, 0.07 * s], 0.13 * s, 0.045 * s) for c in eye_c)
    lids = sum(cv.gauss(c + [0.0, 0.07 * s], 0.12 * s, 0.045 * s) for c in eye_c)
    forehead = _smoothstep(L.forehead_v - 0.04 * s, L.forehead_v + 0.1 * s, cv.v)
    chin = cv.gauss(L.chin, 0.16 * s, 0.1 * s)
    jaw_v = np.interp(cv.u, L.jaw[:, 0], L.jaw[:, 1]).astype(np.float32)  # [1, W]
    inside_u = _smoothstep(L.jaw[0, 0] - 0.05 * s, L.jaw[0, 0] + 0.03 * s, cv.u) * \
        _smoothstep(L.jaw[-1, 0] + 0.05 * s, L.jaw[-1, 0] - 0.03 * s, cv.u)
    neck = _smoothstep(0.0, 0.15 * s, jaw_v - cv.v) * inside_u
    ears = (1.0 - inside_u) * np.exp(-0.5 * ((cv.v - (L.jaw[0, 1] - 0.1 * s)) / (0.3 * s)) ** 2)
    lips = cv.polygon(L.lip_outer, 0.012 * s)
    lip_in = cv.polygon(L.lip_inner, 0.05 * s)

    # chromophore maps ----------------------------------------------------------------------
    m = np.float32(p.melanin) * (1.0 + (0.04 + 0.04 * age_f) * cv.noise(r_noise, 5)) + 0.01 * cv.noise(r_noise, 5)
    m = m + (0.006 + 0.02 * age_f) * (0.3 + p.melanin) * cv.noise(r_noise, 24)  # blotchiness
    h = np.float32(p.haemoglobin) + 0.05 * cv.noise(r_noise, 6) + 0.04 * age_f * cv.noise(r_noise, 30)
    car = np.float32(_REF_CAR + 0.35 * p.undertone) + 0.05 * cv.noise(r_noise, 6)
    ven = np.zeros_like(h)

    red = p.cheek_redness + 0.5 * age_f ** 1.5
    h = h + cheeks * (0.15 + 0.7 * red) + nose_tip * (0.3 + 0.5 * red) + 0.15 * nose_bridge * red
    h = h + 0.22 * lids + 0.12 * chin + 0.25 * ears - 0.12 * neck - 0.05 * forehead
    h = h + 0.08 * max(-p.undertone, 0.0)  # cool undertone = pinker
    m = m + 0.1 * under_eye * (0.5 + p.melanin) + 0.05 * lids * (0.4 + p.melanin) - 0.04 * neck * p.melanin
    ven = ven + 0.5 * under_eye + 0.15 * lids
    # lips: more blood (less with age), melanin offset relative to the skin
    lip_blood = (0.5 + 0.9 * p.lip_redness) * (1.0 - 0.45 * age_f)
    h = h + lips * lip_blood + lips * lip_in * 0.4 * lip_blood
    m = m + lips * p.lip_darkness * (0.4 + 0.6 * p.melanin)
    ven = ven + lips * 0.15 * (1.0 - 0.5 * p.lip_redness)

    # freckles: many small soft dots on the nose and cheeks
    n_fr = int(r_freckle.poisson(500.0 * p.freckles))
    if n_fr:
        centres = np.array([lm[29], lm[30], L.cheeks[0], L.cheeks[1], [0.5, L.forehead_v + 0.1 * s]], np.float32)
        sig = np.array([[0.14, 0.1], [0.1, 0.06], [0.11, 0.1], [0.11, 0.1], [0.4, 0.12]], np.float32) * s
        pts = _sample_points(r_freckle, n_fr, centres, sig, [0.25, 0.15, 0.26, 0.26, 0.08])
        amp = r_freckle.uniform(0.04, 0.16, n_fr).astype(np.float32) * (0.7 + 0.5 * p.freckles)
        small = pts[: n_fr // 2], amp[: n_fr // 2]
        m = m + cv.splat(*small, 0.009 * s) + cv.splat(pts[n_fr // 2:], amp[n_fr // 2:], 0.015 * s)
    # age spots (solar lentigines): fewer, larger, on forehead, cheeks, temples
    n_as = int(r_spot.poisson(25.0 * old_f ** 1.3 * (1.0 - 0.6 * p.melanin)))
    if n_as:
        centres = np.array([[0.5, L.forehead_v + 0.15 * s], L.cheeks[0], L.cheeks[1]], np.float32)
        sig = np.array([[0.5, 0.15], [0.25, 0.2], [0.25, 0.2]], np.float32) * s
        pts = _sample_points(r_spot, n_as, centres, sig, [0.4, 0.3, 0.3])
        m = m + cv.splat(pts, r_spot.uniform(0.06, 0.2, n_as).astype(np.float32), 0.03 * s)
    # moles: few, darker, larger, anywhere on the face (not on the lips)
    for _ in range(int(p.moles)):
        c = np.array([r_mole.uniform(lm[0, 0], lm[16, 0]), r_mole.uniform(lm[8, 1], L.forehead_v + 0.3 * s)])
        r = s * r_mole.uniform(0.012, 0.028)
        g = np.exp(-(((cv.u - c[0]) ** 2 + (cv.v - c[1]) ** 2) / (r * r)) ** 2)
        m = m + g * r_mole.uniform(0.25, 0.6) * (1.0 - lips)
        h = h + g * 0.15
    m, h = np.maximum(m, 0.0), np.maximum(h, 0.0)

    absorb = (m[..., None] * EPS_MEL + h[..., None] * EPS_HB + car[..., None] * EPS_CAR
              + ven[..., None] * EPS_VEN)
    lin = BASE_REFLECTANCE * np.exp(-absorb)

    # beard shadow: chin, jaw, upper lip, lower cheeks and upper neck; bluish-dark
    if p.beard > 1e-3:
        # upper edge: sideburn -> down across the cheek to the mouth corner -> moustache
        up_pts = [(lm[0, 0], lm[0, 1]), (lm[2, 0] + 0.05 * s, lm[1, 1] - 0.05 * s),
                  ((lm[4, 0] + lm[48, 0]) / 2, lm[2, 1]), (lm[48, 0] - 0.03 * s, lm[48, 1] + 0.1 * s),
                  (lm[31, 0], lm[33, 1] - 0.01 * s), (lm[33, 0], lm[33, 1] - 0.03 * s)]
        right = [(2.0 * lm[33, 0] - a, b) for a, b in up_pts[-2::-1]]  # mirror about the midline
        bu = np.array([q[0] for q in up_pts] + [q[0] for q in right])
        bv = np.array([q[1] for q in up_pts] + [q[1] for q in right])
        order = np.argsort(bu)
        top_v = np.interp(cv.u, bu[order], bv[order]).astype(np.float32)
        mask = _smoothstep(0.0, 0.08 * s, top_v - cv.v) * _smoothstep(-0.35 * s, -0.05 * s, cv.v - jaw_v) * inside_u
        mask = cv.blur(mask, 0.06 * s) * (1.0 - lips)
        fine = cv.blur(r_beard.standard_normal((res, res)).astype(np.float32), 0.6 / 256)
        stubble = np.clip(0.8 + 0.25 * fine, 0.0, 1.2)
        a = (0.6 * p.beard * mask * stubble * (1.0 - 0.7 * grey))[..., None]
        lin = lin * (1.0 - a * (1.0 - np.array([0.48, 0.53, 0.63], np.float32)))

    # eyebrows
    hair = _srgb_to_linear((1.0 - grey) * np.asarray(p.brow_colour, np.float32) + grey * _GREY_HAIR_SRGB)
    for brow, r_brow in ((L.brow_l, r_brow_l), (L.brow_r, r_brow_r)):
        cov = _brow_layer(cv, brow, p, r_brow, s)[..., None]
        lin = lin * (1.0 - cov) + hair * cov

    # pores / fine texture (stronger on the nose and cheeks)
    pore = cv.blur(r_pore.standard_normal((res, res)).astype(np.float32), 0.6 / 256)
    pore_amp = 0.035 + 0.03 * np.clip(nose_tip + cheeks, 0, 1) + 0.02 * age_f
    lin = lin * np.exp(pore_amp * pore)[..., None]
    return np.ascontiguousarray(_linear_to_srgb(lin), dtype=np.float32)


def bake_to_vertices(texture: np.ndarray, vertex_uv: np.ndarray) -> np.ndarray:
    """Bilinearly sample ``texture [H, W, 3]`` (row 0 = v = 1) at ``vertex_uv [n, 2]`` (v up).

    Returns ``[n, 3] float32``. UVs outside [0, 1] are clamped to the border pixels.
    """
    tex = np.asarray(texture, np.float32)
    uv = np.asarray(vertex_uv, np.float64)
    if tex.ndim != 3 or tex.shape[2] != 3 or min(tex.shape[:2]) < 1:
        raise ValueError(f"texture must be [H, W, 3], got shape {tex.shape}")
    if uv.ndim != 2 or uv.shape[1] != 2 or not np.isfinite(uv).all():
        raise ValueError(f"vertex_uv must be a finite [n, 2] array, got shape {uv.shape}")
    hgt, wid = tex.shape[:2]
    x = np.clip(uv[:, 0] * wid - 0.5, 0.0, wid - 1)
    y = np.clip((1.0 - uv[:, 1]) * hgt - 0.5, 0.0, hgt - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, wid - 1), np.minimum(y0 + 1, hgt - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = tex[y0, x0] * (1 - fx) + tex[y0, x1] * fx
    bot = tex[y1, x0] * (1 - fx) + tex[y1, x1] * fx
    return (top * (1 - fy) + bot * fy).astype(np.float32)


def generate_vertex_albedo(vertex_uv: np.ndarray, landmarks_uv: np.ndarray, n_faces: int,
                           seed: int, resolution: int = 256) -> np.ndarray:
    """Sample ``n_faces`` random faces and bake them to the vertices.

    ``vertex_uv [n, 2]`` and ``landmarks_uv [68, 2]`` are UV (v up), e.g.
    ``prior.vertex_uv()`` and ``prior.vertex_uv()[prior.landmarks]``. Returns
    ``[n_faces, n, 3] float32`` sRGB. Face ``i`` depends only on ``seed`` and ``i`` (one
    ``SeedSequence(seed).spawn`` child per face), not on ``n_faces``; bit-identical reruns.
    """
    if int(n_faces) != n_faces or n_faces < 0:
        raise ValueError(f"n_faces must be a non-negative integer, got {n_faces!r}")
    vuv = np.asarray(vertex_uv, np.float32)
    if vuv.ndim != 2 or vuv.shape[1] != 2:
        raise ValueError(f"vertex_uv must be [n, 2], got shape {vuv.shape}")
    layout = layout_from_landmarks(landmarks_uv)
    children = np.random.SeedSequence(int(seed)).spawn(int(n_faces))
    out = np.empty((int(n_faces), vuv.shape[0], 3), np.float32)
    for i, child in enumerate(children):
        params = sample_albedo_params(np.random.default_rng(child))
        out[i] = bake_to_vertices(render_albedo_uv(params, layout, resolution), vuv)
    log.debug("generated %d vertex albedos (%d vertices, %d^2 textures)", n_faces, vuv.shape[0], resolution)
    return out
