"""Preview rendering: normals, Lambert shading, coverage alpha, UV textures, EGL vs numpy."""

from __future__ import annotations

import numpy as np
import pytest

from impls import parametrize_impl  # noqa: F401  (with the impl fixture of conftest)

from fv_runtime import raster
from fv_runtime.raster import rasterize
from fv_runtime.render import render_colours, render_texture, sample_bilinear, vertex_normals

W, H, F = 120, 100, 200.0




def camera_to_screen(p: np.ndarray) -> np.ndarray:
    """Camera space (looking down -z, y up) ``[n, 3]`` -> screen ``[n, 3] float32``."""
    z = -p[:, 2]
    return np.stack([W / 2 + F * p[:, 0] / z, H / 2 - F * p[:, 1] / z, z], 1).astype(np.float32)


def unit_sphere(n_lat: int = 24, n_lon: int = 36):
    """Unit sphere: ``dirs [n, 3]`` (also its normals) and outward ``tris [t, 3]``."""
    th = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing="ij")
    dirs = np.stack([np.sin(t) * np.cos(p), np.cos(t), np.sin(t) * np.sin(p)], -1).reshape(-1, 3)
    dirs = np.concatenate([dirs, [[0, 1, 0], [0, -1, 0]]])
    tris = []
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
            tris += [[a, b, a + n_lon], [b, b + n_lon, a + n_lon]]
    top, bot, last = len(dirs) - 2, len(dirs) - 1, (n_lat - 2) * n_lon
    for j in range(n_lon):
        tris += [[top, (j + 1) % n_lon, j], [bot, last + j, last + (j + 1) % n_lon]]
    return dirs, np.array(tris, np.int32)


def sphere_scene():
    dirs, tris = unit_sphere()
    screen = camera_to_screen(dirs + [0.0, 0.0, -4.0])
    return dirs, tris, screen


def test_vertex_normals_of_a_sphere_point_outwards():
    dirs, tris = unit_sphere()
    n = vertex_normals(dirs * 2.0, tris)
    assert n.shape == dirs.shape and n.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert (n * dirs).sum(1).min() > 0.99


def test_vertex_normals_are_area_weighted():
    # vertex 0 is shared by a big triangle in the z = 0 plane and a small one in the x = 0 plane
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, -1], [0, 1, 0]], float)
    n = vertex_normals(v, np.array([[0, 1, 2], [0, 3, 4]]))
    expected = np.array([1.0, 0.0, 100.0]) / np.hypot(1.0, 100.0)
    np.testing.assert_allclose(n[0], expected, atol=1e-6)
    np.testing.assert_allclose(n[1], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(n[3], [1, 0, 0], atol=1e-6)


@parametrize_impl
def test_lit_sphere_is_brightest_facing_the_light_and_alpha_is_coverage(impl):
    dirs, tris, screen = sphere_scene()
    img = render_colours(screen, tris, W, H, normals=dirs, light_dir=(0, 0, 1), impl=impl)
    assert img.shape == (H, W, 4) and img.dtype == np.uint8
    cov = rasterize(screen, tris, W, H, impl=impl).tri_id >= 0
    np.testing.assert_array_equal(img[..., 3] > 0, cov)
    assert set(np.unique(img[..., 3])) == {0, 255}
    assert np.all(img[~cov, :3] == 0)
    lum = img[..., :3].astype(float).mean(-1)
    centre = lum[H // 2 - 2:H // 2 + 3, W // 2 - 2:W // 2 + 3].mean()
    radius = F / np.sqrt(15.0)  # silhouette radius of a unit sphere at distance 4
    rim = lum[H // 2, int(W / 2 + 0.92 * radius)]
    assert cov[H // 2, int(W / 2 + 0.92 * radius)]
    assert centre > 0.9 * 255 * 0.8 and centre > rim + 40


@parametrize_impl
def test_light_from_the_side_lights_that_side(impl):
    dirs, tris, screen = sphere_scene()
    img = render_colours(screen, tris, W, H, normals=dirs, light_dir=(1, 0, 0.3), impl=impl)
    lum = img[..., :3].astype(float).mean(-1)
    dx = int(0.5 * F / np.sqrt(15.0))
    assert lum[H // 2, W // 2 + dx] > lum[H // 2, W // 2 - dx] + 60  # +x is image right


@parametrize_impl
def test_textured_quad_shows_texture_quadrants_v_up(impl):
    # texture image rows top-first: red green / blue white
    tex = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 255]]], np.uint8)
    # a quad filling the image; uvs unshared between the triangles (a seam everywhere)
    screen = np.array([[0, 0, 3], [W, 0, 3], [W, H, 3], [0, H, 3]], np.float32)
    tris = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 1], [1, 0], [0, 0]], np.float32)  # v up
    tri_uv = np.array([[0, 1, 2], [3, 4, 5]], np.int32)
    img = render_texture(screen, tris, W, H, tex, uv, tri_uv, impl=impl)
    assert np.all(img[..., 3] == 255)
    quadrant = {(0, 0): (255, 0, 0), (0, 1): (0, 255, 0), (1, 0): (0, 0, 255),
                (1, 1): (255, 255, 255)}
    for (qi, qj), colour in quadrant.items():
        i, j = int((qi + 0.5) * H / 2), int((qj + 0.5) * W / 2)
        np.testing.assert_allclose(img[i, j, :3], colour, atol=8, err_msg=f"quadrant {qi, qj}")


