"""Tests of fv_training.registration.nonrigid_icp on a curved grid template and a resampled deformed target."""

import numpy as np
import pytest
import scipy.sparse as sp

from fv_training.registration.nonrigid_icp import (
    REJECT_DISTANCE,
    REJECT_TARGET_BOUNDARY,
    REJECT_TEMPLATE_BOUNDARY,
    NICPConfig,
    NICPConfigError,
    nonrigid_icp,
    prepare_template,
)
from fv_training.registration.mesh_tools import barycentric_matrix, boundary_vertices, rigid_align
from fv_runtime.render import vertex_normals


def _grid(n, lo, hi, jitter=0.0, rng=None):
    u, v = np.meshgrid(np.linspace(lo, hi, n), np.linspace(lo, hi, n), indexing="ij")
    uv = np.stack([u.ravel(), v.ravel()], 1)
    if jitter:
        uv = uv + rng.uniform(-jitter, jitter, uv.shape) * (hi - lo) / (n - 1)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    tri = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    return uv, tri


def _surface(uv):
    x, y = uv[:, 0], uv[:, 1]
    z = (0.4 * (1 - 0.5 * (x**2 + y**2)) + 0.15 * np.exp(-((x - 0.3) ** 2 + y**2) / 0.08)
         + 0.1 * np.exp(-((x + 0.4) ** 2 + (y - 0.4) ** 2) / 0.05))
    return np.stack([x, y, z], 1)


def _deform(p):
    x, y = p[:, 0], p[:, 1]
    return p + np.stack([0.08 * x + 0.04 * y**2, -0.05 * y + 0.03 * x * y, 0.1 * np.sin(1.2 * x) * np.cos(0.8 * y)], 1)


LANDMARKS = np.array([0, 19, 380, 399, 210, 105, 294, 115, 284, 50, 350, 170, 230])


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    uv, tri = _grid(20, -1.0, 1.0)
    tmpl = _surface(uv)
    gt = _deform(tmpl)
    tuv, ttri = _grid(120, -1.15, 1.15, jitter=0.3, rng=rng)  # denser, jittered, larger: no exact match
    tgt = _deform(_surface(tuv))
    return tmpl, tri, gt, tgt, ttri, vertex_normals(tgt, ttri, dtype=np.float64)


def test_registration_recovers_deformation(scene):
    tmpl, tri, gt, tgt, ttri, tn = scene
    cfg = NICPConfig(landmark_weights=(10.0,) * 5)
    res = nonrigid_icp(tmpl, tri, tgt, tn, cfg, LANDMARKS, gt[LANDMARKS])
    before = np.linalg.norm(tmpl - gt, axis=1).mean()
    after = np.linalg.norm(res.vertices - gt, axis=1).mean()
    print(f"registration error: before {before:.4f}, after {after:.4f} ({after / before:.1%})")
    assert after < 0.12 * before
    assert res.stage_residuals[-1] < 0.01 * before  # the surface itself is fitted closely
    assert len(res.stage_residuals) == 5 and res.vertices.shape == tmpl.shape


def test_landmark_term_pulls_vertices(scene):
    tmpl, tri, gt, tgt, ttri, tn = scene
    goal = gt[LANDMARKS]
    no_lm = nonrigid_icp(tmpl, tri, tgt, tn, NICPConfig())
    with_lm = nonrigid_icp(tmpl, tri, tgt, tn, NICPConfig(landmark_weights=(10.0,) * 5), LANDMARKS, goal)
    e0 = np.linalg.norm(no_lm.vertices[LANDMARKS] - goal, axis=1).mean()
    e1 = np.linalg.norm(with_lm.vertices[LANDMARKS] - goal, axis=1).mean()
    assert e1 < 0.05 * e0 and e1 < 1e-3


GRAPH = {"graph_nodes": 100}  # a real deformation graph on the 400-vertex template (4 vertices a node)


