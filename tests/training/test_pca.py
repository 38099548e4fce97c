"""PCA: recovers a known subspace, unit-variance coefficients, rank capping, fixed signs."""

import numpy as np
import pytest

from fv_training.models.pca import fit_pca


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


def test_complete_predicts_missing_entries_of_new_low_rank_samples():
    rng = np.random.default_rng(4)
    train, basis, scales = low_rank_data(rng)
    pca = fit_pca(train, 5)
    fresh = rng.normal(size=(40, 5)) * scales @ basis.T + pca.mean  # new samples of the same population
    observed = rng.uniform(size=fresh.shape) > 0.3  # 30 % missing, a different pattern per sample
    corrupted = np.where(observed, fresh, 0.0)
    done = pca.complete(corrupted, observed, noise=1e-3)
    np.testing.assert_array_equal(done[observed], fresh[observed])  # measured entries untouched
    err = np.abs(done - fresh)[~observed]
    assert err.max() < 1e-3 * np.abs(fresh).max()
    # a looser noise term shrinks the coefficients towards the mean: still far better than the mean
    shrunk = pca.complete(corrupted, observed, noise=3.0)
    mean_err = np.abs(pca.mean - fresh)[~observed].mean()
    assert err.mean() < np.abs(shrunk - fresh)[~observed].mean() < 0.5 * mean_err
    with pytest.raises(ValueError, match="does not match"):
        pca.complete(corrupted, observed[:, :3], noise=1.0)
    with pytest.raises(ValueError, match="noise must be positive"):
        pca.complete(corrupted, observed, noise=0.0)
