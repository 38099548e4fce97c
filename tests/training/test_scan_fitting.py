"""Scan fitting through ICP correspondences, and the scan-fitting evaluation (on a small dome
mesh: no ICT prior needed)."""

import numpy as np
import pytest
import torch

from fv_training.evaluation.face_metric import TriangleGrid
from fv_training.synth.hybrid_dataset import DatasetWriter, DetailedScan, open_dataset
from fv_training.evaluation.scan_eval import evaluate_scan, face_region_mask, select_scans, summarise
from fv_training.evaluation.scan_fitting import (
    LinearFaceModel, ScanFitConfig, ScanFitError, SurfaceQuery, _Pose, correspondence_loss, fit_scan, make_pairs,
    plane_jacobian, plane_residuals, rodrigues, sample_surface,
)
from synthetic import grid_face, grid_triangles

G = 21  # 441 vertices, 800 triangles


def rotation(axis, degrees):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def bump_modes(vertices, n, rng, scale):
    """``[n, 3v]`` smooth modes: Gaussian bumps moving along random directions."""
    out = []
    for _ in range(n):
        c = vertices[rng.integers(len(vertices))]
        w = np.exp(-((vertices - c) ** 2).sum(1) / (2 * rng.uniform(3, 6) ** 2))
        out.append((w[:, None] * rng.normal(0, scale, 3)).reshape(-1))
    return np.asarray(out, np.float32)


def face_patch():
    """The test dome with a nose above its centre: no rotation maps it onto itself."""
    verts, _ = grid_face(G)
    verts[:, 2] += 2.5 * np.exp(-(verts[:, 0] ** 2 + (verts[:, 1] - 3.0) ** 2) / 6.0)
    return verts


@pytest.fixture(scope="module")
def model():
    verts = face_patch()
    rng = np.random.default_rng(0)
    return LinearFaceModel("tiny", verts, bump_modes(verts, 8, rng, 0.4), bump_modes(verts, 3, rng, 0.3),
                           grid_triangles(G), np.ones(len(verts), bool))


def subdivide(vertices, triangles):
    """Midpoint subdivision: ``(vertices, triangles, gt_triangle, gt_bary)`` of the finer mesh,
    every new vertex's source point on the coarse mesh."""
    n = len(vertices)
    edges = np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), 1)
    uniq, inv = np.unique(edges[:, 0] * n + edges[:, 1], return_inverse=True)
    mid = n + inv.reshape(-1, 3)
    a, b, c = triangles.T
    tris = np.concatenate([np.stack([a, mid[:, 0], mid[:, 2]], 1), np.stack([mid[:, 0], b, mid[:, 1]], 1),
                           np.stack([mid[:, 2], mid[:, 1], c], 1), np.stack(mid.T, 1)]).astype(np.int32)
    m = n + len(uniq)
    gt_tri, gt_bary = np.zeros(m, np.int32), np.zeros((m, 3), np.float32)
    for corner in range(3):
        gt_tri[triangles[:, corner]] = np.arange(len(triangles))
        gt_bary[triangles[:, corner]] = np.eye(3)[corner]
    for j, (p, q) in enumerate(((0, 1), (1, 2), (2, 0))):
        gt_tri[mid[:, j]] = np.arange(len(triangles))
        bary = np.zeros(3, np.float32)
        bary[[p, q]] = 0.5
        gt_bary[mid[:, j]] = bary
    fine = np.einsum("kc,kcd->kd", gt_bary, vertices[triangles[gt_tri]])
    return fine, tris, gt_tri, gt_bary


def instance_scan(model, rng, degrees=35.0, noise=0.002):
    """A model instance in a random rigid pose, subdivided, with noise: ``(scan vertices,
    scan triangles, true vertices in the scan frame, coef, gt_triangle, gt_bary)``."""
    coef = rng.normal(0, 0.8, model.n_coefficients)
    true = model.vertices_of(coef)
    rot = rotation(rng.normal(size=3), degrees)
    posed = true @ rot.T + rng.uniform(-5, 5, 3)
    fine, tris, gt_tri, gt_bary = subdivide(posed, model.triangles)
    return fine + rng.normal(0, noise, fine.shape), tris, posed, coef, gt_tri, gt_bary


def test_config_validation():
    with pytest.raises(ScanFitError, match="iterations must be a positive integer"):
        ScanFitConfig(iterations=0)
    with pytest.raises(ScanFitError, match="solver must be one of"):
        ScanFitConfig(solver="adam")
    with pytest.raises(ScanFitError, match="trim must exceed 1"):
        ScanFitConfig(trim=0.5)
    with pytest.raises(ScanFitError, match="unknown option"):
        ScanFitConfig.from_options(iters=3)
    assert ScanFitConfig.from_options(iterations=None, n_points=100).n_points == 100


