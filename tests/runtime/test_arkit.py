"""The ARKit readout (fv_runtime.arkit): the bounded least squares against scipy's, exact readout of
the tiny bundle's shapes, the deformation transfer onto an identity, and the default bundle's ICT
shapes read back under their own names."""

import numpy as np
import pytest

from fv_runtime.arkit import ArkitReadout, bounded_least_squares, read_fit
from fv_runtime.bundle import load_bundle
from fv_runtime.contract import ArkitNames, BundleError, Names
from fv_runtime.model import FaceModel


def test_bounded_least_squares_matches_scipy(rng):
    optimize = pytest.importorskip("scipy.optimize")
    for _ in range(20):
        k = int(rng.integers(3, 40))
        a = rng.normal(size=(k + int(rng.integers(0, 20)), k)) @ np.diag(rng.uniform(0.05, 3, k))
        b = rng.normal(size=len(a)) * rng.uniform(0.5, 4)
        cost = lambda w: float(np.sum((a @ w - b) ** 2))  # noqa: E731
        # scipy's BVLS can stop short of the optimum on ill-conditioned square problems (seed
        # 859744499: a variable left at its lower bound with a negative gradient), so the
        # reference is the better of its two methods
        want = min((optimize.lsq_linear(a, b, bounds=(0, 1), method=m, tol=1e-14).x for m in ("bvls", "trf")), key=cost)
        got = bounded_least_squares(a.T @ a, a.T @ b)
        assert got.min() >= 0 and got.max() <= 1
        assert cost(got) <= cost(want) * (1 + 1e-9) + 1e-12
        np.testing.assert_allclose(got, want, atol=1e-6)
        # the optimality conditions themselves: no descent into the box at the bounds, none inside
        g = a.T @ (a @ got - b)
        violation = np.where(got <= 0, np.maximum(-g, 0), np.where(got >= 1, np.maximum(g, 0), np.abs(g)))
        assert violation.max() <= 1e-9 * (np.abs(a.T @ b).max() + 1)


def test_bounded_least_squares_reaches_both_bounds_from_inside(rng):
    """Problems like the readout's: exact or noisy images of weights in [0, 1] with zeros, ones and
    some past 1, so the active set steps onto both bounds (a step that stopped a rounding error
    short of the upper bound once left a variable stuck there)."""
    optimize = pytest.importorskip("scipy.optimize")
    for _ in range(200):
        k = int(rng.integers(2, 53))
        a = rng.normal(size=(k + int(rng.integers(0, 30)), k))
        w = rng.uniform(0, 1, k) * (rng.uniform(size=k) < 0.7)
        w[rng.integers(k, size=2)] = rng.choice([1.0, 1.6], size=2)
        b = a @ w + (0.3 * rng.normal(size=len(a)) if rng.uniform() < 0.5 else 0.0)
        want = optimize.lsq_linear(a, b, bounds=(0, 1), method="bvls", tol=1e-12).x
        got = bounded_least_squares(a.T @ a, a.T @ b)
        cost = lambda x: float(np.sum((a @ x - b) ** 2))  # noqa: E731
        assert cost(got) <= cost(want) * (1 + 1e-8) + 1e-10, (k, np.abs(got - want).max())



def test_bounded_least_squares_warm_start_finds_the_same_optimum(rng):
    """A start (a track's previous frame: near the answer, or anywhere, even outside the box) only
    changes the path: the optimum is the cold solve's."""
    for _ in range(200):
        k = int(rng.integers(2, 53))
        a = rng.normal(size=(k + int(rng.integers(0, 30)), k))
        w = rng.uniform(0, 1, k) * (rng.uniform(size=k) < 0.6)
        w[rng.integers(k, size=2)] = rng.choice([1.0, 1.6], size=2)
        b = a @ w + 0.2 * rng.normal(size=len(a))
        h, g = a.T @ a, a.T @ b
        cold = bounded_least_squares(h, g)
        near = np.clip(cold + rng.normal(0, 0.05, k) * (rng.uniform(size=k) < 0.5), 0, 1)
        for start in (near, rng.uniform(-0.5, 1.5, k), cold):
            warm = bounded_least_squares(h, g, start=start)
            assert warm.min() >= 0 and warm.max() <= 1
            np.testing.assert_allclose(warm, cold, atol=1e-7)
    with pytest.raises(ValueError, match="start"):
        bounded_least_squares(np.eye(3), np.ones(3), start=np.zeros(2))