@pytest.mark.parametrize("impl", [{"impl": "exact"}, GRAPH])
def test_rejects_far_and_boundary_correspondences(scene, impl):
    tmpl, tri, _, tgt, ttri, tn = scene
    keep = tgt[:, 0] < 0.2  # a target missing everything beyond x = 0.2
    idx = np.flatnonzero(keep)
    remap = -np.ones(len(tgt), np.int64)
    remap[idx] = np.arange(len(idx))
    sub_tri = remap[ttri[keep[ttri].all(1)]]
    res = nonrigid_icp(tmpl, tri, tgt[keep], tn[keep], NICPConfig(max_distance=0.05, **impl), target_triangles=sub_tri)
    bnd = boundary_vertices(tri, len(tmpl))
    assert np.all(res.rejection[bnd] & REJECT_TEMPLATE_BOUNDARY)
    assert not np.any(res.rejection[~bnd] & REJECT_TEMPLATE_BOUNDARY)
    far = tmpl[:, 0] > 0.6  # well beyond the cut: farther than 0.05 * diagonal from any target point
    assert np.all(res.rejection[far] & (REJECT_DISTANCE | REJECT_TARGET_BOUNDARY))
    assert np.any(res.rejection & REJECT_TARGET_BOUNDARY)
    assert np.all(res.valid == (res.rejection == 0)) and res.valid[~bnd & (tmpl[:, 0] < -0.2)].all()


def test_rigid_align_recovers_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rot = q * np.sign(np.linalg.det(q))
    dst = 1.7 * src @ rot.T + np.array([0.3, -2.0, 5.0])
    t = rigid_align(src, dst)
    assert t.scale == pytest.approx(1.7) and np.allclose(t.rotation, rot) and np.allclose(t.apply(src), dst)
    assert rigid_align(src, dst, scale=False).scale == 1.0


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"stiffness": ()}, "stiffness"),
        ({"stiffness": (5.0, -1.0)}, "stiffness"),
        ({"landmark_weights": (1.0,)}, "landmark_weights"),
        ({"iterations": 0}, "iterations"),
        ({"max_distance": 0.0}, "max_distance"),
        ({"max_normal_angle": 200.0}, "max_normal_angle"),
        ({"gamma": -1.0}, "gamma"),
        ({"tolerance": float("nan")}, "tolerance"),
        ({"impl": "fast"}, "impl"),
        ({"graph_neighbours": 0}, "graph_neighbours"),
        ({"graph_nodes": 4}, "graph_nodes"),  # not more than graph_neighbours
        ({"vertex_stages": 6}, "vertex_stages"),
        ({"vertex_stages": -1}, "vertex_stages"),
    ],
)
def test_bad_config_raises(kwargs, field):
    with pytest.raises(NICPConfigError, match=field):
        NICPConfig(**kwargs)


def test_bad_shapes_raise(scene):
    tmpl, tri, gt, tgt, _, tn = scene
    with pytest.raises(ValueError, match="template_vertices"):
        nonrigid_icp(tmpl[:, :2], tri, tgt)
    with pytest.raises(ValueError, match="template_triangles"):
        nonrigid_icp(tmpl, tri[:, :2], tgt)
    with pytest.raises(ValueError, match="target_normals"):
        nonrigid_icp(tmpl, tri, tgt, tn[:-1])
    with pytest.raises(ValueError, match="target_landmarks"):
        nonrigid_icp(tmpl, tri, tgt, None, None, LANDMARKS, gt[LANDMARKS[:-1]])
    with pytest.raises(ValueError, match="both"):
        nonrigid_icp(tmpl, tri, tgt, None, None, LANDMARKS, None)


@pytest.fixture(scope="module")
def moved(scene):
    """The scene's target and truth moved by a rigid motion (25 degrees, a shift)."""
    _, _, gt, tgt, _, tn = scene
    a = np.deg2rad(25.0)
    rot = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    shift = np.array([0.3, -0.2, 0.5])
    return gt @ rot.T + shift, tgt @ rot.T + shift, tn @ rot.T