@parametrize_impl
def test_interpolated_normals_are_renormalised_per_pixel(impl):
    # a flat fan of 3 triangles around a centre vertex facing the camera, its outer corners'
    # normals tilted 80 degrees outwards: between two outer corners the interpolated normal is
    # much shorter than 1 (about 0.5 at an edge's midpoint), and only renormalised does it give
    # the expected brightness there
    ring = np.radians([90.0, 210.0, 330.0])
    xy = np.vstack([[60.0, 50.0], np.column_stack([60 + 45 * np.cos(ring), 50 - 45 * np.sin(ring)])])
    screen = np.column_stack([xy, np.full(4, 3.0)]).astype(np.float32)
    tris = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1]], np.int32)
    tilt = np.radians(80.0)
    normals = np.vstack([[0.0, 0.0, 1.0], np.column_stack([np.sin(tilt) * np.cos(ring), np.sin(tilt) * np.sin(ring),
                                                           np.full(3, np.cos(tilt))])])
    light = np.array([0.0, 0.0, 1.0])
    img = render_colours(screen, tris, W, H, np.ones((4, 3)), normals=normals, light_dir=light, impl=impl)
    # by hand: the pixel centre's barycentrics in its triangle (a flat triangle: affine)
    i, j = np.mgrid[0:H, 0:W]
    px = np.stack([j + 0.5, i + 0.5], -1).reshape(-1, 1, 2)
    expected = np.full(H * W, -1.0)
    shortest = np.full(H * W, np.inf)
    for t in tris:
        a, b, c = xy[t]
        m = np.array([b - a, c - a]).T
        l12 = np.linalg.solve(m, (px[:, 0] - a).T).T
        bary = np.column_stack([1 - l12.sum(1), l12])
        inside = (bary > 1e-6).all(1)
        n = bary[inside] @ normals[t]
        length = np.linalg.norm(n, axis=1)
        expected[inside] = 0.3 + 0.7 * np.maximum(n @ light / length, 0.0)
        shortest[inside] = length
    expected, shortest = expected.reshape(H, W), shortest.reshape(H, W)
    seen = (expected >= 0) & (img[..., 3] == 255)
    assert seen.sum() > 0.95 * (expected >= 0).sum() > 2000
    lum = img[..., :3].astype(float)
    np.testing.assert_allclose(lum[seen], np.repeat(np.round(expected[seen] * 255)[:, None], 3, 1),
                               atol=1 if impl == "numpy" else 3)
    assert shortest[seen].min() < 0.6  # where an unnormalised normal would be much darker


def test_sample_bilinear_matches_texel_centres_and_clamps():
    tex = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3) * 10
    uv = np.array([[0.5 / 3, 1 - 0.25], [2.5 / 3, 0.25], [-1.0, 2.0]])
    out = sample_bilinear(tex, uv) * 255
    np.testing.assert_allclose(out, [tex[0, 0], tex[1, 2], tex[0, 0]], atol=1e-9)


