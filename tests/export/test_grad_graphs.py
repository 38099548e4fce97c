"""Gradient graphs: ONNX loss and gradients against torch autograd on fresh random inputs."""

import numpy as np
import onnxruntime as ort
import pytest
import torch

from fv_export import fit_losses as fl
from fv_export.grad_graphs import STAGES, inputs_to_external, trace_stage
from fv_export.onnx_graphs import finish_graph
from synthetic import grid_face, grid_triangles

N_GRID, DIMS, N_LMS = 16, {"shape": 7, "exp": 5, "tex": 6}, 20


@pytest.fixture(scope="module")
def arrays():
    rng = np.random.default_rng(0)
    verts, _ = grid_face(N_GRID)
    n = len(verts)
    tris = grid_triangles(N_GRID)

    def basis(k):
        return (rng.normal(size=(k, 3 * n)) * 0.05).astype(np.float16)

    return {
        "mean_shape": verts, "shape_basis": basis(DIMS["shape"]), "shape_std": rng.uniform(0.5, 2, DIMS["shape"]).astype(np.float32),
        "exp_basis": basis(DIMS["exp"]), "exp_std": rng.uniform(0.5, 1, DIMS["exp"]).astype(np.float32),
        "mean_tex": rng.uniform(0.3, 0.7, (n, 3)).astype(np.float32), "tex_basis": basis(DIMS["tex"]),
        "tex_std": rng.uniform(0.1, 0.3, DIMS["tex"]).astype(np.float32), "triangles": tris,
        "lm_vertices": tris[rng.integers(0, len(tris), N_LMS)], "lm_bary": rng.dirichlet([2, 2, 2], N_LMS).astype(np.float32),
    }


def data_inputs(arrays, rng, n_pixels):
    """Realistic per-call data: pixels inside the triangles they name, as a rasterizer gives."""
    pose = np.array([*rng.normal(0, 0.15, 3), *rng.normal(0, 1, 2), -60 + rng.normal()], np.float32)
    camera = np.array([800, 128, 128], np.float32)
    t = {k: torch.from_numpy(np.asarray(v)) for k, v in arrays.items()}
    with torch.no_grad():
        v = fl.face_vertices(torch.zeros(DIMS["shape"]), torch.zeros(DIMS["exp"]), t["mean_shape"], t["shape_basis"],
                             t["shape_std"], t["exp_basis"], t["exp_std"])
        screen, _ = fl.camera_to_screen(fl.model_to_camera(v, torch.from_numpy(pose)), torch.from_numpy(camera))
    tri = rng.integers(0, len(arrays["triangles"]), n_pixels)
    lam = rng.dirichlet([3, 3, 3], n_pixels)
    xy = (screen.numpy()[arrays["triangles"][tri]] * lam[..., None]).sum(1)
    light = np.zeros(27, np.float32)
    light[[0, 9, 18]] = 0.8
    light += rng.normal(0, 0.05, 27).astype(np.float32)
    return {
        "shape": rng.normal(0, 0.5, DIMS["shape"]), "exp": rng.normal(0, 0.5, DIMS["exp"]), "tex": rng.normal(0, 0.5, DIMS["tex"]),
        "pose": pose, "light": light, "pixel_xy": xy, "pixel_tri": tri.astype(np.int32),
        "pixel_rgb": rng.uniform(0, 1, (n_pixels, 3)), "pixel_weight": rng.uniform(0.5, 1, n_pixels),
        "lm_target": rng.uniform(60, 200, (N_LMS, 2)), "lm_weight": rng.uniform(0.2, 1, N_LMS),
        "lm_depth": rng.normal(0, 10, N_LMS), "w_depth": np.float32(rng.uniform(0.1, 1)), "camera": camera,
        "w_photo": np.float32(1.0), "w_lms": np.float32(rng.uniform(0.5, 2)), "w_shape": np.float32(0.01),
        "w_exp": np.float32(0.02), "w_tex": np.float32(0.03),
    }


def as_feeds(d, names):
    out = {}
    for k in names:
        v = np.asarray(d[k])
        out[k] = v.astype(np.int32) if v.dtype.kind == "i" else v.astype(v.dtype if v.dtype == np.float16 else np.float32)
    return out


@pytest.fixture(scope="module", params=sorted(STAGES))
def exported(request, arrays, tmp_path_factory):
    stage = STAGES[request.param]
    root = tmp_path_factory.mktemp(stage.name)
    (root / "arrays").mkdir()
    for k in stage.arrays:
        np.save(root / "arrays" / f"{k}.npy", arrays[k])
    example = {k: torch.from_numpy(v) for k, v in as_feeds({**data_inputs(arrays, np.random.default_rng(1), 50), **arrays},
                                                            stage.inputs).items()}
    proto = trace_stage(stage, example)
    inputs_to_external(proto, {k: (f"arrays/{k}.npy", root / "arrays" / f"{k}.npy") for k in stage.arrays})
    finish_graph(proto, stage.name, root / f"{stage.name}.onnx")
    path = root / f"{stage.name}.onnx"
    return stage, ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]), path


