"""What ``fv-runtime fit`` writes per face: unwrapped texture, textured OBJ, JSON, preview."""

from __future__ import annotations

import json
from dataclasses import replace
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from fv_runtime import fit_outputs, raster
from fv_runtime.camera import euler_to_matrix, model_to_camera, model_to_screen
from fv_runtime.fit_outputs import (
    landmarks_dict,
    make_preview,
    params_dict,
    unwrap_texture,
    write_fit_outputs,
    write_mesh,
)
from fv_runtime.fit_result import FitResult, StageReport
from fv_runtime.meshio import read_obj
from fv_runtime.raster import rasterize
from fv_runtime.render import render_colours, vertex_normals
from fv_runtime.sh import ambient_light
from impls import parametrize_impl
from synthetic import grid_face, grid_triangles

N, W, H, F, DIST = 25, 200, 180, 520.0, 60.0
TEX = 128
U_SCALE = 0.8  # the grid's UVs fill u in [0, 0.8]; the occluder sits at u in [0.85, 0.95]
ALBEDO = (0.9, 0.1, 0.8)


def scene():
    """A dome grid plus a small square floating 12 cm in front of its top (an occluder).

    Returns ``vertices [n, 3]``, ``triangles [t, 3]``, ``uv [n_uv, 2]`` (permuted, so that
    ``tri_uv`` differs from ``triangles``), ``tri_uv [t, 3]`` and the surface pattern
    ``[n, 3]`` (r = grid u, g = grid v, b = 0.5).
    """
    grid, guv = grid_face(N)
    gtri = grid_triangles(N)
    occ = np.array([[-2, -2, 12], [2, -2, 12], [2, 2, 12], [-2, 2, 12]], np.float32)
    ouv = np.array([[0.85, 0.45], [0.95, 0.45], [0.95, 0.55], [0.85, 0.55]], np.float32)
    k = len(grid)
    vertices = np.vstack([grid, occ])
    triangles = np.vstack([gtri, [[k, k + 1, k + 2], [k, k + 2, k + 3]]]).astype(np.int32)
    uv = np.vstack([guv * [U_SCALE, 1.0], ouv]).astype(np.float32)
    pattern = np.column_stack([np.r_[guv[:, 0], [0.2] * 4], np.r_[guv[:, 1], [0.2] * 4],
                               np.full(len(vertices), 0.5)]).astype(np.float32)
    perm = np.random.default_rng(0).permutation(len(uv))
    inverse = np.argsort(perm)
    return vertices, triangles, uv[perm], inverse[triangles].astype(np.int32), pattern


def make_result(vertices, triangles, yaw_deg=0.0, light=None):
    """A hand-made fit of ``vertices`` seen from ``DIST`` cm and its "photo" (the pattern, unlit)."""
    pose = np.array([0.0, np.radians(yaw_deg), 0.0, 0, 0, 0])
    centre = vertices[: N * N].mean(axis=0)
    pose[3:] = -euler_to_matrix(pose[:3]) @ centre + [0, 0, -DIST]
    camera = np.array([F, W / 2, H / 2], np.float32)
    screen = model_to_screen(vertices, pose, camera)
    rng = np.random.default_rng(1)
    idx = rng.choice(min(N * N, len(vertices)), 468)
    detected = screen[idx, :2]  # continuous pixel convention, as FitResult
    refined = detected + rng.normal(0, 0.5, detected.shape)
    result = FitResult(
        image_name="photo.png", image_size=(W, H),
        params={"shape": np.zeros(6, np.float32), "exp": np.zeros(4, np.float32),
                "tex": np.zeros(5, np.float32), "pose": pose.astype(np.float32),
                "light": ambient_light(0.9) if light is None else light},
        camera=camera, vertices=vertices, colours=np.tile(np.float32(ALBEDO), (len(vertices), 1)),
        landmarks_mediapipe=detected.astype(np.float32), landmarks_refined=refined.astype(np.float32),
        landmarks_fitted=(detected + rng.normal(0, 1, detected.shape)).astype(np.float32),
        landmark_weight=np.ones(468, np.float32), detection_score=0.97, presence=0.99,
        stages=(StageReport("fit_landmarks", 3, 10.0, 2.0, 0.01, (10.0, 5.0, 2.0)),),
        timings={"detect": 0.01, "fit_landmarks": 0.02}, config={"iterations": 3}, bundle_sha256="ab" * 32)
    return result


