"""PCA: recovers a known subspace, unit-variance coefficients, rank capping, fixed signs."""

import numpy as np
import pytest

from fv_training.pca import fit_pca


def low_rank_data(rng, n=300, d=50, rank=5):
    basis, _ = np.linalg.qr(rng.normal(size=(d, rank)))
    scales = np.array([10.0, 5.0, 3.0, 2.0, 1.0])[:rank]
    coeffs = rng.normal(size=(n, rank)) * scales
    return coeffs @ basis.T + rng.normal(size=d) * 4, basis, scales


def test_recovers_subspace_and_unit_variance():
    rng = np.random.default_rng(0)
    data, basis, scales = low_rank_data(rng)
    pca = fit_pca(data, 5)
    # components span the true subspace
    proj = pca.components @ basis
    np.testing.assert_allclose(np.linalg.svd(proj, compute_uv=False), 1.0, atol=1e-8)
    np.testing.assert_allclose(pca.components @ pca.components.T, np.eye(5), atol=1e-10)
    coeffs = pca.project(data)
    np.testing.assert_allclose(coeffs.std(axis=0, ddof=1), 1.0, atol=1e-8)
    np.testing.assert_allclose(coeffs.mean(axis=0), 0.0, atol=1e-8)
    recon = pca.mean + (coeffs * pca.std) @ pca.components
    np.testing.assert_allclose(recon, data, atol=1e-8)
    assert pca.std == pytest.approx(sorted(pca.std, reverse=True))
    assert pca.explained.sum() == pytest.approx(1.0)


def test_rank_is_capped_with_a_record_of_what_was_asked():
    rng = np.random.default_rng(1)
    data, _, _ = low_rank_data(rng)
    pca = fit_pca(data, 20)
    assert len(pca.std) == 5 and pca.requested == 20
    table = pca.explained_table((1, 10, 20))
    assert table == [[1, pytest.approx(10**2 / (10**2 + 5**2 + 3**2 + 2**2 + 1), abs=0.05)], [5, pytest.approx(1.0)]]


def test_uncentred_keeps_zero_mean_and_unit_second_moment():
    rng = np.random.default_rng(2)
    data, _, _ = low_rank_data(rng)
    data = data - data.mean(axis=0) + 0.3  # offsets that do not average to zero
    pca = fit_pca(data, 10, center=False)
    assert not pca.mean.any()
    c = pca.project(data)
    np.testing.assert_allclose((c ** 2).mean(axis=0), 1.0, atol=1e-8)


def test_signs_are_fixed_and_results_reproducible():
    rng = np.random.default_rng(3)
    data, _, _ = low_rank_data(rng)
    a, b = fit_pca(data, 5), fit_pca(data[::-1].copy(), 5)
    np.testing.assert_allclose(a.components, b.components, atol=1e-9)
    for row in a.components:
        assert row[np.abs(row).argmax()] > 0


def test_bad_input():
    with pytest.raises(ValueError, match="N >= 2"):
        fit_pca(np.zeros((1, 4)), 1)
    with pytest.raises(ValueError, match="no variance"):
        fit_pca(np.ones((5, 4)), 2)
