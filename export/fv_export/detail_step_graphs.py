"""The fused step graphs of fitting phases 2 and 3 (contract 1.5, optional; docs/design.md §4,
docs/detail_model.md "Fused against chained graphs").

One graph per generator kind ``k`` computes a whole fitting step: the generator's maps, the
UV-grid mesh they make, the photometric + landmark loss of :mod:`fv_export.detail_fit_graph`
and its gradients with respect to ``z_k`` and the noise maps, where the chained graphs
(``g_k_forward``, ``fit_detail``, ``g_k_vjp``) run the generator twice. Graph ``g_k_step`` (role
``grad``), batch 1:

- inputs ``z_k [1, z_dim]``, ``noise_0 ... [1, 1, r, r]``, ``condition [1, 6, R, R]``, the
  encoder's ``feature_*`` (run once per fit), then for ``detail`` ``offset_map [1, 3, R, R]``
  (phase 1's expression offset, network units, added to ``S_detail``; the albedo is the map's
  texture) and for ``exp`` ``texel_albedo [n_texels, 3]`` (phase 2's, fixed), then
  ``fit_detail``'s per-call data (pose, light, camera, the grid triangles, the pixels with their
  triangles, ``n_pixels`` chosen per call, the landmarks and the loss weights);
- outputs ``loss``, ``grad_z_k``, ``grad_noise_*`` and ``maps [1, C, R, R]`` (the maps of this
  step's latents: the runtime rasterizes the mesh they make for the next step's pixels).

The UV mask, the texels' indices and the mean face's geometry at the texels are constants of the
graph; the generator's weights are external data in the bundle's flat ``g_k_weights`` array
(:func:`~fv_export.detail_graphs.weights_to_external`), not a second copy. The noise regulariser
stays in the runtime (:meth:`fv_runtime.detail_fit.DetailFitter._noise_term`), as for the chain.
:func:`step_loss` is the one torch definition: traced here and differentiated by autograd in the
torch reference fitter (``fv_training.evaluation.reference_fit``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnx.numpy_helper
import onnxruntime as ort
import torch
from fv_runtime.contract import DetailNames, GraphSpec, TensorSpec
from fv_runtime.uv_maps import UVLayout
from torch.func import grad_and_value
from torch.fx.experimental.proxy_tensor import make_fx

from . import detail_fit_graph
from . import fit_losses as fl
from .decompositions import gradient_decompositions
from .detail_graphs import VJP_INPUTS, VJP_QUANTILE, VJP_TOLERANCE, _call_method, graph_names, weights_to_external
from .detail_networks import ConditionalGenerator
from .onnx_graphs import OPSET, ExportError, finish_graph, quiet_tracing

#: the input after the features: what the mesh adds to the generator's maps
EXTRA = {"detail": "offset_map", "exp": "texel_albedo"}
LOSS_TOLERANCE = 1e-4
TRACE_PIXELS = 1013  # prime, unlike the sizes of weights, maps and meshes (which it must not equal)


class StepConstants:
    """What a step graph holds as constants: the UV mask ``[1, 1, R, R]``, the texels' places in
    a flattened map ``[m] int64`` (``row * R + column``: a ``Gather``, where indexing by rows and
    columns exports as a ``GatherND``, twice as slow in onnxruntime), the mean face's geometry at
    the texels ``[3, m] float32`` (cm) and the map units' ``geometry_scale``."""

    def __init__(self, layout: UVLayout, mean_geometry: np.ndarray, geometry_scale: float):
        R = layout.size
        self.mask = torch.from_numpy(np.asarray(layout.mask, np.float32)).reshape(1, 1, R, R)
        self.texels = torch.from_numpy(layout.texel[:, 0].astype(np.int64) * R + layout.texel[:, 1])
        mean = np.asarray(mean_geometry, np.float32).reshape(3, R, R)
        self.mean = torch.from_numpy(np.ascontiguousarray(mean[:, layout.texel[:, 0], layout.texel[:, 1]]))
        self.scale = float(geometry_scale)