def test_knn_closest_points_match_the_exact_grid(model):
    rng = np.random.default_rng(1)
    v = model.vertices_of(rng.normal(size=model.n_coefficients))
    b = rng.dirichlet([1, 1, 1], 2000)
    t = rng.integers(0, len(model.triangles), 2000)
    pts = np.einsum("kc,kcd->kd", b, v[model.triangles[t]]) + rng.normal(0, 0.05, (2000, 3))
    exact, _, _ = TriangleGrid(v, model.triangles).query(pts)
    d3, tri3, bary3 = SurfaceQuery(model.triangles, model.n_vertices, "knn", 3).query(pts, v)
    np.testing.assert_allclose(d3, exact, atol=1e-9)
    corners = v[model.triangles[tri3]]
    np.testing.assert_allclose(np.linalg.norm(np.einsum("kc,kcd->kd", bary3, corners) - pts, axis=1), d3, atol=1e-9)
    d1, _, _ = SurfaceQuery(model.triangles, model.n_vertices, "knn", 1).query(pts, v)
    assert (d1 >= exact - 1e-9).all() and np.mean(d1 - exact < 1e-9) > 0.95 and (d1 - exact).mean() < 1e-3
    dg, _, _ = SurfaceQuery(model.triangles, model.n_vertices, "grid").query(pts, v)
    np.testing.assert_allclose(dg, exact, atol=1e-12)


def test_rodrigues_matches_the_axis_angle_rotation_and_is_smooth_at_zero():
    w = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    np.testing.assert_allclose(rodrigues(w).numpy(), rotation(w.numpy(), np.degrees(w.norm().item())), atol=1e-12)
    z = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    (rodrigues(z) @ torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)).sum().backward()
    np.testing.assert_allclose(z.grad.numpy(), np.cross([1.0, 2.0, 3.0], [1.0, 1.0, 1.0]), atol=1e-12)


def _random_state(model, rng, with_pairs=300):
    coef = rng.normal(0, 0.5, model.n_coefficients)
    v = model.vertices_of(coef)
    pose = _Pose(rotation(rng.normal(size=3), 40), rng.normal(size=3), 1.3, v.mean(0))
    tri = rng.integers(0, len(model.triangles), with_pairs)
    bary = rng.dirichlet([2, 2, 2], with_pairs)
    on = np.einsum("kc,kcd->kd", bary, v[model.triangles[tri]])
    points = pose.apply(on + rng.normal(0, 0.1, on.shape))
    return coef, v, pose, make_pairs(model, v, points, tri, bary)


@pytest.mark.parametrize("with_scale", [False, True])
def test_plane_jacobian_matches_autograd_of_the_correspondence_loss(model, with_scale):
    rng = np.random.default_rng(2)
    coef, _, pose, pairs = _random_state(model, rng)
    r = plane_residuals(pairs, coef, pose)
    jac = plane_jacobian(pairs, coef, pose, with_scale)
    f64 = torch.float64
    c = torch.tensor(coef, dtype=f64, requires_grad=True)
    w, dt, ds = (torch.zeros(k, dtype=f64, requires_grad=True) for k in (3, 3, 1))
    verts = (torch.from_numpy(model.mean.astype(np.float64).reshape(-1))
             + c @ torch.from_numpy(model.flat_modes.astype(np.float64))).view(-1, 3)
    loss = correspondence_loss(verts, torch.from_numpy(pairs.corners), torch.from_numpy(pairs.bary),
                               torch.from_numpy(pairs.points), pose.scale * torch.exp(ds[0]),
                               rodrigues(w) @ torch.from_numpy(pose.rotation),
                               torch.from_numpy(pose.translation) + dt, torch.from_numpy(pose.centre))
    np.testing.assert_allclose(loss.item(), np.mean(r * r), rtol=1e-5)
    loss.backward()
    auto = np.concatenate([c.grad.numpy(), w.grad.numpy(), dt.grad.numpy()] + ([ds.grad.numpy()] if with_scale else []))
    mine = 2.0 / len(r) * jac.T @ r
    np.testing.assert_allclose(mine, auto, rtol=2e-4, atol=1e-6 * np.abs(auto).max())