def test_egl_and_numpy_previews_agree():
    if not raster.egl_available():
        pytest.skip(f"no EGL context: {raster.egl_error()}")
    dirs, tris, screen = sphere_scene()
    rng = np.random.default_rng(1)
    colours = rng.uniform(0.2, 1.0, dirs.shape)
    bg = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    kw = {"colours": colours, "normals": dirs, "light_dir": (0.3, 0.5, 1.0), "background": bg}
    a = render_colours(screen, tris, W, H, impl="egl", **kw).astype(int)
    b = render_colours(screen, tris, W, H, impl="numpy", **kw).astype(int)
    diff = np.abs(a - b).max(-1)
    assert (diff <= 2).mean() >= 0.99
    assert np.abs(a - b).mean() < 1.0


def test_each_thread_renders_with_its_own_context_the_same_image():
    import threading

    if not raster.egl_available():
        pytest.skip(f"no EGL context: {raster.egl_error()}")
    dirs, tris, screen = sphere_scene()
    kw = {"colours": np.full(dirs.shape, 0.7), "normals": dirs, "light_dir": (0.3, 0.5, 1.0), "impl": "egl"}
    here = (render_colours(screen, tris, W, H, **kw), rasterize(screen, tris, W, H, impl="egl").tri_id)
    there, contexts = [], []

    def work():  # a context is current in one thread: another thread makes its own
        contexts.append(raster.gl_context())
        there.append((render_colours(screen, tris, W, H, **kw), rasterize(screen, tris, W, H, impl="egl").tri_id))
        raster.release_gl_context()
    for _ in range(2):
        t = threading.Thread(target=work)
        t.start()
        t.join()
    assert len(there) == 2 and contexts[0] is not raster.gl_context() and contexts[0] is not contexts[1]
    for image, tri_id in there:
        np.testing.assert_array_equal(image, here[0])
        np.testing.assert_array_equal(tri_id, here[1])


def test_a_thread_that_cannot_make_a_context_leaves_this_threads_context_working(monkeypatch):
    import threading

    import moderngl

    if not raster.egl_available():
        pytest.skip(f"no EGL context: {raster.egl_error()}")
    mine = raster.gl_context()

    def fail(*args, **kwargs):
        raise RuntimeError("no display here")
    monkeypatch.setattr(raster, "_ctx_failed", False)
    monkeypatch.setattr(raster, "_ctx_error", [""])
    monkeypatch.setattr(moderngl, "create_standalone_context", fail)
    got = []
    t = threading.Thread(target=lambda: got.append(raster.gl_context()))
    t.start()
    t.join()
    assert got == [None] and raster._ctx_failed  # that thread falls back to numpy
    assert raster.gl_context() is mine and raster.resolve_impl("egl") == "egl"  # this one keeps EGL


@parametrize_impl
def test_background_is_composited_where_there_is_no_surface(impl):
    dirs, tris, screen = sphere_scene()
    bg = np.full((H, W, 3), 7, np.uint8)
    img = render_colours(screen, tris, W, H, np.ones_like(dirs), background=bg, impl=impl)
    out = img[..., 3] == 0
    assert out.any() and np.all(img[out, :3] == 7)
    assert np.all(img[~out, :3] == 255)  # unlit white


def test_bad_inputs_raise():
    dirs, tris, screen = sphere_scene()
    tex = np.zeros((2, 2, 3), np.uint8)
    with pytest.raises(ValueError, match="texture must be"):
        render_texture(screen, tris, W, H, tex[..., :2], np.zeros((3, 2)), np.zeros((len(tris), 3), int), impl="numpy")
    with pytest.raises(ValueError, match="tri_uv indexes UVs out of range"):
        render_texture(screen, tris, W, H, tex, np.zeros((3, 2)), np.full((len(tris), 3), 5), impl="numpy")
    with pytest.raises(ValueError, match="colours must be"):
        render_colours(screen, tris, W, H, dirs[:5], impl="numpy")
    with pytest.raises(ValueError, match="normals must be"):
        render_texture(screen, tris, W, H, tex, np.zeros((3, 2)), np.zeros((len(tris), 3), int), normals=dirs[:5],
                       impl="numpy")
    with pytest.raises(ValueError, match="light_dir"):
        render_colours(screen, tris, W, H, normals=dirs, light_dir=(0, 0, 0), impl="numpy")
    with pytest.raises(ValueError, match="background"):
        render_colours(screen, tris, W, H, background=np.zeros((H, W), np.uint8), impl="numpy")
    with pytest.raises(ValueError, match="impl"):
        render_colours(screen, tris, W, H, impl="vulkan")