def step_mesh(kind: str, c: StepConstants, maps, extra):
    """``(positions [m, 3], albedo [m, 3])`` of the UV-grid mesh of generator maps ``[1, C, R,
    R]``: ``(S + offset_map) / geometry_scale + mean`` at the texels with the map's texture
    ``(t + 1) / 2`` clipped to [0, 1] (``detail``, ``extra`` the offset map), or ``S_refine``
    with ``extra`` as the albedo (``exp``)."""
    m = maps[0]
    geometry = m[:3] + extra[0] if kind == "detail" else m[:3]
    positions = (geometry.reshape(3, -1).index_select(1, c.texels) / c.scale + c.mean).T
    if kind != "detail":
        return positions, extra
    albedo = ((m[3:6].reshape(3, -1).index_select(1, c.texels).T + 1.0) * 0.5).clamp(0.0, 1.0)
    return positions, albedo


def step_loss(synthesize, kind: str, c: StepConstants, z, noise, condition, features, extra, data):
    """``(loss, maps)`` of one step: ``synthesize(z, features, noise, condition, mask) -> maps
    [1, C, R, R]``, the loss of their mesh (:func:`step_mesh`); ``data`` the ``fit_detail`` data
    in :data:`fv_export.detail_fit_graph.STAGE`'s order."""
    maps = synthesize(z, list(features), list(noise), condition, c.mask)
    positions, albedo = step_mesh(kind, c, maps, extra)
    return detail_fit_graph.detail_render_loss(positions, albedo, *data)[0], maps


def input_names(g: ConditionalGenerator, kind: str) -> list[str]:
    names = graph_names(g, kind)
    return [names.z, *names.noise, "condition", *names.features, EXTRA[kind], *detail_fit_graph.STAGE.data]


def output_names(g: ConditionalGenerator, kind: str) -> list[str]:
    names = graph_names(g, kind)
    return ["loss", f"grad_{names.z}", *(f"grad_{n}" for n in names.noise), "maps"]


