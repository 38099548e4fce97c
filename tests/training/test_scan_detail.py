"""Fine scan detail in template UV: pores, expression and static wrinkles (no prior needed)."""

from dataclasses import replace

import numpy as np
import pytest
from fv_training.synth.albedo import layout_from_landmarks
from fv_training.synth.expressions import EXPRESSION_NAMES, expression_index, expression_weight_dict
from fv_training.synth.scan_detail import (
    WRINKLE_TYPES,
    PersonDetail,
    darken_pores,
    pore_density,
    pore_map,
    render_detail_uv,
    sample_detail_params,
    sample_map,
    wrinkle_activations,
)
from synthetic import LANDMARKS_UV

CM_PER_UV = 29.6  # about ICT's


@pytest.fixture(scope="module")
def layout():
    return layout_from_landmarks(LANDMARKS_UV)


def _person(layout, age: float, seed: int = 0, res: int = 256) -> PersonDetail:
    params = sample_detail_params(np.random.default_rng(seed), age)
    return PersonDetail(params, layout, CM_PER_UV, pore_map(params, layout, CM_PER_UV, res))


def _acts(name: str) -> dict:
    return wrinkle_activations(expression_weight_dict(expression_index(name)))


def test_activations_belong_to_their_expressions():
    on = {name: {t for t, (a, b) in _acts(name).items() if max(a, b) > 0} for name in EXPRESSION_NAMES}
    assert on["neutral"] == set()
    assert on["brow_raiser"] == {"forehead"}
    assert "glabella" in on["brow_lower"] and "forehead" not in on["brow_lower"]
    assert {"crow", "nasolabial"} <= on["smile"] and not {"forehead", "glabella"} & on["smile"]
    assert on["eyes_closed"] == {"crow"}
    assert on["jaw_left"] == set() and on["lip_puckerer"] == set()
    assert "glabella" in on["nose_wrinkler"] and "nasolabial" in on["nose_wrinkler"]
    one_sided = wrinkle_activations({"browInnerUp_L": 1.0})
    assert one_sided["forehead"] == (1.0, 0.0)


def test_wrinkles_appear_only_with_their_expressions(layout):
    young = _person(layout, age=20)  # no static wrinkles
    assert young.static_level() == 0
    res = 128
    v = (1.0 - (np.arange(res) + 0.5) / res)[:, None] * np.ones((1, res))
    brow_top = layout.landmarks[17:27, 1].max()
    neutral = render_detail_uv(young, res, _acts("neutral"), pores=False)
    assert not neutral.any()
    raised = render_detail_uv(young, res, _acts("brow_raiser"), pores=False)
    assert np.abs(raised).max() > 0.02  # cm
    assert np.abs(raised[v < brow_top]).max() < 1e-6  # only on the forehead
    smile = render_detail_uv(young, res, _acts("smile"), pores=False)
    assert np.abs(smile[v > brow_top + 0.02]).max() < 1e-6  # no forehead lines when smiling
    assert np.abs(smile[v < layout.landmarks[30, 1]]).max() > 0.02  # nasolabial folds
    lowered = render_detail_uv(young, res, _acts("brow_lower"), pores=False)
    mid = np.abs(layout.landmarks[27, 0] - (np.arange(res) + 0.5) / res)[None, :] * np.ones((res, 1))
    assert np.abs(lowered[mid < 0.04]).max() > 0.01  # glabella lines between the brows
    assert np.abs(lowered[mid > 0.1]).max() < 0.25 * np.abs(lowered).max()


def test_wrinkle_depth_and_profile(layout):
    p = _person(layout, age=20)
    full = {t: (1.0, 1.0) for t in WRINKLE_TYPES}
    d = render_detail_uv(p, 256, full, pores=False)
    depth = p.params.wrinkle_depth
    assert 0.014 <= depth <= 0.07  # cm: 0.14 .. 0.7 mm for the default 0.4 mm mean
    assert 0.5 * depth < -d.min() <= 1.3 * 1.4 * depth  # furrows (families overlap a little)
    assert 0 < d.max() < -d.min()  # smaller bulges beside the furrows
    # the gate scales the dynamic part, and left/right activations are separate
    uv = np.random.default_rng(0).uniform(0.05, 0.95, (4000, 2))
    base = p.wrinkles(uv, full)
    np.testing.assert_allclose(p.wrinkles(uv, full, gate=np.full(len(uv), 0.5)), 0.5 * base, atol=1e-7)
    left = p.wrinkles(uv, {t: (1.0, 0.0) for t in WRINKLE_TYPES})
    right = p.wrinkles(uv, {t: (0.0, 1.0) for t in WRINKLE_TYPES})
    np.testing.assert_allclose(left + right, base, atol=1e-6)
    u_left = uv[:, 0] > layout.landmarks[27, 0] + 0.05  # the subject's left has the larger u here
    assert np.abs(left[u_left]).sum() > 10 * np.abs(left[~u_left & (uv[:, 0] < layout.landmarks[27, 0] - 0.05)]).sum()