def photo_of(result, triangles, pattern, impl):
    rgba = render_colours(result.screen(), triangles, W, H, pattern, background=np.full((H, W, 3), 30, np.uint8),
                          impl=impl)
    return rgba[..., :3].copy()


def texel_grid_xy(size=TEX):
    """Grid-face (x, y) in cm of each texel centre, from its UV (u up to U_SCALE)."""
    j, i = np.meshgrid(np.arange(size), np.arange(size))
    u, v = (j + 0.5) / size / U_SCALE, 1.0 - (i + 0.5) / size
    return u, v, (u - 0.5) * 16, (v - 0.5) * 22


def assert_albedo(texels):
    """``texels [m, 3] uint8`` all have the albedo colour (within rounding)."""
    assert np.abs(texels.astype(float) - np.round(np.float32(ALBEDO) * 255)).max() <= 1


@parametrize_impl
def test_unwrap_maps_the_photo_back_and_hidden_texels_keep_the_albedo(impl):
    vertices, triangles, uv, tri_uv, pattern = scene()
    result = make_result(vertices, triangles)
    photo = photo_of(result, triangles, pattern, impl)
    texture, vis = unwrap_texture(result, photo, triangles, uv, tri_uv, size=TEX, impl=impl)
    assert texture.shape == (TEX, TEX, 3) and texture.dtype == np.uint8
    assert vis.shape == (TEX, TEX) and vis.dtype == np.float32
    assert vis.min() >= 0 and vis.max() <= 1
    u, v, x, y = texel_grid_xy()
    on_grid = (u > 0.02) & (u < 0.98) & (v > 0.02) & (v < 0.98)
    # seen texels reproduce the photo's pattern (r = u, g = v, b = 0.5), also next to the
    # occluder's and the mesh's edges in the photo (no background or occluder colour bleeds in)
    seen = on_grid & (vis > 0.99)
    assert seen.sum() > 0.8 * on_grid.sum()
    expected = np.stack([u, v, np.full_like(u, 0.5)], -1) * 255
    err = np.abs(texture.astype(float) - expected)[seen].max(axis=1)
    assert np.median(err) <= 1.0 and err.max() <= 3.0
    # the grid's centre is hidden behind the occluder: it keeps the albedo
    hidden = on_grid & (np.abs(x) < 1.5) & (np.abs(y) < 1.5)
    assert hidden.sum() > 20
    assert np.all(vis[hidden] == 0)
    assert_albedo(texture[hidden])
    # the occluder's own texels are seen and carry its photo colour (0.2, 0.2, 0.5)
    occ = texture[int(0.47 * TEX):int(0.53 * TEX), int(0.87 * TEX):int(0.93 * TEX)]
    np.testing.assert_allclose(occ.reshape(-1, 3).mean(0), [51, 51, 127.5], atol=3)
    # texels outside every UV triangle were filled: no black seams
    assert texture.reshape(-1, 3).sum(1).min() > 0


