"""Rasterizer: known answers, EGL vs numpy agreement, depth order, barycentrics, errors."""

from __future__ import annotations

import logging
import threading

import numpy as np
import pytest

from impls import parametrize_impl  # noqa: F401  (with the impl fixture of conftest)

from fv_runtime import raster
from fv_runtime.raster import Raster, barycentrics, rasterize

W, H, F = 200, 160, 300.0  # non-square, so a swapped width/height shows




def require_egl():
    if not raster.egl_available():
        pytest.skip(f"no EGL context: {raster.egl_error()}")


def camera_to_screen(p: np.ndarray) -> np.ndarray:
    """Camera space (looking down -z, y up) ``[n, 3]`` -> screen ``[n, 3] float32``."""
    z = -p[:, 2]
    return np.stack([W / 2 + F * p[:, 0] / z, H / 2 - F * p[:, 1] / z, z], 1).astype(np.float32)


def sphere(n_lat: int = 30, n_lon: int = 50, seed: int = 0, noise: float = 0.05):
    """A perturbed unit sphere at 4 units in front of the camera (camera space)."""
    rng = np.random.default_rng(seed)
    th = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing="ij")
    dirs = np.stack([np.sin(t) * np.cos(p), np.cos(t), np.sin(t) * np.sin(p)], -1).reshape(-1, 3)
    dirs = np.concatenate([dirs, [[0, 1, 0], [0, -1, 0]]])
    r = 1.0 + noise * rng.standard_normal(len(dirs))
    verts = dirs * r[:, None] + [0.0, 0.0, -4.0]
    tris = []
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
            c, d = a + n_lon, b + n_lon
            tris += [[a, c, b], [b, c, d]]
    top, bot = len(dirs) - 2, len(dirs) - 1
    last = (n_lat - 2) * n_lon
    for j in range(n_lon):
        tris.append([top, j, (j + 1) % n_lon])
        tris.append([bot, last + (j + 1) % n_lon, last + j])
    return verts, np.array(tris, np.int32)


# --------------------------------------------------------------------------- known answers


@parametrize_impl
def test_single_triangle_covers_known_pixel_centres(impl):
    screen = np.array([[1, 1, 5], [7, 1, 5], [1, 6, 5]], np.float32)
    r = rasterize(screen, np.array([[0, 1, 2]], np.int32), 8, 9, impl=impl)
    assert isinstance(r, Raster)
    assert r.tri_id.shape == (9, 8) and r.tri_id.dtype == np.int32
    assert r.depth.shape == (9, 8) and r.depth.dtype == np.float32
    i, j = np.mgrid[0:9, 0:8]
    x, y = j + 0.5, i + 0.5
    expected = (x > 1) & (y > 1) & ((x - 1) / 6 + (y - 1) / 5 < 1)
    np.testing.assert_array_equal(r.tri_id >= 0, expected)
    assert np.all(r.tri_id[~expected] == -1)
    np.testing.assert_allclose(r.depth[expected], 5.0, rtol=1e-5)
    assert np.all(np.isposinf(r.depth[~expected]))


@parametrize_impl
def test_quad_split_in_two_covers_each_pixel_once(impl):
    # the diagonal passes exactly through pixel centres: a fill rule must give each to one side
    screen = np.array([[1, 1, 2], [9, 1, 2], [9, 9, 2], [1, 9, 2]], np.float32)
    tris = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    r = rasterize(screen, tris, 12, 11, impl=impl)
    i, j = np.mgrid[0:11, 0:12]
    inside = (i >= 1) & (i < 9) & (j >= 1) & (j < 9)
    np.testing.assert_array_equal(r.tri_id >= 0, inside)
    assert np.all(r.tri_id[inside & (j > i)] == 0)  # above the diagonal (x > y)
    assert np.all(r.tri_id[inside & (j < i)] == 1)
    assert np.all(np.isin(r.tri_id[inside & (j == i)], [0, 1]))


def centre_aligned_meshes():
    """Meshes whose every edge runs through pixel centres (vertices on centres too).

    Returns ``[(screen [n, 2], triangles [t, 3], area)]``: a square fan of 8 triangles around
    its centre (vertical, horizontal and both diagonal edges), and a parallelogram strip of 8
    triangles whose slanted edges pass through a centre every second or fourth row."""
    c = [[5.5, 5.5], [1.5, 1.5], [5.5, 1.5], [9.5, 1.5], [9.5, 5.5], [9.5, 9.5], [5.5, 9.5], [1.5, 9.5],
         [1.5, 5.5]]
    fan = np.array([[0, 1 + k, 1 + (k + 1) % 8] for k in range(8)], np.int32)
    bottom = [[2.5 + 2 * k, 9.5] for k in range(5)]  # a strip between y = 1.5 and y = 9.5 ...
    top = [[6.5 + 2 * k, 1.5] for k in range(5)]  # ... slanted by 4 px over 8 rows
    strip = np.array([t for k in range(4) for t in ([k, k + 1, 5 + k], [k + 1, 6 + k, 5 + k])], np.int32)
    return [(np.array(c, np.float32), fan, 64), (np.array(bottom + top, np.float32), strip, 64)]


