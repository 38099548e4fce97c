"""The docs/design.md §7 face metric: exact point-to-surface distances, ICP alignment, the reported error."""

import numpy as np
import pytest
from fv_runtime.camera import euler_to_matrix
from fv_training.evaluation.face_metric import TriangleGrid, border_mask, closest_on_triangles, face_error_mm, umeyama
from fv_training.models.landmark_embedding import _closest_on_triangle
from synthetic import grid_face, grid_triangles


def icosphere(subdivisions: int, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``[n, 3]`` and outward triangles ``[t, 3]`` of a subdivided icosahedron."""
    phi = (1 + 5 ** 0.5) / 2
    v = [[-1, phi, 0], [1, phi, 0], [-1, -phi, 0], [1, -phi, 0], [0, -1, phi], [0, 1, phi],
         [0, -1, -phi], [0, 1, -phi], [phi, 0, -1], [phi, 0, 1], [-phi, 0, -1], [-phi, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
         [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]

    def mid(cache, i, j):
        key = (min(i, j), max(i, j))
        if key not in cache:
            m = verts[i] + verts[j]
            verts.append(m / np.linalg.norm(m))
            cache[key] = len(verts) - 1
        return cache[key]

    for _ in range(subdivisions):
        cache, faces = {}, []
        for a, b, c in f:
            ab, bc, ca = mid(cache, a, b), mid(cache, b, c), mid(cache, c, a)
            faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        f = faces
    return np.array(verts) * radius, np.array(f, np.int64)


def brute_force(points, vertices, triangles):
    """Nearest distance of each point, triangle by triangle with the scalar reference."""
    out = []
    for p in points:
        out.append(min(np.linalg.norm(p - _closest_on_triangle(p, *vertices[t])[0]) for t in triangles))
    return np.array(out)


def test_closest_on_triangles_matches_the_scalar_reference():
    rng = np.random.default_rng(0)
    k = 3000
    a, b, c = (rng.normal(size=(k, 3)) for _ in range(3))
    c[:100] = a[:100] + 0.5 * (b[:100] - a[:100])  # degenerate (collinear) triangles
    p = rng.normal(size=(k, 3)) * 2.0
    q, bary = closest_on_triangles(p, a, b, c)
    ref = np.array([_closest_on_triangle(p[i], a[i], b[i], c[i])[0] for i in range(k)])
    d, d_ref = np.linalg.norm(q - p, axis=1), np.linalg.norm(ref - p, axis=1)
    np.testing.assert_allclose(d[100:], d_ref[100:], atol=1e-9)
    np.testing.assert_allclose(q[100:], ref[100:], atol=1e-7)
    assert (d[:100] <= d_ref[:100] + 1e-9).all()  # a segment: at least as close as the reference
    np.testing.assert_allclose(bary.sum(1), 1.0, atol=1e-12)
    assert (bary >= -1e-12).all()
    np.testing.assert_allclose(bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c, q, atol=1e-12)


@pytest.mark.parametrize("spread", [0.05, 1.0, 30.0])
def test_grid_query_matches_brute_force(spread):
    rng = np.random.default_rng(1)
    verts, _ = grid_face(9)
    verts = verts + rng.normal(0, 0.3, verts.shape)
    tris = grid_triangles(9)
    points = verts[rng.integers(0, len(verts), 150)] + rng.normal(0, spread, (150, 3))
    grid = TriangleGrid(verts, tris)
    d, tri, bary = grid.query(points)
    np.testing.assert_allclose(d, brute_force(points, verts.astype(np.float64), tris), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(grid.points(tri, bary) - points, axis=1), d, atol=1e-9)


def test_border_mask():
    tris = grid_triangles(4)  # a 3 x 3 quad grid: vertex 5 is inside, 0 a corner
    t = int(np.flatnonzero((tris == 5).any(1))[0])
    inner = np.eye(3)[list(tris[t]).index(5)]
    corner_t = int(np.flatnonzero((tris == 0).any(1))[0])
    corner = np.eye(3)[list(tris[corner_t]).index(0)]
    out = border_mask(tris, np.array([t, corner_t, t]), np.array([inner, corner, [1 / 3, 1 / 3, 1 / 3]]))
    assert out.tolist() == [False, True, False]


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(50, 3))
    rot = euler_to_matrix([0.3, -0.5, 1.2])
    dst = 1.7 * src @ rot.T + [1, 2, 3]
    s, r, t = umeyama(src, dst)
    assert s == pytest.approx(1.7)
    np.testing.assert_allclose(r, rot, atol=1e-12)
    np.testing.assert_allclose(t, [1, 2, 3], atol=1e-12)


def _face():
    verts, _ = grid_face(41)
    return verts.astype(np.float64), grid_triangles(41)


def test_identical_meshes_have_zero_error():
    verts, tris = _face()
    err = face_error_mm(verts, tris, verts, tris)
    assert err["mean_mm"] < 1e-6 and err["p95_mm"] < 1e-6
    assert err["scale"] == pytest.approx(1.0, abs=1e-6)
    assert set(err) == {"mean_mm", "var_mm2", "median_mm", "p95_mm", "scale"}


@pytest.mark.parametrize("icp", ["plane", "point"])
def test_a_moved_copy_aligns_to_zero(icp):
    verts, tris = _face()
    rot = euler_to_matrix(np.radians([15, -25, 10]))
    moved = 1.3 * verts @ rot.T + [4.0, -2.0, 7.0]
    err = face_error_mm(verts, tris, moved, tris, correspondence=True, icp=icp)
    assert err["mean_mm"] < 1e-3
    assert err["scale"] == pytest.approx(1 / 1.3, rel=1e-4)


def test_a_moved_copy_aligns_from_the_centroids():
    # what a different topology allows (no corresponding vertices): point-to-plane ICP from the
    # centroids; point-to-point ICP would slide towards the optimum too slowly for 30 iterations
    verts, tris = _face()
    rot = euler_to_matrix(np.radians([4, -6, 3]))
    err = face_error_mm(verts, tris, 1.1 * verts @ rot.T + [1.0, 0.5, -0.5], tris)
    assert err["mean_mm"] < 0.02, err
    assert err["scale"] == pytest.approx(1 / 1.1, rel=1e-3)


def test_without_scale_alignment_a_scaled_copy_has_an_error():
    verts, tris = _face()
    err = face_error_mm(verts, tris, 1.05 * verts, tris, correspondence=True, scale_align=False)
    assert err["scale"] == 1.0 and err["mean_mm"] > 0.5


def test_one_millimetre_along_the_normals_of_a_sphere():
    gt, gt_tris = icosphere(3, 100.0)  # ~ 200 mm across: the unit is ~ 1
    pred, pred_tris = icosphere(5, 101.0)  # another, finer tessellation, 1 unit out
    unit = 200.0 / (gt.max(0) - gt.min(0)).max()
    rng = np.random.default_rng(3)
    err = face_error_mm(gt, gt_tris, pred + rng.normal(0, 0.5, 3), pred_tris, scale_align=False)
    assert err["mean_mm"] == pytest.approx(unit, rel=0.02)
    assert err["p95_mm"] == pytest.approx(unit, rel=0.03)
    assert err["var_mm2"] < 1e-3
    # with a global scale the offset is a size difference, which the alignment removes
    err = face_error_mm(gt, gt_tris, pred, pred_tris)
    assert err["mean_mm"] < 0.05 and err["scale"] == pytest.approx(100 / 101, rel=1e-3)


def test_a_region_and_a_prediction_that_covers_more():
    verts, tris = _face()
    region = verts[:, 0] < 2.0  # about 60 % of the face
    shifted = verts + [0.3, -0.2, 0.1]
    err = face_error_mm(verts, tris, shifted, tris, region=region)
    assert err["mean_mm"] < 0.02, err
    bumped = verts.copy()
    bumped[~region, 2] += 3.0  # outside the region: must not matter
    assert face_error_mm(verts, tris, bumped, tris, region=region, correspondence=True)["mean_mm"] < 0.05


def test_bad_inputs_raise():
    verts, tris = _face()
    with pytest.raises(ValueError, match="pred_vertices"):
        face_error_mm(verts, tris, verts[:, :2], tris)
    with pytest.raises(ValueError, match="region"):
        face_error_mm(verts, tris, verts, tris, region=np.zeros(len(verts), bool))
    with pytest.raises(ValueError, match="correspondence"):
        face_error_mm(verts, tris, verts[:-1], tris[:10], correspondence=True)
    with pytest.raises(ValueError, match="icp"):
        face_error_mm(verts, tris, verts, tris, icp="nope")