def torch_step(g: ConditionalGenerator, kind: str, c: StepConstants, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
    """The reference of ``g_<kind>_step`` by plain autograd: ``[loss, grad_z, *grad_noise, maps]``."""
    names = graph_names(g, kind)
    t = {k: torch.from_numpy(np.asarray(v)) for k, v in feeds.items()}
    z = t[names.z].clone().requires_grad_(True)
    noise = [t[n].clone().requires_grad_(True) for n in names.noise]
    loss, maps = step_loss(g.synthesize_z, kind, c, z, noise, t["condition"], [t[f] for f in names.features],
                           t[EXTRA[kind]], [t[k] for k in detail_fit_graph.STAGE.data])
    grads = torch.autograd.grad(loss, [z, *noise])
    return [loss.detach().numpy(), *(x.numpy() for x in grads), maps.detach().numpy()]


def trace_step_graph(g: ConditionalGenerator, kind: str, c: StepConstants, example: dict[str, np.ndarray]
                     ) -> onnx.ModelProto:
    """Trace ``g_<kind>_step`` at ``example`` (its inputs by name), the pixel count symbolic; the
    generator's weights are still inputs (``w.<name>``) for :func:`weights_to_external`, the
    constants of :class:`StepConstants` initializers of the graph."""
    names = graph_names(g, kind)
    w_names = list(g.state_dict())
    weights = [t.detach().clone() for t in g.state_dict().values()]
    n_noise, n_feat, n_data = len(names.noise), len(names.features), len(detail_fit_graph.STAGE.data)
    constants = {"c.mask": c.mask, "c.texels": c.texels, "c.mean": c.mean}

    def loss(z, *rest):  # symbolic tracing takes no tensors from outside: the constants are inputs too
        noise, rest = rest[:n_noise], rest[n_noise:]
        condition, feats, extra = rest[0], rest[1:1 + n_feat], rest[1 + n_feat]
        data, rest = rest[2 + n_feat:2 + n_feat + n_data], rest[2 + n_feat + n_data:]
        mask, texels, mean, w = rest[0], rest[1], rest[2], rest[3:]
        params = dict(zip(w_names, w))

        def synth(*args):
            return _call_method(g, params, "synthesize_z", *args)

        traced = StepConstants.__new__(StepConstants)
        traced.mask, traced.texels, traced.mean, traced.scale = mask, texels, mean, c.scale
        return step_loss(synth, kind, traced, z, noise, condition, feats, extra, data)

    def step(*args):
        grads, (value, maps) = grad_and_value(loss, argnums=tuple(range(1 + n_noise)), has_aux=True)(*args)
        return (value, *grads, maps)

    inputs = input_names(g, kind)
    args = (*(torch.from_numpy(np.asarray(example[k])) for k in inputs), *constants.values(), *weights)
    dynamic = detail_fit_graph.STAGE.dynamic
    dim = torch.export.Dim("n_pixels")
    dynamic_shapes = tuple({0: dim} if k in dynamic else None for k in inputs) + (None,) * (len(constants) + len(weights))
    with quiet_tracing():
        gm = make_fx(step, decomposition_table=gradient_decompositions(), tracing_mode="symbolic")(*args)
        program = torch.onnx.export(gm, args, dynamo=True, optimize=False, opset_version=OPSET,
                                    input_names=inputs + list(constants) + [f"w.{n}" for n in w_names],
                                    output_names=output_names(g, kind), dynamic_shapes=dynamic_shapes)
    proto = program.model_proto
    if [i.name for i in proto.graph.input][:len(inputs)] != inputs:
        raise ExportError(f"g_{kind}_step: traced inputs {[i.name for i in proto.graph.input][:5]}... differ")
    pixels = next(i for i in proto.graph.input if i.name == "pixel_xy").type.tensor_type.shape.dim[0]
    if not pixels.dim_param:
        raise ExportError(f"g_{kind}_step: the pixel count was traced as the constant {pixels.dim_value}")
    _inputs_to_initializers(proto, {k: v.numpy() for k, v in constants.items()})
    return proto


def _inputs_to_initializers(model: onnx.ModelProto, values: dict[str, np.ndarray]) -> None:
    """Turn the graph inputs named in ``values`` into initializers holding those arrays."""
    keep = [i for i in model.graph.input if i.name not in values]
    for inp in model.graph.input:
        if inp.name in values:
            model.graph.initializer.append(onnx.numpy_helper.from_array(np.ascontiguousarray(values[inp.name]), inp.name))
    del model.graph.input[:]
    model.graph.input.extend(keep)


def random_feeds(g: ConditionalGenerator, kind: str, c: StepConstants, layout: UVLayout, arrays: tuple,
                 rng: np.random.Generator, n_pixels: int) -> dict[str, np.ndarray]:
    """Fresh inputs of ``g_<kind>_step``: a condition of N(0, 0.3) inside the mask, z and noise from N(0, 1), the features of the condition, an offset map of
    N(0, 0.1) (``detail``) or albedo in [0.2, 0.8] (``exp``), and
    :func:`~fv_export.detail_fit_graph.realistic_inputs` for the rest (``arrays``: mean shape,
    landmark vertices and barycentrics), but for the pixels (at random points of this mesh's
    triangles), their colours (0.05 from its shading) and the landmark targets and depths (2 px from its
    landmarks')."""
    cfg = g.cfg
    R = cfg.resolution
    mask = c.mask.numpy()

    def n(scale, *shape):
        return (rng.normal(size=shape) * scale).astype(np.float32)

    cond = n(0.3, 1, cfg.in_channels, R, R) * mask
    with torch.no_grad():
        feats = [f.numpy() for f in g.encode(torch.from_numpy(cond))]
    names = graph_names(g, kind)
    data = detail_fit_graph.realistic_inputs(layout, *arrays, rng, n_pixels)
    extra = (n(0.1, 1, 3, R, R) * mask if kind == "detail"
             else rng.uniform(0.2, 0.8, (layout.n_texels, 3)).astype(np.float32))
    feeds = {names.z: n(1.0, 1, cfg.z_dim), **{k: n(1.0, 1, *s) for k, s in zip(names.noise, cfg.noise_shapes)},
             "condition": cond, **dict(zip(names.features, feats)), EXTRA[kind]: extra,
             **{k: data[k] for k in detail_fit_graph.STAGE.data}}
    # targets a few pixels from the mesh's landmarks, as near a fit's end (random targets 100 px
    # off make a loss whose float32 gradients cancel to 1e-3 in torch itself)
    t = {k: torch.from_numpy(np.asarray(v)) for k, v in feeds.items()}
    with torch.no_grad():
        maps = g.synthesize_z(t[names.z], [t[f] for f in names.features], [t[k] for k in names.noise], t["condition"],
                              c.mask)
        positions, albedo = step_mesh(kind, c, maps, t[EXTRA[kind]])
        screen, _ = fl.camera_to_screen(fl.model_to_camera(positions.double(), t["pose"].double()),
                                        t["camera"].double())
        corners = screen.numpy()[layout.triangles]  # [f, 3, 2] the pixels on this mesh's triangles
        e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
        area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        candidates = np.flatnonzero(area >= min(0.5, float(np.median(area))))
        tri = candidates[rng.integers(0, len(candidates), n_pixels)]
        feeds["pixel_tri"] = tri.astype(np.int32)
        t["pixel_tri"] = torch.from_numpy(feeds["pixel_tri"])
        xy = (corners[tri] * rng.dirichlet([3, 3, 3], n_pixels)[..., None]).sum(1).astype(np.float32)
        feeds["pixel_xy"], t["pixel_xy"] = xy, torch.from_numpy(xy)
        _, (rendered, uv) = detail_fit_graph.detail_render_loss(positions, albedo,
                                                               *(t[k] for k in detail_fit_graph.STAGE.data))
        points = fl.surface_points_cols(positions, t["lm_grid_vertices"].long(), t["lm_grid_bary"])
        _, depth = fl.camera_to_screen_cols(fl.model_to_camera_cols(points, t["pose"]), t["camera"])
        depth = depth.reshape(-1).numpy()
    relative = feeds["camera"][0] * (depth - depth.mean()) / depth.mean()
    feeds["lm_depth"] = (relative + rng.normal(0, 2.0, depth.shape)).astype(np.float32)
    feeds["lm_target"] = (uv.numpy() + rng.normal(0, 2.0, uv.shape)).astype(np.float32)
    feeds["pixel_rgb"] = np.clip(rendered.numpy() + rng.normal(0, 0.05, rendered.shape), 0, 1).astype(np.float32)
    return feeds


def check_step_graph(path: Path, g: ConditionalGenerator, kind: str, c: StepConstants, layout: UVLayout,
                     arrays: tuple, rng: np.random.Generator, n: int = VJP_INPUTS) -> dict[str, float]:
    """Relative errors of the graph at ``path`` against :func:`torch_step` over ``n`` fresh
    inputs (a few hundred to two thousand pixels each): ``loss`` and ``maps``, the largest;
    ``grad``, the error at :data:`~fv_export.detail_graphs.VJP_QUANTILE` of each gradient's
    elements that half the inputs are within (the leaky ReLUs' kinks, as for the VJP graphs);
    ``grad_max`` the largest element's (reported). Raises :class:`ExportError` above
    :data:`LOSS_TOLERANCE` or :data:`~fv_export.detail_graphs.VJP_TOLERANCE`."""
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    worst = {"loss": 0.0, "maps": 0.0, "grad_max": 0.0}
    per_input = []

    def rel(a, b, q=1.0):
        return float(np.quantile(np.abs(a - b), q)) / max(float(np.abs(b).max()), 1e-12)

    for _ in range(n):
        feeds = random_feeds(g, kind, c, layout, arrays, rng, int(rng.integers(200, 2000)))
        got, want = sess.run(None, feeds), torch_step(g, kind, c, feeds)
        worst["loss"] = max(worst["loss"], rel(got[0], want[0]))
        worst["maps"] = max(worst["maps"], rel(got[-1], want[-1]))
        per_input.append(max(rel(a, b, VJP_QUANTILE) for a, b in zip(got[1:-1], want[1:-1])))
        worst["grad_max"] = max(worst["grad_max"], *(rel(a, b) for a, b in zip(got[1:-1], want[1:-1])))
    worst["grad"] = sorted(per_input)[(len(per_input) - 1) // 2]
    for what, tol in (("loss", LOSS_TOLERANCE), ("maps", LOSS_TOLERANCE), ("grad", VJP_TOLERANCE)):
        if not worst[what] <= tol:
            raise ExportError(f"graph {DetailNames.graph(kind, 'step')}: {what} differs from torch autograd (relative "
                              f"error {worst[what]:.2e} > {tol}; per input {', '.join(f'{e:.1e}' for e in per_input)})")
    return worst


def step_graph_spec(g: ConditionalGenerator, kind: str, specs: dict[str, TensorSpec], file: str) -> GraphSpec:
    """The manifest entry of ``g_<kind>_step``; ``specs`` the generator's tensor specs
    (``detail_bundle._tensor_specs``), the data's from ``fit_detail``'s stage."""
    from .fit_bundle import grad_graph_spec

    fit = grad_graph_spec(detail_fit_graph.STAGE, "fit_detail.onnx")
    data = {t.name: t for t in fit.inputs}
    R = DetailNames.UV_SIZE
    extra = (TensorSpec("offset_map", "float32", (1, 3, R, R)) if kind == "detail"
             else TensorSpec("texel_albedo", "float32", ("n_texels", 3)))
    ins = [specs[k] if k in specs else data[k] for k in input_names(g, kind) if k != EXTRA[kind]]
    ins.insert(input_names(g, kind).index(EXTRA[kind]), extra)
    outs = [TensorSpec("loss", "float32", ()), *(specs[k] for k in output_names(g, kind)[1:])]
    return GraphSpec(file, "grad", tuple(ins), tuple(outs))


def build_step_graph(folder: Path, g: ConditionalGenerator, kind: str, layout: UVLayout, mean_geometry: np.ndarray,
                     geometry_scale: float, weights: tuple[str, Path], arrays: tuple, specs: dict[str, TensorSpec],
                     rng: np.random.Generator) -> tuple[GraphSpec, dict[str, float]]:
    """Trace ``g_<kind>_step`` into ``folder`` (its weights external data at ``weights``: the
    location relative to the graph and the ``.npy`` it names), check it against torch autograd;
    returns its manifest entry and the parity errors."""
    from .detail_graphs import weight_table

    g = g.eval()
    c = StepConstants(layout, mean_geometry, geometry_scale)
    name = DetailNames.graph(kind, "step")
    # a pixel count that no other size shares: symbolic tracing gives equal sizes one symbol
    proto = trace_step_graph(g, kind, c, random_feeds(g, kind, c, layout, arrays, rng, TRACE_PIXELS))
    _, table = weight_table(g)
    weights_to_external(proto, table, weights[0], weights[1])
    path = folder / f"{name}.onnx"
    finish_graph(proto, name, path)
    errors = check_step_graph(path, g, kind, c, layout, arrays, rng)
    return step_graph_spec(g, kind, specs, f"{name}.onnx"), errors
