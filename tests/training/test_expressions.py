"""The 21 scan expressions: names, weights, identity-aware offsets (synthetic prior; the checks
of what the expressions look like need the real ICT prior and skip without it)."""


import numpy as np
import pytest
from fv_training.synth.expressions import (
    EXPRESSION_NAMES,
    EXPRESSION_WEIGHTS,
    blink_scale,
    expression_index,
    expression_offsets,
    expression_weight_dict,
    offsets_from_weights,
    transfer_jacobians,
)
from fv_training.models.ict_prior import load_face_prior
from synthetic import find_ict_prior_dir, write_synthetic_prior


@pytest.fixture(scope="module")
def prior(tmp_path_factory):
    return load_face_prior(write_synthetic_prior(tmp_path_factory.mktemp("prior")))


@pytest.fixture(scope="module")
def ict():
    d = find_ict_prior_dir()
    if d is None:
        pytest.skip("the ICT prior (../shared/data/ict-facekit-light) is not here")
    return load_face_prior(d)


def test_twenty_one_expressions_neutral_first():
    assert len(EXPRESSION_NAMES) == 21 == len(set(EXPRESSION_NAMES)) == len(EXPRESSION_WEIGHTS)
    assert EXPRESSION_NAMES[0] == "neutral" and EXPRESSION_WEIGHTS[0] == {}
    assert expression_index("smile") == 2
    with pytest.raises(ValueError, match="unknown expression"):
        expression_index("surprise")
    for name, w in zip(EXPRESSION_NAMES[1:], EXPRESSION_WEIGHTS[1:]):
        assert w, name
        assert all(0 < v <= 1 for v in w.values()), name
    # no two expressions share their weights
    keys = {tuple(sorted(w.items())) for w in EXPRESSION_WEIGHTS}
    assert len(keys) == 21


def test_weight_jitter_is_small_bounded_and_reproducible():
    nominal = expression_weight_dict(2)
    a = expression_weight_dict(2, np.random.default_rng(5))
    b = expression_weight_dict(2, np.random.default_rng(5))
    assert a == b and set(a) == set(nominal) and a != nominal
    assert all(0 <= v <= 1 for v in a.values())
    assert max(abs(a[k] - nominal[k]) for k in a) < 0.5
    assert expression_weight_dict(0, np.random.default_rng(5)) == {}
    with pytest.raises(ValueError, match="expression index"):
        expression_weight_dict(21)


def test_neutral_is_zero_and_missing_blendshapes_are_ignored(prior):
    assert not expression_offsets(prior, prior.neutral, 0).any()
    # the synthetic prior lacks most ICT names; lip_roll uses none of its blendshapes
    assert not expression_offsets(prior, prior.neutral, expression_index("lip_roll")).any()
    off = expression_offsets(prior, prior.neutral, expression_index("smile"))
    assert off.shape == (9409, 3) and np.abs(off).max() > 0.05


def test_offsets_follow_the_identity(prior):
    wide = prior.neutral * np.array([1.3, 1.0, 1.0], np.float32)
    i = expression_index("brow_lower")
    plain, widened = expression_offsets(prior, prior.neutral, i), expression_offsets(prior, wide, i)
    assert np.abs(widened[:, 0]).sum() > 1.15 * np.abs(plain[:, 0]).sum()
    np.testing.assert_allclose(widened[:, 1], plain[:, 1], atol=0.1 * np.abs(plain).max())


def test_transfer_jacobians_are_regularised(prior):
    v = prior.neutral
    jac = transfer_jacobians(prior, v)
    np.testing.assert_allclose(jac, np.broadcast_to(np.eye(3), jac.shape), atol=1e-4)
    jac = transfer_jacobians(prior, 1.2 * v)
    np.testing.assert_allclose(jac, np.broadcast_to(1.2 * np.eye(3), jac.shape), atol=1e-3)
    s = np.linalg.svd(transfer_jacobians(prior, 3.0 * v), compute_uv=False)
    assert s.max() <= 1.5 + 1e-4  # clipped stretch


def test_ict_weights_use_existing_blendshapes(ict):
    for name, w in zip(EXPRESSION_NAMES, EXPRESSION_WEIGHTS):
        missing = [k for k in w if k not in ict.exp_names]
        assert not missing, (name, missing)


def test_ict_expressions_look_right(ict):
    lm = ict.landmarks
    offs = np.stack([expression_offsets(ict, ict.neutral, i) for i in range(21)])
    assert not offs[0].any()
    diff = np.abs(offs[:, None] - offs[None]).max(axis=(2, 3))
    np.fill_diagonal(diff, np.inf)
    assert diff.min() > 0.1  # cm: 21 distinct shapes
    smile = offs[expression_index("smile")]
    assert (smile[lm[[48, 54]], 1] > 0.3).all()  # mouth corners up
    assert smile[lm[54], 0] > 0 > smile[lm[48], 0]  # ... and outwards
    sad = offs[expression_index("sadness")]
    assert (sad[lm[[48, 54]], 1] < 0).all()
    assert offs[expression_index("mouth_stretch")][lm[8], 1] < -1.0  # the jaw drops
    assert offs[expression_index("brow_raiser")][lm[[19, 24]], 1].min() > 0.3
    assert offs[expression_index("brow_lower")][lm[[21, 22]], 1].max() < 0


def test_ict_eyes_close_on_other_people(ict):
    from fv_training.synth.identity_variation import sample_extended_identity

    up, lo = ict.landmarks[[37, 38, 43, 44]], ict.landmarks[[41, 40, 47, 46]]
    i = expression_index("eyes_closed")
    for seed in range(3):
        person, _ = sample_extended_identity(ict, np.random.default_rng(seed))
        jac = transfer_jacobians(ict, person)
        closed = person + expression_offsets(ict, person, i, jacobians=jac)
        opening = person[up, 1] - person[lo, 1]
        gap = closed[up, 1] - closed[lo, 1]
        assert (np.abs(gap) < 0.2 * np.abs(opening) + 0.02).all(), (seed, opening, gap)
        assert 0.3 <= blink_scale(ict, person, jac, "eyeBlink_L") <= 2.0
    np.testing.assert_allclose(offsets_from_weights(ict, ict.neutral, {}), 0.0)