def test_tiny_bundle_reads_its_shapes_back(tiny_bundle_dir, rng):
    readout = ArkitReadout(load_bundle(tiny_bundle_dir))
    assert readout.names == ArkitNames.ALL
    c = readout.coefficients(None)
    present = [i for i, n in enumerate(ArkitNames.ALL) if np.abs(c[i]).max() > 0]
    assert [ArkitNames.ALL[i] for i in present] == ["jawOpen", "mouthSmileLeft", "mouthSmileRight", "browInnerUp"]
    for _ in range(5):  # any weights in [0, 1] of the four shapes come back
        w = np.zeros(len(ArkitNames.ALL))
        w[present] = rng.uniform(0, 1, len(present)) * (rng.uniform(size=len(present)) < 0.7)
        got = readout.weights(readout.expression(w))
        np.testing.assert_allclose(got, w, atol=1e-4)
    # beyond the box: weights are clipped by the least squares, not after it
    w = np.zeros(len(ArkitNames.ALL))
    w[present[0]] = 1.6
    got = readout.weights(readout.expression(w))
    assert got[present[0]] == pytest.approx(1.0, abs=1e-6) and got.min() >= 0 and got.max() <= 1


def test_read_fit_follows_the_identity(tiny_bundle_dir, rng):
    model = FaceModel.load(tiny_bundle_dir)
    readout = ArkitReadout(model.bundle)
    shape = rng.normal(size=model.dims["shape"]).astype(np.float32)
    exp = rng.normal(size=model.dims["exp"]).astype(np.float32)
    face = model.evaluate(shape=shape, exp=exp, engine="numpy")
    fit = read_fit(model.bundle, face.vertices, exp)
    neutral = model.evaluate(shape=shape, engine="numpy").vertices
    np.testing.assert_allclose(fit.neutral, neutral, atol=1e-4)
    assert fit.weights.shape == (52,) and fit.weights.min() >= 0 and fit.weights.max() <= 1
    # the read-out targets are the shapes moved onto this identity and projected
    from fv_runtime.deformation_transfer import deformation_jacobians, transfer_offsets

    jac = deformation_jacobians(model.bundle.array(Names.MEAN_SHAPE), neutral, model.triangles)
    moved = transfer_offsets(jac, readout.shapes.astype(np.float64)).reshape(52, -1)
    basis = model.bundle.array(Names.EXP_BASIS).astype(np.float64)
    projected = moved @ basis.T @ basis  # the tiny basis has orthonormal rows
    np.testing.assert_allclose(fit.targets().reshape(52, -1), projected, atol=1e-3 * np.abs(projected).max())


def test_a_bundle_without_a_readout(tmp_path):
    from fv_export.bundle_writer import write_base_bundle
    from synthetic import tiny_model

    bundle = load_bundle(write_base_bundle(tiny_model(), tmp_path / "bundle"))
    assert not ArkitReadout.available(bundle) and read_fit(bundle, np.zeros((40, 3)), np.zeros(4)) is None
    with pytest.raises(BundleError, match="no ARKit readout"):
        ArkitReadout(bundle)


def test_default_bundle_reads_each_ict_shape_as_itself():
    """Every ICT shape that has an ARKit name, at weight 1 on the mean face, put into the model's
    expression space, reads back as that name with weight near 1 and the others near 0."""
    bundle = load_bundle(None)
    if not ArkitReadout.available(bundle):
        pytest.skip("the default bundle has no ARKit readout yet")
    readout = ArkitReadout(bundle)
    shapes = readout.shapes.astype(np.float64).reshape(52, -1)
    basis, std = bundle.array(Names.EXP_BASIS).astype(np.float64), bundle.array(Names.EXP_STD)
    exps = np.linalg.lstsq(basis.T, shapes.T, rcond=None)[0].T / std  # [52, n_exp], one solve for all
    for k, name in enumerate(readout.names):
        if not shapes[k].any():
            assert name == "tongueOut"
            continue
        w = readout.weights(exps[k])
        assert w[k] > 0.98, name
        assert np.delete(w, k).max() < 0.02, (name, readout.names[int(np.argmax(np.delete(w, k)))])