@parametrize_impl
def test_unwrap_gives_the_albedo_where_the_surface_faces_away(impl):
    vertices, triangles, uv, tri_uv, pattern = scene()
    result = make_result(vertices, triangles, yaw_deg=70.0)
    photo = photo_of(result, triangles, pattern, impl)
    texture, vis = unwrap_texture(result, photo, triangles, uv, tri_uv, size=TEX, impl=impl)
    grid = vertices[: N * N]
    r = euler_to_matrix(result.params["pose"][:3])
    n = vertex_normals(vertices, triangles)[: N * N] @ r.T
    cam = model_to_camera(grid, result.params["pose"])
    facing = -(n * cam).sum(1) / np.linalg.norm(cam, axis=1)
    guv = uv[tri_uv][:-2].reshape(-1, 2)  # per-corner UVs of the grid triangles ...
    gv = triangles[:-2].reshape(-1)  # ... and their vertices
    away = facing[gv] < -0.05
    toward = facing[gv] > 0.6
    assert away.sum() > 10 and toward.sum() > 10
    jj = np.clip((guv[:, 0] * TEX).astype(int), 0, TEX - 1)
    ii = np.clip(((1 - guv[:, 1]) * TEX).astype(int), 0, TEX - 1)
    assert np.all(vis[ii[away], jj[away]] == 0)
    assert_albedo(texture[ii[away], jj[away]])
    assert np.median(vis[ii[toward], jj[toward]]) == 1.0


QUAD_W, QUAD_H, QUAD_N = 7.0, 6.1, 9  # cm: its edges fall at fractional pixels of the photo


def flat_scene():
    """A flat ``QUAD_W x QUAD_H`` cm rectangle facing the camera, a ``QUAD_N x QUAD_N`` grid, its
    UVs spanning [0, 1]^2 with v up (model y up); ``vertices, triangles, uv, tri_uv``."""
    u, v = np.meshgrid(np.linspace(0, 1, QUAD_N), np.linspace(0, 1, QUAD_N))
    uv = np.column_stack([u.ravel(), v.ravel()]).astype(np.float32)
    vertices = np.column_stack([(uv[:, 0] - 0.5) * QUAD_W, (uv[:, 1] - 0.5) * QUAD_H, np.zeros(len(uv))])
    triangles = grid_triangles(QUAD_N)
    return vertices.astype(np.float32), triangles, uv, triangles.copy()


def texel_photo_xy(result, size):
    """By hand: where each texel centre's surface point lies in the photo (continuous pixels)."""
    j, i = np.meshgrid(np.arange(size), np.arange(size))
    u, v = (j + 0.5) / size, 1.0 - (i + 0.5) / size  # row 0 of the texture is v = 1
    points = np.column_stack([((u - 0.5) * QUAD_W).ravel(), ((v - 0.5) * QUAD_H).ravel(), np.zeros(u.size)])
    xy = model_to_screen(points, result.params["pose"], result.camera)[:, :2].astype(np.float64)
    return xy[:, 0].reshape(size, size), xy[:, 1].reshape(size, size)