@parametrize_impl
@pytest.mark.parametrize("mesh", range(2), ids=["fan", "strip"])
def test_centres_on_shared_edges_belong_to_exactly_one_triangle(impl, mesh):
    # every edge passes through pixel centres: with a consistent fill rule each centre on a
    # shared edge goes to one of its two triangles, and of two opposite unshared edges through
    # centres only one takes them (both meshes tile the plane by translation), so the
    # triangles, each rasterized alone, cover every centre at most once and the area exactly.
    # (A power-of-two image keeps the centres exact in GL's clip space too.)
    xy, tris, area = centre_aligned_meshes()[mesh]
    screen = np.column_stack([xy, np.full(len(xy), 3.0, np.float32)])
    alone = np.stack([rasterize(screen, tris[k:k + 1], 16, 16, impl=impl).tri_id >= 0 for k in range(len(tris))])
    counts = alone.sum(0)
    assert counts.max() == 1
    assert counts.sum() == area
    e1, e2 = xy[tris[:, 1]] - xy[tris[:, 0]], xy[tris[:, 2]] - xy[tris[:, 0]]
    assert np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum() == 2 * area
    whole = rasterize(screen, tris, 16, 16, impl=impl).tri_id
    np.testing.assert_array_equal(whole >= 0, counts == 1)
    owner = np.argmax(alone, axis=0)
    np.testing.assert_array_equal(whole[counts == 1], owner[counts == 1])
    assert len(np.unique(whole[whole >= 0])) == len(tris)


@parametrize_impl
def test_background_is_minus_one(impl):
    empty = rasterize(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), 5, 4, impl=impl)
    assert np.all(empty.tri_id == -1) and np.all(np.isposinf(empty.depth))
    off = np.array([[-10, -10, 1], [-5, -10, 1], [-10, -5, 1]], np.float32)
    r = rasterize(off, np.array([[0, 1, 2]]), 5, 4, impl=impl)
    assert np.all(r.tri_id == -1)


@parametrize_impl
def test_triangles_behind_the_camera_are_skipped(impl):
    screen = np.array([[0, 0, 1], [10, 0, 1], [0, 10, 1], [10, 10, -1]], np.float32)
    r = rasterize(screen, np.array([[0, 1, 3], [0, 1, 2]], np.int32), 10, 10, impl=impl)
    assert set(np.unique(r.tri_id)) <= {-1, 1}
    assert (r.tri_id == 1).sum() > 30


# --------------------------------------------------------------------------- depth order


@parametrize_impl
@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_nearer_of_two_overlapping_triangles_wins(impl, order):
    far = [[0, 0, 6], [20, 0, 6], [0, 20, 6]]
    near = [[2, 2, 3], [20, 2, 3], [2, 20, 3]]
    tris = [[0, 1, 2], [3, 4, 5]]
    screen = np.array(far + near, np.float32)
    t = np.array([tris[k] for k in order], np.int32)
    r = rasterize(screen, t, 16, 16, impl=impl)
    near_id = order.index(1)
    assert r.tri_id[5, 5] == near_id and r.depth[5, 5] == pytest.approx(3.0)
    assert r.tri_id[0, 5] == 1 - near_id and r.depth[0, 5] == pytest.approx(6.0)


@parametrize_impl
def test_interpenetrating_triangles_follow_perspective_depth(impl):
    # a plane at z = 5 and a plane tilted in depth from 3 to 7 (camera space, projected)
    flat = np.array([[-2, -2, -5], [2, -2, -5], [0, 2, -5]], float)
    tilt = np.array([[-2, -1.5, -3], [2, -1.5, -7], [0, 1.5, -5]], float)
    screen = camera_to_screen(np.concatenate([flat, tilt]))
    tris = np.array([[0, 1, 2], [3, 4, 5]], np.int32)
    r = rasterize(screen, tris, W, H, impl=impl)
    both = np.full((H, W), True)
    depths = []
    for k in range(2):
        single = rasterize(screen, tris[k:k + 1], W, H, impl="numpy")
        both &= single.tri_id >= 0
        depths.append(single.depth)
    gap = np.abs(np.subtract(*depths, out=np.zeros((H, W), np.float32), where=both))
    clear = both & (gap > 1e-3)
    assert clear.sum() > 500
    expected = np.where(depths[1] < depths[0], 1, 0)
    np.testing.assert_array_equal(r.tri_id[clear], expected[clear])
    assert (expected[clear] == 0).any() and (expected[clear] == 1).any()


# --------------------------------------------------------------------------- agreement


def test_egl_and_numpy_agree_on_a_perturbed_sphere():
    require_egl()
    verts, tris = sphere()
    assert len(tris) > 2500
    screen = camera_to_screen(verts)
    a = rasterize(screen, tris, W, H, impl="egl")
    b = rasterize(screen, tris, W, H, impl="numpy")
    covered = (a.tri_id >= 0) | (b.tri_id >= 0)
    assert covered.sum() > 0.2 * W * H
    assert (a.tri_id == b.tri_id).mean() >= 0.99
    assert (a.tri_id == b.tri_id)[covered].mean() >= 0.99
    same = (a.tri_id == b.tri_id) & (a.tri_id >= 0)
    np.testing.assert_allclose(a.depth[same], b.depth[same], rtol=1e-4)