def test_static_wrinkles_grow_with_age(layout):
    uv = np.random.default_rng(1).uniform(0.05, 0.95, (20000, 2))
    young, old = _person(layout, 22, seed=3), _person(layout, 75, seed=3)
    assert not young.wrinkles(uv).any()
    assert old.static_level() == 1.0 and np.abs(old.wrinkles(uv)).max() > 0.005
    # a permanent line is shallower than the same line fully activated
    full = {t: (1.0, 1.0) for t in WRINKLE_TYPES}
    assert np.abs(old.wrinkles(uv)).max() < 0.7 * np.abs(old.wrinkles(uv, full)).max()


def test_pores(layout):
    res = 1024  # 0.29 mm pixels: resolves pores (the default is 2048)
    p = _person(layout, 40, seed=2, res=res)
    pores = p.pores
    assert pores.shape == (res, res) and pores.max() <= 0
    depth = -pores[pores < 0]
    assert 0.002 < np.quantile(depth, 0.99) < 0.012  # cm: ~0.05 mm pits (0.02 .. 0.12 mm)
    assert 0.02 < (pores < 0).mean() < 0.5  # sparse pits, not a ripple
    lip = layout.lip_outer.mean(0)[None]
    assert sample_map(pore_density(layout), lip)[0] < 0.05  # no pores on the lips
    cheek = layout.cheeks[:1]
    assert sample_map(pore_density(layout), cheek)[0] > 0.5
    # count pits per cm^2 on a cheek patch: pores are ~0.5 .. 1 mm apart
    px = CM_PER_UV / res
    r, c = int((1 - cheek[0, 1]) * res), int(cheek[0, 0] * res)
    patch = pores[r - 30:r + 30, c - 30:c + 30]
    inner = patch[1:-1, 1:-1]
    minima = (inner < 0) & np.all([inner <= np.roll(np.roll(patch, dy, 0), dx, 1)[1:-1, 1:-1]
                                   for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)
    per_cm2 = minima.sum() / (inner.size * px * px)
    assert 50 < per_cm2 < 1000, per_cm2
    again = pore_map(p.params, layout, CM_PER_UV, res)
    np.testing.assert_array_equal(again, pores)
    other = pore_map(replace(p.params, pore_seed=p.params.pore_seed + 1), layout, CM_PER_UV, res)
    assert not np.array_equal(other, pores)


def test_pores_darken_the_albedo(layout):
    p = _person(layout, 40, seed=2, res=128)
    albedo = np.full((128, 128, 3), 0.6, np.float32)
    dark = darken_pores(albedo, p.pores, p.params.pore_depth)
    pit = p.pores < -0.5 * p.params.pore_depth
    assert (dark[pit] < 0.59).all() and np.allclose(dark[p.pores == 0], 0.6)
    small = darken_pores(np.full((64, 64, 3), 0.6, np.float32), p.pores, p.params.pore_depth)
    assert small.shape == (64, 64, 3) and small.min() < 0.6


def test_sample_map_reads_pixel_centres():
    img = np.arange(12, dtype=np.float32).reshape(3, 4)
    uv = np.array([[0.5 / 4, 1 - 0.5 / 3], [3.5 / 4, 1 - 2.5 / 3], [2 / 4, 0.5]])
    np.testing.assert_allclose(sample_map(img, uv), [0.0, 11.0, 5.5], atol=1e-5)


def test_displacement_adds_pores_and_wrinkles(layout):
    p = _person(layout, 50, seed=4)
    uv = np.random.default_rng(2).uniform(0.05, 0.95, (500, 2))
    acts = _acts("smile")
    np.testing.assert_allclose(p.displacement(uv, acts), p.pore_depth_at(uv) + p.wrinkles(uv, acts), atol=1e-7)
    assert set(p.params.to_dict()) >= {"age", "pore_depth", "wrinkle_depth"}