def bilinear(image, x, y):
    """``image [H, W, C]`` sampled bilinearly at continuous pixels (centres at j + 0.5)."""
    x, y = x - 0.5, y - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    im = image.astype(np.float64)
    top = im[y0, x0] * (1 - fx) + im[y0, x0 + 1] * fx
    bottom = im[y0 + 1, x0] * (1 - fx) + im[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


@parametrize_impl
def test_unwrap_takes_the_photo_at_the_texels_surface_point_and_visibility_by_its_pixel(impl):
    vertices, triangles, uv, tri_uv = flat_scene()
    result = make_result(vertices, triangles)
    # a sharp pattern (periods of 7 to 11 pixels): half a pixel off shows as tens of levels
    i, j = np.mgrid[0:H, 0:W]
    photo = np.stack([128 + 100 * np.sin(2 * np.pi * j / 8), 128 + 100 * np.sin(2 * np.pi * i / 7),
                      128 + 90 * np.sin(2 * np.pi * (i + j) / 11)], -1).round().astype(np.uint8)
    texture, vis = unwrap_texture(result, photo, triangles, uv, tri_uv, size=TEX, impl=impl)
    sx, sy = texel_photo_xy(result, TEX)
    # visible: the photo pixel containing the point, and its 8 neighbours, show the surface
    # (everything faces the camera: the weight is 1 there)
    covered = rasterize(result.screen(), triangles, W, H, impl="numpy").tri_id >= 0
    steady = cv2.erode(covered.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    expected = steady[np.floor(sy).astype(int), np.floor(sx).astype(int)]
    clear = (np.abs(sx - np.round(sx)) > 0.02) & (np.abs(sy - np.round(sy)) > 0.02)  # not on a pixel edge
    assert 0.5 * TEX * TEX < expected.sum() < 0.95 * TEX * TEX
    np.testing.assert_array_equal(vis[clear], expected[clear].astype(np.float32))
    # where visible, the texel is the photo sampled bilinearly at its point (OpenCV's remap
    # resolves positions to 1/32 pixel: a level or two on this pattern)
    seen = vis == 1
    err = np.abs(texture[seen].astype(float) - bilinear(photo, sx[seen], sy[seen]))
    assert err.max() <= 3.0 and np.median(err) <= 1.0
    assert_albedo(texture[vis == 0])


def test_mesh_files_reference_each_other_and_parse_back(tmp_path):
    vertices, triangles, uv, tri_uv, _ = scene()
    result = make_result(vertices, triangles)
    texture = np.random.default_rng(0).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    path = write_mesh(tmp_path, result, triangles, uv, tri_uv, texture)
    assert path == tmp_path / "mesh.obj"
    text = path.read_text()
    assert "mtllib mesh.mtl\n" in text and "usemtl face\n" in text
    obj = read_obj(path)
    np.testing.assert_allclose(obj["vertices"], vertices, atol=1e-5)
    np.testing.assert_allclose(obj["uv"], uv, atol=1e-5)
    np.testing.assert_array_equal(obj["triangles"], triangles)
    np.testing.assert_array_equal(obj["tri_uv"], tri_uv)
    mtl = (tmp_path / "mesh.mtl").read_text().split("\n")
    assert "newmtl face" in mtl and "map_Kd texture.png" in mtl and "Kd 1 1 1" in mtl
    back = cv2.cvtColor(cv2.imread(str(tmp_path / "texture.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, texture)


def test_params_and_landmarks_are_json_with_the_right_lengths():
    vertices, triangles, *_ = scene()
    result = make_result(vertices, triangles, yaw_deg=20.0)
    p = json.loads(json.dumps(params_dict(result, units="cm")))
    assert {k: len(v) for k, v in p["params"].items()} == {"shape": 6, "exp": 4, "tex": 5, "pose": 6, "light": 27}
    assert p["camera"] == {"f": F, "cx": W / 2, "cy": H / 2, "image_size": [W, H]}
    np.testing.assert_allclose(p["pose"]["rotation"], euler_to_matrix(result.params["pose"][:3]), atol=1e-6)
    np.testing.assert_allclose(p["pose"]["translation"], result.params["pose"][3:], rtol=1e-6)
    assert "Rz @ Ry @ Rx" in p["conventions"]["pose"] and "-z" in p["conventions"]["camera"]
    assert "cm" in p["conventions"]["units"]
    assert p["stages"][0]["iterations"] == 3 and p["stages"][0]["loss_end"] == 2.0
    assert p["stages"][0]["history"] == [10.0, 5.0, 2.0]
    assert p["timings"] == {"detect": 0.01, "fit_landmarks": 0.02} and p["config"] == {"iterations": 3}
    assert p["bundle_sha256"] == "ab" * 32
    assert set(p["versions"]) == {"fv_runtime", "numpy", "onnxruntime", "opencv", "python"}
    lm = json.loads(json.dumps(landmarks_dict(result)))
    assert len(lm["mediapipe"]) == len(lm["refined"]) == len(lm["fitted"]) == len(lm["weight"]) == 468
    assert all(len(q) == 2 for q in lm["mediapipe"] + lm["refined"] + lm["target"] + lm["fitted"])
    assert "OpenCV" in lm["pixel_convention"]
    np.testing.assert_allclose(lm["mediapipe"], result.landmarks_mediapipe, atol=1e-3)
    np.testing.assert_allclose(lm["refined"], result.landmarks_refined, atol=1e-3)
    np.testing.assert_allclose(lm["target"], result.landmarks_refined, atol=1e-3)  # the refined ones were fitted
    unrefined = landmarks_dict(replace(result, landmarks_refined=None))
    assert unrefined["refined"] is None and unrefined["target"] == unrefined["mediapipe"]


@parametrize_impl
def test_preview_has_four_panels_and_the_overlay_shows_the_mesh(impl):
    vertices, triangles, uv, tri_uv, pattern = scene()
    light = ambient_light(0.8)
    light[[2, 11, 20]] = 0.5  # some light from the camera (first-order term in z)
    result = make_result(vertices, triangles, yaw_deg=15.0, light=light)
    photo = photo_of(result, triangles, pattern, impl)
    texture, vis = unwrap_texture(result, photo, triangles, uv, tri_uv, size=TEX, impl=impl)
    prev = make_preview(result, photo, triangles, uv, tri_uv, texture, impl=impl, visibility=vis)
    assert prev.shape == (384, 1536, 3) and prev.dtype == np.uint8
    a, b, c, d = (prev[:, k * 384:(k + 1) * 384].astype(float) for k in range(4))
    centre = np.s_[150:234, 150:234]
    assert np.abs(c - a)[centre].mean() > 20  # the grey render over the photo
    assert np.abs(b - a).max() > 100  # landmark dots
    # the textured render where the photo was unwrapped looks like the photo
    assert np.abs(d - a)[centre].mean() < 12
    # without visibility the whole texture is lit by the SH light (brighter here)
    lit = make_preview(result, photo, triangles, uv, tri_uv, texture, impl=impl)[:, 3 * 384:]
    assert lit.astype(float)[centre].mean() > d[centre].mean() + 5


@parametrize_impl
def test_preview_lights_the_albedo_part_of_the_texture_by_its_uv_row(impl):
    # the photo is visible in the texture's top half (v > 1/2: the rectangle's upper half, model
    # y up): the textured panel shows the texture as it is there, and lit by the SH irradiance
    # (0.5 for every normal) below
    vertices, triangles, uv, tri_uv = flat_scene()
    result = make_result(vertices, triangles, light=ambient_light(0.5))
    photo = np.full((H, W, 3), 60, np.uint8)
    texture = np.full((TEX, TEX, 3), 200, np.uint8)
    vis = np.zeros((TEX, TEX), np.float32)
    vis[: TEX // 2] = 1.0
    d = make_preview(result, photo, triangles, uv, tri_uv, texture, impl=impl, visibility=vis)[:, 3 * 384:]
    d = d.astype(float).mean(-1)
    on = np.abs(d - fit_outputs.PREVIEW_BACKGROUND) > 3
    on[:30] = False  # the label
    rows, cols = np.nonzero(on)  # the rectangle
    top, bottom = rows.min(), rows.max() + 1  # v = 1 and v = 0
    v = (bottom - (np.arange(384) + 0.5)) / (bottom - top)
    lum = d[:, cols.min() + 3:cols.max() - 2].mean(1)
    upper = (v > 0.55) & (v < 0.97)  # the vertices from v = 1/2 up see the photo
    lower = (v > 0.03) & (v < 0.35)  # those from v = 3/8 down hold the albedo
    assert upper.sum() > 20 and lower.sum() > 20
    np.testing.assert_allclose(lum[upper], 201, atol=2)  # 200 * (2 * 128 / 255)
    np.testing.assert_allclose(lum[lower], 100, atol=2)  # 200 * (2 * 64 / 255)


@parametrize_impl
def test_preview_renders_lie_on_the_photo_of_the_mesh(impl):
    # the photo shows the mesh (white on black); in the preview the overlay's and the textured
    # render's mesh lie where the photo panel shows it, up to the edge (the photo's pixels are
    # about 4 panel pixels: its silhouette is that coarse)
    vertices, triangles, uv, tri_uv = flat_scene()
    result = make_result(vertices, triangles, light=ambient_light(1.0))
    photo = render_colours(result.screen(), triangles, W, H, np.ones((len(vertices), 3)), impl=impl)[..., :3].copy()
    texture = np.full((TEX, TEX, 3), 200, np.uint8)
    prev = make_preview(result, photo, triangles, uv, tri_uv, texture, impl=impl).astype(int)
    a, c, d = prev[30:, :384], prev[30:, 768:1152], prev[30:, 1152:]  # below the labels
    in_photo = a.min(-1) > 127
    box = np.ones((7, 7), np.uint8)
    edge = cv2.dilate(in_photo.astype(np.uint8), box) != cv2.erode(in_photo.astype(np.uint8), box)
    assert in_photo.sum() > 0.2 * in_photo.size
    for name, on in (("overlay", np.abs(c - a).max(-1) > 0), ("textured", np.abs(d - 201).max(-1) <= 2)):
        assert not (on != in_photo)[~edge].any(), name


def test_preview_dots_sit_at_the_landmarks(rng):
    # 156 landmarks, each given 3 times, far enough apart that every dot stands alone; a dot's
    # intensity-weighted centroid is where it was drawn
    vertices, triangles, uv, tri_uv = flat_scene()
    result = make_result(vertices, triangles)
    gx, gy = np.meshgrid(np.linspace(55, 145, 12), np.linspace(45, 135, 13))
    points = np.column_stack([gx.ravel(), gy.ravel()]) + rng.uniform(-0.5, 0.5, (156, 2))
    points = np.tile(points, (3, 1)).astype(np.float32)
    result = replace(result, landmarks_refined=points, landmarks_fitted=points)
    photo = np.full((H, W, 3), 128, np.uint8)
    prev = make_preview(result, photo, triangles, uv, tri_uv, np.full((8, 8, 3), 128, np.uint8), impl="numpy")
    a, b = prev[:, :384].astype(float), prev[:, 384:768].astype(float)
    x0, y0, side = fit_outputs.preview_box(points.astype(np.float64), W, H)
    want = (points[:156] - [x0, y0]) * (384 / side) - 0.5  # continuous -> OpenCV pixel indices
    weight = np.abs(b - a).sum(-1)
    n, labels = cv2.connectedComponents((weight > 0).astype(np.uint8))
    ii, jj = np.mgrid[0:384, 0:384]
    got = []
    for k in range(1, n):
        m = labels == k
        if ii[m].min() < 30 or ii[m].max() > 380 or jj[m].min() < 3 or jj[m].max() > 380:
            continue  # the panels' labels differ, or cut by the panel's edge
        w = weight[m]
        got.append([(jj[m] * w).sum() / w.sum(), (ii[m] * w).sum() / w.sum()])
    assert len(got) > 140
    dist = np.linalg.norm(np.array(got)[:, None] - want[None], axis=2).min(1)
    assert dist.max() < 0.25 and np.median(dist) < 0.1, (dist.max(), np.median(dist))


def stand_in_model(vertices, triangles, uv, tri_uv):
    """What write_fit_outputs uses of a FaceModel."""
    manifest = SimpleNamespace(model={"units": "cm"}, arrays={})  # no ARKit readout
    return SimpleNamespace(triangles=triangles, uv=uv, tri_uv=tri_uv, bundle=SimpleNamespace(manifest=manifest))


EXPECTED_FILES = {"mesh.obj", "mesh.mtl", "mesh.glb", "texture.png", "params.json", "landmarks.json", "preview.png"}


@parametrize_impl
def test_write_fit_outputs_writes_the_folder(impl, tmp_path):
    vertices, triangles, uv, tri_uv, pattern = scene()
    result = make_result(vertices, triangles)
    photo = photo_of(result, triangles, pattern, impl)
    out = write_fit_outputs(tmp_path / "out" / "photo", result, photo, stand_in_model(vertices, triangles, uv, tri_uv),
                            impl=impl, texture_size=64)
    assert out == tmp_path / "out" / "photo"
    assert {p.name for p in out.iterdir()} == EXPECTED_FILES
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["photo"]  # no staging left over
    assert cv2.imread(str(out / "texture.png")).shape == (64, 64, 3)
    assert cv2.imread(str(out / "preview.png")).shape == (384, 1536, 3)
    assert json.loads((out / "params.json").read_text())["conventions"]["units"].endswith("cm")
    assert len(json.loads((out / "landmarks.json").read_text())["fitted"]) == 468


def test_a_failure_leaves_no_folder_and_keeps_an_existing_one(tmp_path, monkeypatch):
    vertices, triangles, uv, tri_uv, pattern = scene()
    result = make_result(vertices, triangles)
    photo = photo_of(result, triangles, pattern, "numpy")
    model = stand_in_model(vertices, triangles, uv, tri_uv)

    def boom(*args, **kwargs):
        raise RuntimeError("preview failed")

    monkeypatch.setattr(fit_outputs, "make_preview", boom)
    with pytest.raises(RuntimeError, match="preview failed"):
        write_fit_outputs(tmp_path / "new", result, photo, model, impl="numpy", texture_size=32)
    assert list(tmp_path.iterdir()) == []
    old = tmp_path / "old"
    old.mkdir()
    (old / "mesh.obj").write_text("old\n")
    with pytest.raises(RuntimeError):
        write_fit_outputs(old, result, photo, model, impl="numpy", texture_size=32)
    assert [p.name for p in tmp_path.iterdir()] == ["old"]
    assert [p.name for p in old.iterdir()] == ["mesh.obj"] and (old / "mesh.obj").read_text() == "old\n"


def test_unwrap_egl_and_numpy_agree():
    if not raster.egl_available():
        pytest.skip(f"no EGL context: {raster.egl_error()}")
    vertices, triangles, uv, tri_uv, pattern = scene()
    result = make_result(vertices, triangles, yaw_deg=40.0)
    photo = photo_of(result, triangles, pattern, "numpy")
    tex_e, vis_e = unwrap_texture(result, photo, triangles, uv, tri_uv, size=TEX, impl="egl")
    tex_n, vis_n = unwrap_texture(result, photo, triangles, uv, tri_uv, size=TEX, impl="numpy")
    close = np.abs(tex_e.astype(int) - tex_n).max(axis=2) <= 2
    assert close.mean() > 0.99
    assert np.mean(np.abs(vis_e - vis_n) < 0.02) > 0.99


def test_params_json_keeps_each_list_of_numbers_on_one_line_and_reads_back_the_same():
    from pathlib import Path

    from fv_runtime.fit_outputs import _json, _json_default

    obj = {"z": np.linspace(-1, 1, 7, dtype=np.float32), "noise": [np.eye(3).tolist(), [[1.5, None]]],
           "name": "a b", "pair": (1, 2), "flags": [True, False], "mixed": [1, "x", [2, 3]], "empty": [],
           "path": Path("/tmp/p"), "stages": [{"history": [3.0, 2.0, 1.0]}]}
    text = _json(obj, indent=2)
    assert json.loads(text) == json.loads(json.dumps(obj, default=_json_default))
    lines = text.splitlines()
    assert '  "noise": [[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [[1.5, null]]],' in lines
    assert any(line.strip() == '"history": [3.0, 2.0, 1.0]' for line in lines)
    assert '  "flags": [' in lines  # booleans are not numbers: indented as before
    for odd in ({"name": "\x000\x00", "z": [1.0]}, {"\x009\x00": [1, 2]}, {"s": 'x"\x000\x00', "z": [[1.5]]}):
        assert json.loads(_json(odd, indent=2)) == odd  # strings that look like the writer's markers