def test_plane_jacobian_matches_finite_differences(model):
    from fv_training.evaluation.scan_fitting import _update

    rng = np.random.default_rng(3)
    coef, _, pose, pairs = _random_state(model, rng, 50)
    jac = plane_jacobian(pairs, coef, pose, True)
    n_scan = pairs.normals @ pose.rotation.T  # the normals held constant, as in the Jacobian

    def residuals(c, p):
        return np.einsum("ij,ij->i", pairs.points - p.apply(pairs.model_points(c)), n_scan)

    np.testing.assert_allclose(residuals(coef, pose), plane_residuals(pairs, coef, pose), atol=1e-12)
    k = len(coef)
    for col in list(range(0, k, 3)) + list(range(k, k + 7)):
        eps = 0.1 if col < k else 1e-6  # linear in the (float32) coefficients: a large step is exact
        delta = np.zeros(k + 7)
        delta[col] = eps
        fd = (residuals(*_update(coef, pose, delta, k, True)) - residuals(*_update(coef, pose, -delta, k, True)))
        np.testing.assert_allclose(fd / (2 * eps), jac[:, col], rtol=1e-4, atol=1e-6)


def test_fit_recovers_a_model_instance_in_a_random_pose(model):
    rng = np.random.default_rng(4)
    scan, tris, true, coef, _, _ = instance_scan(model, rng)
    fit = fit_scan(model, scan, tris, ScanFitConfig(n_points=1500, iterations=25))
    mean_fit = fit_scan(model.mean_only("mean"), scan, tris, ScanFitConfig(n_points=1500, iterations=10))
    err = np.linalg.norm(fit.vertices - true, axis=1).mean()
    err_mean = np.linalg.norm(mean_fit.vertices - true, axis=1).mean()
    assert err < 0.05 * err_mean and err < 0.01  # cm: < 0.1 mm where the mean face is off by millimetres
    np.testing.assert_allclose(np.concatenate([fit.shape, fit.exp]), coef, atol=0.05)
    assert fit.rms_mm < 0.1 and fit.init_mm > 10 * fit.rms_mm
    np.testing.assert_allclose(fit.rotation @ fit.rotation.T, np.eye(3), atol=1e-9)


def test_start_finds_an_upside_down_scan(model):
    rng = np.random.default_rng(5)
    scan, tris, true, _, _, _ = instance_scan(model, rng, degrees=170.0)
    fit = fit_scan(model, scan, tris, ScanFitConfig(n_points=1500, iterations=10))
    assert np.linalg.norm(fit.vertices - true, axis=1).mean() < 0.01


def test_lbfgs_reference_reaches_the_gauss_newton_fit(model):
    rng = np.random.default_rng(6)
    scan, tris, true, _, _, _ = instance_scan(model, rng, degrees=20.0)
    gn = fit_scan(model, scan, tris, ScanFitConfig(n_points=1000, iterations=10))
    lb = fit_scan(model, scan, tris, ScanFitConfig(n_points=1000, iterations=120, refresh_every=30, solver="lbfgs"))
    err_gn = np.linalg.norm(gn.vertices - true, axis=1).mean()
    err_lb = np.linalg.norm(lb.vertices - true, axis=1).mean()
    # the same optimum; L-BFGS gets there far more slowly (ill-conditioned: pose vs small modes)
    assert err_gn < 0.005 and err_lb < 0.1
    assert lb.history[-1] < 10 * gn.history[-1] and (np.diff(lb.history) < 0).all()


def test_sample_surface_is_area_uniform():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [0, 3, 0]], float)
    tris = np.array([[0, 1, 2], [0, 3, 4]])  # areas 0.5 and 4.5, the first inside the second
    p = sample_surface(v, tris, 20000, np.random.default_rng(0))
    inside_small = (p[:, 0] + p[:, 1] <= 1).mean()
    assert abs(inside_small - (0.5 + 0.5) / 5.0) < 0.02  # all of the small one + 0.5 of the large one's 4.5
    with pytest.raises(ScanFitError, match="no area"):
        sample_surface(v, np.array([[0, 1, 1]]), 10, np.random.default_rng(0))


# --- evaluation -------------------------------------------------------------------------------------------

def _scan_sample(model, rng, name, identity, expression, split):
    scan, tris, true, _, gt_tri, gt_bary = instance_scan(model, rng)
    return DetailedScan(name, identity, expression, split, scan.astype(np.float32), tris,
                        np.zeros((len(scan), 2), np.float32), np.zeros((4, 4, 3), np.uint8),
                        true.astype(np.float32), gt_tri, gt_bary)


def test_face_region_mask_uses_the_ground_truth_triangles(model):
    tris = model.triangles
    gt_tri = np.arange(len(tris))
    mask = face_region_mask(gt_tri, tris, region_vertices=200)
    assert np.array_equal(mask, (tris < 200).all(1))
    with pytest.raises(ScanFitError, match="does not have"):
        face_region_mask(np.array([len(tris)]), tris)


