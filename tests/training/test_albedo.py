"""Tests of the procedural UV albedo generator (no prior data needed: synthetic layout)."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from fv_training.synth.albedo import (
    AlbedoParams,
    UVLayout,
    bake_to_vertices,
    generate_vertex_albedo,
    layout_from_landmarks,
    render_albedo_uv,
    sample_albedo_params,
)

# A hand-made 68-landmark set in UV (v up), roughly the ICT FaceKit face unwrapping.
_HALF = {  # image-left half + midline; the right half is mirrored about u = 0.5
    0: (0.14, 0.71), 1: (0.16, 0.615), 2: (0.173, 0.534), 3: (0.182, 0.456), 4: (0.209, 0.368),
    5: (0.276, 0.297), 6: (0.346, 0.275), 7: (0.433, 0.285), 8: (0.5, 0.283),
    17: (0.243, 0.796), 18: (0.298, 0.814), 19: (0.353, 0.814), 20: (0.415, 0.809), 21: (0.46, 0.802),
    27: (0.5, 0.723), 28: (0.5, 0.68), 29: (0.5, 0.65), 30: (0.5, 0.607),
    31: (0.433, 0.543), 32: (0.47, 0.541), 33: (0.5, 0.541),
    36: (0.315, 0.719), 37: (0.339, 0.723), 38: (0.368, 0.722), 39: (0.401, 0.714),
    40: (0.368, 0.712), 41: (0.33, 0.712),
    48: (0.388, 0.442), 49: (0.424, 0.493), 50: (0.469, 0.51), 51: (0.5, 0.51),
    57: (0.5, 0.359), 58: (0.444, 0.363), 59: (0.406, 0.385),
    60: (0.411, 0.434), 61: (0.455, 0.466), 62: (0.5, 0.469), 66: (0.5, 0.391), 67: (0.444, 0.395),
}
_MIRROR = {16: 0, 15: 1, 14: 2, 13: 3, 12: 4, 11: 5, 10: 6, 9: 7, 26: 17, 25: 18, 24: 19, 23: 20, 22: 21,
           35: 31, 34: 32, 45: 36, 44: 37, 43: 38, 42: 39, 47: 40, 46: 41, 54: 48, 53: 49, 52: 50,
           55: 59, 56: 58, 64: 60, 63: 61, 65: 67}


def _landmarks() -> np.ndarray:
    lm = np.zeros((68, 2), np.float32)
    for i, p in _HALF.items():
        lm[i] = p
    for i, j in _MIRROR.items():
        lm[i] = (1.0 - _HALF[j][0], _HALF[j][1])
    return lm


LM = _landmarks()
LAYOUT = layout_from_landmarks(LM)
RES = 128

BASE = AlbedoParams(
    melanin=0.25, haemoglobin=0.6, undertone=0.0, age=30.0, beard=0.0, lip_redness=0.6,
    lip_darkness=0.0, brow_colour=np.array([0.16, 0.11, 0.08], np.float32), brow_density=0.8,
    brow_thickness=1.0, cheek_redness=0.3, freckles=0.0, moles=0, seed=1234,
)


def _patch(img: np.ndarray, u0: float, u1: float, v0: float, v1: float) -> np.ndarray:
    """Pixels of ``img`` (row 0 = v 1) whose centres lie in the UV box: ``[k, 3]``."""
    h, w = img.shape[:2]
    c = (np.arange(w) + 0.5) / w
    r = 1.0 - (np.arange(h) + 0.5) / h
    rows, cols = (r >= v0) & (r <= v1), (c >= u0) & (c <= u1)
    return img[rows][:, cols].reshape(-1, 3)


def _lum(px: np.ndarray) -> float:
    return float((px @ np.array([0.2126, 0.7152, 0.0722])).mean())


FOREHEAD = (0.42, 0.58, 0.88, 0.95)
LIPS = [(0.47, 0.53, 0.48, 0.50), (0.47, 0.53, 0.37, 0.40)]  # upper and lower lip bodies
NOSE_CHEEKS = [(0.44, 0.56, 0.58, 0.66), (0.22, 0.34, 0.55, 0.65), (0.66, 0.78, 0.55, 0.65)]


def test_layout_fields():
    assert isinstance(LAYOUT, UVLayout)
    assert LAYOUT.lip_outer.shape == (12, 2) and LAYOUT.brow_l.shape == (5, 2)
    np.testing.assert_allclose(LAYOUT.brow_l[0], LM[21])  # medial first
    np.testing.assert_allclose(LAYOUT.scale, np.linalg.norm(LM[45] - LM[36]), rtol=1e-6)
    assert LAYOUT.forehead_v > LM[17:27, 1].max()
    assert LAYOUT.cheeks[0, 0] < 0.5 < LAYOUT.cheeks[1, 0]


def test_render_shape_range_and_determinism():
    a = render_albedo_uv(BASE, LAYOUT, RES)
    b = render_albedo_uv(BASE, LAYOUT, RES)
    assert a.shape == (RES, RES, 3) and a.dtype == np.float32
    assert np.isfinite(a).all() and a.min() >= 0.0 and a.max() <= 1.0
    np.testing.assert_array_equal(a, b)
    c = render_albedo_uv(replace(BASE, seed=99), LAYOUT, RES)
    assert np.abs(a - c).mean() > 1e-3


def test_lips_redder_than_forehead():
    img = render_albedo_uv(BASE, LAYOUT, RES)
    fh = _patch(img, *FOREHEAD).mean(0)
    for box in LIPS:
        lip = _patch(img, *box).mean(0)
        assert lip[0] / lip[1] > 1.15 * fh[0] / fh[1]


def test_lips_paler_with_age():
    young = render_albedo_uv(replace(BASE, age=20.0), LAYOUT, RES)
    old = render_albedo_uv(replace(BASE, age=80.0), LAYOUT, RES)
    rg = lambda im: (lambda p: p[0] / p[1])(_patch(im, *LIPS[0]).mean(0))  # noqa: E731
    assert rg(old) < rg(young)


def test_brows_darker_than_forehead():
    img = render_albedo_uv(BASE, LAYOUT, RES)
    fh = _lum(_patch(img, *FOREHEAD))
    s = LAYOUT.scale
    for i in (19, 24):  # mid-brow, just under the upper-edge landmark
        u, v = LM[i]
        brow = _lum(_patch(img, u - 0.02, u + 0.02, v - 0.04 * s, v - 0.01 * s))
        assert brow < 0.75 * fh


def test_melanin_darkens():
    lums = [_lum(render_albedo_uv(replace(BASE, melanin=m), LAYOUT, RES).reshape(-1, 3)) for m in (0.0, 0.5, 1.0)]
    assert lums[0] > lums[1] > lums[2]
    assert lums[0] > 0.55 and lums[2] < 0.25  # spans very light to very dark skin


def test_freckles_raise_high_frequency_variance():
    def hf_var(img):
        hp = img - cv2.GaussianBlur(img, (0, 0), 2.0)
        return float(np.mean([_patch(hp, *box).var(0).sum() for box in NOSE_CHEEKS]))

    plain = render_albedo_uv(replace(BASE, melanin=0.05), LAYOUT, RES)
    freckled = render_albedo_uv(replace(BASE, melanin=0.05, freckles=0.9), LAYOUT, RES)
    assert hf_var(freckled) > 2.0 * hf_var(plain)
    # and the freckles darken the nose/cheeks, not the lower neck
    assert _lum(_patch(freckled, *NOSE_CHEEKS[0])) < _lum(_patch(plain, *NOSE_CHEEKS[0]))
    np.testing.assert_allclose(_patch(freckled, 0.3, 0.7, 0.02, 0.1), _patch(plain, 0.3, 0.7, 0.02, 0.1), atol=0.02)


def test_beard_darkens_chin_bluish():
    clean = render_albedo_uv(BASE, LAYOUT, RES)
    beard = render_albedo_uv(replace(BASE, beard=1.0), LAYOUT, RES)
    chin = (0.44, 0.56, 0.29, 0.33)
    c0, c1 = _patch(clean, *chin).mean(0), _patch(beard, *chin).mean(0)
    assert _lum(c1[None]) < 0.9 * _lum(c0[None])
    assert c1[2] / c1[0] > c0[2] / c0[0]  # bluish shadow
    np.testing.assert_allclose(_patch(beard, *FOREHEAD), _patch(clean, *FOREHEAD), atol=1e-6)


def test_sampled_params_plausible():
    rng = np.random.default_rng(0)
    ps = [sample_albedo_params(rng) for _ in range(400)]
    mel = np.array([p.melanin for p in ps])
    fr = np.array([p.freckles for p in ps])
    assert mel.min() < 0.1 and mel.max() > 0.85
    assert all(18 <= p.age <= 80 and 0 <= p.beard <= 1 and p.moles >= 0 for p in ps)
    assert all(p.brow_colour.shape == (3,) and 0 <= p.brow_colour.min() <= p.brow_colour.max() <= 1 for p in ps)
    assert fr[mel < 0.3].mean() > 4 * max(fr[mel > 0.6].mean(), 1e-3)
    assert len({p.seed for p in ps}) == len(ps)
    img = render_albedo_uv(ps[0], LAYOUT, 64)
    assert img.min() >= 0 and img.max() <= 1


def test_bake_gradient_returns_uv():
    h, w = 40, 64
    u = (np.arange(w) + 0.5) / w
    v = 1.0 - (np.arange(h) + 0.5) / h
    tex = np.zeros((h, w, 3), np.float32)
    tex[..., 0], tex[..., 1], tex[..., 2] = u[None, :], v[:, None], 0.5
    rng = np.random.default_rng(3)
    uv = np.column_stack([rng.uniform(0.5 / w, 1 - 0.5 / w, 200), rng.uniform(0.5 / h, 1 - 0.5 / h, 200)])
    out = bake_to_vertices(tex, uv)
    assert out.shape == (200, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out[:, :2], uv, atol=1e-5)
    np.testing.assert_allclose(out[:, 2], 0.5)
    corners = bake_to_vertices(tex, np.array([[0.0, 1.0], [1.0, 0.0]]))  # clamped to border pixels
    np.testing.assert_allclose(corners[:, :2], [[u[0], v[0]], [u[-1], v[-1]]], atol=1e-6)


def test_generate_vertex_albedo_prefix_stable_and_deterministic():
    vuv = np.array([[0.5, 0.9], [0.5, 0.44], [0.3, 0.6], [0.7, 0.6], [0.5, 0.3], [0.1, 0.1]], np.float32)
    two = generate_vertex_albedo(vuv, LM, 2, seed=7, resolution=48)
    five = generate_vertex_albedo(vuv, LM, 5, seed=7, resolution=48)
    again = generate_vertex_albedo(vuv, LM, 5, seed=7, resolution=48)
    other = generate_vertex_albedo(vuv, LM, 2, seed=8, resolution=48)
    assert two.shape == (2, 6, 3) and five.shape == (5, 6, 3) and five.dtype == np.float32
    np.testing.assert_array_equal(two, five[:2])
    np.testing.assert_array_equal(five, again)
    assert not np.array_equal(two, other)
    assert np.abs(five[0] - five[1]).max() > 1e-3  # faces differ


def test_bad_inputs():
    with pytest.raises(ValueError):
        render_albedo_uv(BASE, LAYOUT, 8)
    with pytest.raises(ValueError):
        layout_from_landmarks(LM[:60])
    with pytest.raises(ValueError):
        layout_from_landmarks(np.full((68, 2), np.nan))
    with pytest.raises(ValueError):
        bake_to_vertices(np.zeros((8, 8), np.float32), np.zeros((3, 2)))
    with pytest.raises(ValueError):
        bake_to_vertices(np.zeros((8, 8, 3), np.float32), np.zeros((3, 3)))
    with pytest.raises(ValueError):
        generate_vertex_albedo(np.zeros((4, 3)), LM, 1, seed=0)