def autograd_reference(stage, feeds, arrays):
    """Loss and gradients through plain torch autograd (not the traced grad_and_value)."""
    t = {k: torch.tensor(np.asarray(v)) for k, v in {**feeds, **arrays}.items()}
    params = [t[p].clone().requires_grad_(True) for p in stage.params]
    args = params + [t[k] for k in stage.data + stage.arrays]
    loss, _ = stage.loss(*args)
    grads = torch.autograd.grad(loss, params)
    return [loss.detach().numpy()] + [g.numpy() for g in grads]


def test_graph_inputs_are_parameters_and_data_only(exported):
    stage, sess, _ = exported
    assert [i.name for i in sess.get_inputs()] == list(stage.params + stage.data)
    assert [o.name for o in sess.get_outputs()] == list(stage.outputs)


@pytest.mark.parametrize("n_pixels", [300, 1234])
def test_loss_and_gradients_match_torch_autograd(exported, arrays, n_pixels, rng):
    stage, sess, _ = exported
    for _ in range(3):
        feeds = as_feeds(data_inputs(arrays, rng, n_pixels), stage.params + stage.data)
        out = sess.run(None, feeds)
        ref = autograd_reference(stage, feeds, arrays)
        for name, got, want in zip(stage.outputs, out, ref):
            err = np.abs(got - want).max() / max(np.abs(want).max(), 1e-12)
            assert err <= 1e-4, f"{stage.name} {name}: relative error {err:.2e}"
            assert np.isfinite(got).all()
        assert np.abs(out[1]).max() > 0  # gradients are not trivially zero


def test_aux_outputs_are_the_projected_landmarks_and_the_shading(exported, arrays, rng):
    """``landmarks_2d``: the model's surface landmarks projected by the runtime's numpy camera;
    ``rendered``: the loss's own shading of the given pixels."""
    from fv_runtime.camera import model_to_screen

    stage, sess, _ = exported
    feeds = as_feeds(data_inputs(arrays, rng, 200), stage.params + stage.data)
    out = dict(zip(stage.outputs, sess.run(None, feeds)))
    a = {k: np.asarray(v, np.float64) for k, v in arrays.items()}
    verts = (a["mean_shape"].reshape(-1) + (feeds["shape"] * a["shape_std"]) @ a["shape_basis"]
             + (feeds["exp"] * a["exp_std"]) @ a["exp_basis"]).reshape(-1, 3)
    points = (verts[arrays["lm_vertices"]] * a["lm_bary"][..., None]).sum(1)
    want = model_to_screen(points, feeds["pose"], feeds["camera"])[:, :2]
    np.testing.assert_allclose(out["landmarks_2d"], want, rtol=0, atol=2e-3)
    if "rendered" in out:
        t = {k: torch.from_numpy(np.asarray(v)) for k, v in {**feeds, **arrays}.items()}
        v = fl.face_vertices(t["shape"], t["exp"], t["mean_shape"], t["shape_basis"], t["shape_std"],
                             t["exp_basis"], t["exp_std"])
        c = fl.face_colours(t["tex"], t["mean_tex"], t["tex_basis"], t["tex_std"])
        shaded = fl.shade_pixels(v, c, t["pose"], t["light"], t["camera"], t["triangles"].long(), t["pixel_xy"],
                                 t["pixel_tri"].long()).numpy()
        np.testing.assert_allclose(out["rendered"], shaded, rtol=0, atol=1e-5)