def test_evaluate_scan_scores_a_good_model_far_below_its_mean_face(model):
    scan = _scan_sample(model, np.random.default_rng(7), "s0", "a", 0, "test")
    config = ScanFitConfig(n_points=1500, iterations=8)
    rec = evaluate_scan(scan, [model, model.mean_only("mean face")], model.triangles, config,
                        region_vertices=model.n_vertices)
    assert rec["region_vertices"] == len(scan.vertices)
    assert rec["tiny"]["mean_mm"] < 0.1 * rec["mean face"]["mean_mm"]
    assert rec["tiny"]["fit_s"] > 0 and rec["tiny"]["mean_mm"] < 0.2  # mm at the 200 mm scale
    none = evaluate_scan(scan, [model], model.triangles, config, region_vertices=3)
    assert "failure" in none["tiny"]


def test_summarise_pools_the_vertex_distances():
    rng = np.random.default_rng(8)
    dists = [rng.gamma(2.0, 0.3, 50), rng.gamma(2.0, 0.5, 80), rng.gamma(2.0, 0.4, 30)]
    records = [{"region_vertices": len(d), "m": {"mean_mm": d.mean(), "var_mm2": d.var(), "median_mm": np.median(d),
                                                 "p95_mm": np.percentile(d, 95), "fit_s": 1.0}} for d in dists]
    records.append({"region_vertices": 10, "m": {"failure": "boom"}})
    s = summarise(records, "m")
    pooled = np.concatenate(dists)
    assert s["scans"] == 3 and s["failures"] == 1
    assert s["mae_mm"] == pytest.approx(pooled.mean()) and s["var_mm2"] == pytest.approx(pooled.var())
    assert s["scan_worst_mm"] == pytest.approx(max(d.mean() for d in dists))
    assert np.isnan(summarise(records[3:], "m")["mae_mm"])


def test_select_scans_by_split_identity_and_expression(model, tmp_path):
    writer = DatasetWriter(tmp_path / "det", "detailed", {"test": 1})
    rng = np.random.default_rng(9)
    scan = _scan_sample(model, rng, "x", "x", 0, "test")
    for ident, split in (("id0", "train"), ("id1", "test"), ("id2", "test")):
        for e in range(3):
            writer.write(DetailedScan(**{**scan.__dict__, "name": f"{ident}_exp{e:02d}", "identity": ident,
                                         "expression": e, "split": split}))
    ds = open_dataset(tmp_path / "det", "detailed")
    assert select_scans(ds) == [f"id{i}_exp{e:02d}" for i in (1, 2) for e in range(3)]
    assert select_scans(ds, n_ids=1, n_expressions=2) == ["id1_exp00", "id1_exp01"]
    assert select_scans(ds, split="train", n_expressions=1) == ["id0_exp00"]


def test_linear_models_from_a_base_model_file_and_from_the_prior(tmp_path):
    from fv_training.models.ict_prior import load_face_prior
    from synthetic import tiny_model, write_synthetic_prior

    arrays = tiny_model()
    lin = LinearFaceModel.from_base_model(arrays, "m", region_vertices=0)
    rng = np.random.default_rng(10)
    a, e = rng.normal(size=6), rng.normal(size=4)
    expect = (arrays.mean_shape.reshape(-1) + (a * arrays.shape_std) @ arrays.shape_basis
              + (e * arrays.exp_std) @ arrays.exp_basis).reshape(-1, 3)
    np.testing.assert_allclose(lin.vertices(a, e), expect, atol=1e-4)
    np.testing.assert_allclose(lin.vertices_of(np.concatenate([a, e])), expect, atol=1e-4)
    assert lin.region.all() and lin.vertex_modes.shape == (40, 3, 10)
    mean = lin.mean_only("mean face")
    assert mean.n_coefficients == 0 and np.array_equal(mean.vertices(), arrays.mean_shape)
    prior = load_face_prior(write_synthetic_prior(tmp_path / "prior"))
    ict = LinearFaceModel.from_prior(prior)
    assert ict.name == "ICT PCA" and ict.shape_modes.shape == (8, 3 * 9409) and ict.exp_modes.shape == (6, 3 * 9409)
    assert ict.region.sum() == 6706
    np.testing.assert_allclose(ict.vertices(np.eye(8)[2]), prior.neutral + prior.id_deltas[2], atol=1e-5)
    with pytest.raises(ScanFitError, match="inconsistent shape"):
        LinearFaceModel("bad", arrays.mean_shape, arrays.shape_basis[:, :9], lin.exp_modes, lin.triangles, lin.region)