def test_graph_recovers_deformation_and_rigid_motion(scene, moved):
    tmpl, tri, *_ = scene
    gt, tgt, tn = moved
    start = rigid_align(tmpl[LANDMARKS], gt[LANDMARKS]).apply(tmpl)
    cfg = NICPConfig(landmark_weights=(10.0,) * 5, **GRAPH)
    res = nonrigid_icp(start, tri, tgt, tn, cfg, LANDMARKS, gt[LANDMARKS])
    before = np.linalg.norm(start - gt, axis=1).mean()  # what the similarity leaves: the non-rigid part
    err = np.linalg.norm(res.vertices - gt, axis=1)
    print(f"graph registration error: before {before:.4f}, after {err.mean():.4f} ({err.mean() / before:.1%})")
    assert err.mean() < 0.15 * before and err.max() < 0.6 * before
    assert res.stage_residuals[-1] < 0.01 * before
    # the per-vertex transforms reproduce the vertices in normalised coordinates
    edges = np.sort(tri[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), 1)
    unit = np.linalg.norm(np.diff(start[np.unique(edges, axis=0)], axis=1), axis=2).mean()
    vh = np.c_[(start - start.mean(0)) / unit, np.ones(len(start))]
    assert np.allclose(np.einsum("ij,ijk->ik", vh, res.transforms) * unit + start.mean(0), res.vertices, atol=1e-9)


def test_graph_agrees_with_exact(scene):
    tmpl, tri, gt, tgt, _, tn = scene
    cfg = {"landmark_weights": (10.0,) * 5}
    exact = nonrigid_icp(tmpl, tri, tgt, tn, NICPConfig(impl="exact", **cfg), LANDMARKS, gt[LANDMARKS])
    graph = nonrigid_icp(tmpl, tri, tgt, tn, NICPConfig(vertex_stages=0, **cfg, **GRAPH), LANDMARKS, gt[LANDMARKS])
    scale = np.linalg.norm(tmpl - gt, axis=1).mean()
    d = np.linalg.norm(graph.vertices - exact.vertices, axis=1)
    print(f"graph vs exact: mean {d.mean() / scale:.2%}, max {d.max() / scale:.2%} of the deformation")
    assert d.mean() < 0.05 * scale and d.max() < 0.3 * scale
    # one node per vertex: the graph path is the exact solve
    full = nonrigid_icp(tmpl, tri, tgt, tn, NICPConfig(vertex_stages=0, graph_nodes=len(tmpl), **cfg), LANDMARKS,
                        gt[LANDMARKS])
    assert np.allclose(full.vertices, exact.vertices, atol=1e-9) and np.allclose(full.transforms, exact.transforms, atol=1e-9)


def _surface_points(vertices, tri, faces, bary):
    return np.einsum("kj,kjd->kd", bary, vertices[tri[faces]])


def test_barycentric_landmarks_pull_their_surface_points(scene):
    tmpl, tri, gt, tgt, _, tn = scene
    rng = np.random.default_rng(3)
    faces = rng.choice(len(tri), 12, replace=False)
    bary = rng.dirichlet(np.ones(3), 12)
    given = bary.copy()
    goal = _surface_points(gt, tri, faces, bary)
    cfg = NICPConfig(landmark_weights=(10.0,) * 5, **GRAPH)
    prep = prepare_template(tmpl, tri, cfg)
    res = nonrigid_icp(tmpl, tri, tgt, tn, cfg, target_landmarks=goal, template_landmark_bary=(faces, bary), prepared=prep)
    free = nonrigid_icp(tmpl, tri, tgt, tn, cfg, prepared=prep)
    e1 = np.linalg.norm(_surface_points(res.vertices, tri, faces, bary) - goal, axis=1).mean()
    e0 = np.linalg.norm(_surface_points(free.vertices, tri, faces, bary) - goal, axis=1).mean()
    nearest = tri[faces, bary.argmax(1)]  # the vertex-index approximation is off by the in-triangle offset
    e_vertex = np.linalg.norm(res.vertices[nearest] - goal, axis=1).mean()
    print(f"landmark points: {e0:.4f} without the term, {e1:.2e} with it; nearest vertices {e_vertex:.4f}")
    assert np.array_equal(bary, given)  # the caller's array is not reordered
    assert e1 < 0.2 * e0 and e1 < 1e-3 and e_vertex > 5 * e1
    # the same landmarks as corners, as a sparse matrix, and weighted: weight 0 is no landmark at all
    corners = nonrigid_icp(tmpl, tri, tgt, tn, cfg, target_landmarks=goal, template_landmark_bary=(tri[faces], bary),
                           prepared=prep)
    matrix = nonrigid_icp(tmpl, tri, tgt, tn, cfg, barycentric_matrix(tri[faces], bary, len(tmpl)), goal, prepared=prep)
    assert np.allclose(corners.vertices, res.vertices, atol=1e-12) and np.allclose(matrix.vertices, res.vertices, atol=1e-12)
    wrong = goal + np.array([0.0, 0.0, 0.3])  # far off the surface: would pull hard
    both = nonrigid_icp(tmpl, tri, tgt, tn, cfg, target_landmarks=np.r_[goal, wrong],
                        template_landmark_bary=(np.r_[faces, faces], np.r_[bary, bary]),
                        landmark_point_weights=np.r_[np.ones(12), np.zeros(12)], prepared=prep)
    assert np.allclose(both.vertices, res.vertices, atol=1e-9)