def test_torch_losses_agree_with_the_runtime_numpy_shading(arrays, rng):
    """The coordinate-major torch code against the runtime's row-major numpy: vertex normals,
    SH basis, and a pixel placed on a triangle corner shades as that vertex's albedo under
    the SH light of its normal; the landmark points are the barycentric mixes of their corners."""
    from fv_runtime.camera import camera_to_screen, model_to_camera
    from fv_runtime.render import vertex_normals
    from fv_runtime.sh import sh_basis, shade

    d = data_inputs(arrays, rng, 10)
    t = {k: torch.from_numpy(np.asarray(v)) for k, v in arrays.items()}
    verts = arrays["mean_shape"] + rng.normal(0, 0.1, arrays["mean_shape"].shape).astype(np.float32)
    tris = arrays["triangles"]
    cam = model_to_camera(verts, d["pose"])
    got = fl.vertex_normals(torch.from_numpy(cam), t["triangles"].long()).numpy()
    np.testing.assert_allclose(got, vertex_normals(cam, tris), atol=1e-5)
    unit = rng.normal(size=(50, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    np.testing.assert_allclose(fl.sh_basis(torch.from_numpy(unit)).numpy(), sh_basis(unit), atol=1e-12)

    screen = camera_to_screen(cam, d["camera"])
    e1, e2 = screen[tris[:, 1], :2] - screen[tris[:, 0], :2], screen[tris[:, 2], :2] - screen[tris[:, 0], :2]
    covering = np.flatnonzero(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) >= 2.0)  # as a rasterizer reports
    tri = rng.choice(covering, 40)
    vid = tris[tri, rng.integers(0, 3, 40)]
    colours = rng.uniform(0.2, 0.9, verts.shape).astype(np.float32)
    light = d["light"].astype(np.float32)
    shaded = fl.shade_pixels(torch.from_numpy(verts), torch.from_numpy(colours), torch.from_numpy(d["pose"]),
                             torch.from_numpy(light), torch.from_numpy(d["camera"]), t["triangles"].long(),
                             torch.from_numpy(screen[vid, :2]), torch.from_numpy(tri).long()).numpy()
    want = shade(colours[vid], vertex_normals(cam, tris)[vid], light)
    np.testing.assert_allclose(shaded, want, atol=2e-4)

    lm = fl.landmark_points(torch.from_numpy(verts), t["lm_vertices"].long(), t["lm_bary"]).numpy()
    np.testing.assert_allclose(lm, (verts[arrays["lm_vertices"]] * arrays["lm_bary"][..., None]).sum(1), atol=1e-5)
    geometry = (torch.from_numpy(d["shape"]).float(), torch.from_numpy(d["exp"]).float(), t["mean_shape"],
                t["shape_basis"], t["shape_std"], t["exp_basis"], t["exp_std"])
    from_basis = fl.landmark_points_cols(*geometry, t["lm_vertices"].long(), t["lm_bary"]).numpy().T
    full = fl.face_vertices(*geometry).numpy()
    np.testing.assert_allclose(from_basis, (full[arrays["lm_vertices"]] * arrays["lm_bary"][..., None]).sum(1),
                               atol=1e-5)


def _same_shape(a, b):
    """Shapes equal, symbolic dimensions matching anything."""
    return len(a) == len(b) and all(isinstance(x, str) or isinstance(y, str) or x == y for x, y in zip(a, b))


def test_traced_graphs_broadcast_only_along_long_rows(exported):
    """No elementwise op of the traced graph broadcasts into a row-major ``[m, k]`` result with
    a short last axis (``k <= 9``) and a long first one: onnxruntime runs those one row at a
    time, 30 to 100 times slower than the coordinate-major ``[k, m]`` that fit_losses uses.
    (Filling a tensor from a scalar, ``Expand`` of a rank-0 value, is fast and allowed.)"""
    import onnx
    from onnx import shape_inference

    stage, _, path = exported
    model = shape_inference.infer_shapes(onnx.load(path, load_external_data=False))
    dims = {v.name: [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?") for d in v.type.tensor_type.shape.dim]
            for v in [*model.graph.value_info, *model.graph.input, *model.graph.output]}
    dims.update({i.name: list(i.dims) for i in model.graph.initializer})
    slow = []
    for node in model.graph.node:
        if node.op_type not in {"Add", "Sub", "Mul", "Div", "Pow", "Where", "Max", "Min", "Expand"}:
            continue
        out = dims.get(node.output[0])
        if (not out or len(out) < 2 or not isinstance(out[-1], int) or out[-1] > 9
                or (isinstance(out[0], int) and out[0] < N_LMS)):
            continue
        ins = [dims.get(x) for x in (node.input[:1] if node.op_type == "Expand" else node.input)]
        if any(s is not None and not (node.op_type == "Expand" and not s) and not _same_shape(s, out) for s in ins):
            slow.append((node.op_type, ins, out))
    assert not slow, f"{stage.name}: row-wise broadcasts {slow[:5]}"


def test_stages_are_what_the_default_bundle_was_traced_with_and_the_runtime_unpacks():
    """The fitter (fv_runtime.fitting) unpacks each stage's outputs by position, as the parameter
    names of the stage: loss, one gradient per parameter in that order, then the auxiliary
    outputs; the default bundle's graphs were traced from these stage definitions."""
    from fv_runtime.bundle import load_bundle

    expected = {
        "fit_landmarks": (("shape", "exp", "pose"), ("landmarks_2d",)),
        "fit_photo": (("shape", "exp", "tex", "pose", "light"), ("rendered", "landmarks_2d")),
    }
    graphs = load_bundle().manifest.graphs
    assert sorted(STAGES) == sorted(expected)
    for name, (params, aux) in expected.items():
        stage = STAGES[name]
        assert stage.params == params and stage.aux == aux, name
        assert stage.outputs == ("loss", *(f"grad_{p}" for p in params), *aux), name
        assert [t.name for t in graphs[name].outputs] == list(stage.outputs), name
        assert [t.name for t in graphs[name].inputs] == list(stage.params + stage.data), name
