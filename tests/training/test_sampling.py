"""Identity sampling and identity-aware expression transfer."""

import numpy as np
import pytest

from fv_training.models.ict_prior import load_face_prior
from fv_training.models.sampling import (
    deformation_jacobians, expression_weights, sample_expression_offsets, sample_identities,
)
from synthetic import write_synthetic_prior


@pytest.fixture(scope="module")
def prior(tmp_path_factory):
    return load_face_prior(write_synthetic_prior(tmp_path_factory.mktemp("prior")))


def test_jacobians_of_identity_and_of_scaling(prior):
    v, t = prior.neutral, prior.triangles
    np.testing.assert_allclose(deformation_jacobians(v, v, t), np.broadcast_to(np.eye(3), (len(v), 3, 3)), atol=1e-9)
    rot = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)
    jac = deformation_jacobians(v, 1.5 * v @ rot.T, t)
    np.testing.assert_allclose(jac, np.broadcast_to(1.5 * rot, jac.shape), atol=1e-5)  # float32 input


def test_expressions_follow_the_identity(prior):
    rng = np.random.default_rng(0)
    wide = (prior.neutral * np.array([1.3, 1.0, 1.0], np.float32))[None]
    off_wide = sample_expression_offsets(prior, wide, 4, np.random.default_rng(1))
    off_plain = sample_expression_offsets(prior, prior.neutral[None], 4, np.random.default_rng(1))
    # same weights: x offsets scaled by 1.3 up to the normal term, y unchanged
    np.testing.assert_allclose(off_wide[..., 1], off_plain[..., 1], atol=0.05 * np.abs(off_plain).max())
    assert np.abs(off_wide[..., 0]).sum() > 1.2 * np.abs(off_plain[..., 0]).sum()
    ids = sample_identities(prior, 3, rng)
    assert ids.shape == (3, 9409, 3) and not np.allclose(ids[0], ids[1])


def test_weights_are_sparse_bounded_and_skip_the_pupils(prior):
    w = expression_weights(prior, 500, np.random.default_rng(0))
    assert w.min() >= 0 and w.max() <= 1
    assert not w[:, 0].any()  # PupilDilate_L
    assert ((w > 0).sum(1) <= 12).all() and ((w > 0).sum(1) >= 1).all()
    # left/right pairs often move together
    both = ((w[:, 4] > 0) & (w[:, 5] > 0)).sum()
    assert both > 0.3 * ((w[:, 4] > 0) | (w[:, 5] > 0)).sum()