@pytest.mark.parametrize("impl", [{"impl": "exact"}, GRAPH])
def test_landmark_of_distant_vertices(scene, impl):
    """A landmark row coupling vertices far apart lies outside the precomputed pattern."""
    tmpl, tri, gt, tgt, _, tn = scene
    rows = sp.csr_matrix(([0.5, 0.5], ([0, 0], [0, 399])), shape=(1, len(tmpl)))
    goal = 0.5 * (gt[0] + gt[399])[None] + np.array([[0.0, 0.0, 0.05]])
    res = nonrigid_icp(tmpl, tri, tgt, tn, NICPConfig(landmark_weights=(30.0,) * 5, **impl), rows, goal)
    assert np.linalg.norm(0.5 * (res.vertices[0] + res.vertices[399]) - goal[0]) < 0.01


def test_prepared_template_is_checked_and_reused(scene):
    tmpl, tri, _, tgt, _, tn = scene
    cfg = NICPConfig(**GRAPH)
    prep = prepare_template(tmpl, tri, cfg)
    assert prep.n_nodes == 100 and prep.graph.basis.shape == (len(tmpl), 100)
    assert np.allclose(np.asarray(prep.graph.basis.sum(1)).ravel(), 1.0)  # a partition of unity
    again = nonrigid_icp(tmpl, tri, tgt, tn, cfg, prepared=prep)
    fresh = nonrigid_icp(tmpl, tri, tgt, tn, cfg)
    assert np.array_equal(again.vertices, fresh.vertices)
    with pytest.raises(ValueError, match="graph_nodes"):
        nonrigid_icp(tmpl, tri, tgt, tn, NICPConfig(graph_nodes=50), prepared=prep)
    with pytest.raises(ValueError, match="topology"):
        nonrigid_icp(tmpl, tri[::-1], tgt, tn, cfg, prepared=prep)


def test_bad_landmarks_raise(scene):
    tmpl, tri, gt, tgt, _, _ = scene
    faces, bary = np.array([3, 7]), np.array([[0.2, 0.3, 0.5], [1.0, 0.0, 0.0]])
    goal = gt[:2]
    with pytest.raises(ValueError, match="not both"):
        nonrigid_icp(tmpl, tri, tgt, None, None, LANDMARKS[:2], goal, template_landmark_bary=(faces, bary))
    with pytest.raises(ValueError, match="affine"):
        nonrigid_icp(tmpl, tri, tgt, None, None, target_landmarks=goal, template_landmark_bary=(faces, 2 * bary))
    with pytest.raises(ValueError, match="landmark_point_weights"):
        nonrigid_icp(tmpl, tri, tgt, None, None, LANDMARKS[:2], goal, landmark_point_weights=[1.0, -1.0])
    with pytest.raises(ValueError, match="triangles index"):
        nonrigid_icp(tmpl, tri, tgt, None, None, target_landmarks=goal, template_landmark_bary=(faces + len(tri), bary))