# --------------------------------------------------------------------------- barycentrics


def test_barycentrics_affine_case_reproduces_pixel_centres():
    screen = np.array([[3.2, 2.1, 4], [40.7, 9.3, 4], [12.4, 30.8, 4]], np.float32)
    tris = np.array([[0, 1, 2]], np.int32)
    r = rasterize(screen, tris, 48, 36, impl="numpy")
    b = barycentrics(screen, tris, r.tri_id)
    assert b.shape == (36, 48, 3) and b.dtype == np.float32
    cov = r.tri_id >= 0
    assert np.all(b[~cov] == 0)
    np.testing.assert_allclose(b[cov].sum(-1), 1.0, atol=1e-5)
    assert b[cov].min() >= -1e-5
    i, j = np.nonzero(cov)
    xy = b[cov] @ screen[:, :2]
    np.testing.assert_allclose(xy, np.stack([j + 0.5, i + 0.5], 1), atol=1e-3)


@parametrize_impl
def test_barycentrics_are_perspective_correct(impl):
    cam = np.array([[-1.5, -1, -2.5], [1.5, -1, -8], [0, 1.4, -4]], float)
    screen = camera_to_screen(cam)
    tris = np.array([[0, 1, 2]], np.int32)
    r = rasterize(screen, tris, W, H, impl=impl)
    b = barycentrics(screen, tris, r.tri_id).astype(np.float64)
    cov = r.tri_id >= 0
    assert cov.sum() > 1000
    np.testing.assert_allclose(b[cov].sum(-1), 1.0, atol=1e-5)
    # the 3-D point interpolated with the barycentrics projects back onto the pixel centre
    p = b[cov] @ cam
    i, j = np.nonzero(cov)
    np.testing.assert_allclose(camera_to_screen(p)[:, :2], np.stack([j + 0.5, i + 0.5], 1),
                               atol=2e-3)
    # ... and its depth is the rasterizer's depth
    np.testing.assert_allclose(-p[:, 2], r.depth[cov], rtol=1e-4)
    # equivalently: b_k is proportional to (screen-space weight / z_k)
    affine = b[cov] * screen[:, 2]
    affine /= affine.sum(-1, keepdims=True)
    xy = affine @ screen[:, :2].astype(np.float64)
    np.testing.assert_allclose(xy, np.stack([j + 0.5, i + 0.5], 1), atol=2e-3)
    assert np.abs(affine - b[cov]).max() > 0.05  # the tilt matters


# --------------------------------------------------------------------------- errors, fallback


@pytest.mark.parametrize("screen, tris, match", [
    (np.zeros((3, 2)), [[0, 1, 2]], "screen must be"),
    (np.zeros((3, 3)), [[0, 1]], "triangles must be"),
    (np.zeros((3, 3)), [[0, 1, 3]], "index vertices"),
    (np.zeros((3, 3)), [[0.0, 1.0, 2.0]], "integer"),
    (np.array([[0, 0, 1], [1, 0, 1], [0, np.nan, 1]]), [[0, 1, 2]], "non-finite"),
])
def test_bad_mesh_raises(screen, tris, match):
    with pytest.raises(ValueError, match=match):
        rasterize(screen, np.array(tris), 4, 4, impl="numpy")


def test_bad_size_and_impl_raise():
    s, t = np.ones((3, 3), np.float32), np.array([[0, 1, 2]])
    with pytest.raises(ValueError, match="width"):
        rasterize(s, t, 0, 4)
    with pytest.raises(ValueError, match="height"):
        rasterize(s, t, 4, 2.5)
    with pytest.raises(ValueError, match="impl"):
        rasterize(s, t, 4, 4, impl="cuda")
    with pytest.raises(ValueError, match="tri_id"):
        barycentrics(s, t, np.zeros((4, 4), np.float32))


def test_egl_falls_back_to_numpy_with_one_warning(monkeypatch, caplog):
    monkeypatch.setattr(raster, "_local", threading.local())  # as a thread that has no context yet
    monkeypatch.setattr(raster, "_ctx_failed", True)
    monkeypatch.setattr(raster, "_ctx_error", ["RuntimeError: test"])
    monkeypatch.setattr(raster, "_warned", False)
    verts, tris = sphere(10, 16)
    screen = camera_to_screen(verts)
    with caplog.at_level(logging.WARNING, logger="fv_runtime.raster"):
        a = rasterize(screen, tris, 40, 30, impl="egl")
        rasterize(screen, tris, 40, 30, impl="egl")
    warnings = [rec for rec in caplog.records if "falling back" in rec.getMessage()]
    assert len(warnings) == 1 and "numpy" in warnings[0].getMessage()
    b = rasterize(screen, tris, 40, 30, impl="numpy")
    np.testing.assert_array_equal(a.tri_id, b.tri_id)
