"""The detail model part of a bundle (contract 1.2): ``fv-export detail`` puts one or both
trained generators (``generator.pt`` of ``fv-train detail`` / ``exp``) into an existing bundle.

Per generator: its flat weight array, and its ``encoder``, ``forward`` and ``vjp`` graphs
(:mod:`fv_export.detail_graphs`), each checked against torch on fresh random inputs before the
manifest names it (forward outputs to :data:`~fv_export.detail_graphs.FORWARD_TOLERANCE`, the
vector-Jacobian products against autograd to :data:`~fv_export.detail_graphs.VJP_TOLERANCE`,
relative). Shared by both: the UV mask and the mean face's geometry map at the generators'
resolution, computed from the bundle's own topology (:mod:`fv_runtime.uv_maps`), and, for a
bundle with a landmark embedding, the ``fit_detail`` gradient graph of fitting phases 2 and 3
(:mod:`fv_export.detail_fit_graph`), checked against torch autograd. The bundle stays
valid at every step: new files first, the manifest last, atomically.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
from fv_runtime.atomic import write_text_atomic
from fv_runtime.bundle import load_bundle, sha256_file
from fv_runtime.contract import (
    CONTRACT_VERSION,
    MANIFEST_NAME,
    ArraySpec,
    DetailNames,
    GraphSpec,
    Manifest,
    Names,
    TensorSpec,
)
from fv_runtime.uv_maps import build_uv_layout

from . import detail_fit_graph
from .detail_graphs import (
    FORWARD_TOLERANCE,
    VJP_TOLERANCE,
    graph_names,
    torch_vjp,
    trace_generator_graphs,
    weight_table,
    weights_to_external,
)
from .detail_networks import ConditionalGenerator, load_generator
from .fit_bundle import GRAD_TOLERANCE, autograd_reference, grad_graph_spec
from .grad_graphs import trace_stage
from .onnx_graphs import ExportError, export_versions, finish_graph

log = logging.getLogger(__name__)

ARRAY_DIR = "arrays"
F32 = "float32"


def _tensor_specs(g: ConditionalGenerator, kind: str) -> dict[str, TensorSpec]:
    cfg, names = g.cfg, graph_names(g, kind)
    R = DetailNames.UV_SIZE
    specs = {names.z: TensorSpec(names.z, F32, (1, cfg.z_dim)),
             "condition": TensorSpec("condition", F32, (1, cfg.in_channels, R, R)),
             "maps": TensorSpec("maps", F32, (1, cfg.out_channels, R, R)),
             "grad_maps": TensorSpec("grad_maps", F32, (1, cfg.out_channels, R, R))}
    for n, s in zip(names.noise, cfg.noise_shapes):
        specs[n] = TensorSpec(n, F32, (1, *s))
    for n, r in zip(names.features, cfg.resolutions):
        specs[n] = TensorSpec(n, F32, (1, cfg.channels(r), r, r))
    for n in [names.z, *names.noise]:
        specs[f"grad_{n}"] = TensorSpec(f"grad_{n}", F32, specs[n].shape)
    return specs


def _random_inputs(g: ConditionalGenerator, mask: torch.Tensor, rng: np.random.Generator):
    """Fresh inputs: a condition of N(0, 1) maps inside the mask, z, noise maps, an output gradient."""
    cfg = g.cfg
    R = cfg.resolution

    def n(*shape):
        return torch.from_numpy(rng.normal(size=shape).astype(np.float32))

    return (n(1, cfg.in_channels, R, R) * mask, n(1, cfg.z_dim), [n(1, *s) for s in cfg.noise_shapes],
            n(1, cfg.out_channels, R, R))


def check_generator_graphs(g: ConditionalGenerator, kind: str, mask: torch.Tensor, paths: dict[str, Path],
                           rng: np.random.Generator, n: int = 2) -> dict[str, float]:
    """Largest relative errors of the graphs at ``paths`` against torch over ``n`` fresh inputs;
    raises :class:`ExportError` above the tolerances."""
    names = graph_names(g, kind)
    sess = {k: ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]) for k, p in paths.items()}
    worst = {"encoder": 0.0, "forward": 0.0, "vjp": 0.0}

    def rel(a, b):
        b = b.detach().numpy()
        return float(np.abs(a - b).max()) / max(float(np.abs(b).max()), 1e-12)

    for _ in range(n):
        cond, z, noise, cot = _random_inputs(g, mask, rng)
        with torch.no_grad():
            feats = g.encode(cond)
            maps = g.synthesize_z(z, feats, noise, cond, mask)
        got = sess["encoder"].run(None, {"condition": cond.numpy()})
        worst["encoder"] = max(worst["encoder"], *(rel(a, b) for a, b in zip(got, feats)))
        noise_feeds = {k: v.numpy() for k, v in zip(names.noise, noise)}
        (fwd,) = sess["forward"].run(None, {names.z: z.numpy(), "condition": cond.numpy(), **noise_feeds})
        worst["forward"] = max(worst["forward"], rel(fwd, maps))
        feeds = {names.z: z.numpy(), "condition": cond.numpy(), "grad_maps": cot.numpy(), **noise_feeds,
                 **{k: np.asarray(v, np.float32) for k, v in zip(names.features, got)}}
        out = sess["vjp"].run(None, feeds)
        want = torch_vjp(g, mask, z, cond, cot, noise, feats)
        worst["vjp"] = max(worst["vjp"], *(rel(a, b) for a, b in zip(out, want)))
    for what, tol in (("encoder", FORWARD_TOLERANCE), ("forward", FORWARD_TOLERANCE), ("vjp", VJP_TOLERANCE)):
        if not worst[what] <= tol:
            raise ExportError(f"graph {names.graph(what)} differs from torch (relative error {worst[what]:.2e} > {tol})")
    return worst


def _add_fit_detail(root: Path, bundle, layout, rng: np.random.Generator) -> tuple[GraphSpec, float]:
    """Trace :data:`fv_export.detail_fit_graph.STAGE` for ``layout`` into ``root`` and check it
    against torch autograd on fresh inputs; returns its spec and the largest relative error."""
    stage = detail_fit_graph.STAGE
    a = bundle.array
    arrays = (a(Names.MEAN_SHAPE), a(Names.LM_VERTICES), a(Names.LM_BARY))
    example = {k: torch.from_numpy(v) for k, v in detail_fit_graph.realistic_inputs(layout, *arrays, rng, 64).items()}
    proto = trace_stage(stage, example)
    tmp = root / f".{stage.name}.onnx.tmp"
    finish_graph(proto, stage.name, tmp)
    sess = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
    worst = 0.0
    for _ in range(2):
        feeds = detail_fit_graph.realistic_inputs(layout, *arrays, rng, int(rng.integers(200, 2000)))
        got = sess.run(None, feeds)
        for name, g, w in zip(stage.outputs, got, autograd_reference(stage, feeds, {})):
            err = float(np.abs(g - w).max()) / max(float(np.abs(w).max()), 1e-12)
            worst = max(worst, err)
            if not err <= GRAD_TOLERANCE:
                tmp.unlink()
                raise ExportError(f"graph {stage.name}: {name} differs from torch autograd (relative error {err:.2e})")
    os.replace(tmp, root / f"{stage.name}.onnx")
    return grad_graph_spec(stage, f"{stage.name}.onnx"), worst


def add_detail_model(bundle_dir: Path | str, generator_files: dict[str, Path | str], seed: int = 0) -> dict:
    """Put the generators of ``generator_files`` (kind -> ``generator.pt``) into the bundle at
    ``bundle_dir`` (replacing a kind it has). Returns the parity errors per graph.

    Raises:
        ExportError: a generator file of the wrong kind, generators of different resolutions, a
            graph that differs from torch, or a bundle whose topology has no UVs for the maps.
    """
    bundle = load_bundle(bundle_dir)
    root, m = bundle.root, bundle.manifest
    loaded = {}
    for kind, path in generator_files.items():
        g, info = load_generator(path)
        if info["kind"] != kind:
            raise ExportError(f"{path} holds a {info['kind']} generator, not {kind}")
        loaded[kind] = (g, info)
    detail = dict(m.model.get("detail", {}))
    resolution = {g.cfg.resolution for g, _ in loaded.values()} | ({detail["resolution"]} if detail else set())
    if len(resolution) != 1:
        raise ExportError(f"the generators' resolutions differ: {sorted(resolution)}")
    R = resolution.pop()
    a = bundle.array
    layout = build_uv_layout(a(Names.MEAN_SHAPE), a(Names.TRIANGLES), a(Names.UV), a(Names.TRI_UV), R)
    mask_np = layout.mask.astype(np.uint8)
    mean_geometry = np.moveaxis(layout.unwrap(a(Names.MEAN_SHAPE)), -1, 0).astype(np.float32)
    (root / ARRAY_DIR).mkdir(exist_ok=True)
    arrays, files, graphs, errors = {}, {}, {}, {}
    for name, value, shape in ((DetailNames.MASK, mask_np, (DetailNames.UV_SIZE, DetailNames.UV_SIZE)),
                               (DetailNames.MEAN_GEOMETRY, mean_geometry, (3, DetailNames.UV_SIZE, DetailNames.UV_SIZE))):
        rel = f"{ARRAY_DIR}/{name}.npy"
        np.save(root / rel, value)
        arrays[name] = ArraySpec(rel, str(value.dtype), shape)
        files[rel] = sha256_file(root / rel)
    mask = torch.from_numpy(layout.mask.astype(np.float32))[None, None]
    rng = np.random.default_rng(seed)
    generators = dict(detail.get("generators", {}))
    for kind, (g, info) in loaded.items():
        flat, table = weight_table(g)
        rel = f"{ARRAY_DIR}/{DetailNames.weights(kind)}.npy"
        np.save(root / rel, flat)
        arrays[DetailNames.weights(kind)] = ArraySpec(rel, F32, (flat.size,))
        files[rel] = sha256_file(root / rel)
        specs = _tensor_specs(g, kind)
        tmp = {}
        for name, (proto, ins, outs) in trace_generator_graphs(g, kind, layout.mask).items():
            weights_to_external(proto, table, rel, root / rel)
            tmp[name] = root / f".{name}.onnx.tmp"
            finish_graph(proto, name, tmp[name])
            role = "vjp" if name.endswith("_vjp") else "forward"
            graphs[name] = GraphSpec(f"{name}.onnx", role, tuple(specs[i] for i in ins), tuple(specs[o] for o in outs))
        try:
            errors.update({f"{kind}_{k}": v for k, v in check_generator_graphs(
                g, kind, mask, {w: tmp[DetailNames.graph(kind, w)] for w in ("encoder", "forward", "vjp")}, rng).items()})
        except ExportError:
            for t in tmp.values():
                t.unlink(missing_ok=True)
            raise
        for name, t in tmp.items():
            os.replace(t, root / f"{name}.onnx")
            files[f"{name}.onnx"] = sha256_file(root / f"{name}.onnx")
        cfg = g.cfg
        generators[kind] = {"z_dim": cfg.z_dim, "in_channels": cfg.in_channels, "out_channels": cfg.out_channels,
                            "noise_shapes": [list(s) for s in cfg.noise_shapes],
                            "feature_shapes": [[cfg.channels(r), r, r] for r in cfg.resolutions],
                            "net": cfg.to_dict(), "meta": info["meta"]}
        detail["map_units"] = info["maps"]
    dims = {**m.dims, DetailNames.UV_SIZE: R, "n_texels": layout.n_texels, "n_grid_triangles": len(layout.triangles)}
    if Names.LM_VERTICES in m.arrays:  # phases 2 and 3 fit to landmarks: only with an embedding
        spec, errors[detail_fit_graph.NAME] = _add_fit_detail(root, bundle, layout, rng)
        graphs[detail_fit_graph.NAME] = spec
        files[spec.file] = sha256_file(root / spec.file)
    detail.update(resolution=R, generators=generators)
    model = {**m.model, "detail": detail}
    manifest = Manifest(CONTRACT_VERSION, model, dims, {**m.arrays, **arrays},
                        {**m.graphs, **graphs}, {**m.files, **files}, m.licences,
                        {**m.provenance, "detail_model": {"errors": errors, "versions": export_versions()}})
    write_text_atomic(root / MANIFEST_NAME, manifest.to_json())
    load_bundle(root).check_graphs()
    log.info("added the %s generator(s) to %s (R = %d; parity %s)", ", ".join(loaded), root, R,
             ", ".join(f"{k} {v:.1e}" for k, v in errors.items()))
    return errors


def generator_from_bundle(bundle, kind: str) -> ConditionalGenerator:
    """The ``kind`` generator of a bundle as a torch module (eval mode), rebuilt from the
    manifest's network settings and the flat weight array (:func:`~fv_export.detail_graphs.weight_table`'s
    order): the torch reference of the bundle's graphs."""
    from .detail_networks import NetConfig

    spec = bundle.manifest.model["detail"]["generators"][kind]
    g = ConditionalGenerator(NetConfig(**spec["net"]))
    flat = np.asarray(bundle.array(DetailNames.weights(kind)))
    _, table = weight_table(g)
    state = {name: torch.from_numpy(flat[off:off + int(np.prod(shape))].reshape(shape).copy())
             for name, (off, shape) in table.items()}
    g.load_state_dict(state)
    return g.eval().requires_grad_(False)
