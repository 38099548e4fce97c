"""The torch fitting losses against independent numpy computations of the runtime: the
perspective-correct shading of interior pixels (raster + barycentrics + SH shade), and the
landmark terms written out from their definitions."""

import numpy as np
import torch

from fv_export import fit_losses as fl
from fv_runtime.camera import model_to_camera, model_to_screen
from fv_runtime.raster import barycentrics, rasterize
from fv_runtime.render import vertex_normals
from fv_runtime.sh import shade
from synthetic import grid_face, grid_triangles


def _close_tilted_face(rng, n=9):
    """A coarse face patch close to the camera and turned by about 50 degrees, so that depth
    varies a lot across each triangle (affine and perspective interpolation differ)."""
    verts, _ = grid_face(n)
    verts = verts.astype(np.float64) * 0.5
    pose = np.array([rng.normal(0, 0.1), np.radians(50) * rng.choice([-1, 1]), rng.normal(0, 0.1), 0.0, 0.0, -16.0])
    camera = np.array([300.0, 64.0, 64.0])
    return verts.astype(np.float32), grid_triangles(n), pose, camera


def _torch(*arrays):
    return [torch.from_numpy(np.asarray(a, np.float32)) for a in arrays]


def test_interior_pixels_shade_as_raster_barycentrics_and_sh(rng):
    """Every covered pixel of a rasterized mesh (not only triangle corners) gets the albedo and
    normal interpolated with the rasterizer's perspective-correct barycentrics and the runtime's
    SH shading; affine interpolation would be far off here."""
    verts, tris, pose, camera = _close_tilted_face(rng)
    colours = rng.uniform(0.05, 0.95, verts.shape).astype(np.float32)  # per-vertex: interpolation shows
    light = np.zeros(27, np.float32)
    light[[0, 9, 18]] = 0.9
    light += rng.normal(0, 0.15, 27).astype(np.float32)
    screen = model_to_screen(verts, pose, camera)
    raster = rasterize(screen, tris, 128, 128, impl="numpy")
    ii, jj = np.nonzero(raster.tri_id >= 0)
    assert len(ii) > 2000
    tri = raster.tri_id[ii, jj]
    bary = barycentrics(screen, tris, raster.tri_id)[ii, jj].astype(np.float64)  # [p, 3]
    corners = tris[tri]  # [p, 3]
    normals = vertex_normals(model_to_camera(verts, pose), tris).astype(np.float64)
    n = (normals[corners] * bary[..., None]).sum(1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    want = shade((colours[corners] * bary[..., None]).sum(1), n, light)

    pixel_xy = np.stack([jj + 0.5, ii + 0.5], 1)
    v, c, p, li, cam, xy = _torch(verts, colours, pose, light, camera, pixel_xy)
    got = fl.shade_pixels(v, c, p, li, cam, torch.from_numpy(tris).long(), xy, torch.from_numpy(tri).long()).numpy()
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-4)

    # the set-up tells the two interpolations apart: screen-space (affine) weights give other albedos
    affine = bary * screen[corners, 2]
    affine /= affine.sum(1, keepdims=True)
    albedo = colours[corners].astype(np.float64)
    assert np.abs(((affine - bary)[..., None] * albedo).sum(1)).max() > 10 * 2e-4


def test_landmark_term_is_its_definition(rng):
    """2-D term: weighted mean squared pixel distance; depth term: weighted mean squared
    difference of the relative depths ``f (d - mean d) / mean d`` and the centred target."""
    verts, tris, pose, camera = _close_tilted_face(rng)
    k = 30
    points = verts[rng.choice(len(verts), k, replace=False)].astype(np.float64)
    screen = model_to_screen(points, pose, camera).astype(np.float64)
    target = screen[:, :2] + rng.normal(0, 3, (k, 2))
    weight = rng.uniform(0.1, 1.0, k)
    lm_depth = rng.normal(0, 10, k)
    total = weight.sum()
    want_2d = (((screen[:, :2] - target) ** 2).sum(1) * weight).sum() / total
    d = screen[:, 2]
    mean_d = (d * weight).sum() / total
    rel = camera[0] * (d - mean_d) / mean_d
    centred = lm_depth - (lm_depth * weight).sum() / total
    want_depth = ((rel - centred) ** 2 * weight).sum() / total

    pts, p, cam, tgt, w, dep = _torch(points.T, pose, camera, target, weight, lm_depth)
    l_2d, l_depth, uv = fl.landmark_term(pts, p, cam, tgt, w, dep)
    np.testing.assert_allclose(float(l_2d), want_2d, rtol=1e-4)
    np.testing.assert_allclose(float(l_depth), want_depth, rtol=1e-4)
    np.testing.assert_allclose(uv.numpy(), screen[:, :2], rtol=0, atol=1e-3)


def test_photometric_term_is_a_weighted_mean(rng):
    p = 50
    rendered, rgb, weight = rng.uniform(0, 1, (3, p)), rng.uniform(0, 1, (p, 3)), rng.uniform(0, 1, p)
    want = (((rendered.T - rgb) ** 2).sum(1) * weight).sum() / weight.sum()
    got = fl.photometric_term(*_torch(rendered, rgb, weight))
    np.testing.assert_allclose(float(got), want, rtol=1e-5)
