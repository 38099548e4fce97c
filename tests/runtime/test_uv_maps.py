"""UV maps: unwrap and back, the UV-grid mesh, and normal maps of known surfaces."""

import numpy as np
import pytest

from fv_runtime import FaceModel
from fv_runtime.render import vertex_normals
from fv_runtime.uv_maps import UVMapError, build_uv_layout, normal_map
from synthetic import grid_face, grid_triangles


@pytest.fixture(scope="module")
def model():
    return FaceModel.load()


def _plane(n=21, a=0.3, b=-0.2):
    """A tilted plane ``z = a x + b y`` over a square, with UVs ``(u, v) = (x, y) / 10``."""
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    x, y = 10.0 * u.ravel(), 10.0 * v.ravel()
    verts = np.stack([x, y, a * x + b * y], 1)
    return verts, grid_triangles(n), np.stack([u.ravel(), v.ravel()], 1)


def test_unwrap_and_back_round_trip(model, rng):
    layout = build_uv_layout(model.evaluate().vertices, model.triangles, model.uv, model.tri_uv, 64)
    values = rng.normal(size=(model.n_vertices, 3))
    texels = layout.sample(values)
    image = layout.to_map(texels)
    assert image.shape == (64, 64, 3) and np.all(image[~layout.mask] == 0)
    np.testing.assert_array_equal(layout.from_map(image), texels.astype(image.dtype))
    np.testing.assert_allclose(layout.unwrap(values), image, atol=1e-6)
    # each texel is a convex mix of its triangle's corners, at its own UV position
    assert np.all(layout.bary >= 0) and np.allclose(layout.bary.sum(1), 1)
    corner_uv = model.uv[model.tri_uv[layout.triangle]]  # [m, 3, 2]
    np.testing.assert_allclose(np.einsum("mk,mkc->mc", layout.bary, corner_uv), layout.uv(), atol=1e-9)


def test_a_linear_function_unwraps_exactly(model):
    """Values linear in the mesh's UVs come back as that function of the texel centres."""
    layout = build_uv_layout(model.evaluate().vertices, model.triangles, model.uv, model.tri_uv, 128)
    uv_of_vertex = np.zeros((model.n_vertices, 2))
    uv_of_vertex[model.triangles.ravel()] = model.uv[model.tri_uv.ravel()]
    seamless = np.ones(layout.n_texels, bool)  # texels whose corners have one UV each
    for k in range(3):
        seamless &= np.allclose(uv_of_vertex[layout.corners[:, k]], model.uv[model.tri_uv[layout.triangle, k]])
    f = uv_of_vertex @ [2.0, -3.0] + 1.0
    np.testing.assert_allclose(layout.sample(f[:, None])[seamless, 0], (layout.uv() @ [2.0, -3.0] + 1.0)[seamless],
                               atol=1e-9)
    assert seamless.mean() > 0.9


def test_uv_grid_mesh_of_a_plane(rng):
    verts, tris, uv = _plane()
    layout = build_uv_layout(verts, tris, uv, tris, 32)
    assert layout.n_texels == 32 * 32  # the whole square: every texel centre is inside
    dense = layout.sample(verts)
    np.testing.assert_allclose(dense[:, :2] / 10.0, layout.uv(), atol=1e-9)
    # the grid mesh: two triangles per quad, wound like the source (normals along +z side)
    assert len(layout.triangles) == 2 * 31 * 31
    n = vertex_normals(dense, layout.triangles)
    src = vertex_normals(verts, tris)
    assert np.all(n @ src[0] > 0.99)


def test_normal_map_of_a_plane_is_exact():
    a, b = 0.3, -0.2
    verts, tris, uv = _plane(a=a, b=b)
    layout = build_uv_layout(verts, tris, uv, tris, 40)
    n = normal_map(layout.unwrap(verts), layout.mask)
    want = np.array([-a, -b, 1.0]) / np.linalg.norm([-a, -b, 1.0])
    np.testing.assert_allclose(n[layout.mask], np.broadcast_to(want, (layout.n_texels, 3)), atol=1e-5)
    assert np.all(n[~layout.mask] == 0)


def test_normal_map_of_a_dome_points_outwards():
    """The dome of the test prior (z out of the face): the normal map agrees with the analytic
    normals of the ellipsoid it samples, wherever it is not clamped."""
    verts, uv = grid_face(49)
    tris = grid_triangles(49)
    layout = build_uv_layout(verts, tris, uv, tris, 48)
    g = layout.unwrap(verts)
    n = normal_map(g, layout.mask)[layout.mask]
    x, y, z = layout.from_map(g).T
    analytic = np.stack([x / 11 ** 2, y / 15 ** 2, z / 8 ** 2], 1)
    analytic /= np.linalg.norm(analytic, axis=1, keepdims=True)
    unclamped = 1 - (x / 11) ** 2 - (y / 15) ** 2 > 0.1
    assert unclamped.mean() > 0.5
    assert np.percentile((n * analytic).sum(1)[unclamped], 5) > 0.995


def test_normal_map_of_the_default_face_follows_its_vertex_normals(model):
    v = model.evaluate().vertices
    for size in (256, 512):
        layout = build_uv_layout(v, model.triangles, model.uv, model.tri_uv, size)
        n = normal_map(layout.unwrap(v), layout.mask)[layout.mask]
        vn = layout.sample(vertex_normals(v, model.triangles))
        cos = (n * vn).sum(1) / np.linalg.norm(vn, axis=1)
        assert np.median(cos) > 0.995 and np.percentile(cos, 5) > 0.95, size


def test_bad_sizes_are_refused(model):
    v = model.evaluate().vertices
    for size in (4, 5000, 64.0, True):
        with pytest.raises(UVMapError, match="size must be an integer"):
            build_uv_layout(v, model.triangles, model.uv, model.tri_uv, size)
    with pytest.raises(UVMapError, match="covers"):
        build_uv_layout(v, model.triangles, model.uv * 0.0, model.tri_uv, 16)
