"""The detail model part of a bundle (contract 1.2): ``fv-export detail`` puts one or both
trained generators (``generator.pt`` of ``fv-train detail`` / ``exp``) into an existing bundle.

Per generator: its flat weight array, and its ``encoder``, ``forward`` and ``vjp`` graphs
(:mod:`fv_export.detail_graphs`), each checked against torch on fresh random inputs before the
manifest names it (forward outputs to :data:`~fv_export.detail_graphs.FORWARD_TOLERANCE`, the
vector-Jacobian products against autograd to :data:`~fv_export.detail_graphs.VJP_TOLERANCE`
on at least half of them, relative: see :data:`~fv_export.detail_graphs.VJP_QUANTILE` for the
kinks of the leaky ReLUs). Shared by both: the UV mask and the mean face's geometry map at the
generators' resolution, computed from the bundle's own topology (:mod:`fv_runtime.uv_maps`), and, for a
bundle with a landmark embedding, the ``fit_detail`` gradient graph of fitting phases 2 and 3
(:mod:`fv_export.detail_fit_graph`), checked against torch autograd, and per generator the fused
step graph ``g_<kind>_step`` of contract 1.5 (:mod:`fv_export.detail_step_graphs`;
:func:`add_step_graphs` adds it alone to a bundle exported before). Everything is built and
checked in a scratch folder beside the bundle, then moved in, the manifest last: a failed export
leaves the bundle as it was.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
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
from fv_runtime.uv_maps import UVMapError, bundle_layout

from . import detail_fit_graph
from .detail_graphs import (
    FORWARD_TOLERANCE,
    VJP_INPUTS,
    VJP_QUANTILE,
    VJP_TOLERANCE,
    graph_names,
    torch_vjp,
    trace_generator_graphs,
    weight_table,
    weights_to_external,
)
from .detail_networks import ConditionalGenerator, load_generator
from .detail_step_graphs import build_step_graph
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
                           rng: np.random.Generator, n: int = VJP_INPUTS) -> dict[str, float]:
    """Relative errors of the graphs at ``paths`` against torch over ``n`` fresh inputs: the
    largest of the encoder's and the forward's; for the VJP (at kinks, see
    :data:`~fv_export.detail_graphs.VJP_QUANTILE`) ``vjp``, the error that half the inputs are
    within, and ``vjp_max``, the largest element's (reported, not checked). Raises
    :class:`ExportError` above the tolerances."""
    names = graph_names(g, kind)
    sess = {k: ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]) for k, p in paths.items()}
    worst = {"encoder": 0.0, "forward": 0.0, "vjp_max": 0.0}
    vjp = []

    def rel(a, b, quantile=1.0):
        b = b.detach().numpy()
        return float(np.quantile(np.abs(a - b), quantile)) / max(float(np.abs(b).max()), 1e-12)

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
        vjp.append(max(rel(a, b, VJP_QUANTILE) for a, b in zip(out, want)))
        worst["vjp_max"] = max(worst["vjp_max"], *(rel(a, b) for a, b in zip(out, want)))
    worst["vjp"] = sorted(vjp)[(len(vjp) - 1) // 2]  # half the inputs are within it
    for what, tol in (("encoder", FORWARD_TOLERANCE), ("forward", FORWARD_TOLERANCE), ("vjp", VJP_TOLERANCE)):
        if not worst[what] <= tol:
            per_input = f"; per input {', '.join(f'{e:.1e}' for e in vjp)}" if what == "vjp" else ""
            raise ExportError(f"graph {names.graph(what)} differs from torch (relative error {worst[what]:.2e} > "
                              f"{tol}{per_input})")
    return worst


def _fit_arrays(bundle) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mean shape and the landmark embedding: what the fitting graphs' random inputs need."""
    a = bundle.array
    return a(Names.MEAN_SHAPE), a(Names.LM_VERTICES), a(Names.LM_BARY)


def _add_fit_detail(folder: Path, bundle, layout, rng: np.random.Generator) -> tuple[GraphSpec, float]:
    """Trace :data:`fv_export.detail_fit_graph.STAGE` for ``layout`` into ``folder`` and check it
    against torch autograd on fresh inputs; returns its spec and the largest relative error."""
    stage = detail_fit_graph.STAGE
    arrays = _fit_arrays(bundle)
    example = {k: torch.from_numpy(v) for k, v in detail_fit_graph.realistic_inputs(layout, *arrays, rng, 64).items()}
    path = folder / f"{stage.name}.onnx"
    finish_graph(trace_stage(stage, example), stage.name, path)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    worst = 0.0
    for _ in range(2):
        feeds = detail_fit_graph.realistic_inputs(layout, *arrays, rng, int(rng.integers(200, 2000)))
        got = sess.run(None, feeds)
        for name, g, w in zip(stage.outputs, got, autograd_reference(stage, feeds, {})):
            err = float(np.abs(g - w).max()) / max(float(np.abs(w).max()), 1e-12)
            worst = max(worst, err)
            if not err <= GRAD_TOLERANCE:
                raise ExportError(f"graph {stage.name}: {name} differs from torch autograd (relative error {err:.2e})")
    return grad_graph_spec(stage, f"{stage.name}.onnx"), worst


def _check_generators(loaded: dict, detail: dict, n_texels_of) -> int:
    """The resolution the generators of ``loaded`` (kind -> (generator, info)) and those already
    in the bundle (``detail``) share; raises :class:`ExportError` for a mismatch of resolution, map
    units or topology (the texel count their training data had), or for G_exp without G_detail."""
    if "detail" not in loaded and "detail" not in detail.get("generators", {}):
        raise ExportError("G_exp needs G_detail: give --detail too (the bundle has no G_detail)")
    resolution = {g.cfg.resolution for g, _ in loaded.values()} | ({detail["resolution"]} if detail else set())
    if len(resolution) != 1:
        raise ExportError(f"the generators' resolutions differ: {sorted(resolution)}")
    R = resolution.pop()
    units = [info["maps"] for _, info in loaded.values()] + ([detail["map_units"]] if detail else [])
    if any(u != units[0] for u in units):
        raise ExportError(f"the generators were trained with different map units: {units}")
    for kind, (_, info) in loaded.items():
        texels = info["meta"].get("data", {}).get("texels")
        if texels is not None and texels != n_texels_of(R):
            raise ExportError(f"the {kind} generator was trained on maps of {texels} texels, this bundle's topology "
                              f"has {n_texels_of(R)} at R = {R}: another topology")
    return R


def add_detail_model(bundle_dir: Path | str, generator_files: dict[str, Path | str], seed: int = 0) -> dict:
    """Put the generators of ``generator_files`` (kind -> ``generator.pt``) into the bundle at
    ``bundle_dir`` (replacing a kind it has). Returns the parity errors per graph.

    Everything new is written and checked in a scratch folder beside the bundle; only then are
    the files moved in (renames) and the manifest replaced: a failed export leaves the bundle as
    it was.

    Raises:
        ExportError: a generator file of the wrong kind, G_exp without G_detail, generators of
            different resolutions, map units or topology, a graph that differs from torch, or a
            bundle whose topology has no UVs for the maps.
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
    if set(detail.get("generators", {})) <= set(loaded):  # every generator replaced: nothing kept to match
        detail = {}
    a = bundle.array

    def layout_at(size):
        try:
            return bundle_layout(bundle, size)
        except UVMapError as exc:
            raise ExportError(f"bundle {root}: {exc}") from None

    R = _check_generators(loaded, detail, lambda size: layout_at(size).n_texels)
    layout = layout_at(R)
    work = Path(tempfile.mkdtemp(prefix=f".{root.name}.detail.", dir=root.parent))
    try:
        (work / ARRAY_DIR).mkdir()
        arrays, new_files, graphs, errors = {}, [], {}, {}
        mean_geometry = np.moveaxis(layout.unwrap(a(Names.MEAN_SHAPE)), -1, 0).astype(np.float32)
        for name, value, shape in ((DetailNames.MASK, layout.mask.astype(np.uint8), (DetailNames.UV_SIZE,) * 2),
                                   (DetailNames.MEAN_GEOMETRY, mean_geometry, (3, DetailNames.UV_SIZE, DetailNames.UV_SIZE))):
            rel = f"{ARRAY_DIR}/{name}.npy"
            np.save(work / rel, value)
            arrays[name] = ArraySpec(rel, str(value.dtype), shape)
            new_files.append(rel)
        mask = torch.from_numpy(layout.mask.astype(np.float32))[None, None]
        rng = np.random.default_rng(seed)
        generators = dict(detail.get("generators", {}))
        for kind, (g, info) in loaded.items():
            flat, table = weight_table(g)
            rel = f"{ARRAY_DIR}/{DetailNames.weights(kind)}.npy"
            np.save(work / rel, flat)
            arrays[DetailNames.weights(kind)] = ArraySpec(rel, F32, (flat.size,))
            new_files.append(rel)
            specs = _tensor_specs(g, kind)
            paths = {}
            for name, (proto, ins, outs) in trace_generator_graphs(g, kind, layout.mask).items():
                weights_to_external(proto, table, rel, work / rel)
                finish_graph(proto, name, work / f"{name}.onnx")
                paths[name.rsplit("_", 1)[-1]] = work / f"{name}.onnx"
                new_files.append(f"{name}.onnx")
                role = "vjp" if name.endswith("_vjp") else "forward"
                graphs[name] = GraphSpec(f"{name}.onnx", role, tuple(specs[i] for i in ins), tuple(specs[o] for o in outs))
            errors.update({f"{kind}_{k}": v for k, v in check_generator_graphs(g, kind, mask, paths, rng).items()})
            if Names.LM_VERTICES in m.arrays:  # the fused step of phases 2-3 (contract 1.5)
                spec, step_errors = build_step_graph(work, g, kind, layout, mean_geometry, info["maps"]["geometry_scale"],
                                                     (rel, work / rel), _fit_arrays(bundle), specs, rng)
                graphs[DetailNames.graph(kind, "step")] = spec
                new_files.append(spec.file)
                errors.update({f"{kind}_step_{k}": v for k, v in step_errors.items()})
            cfg = g.cfg
            generators[kind] = {"z_dim": cfg.z_dim, "in_channels": cfg.in_channels, "out_channels": cfg.out_channels,
                                "noise_shapes": [list(s) for s in cfg.noise_shapes],
                                "feature_shapes": [[cfg.channels(r), r, r] for r in cfg.resolutions],
                                "net": cfg.to_dict(), "meta": info["meta"]}
            detail["map_units"] = info["maps"]
        dims = {**m.dims, DetailNames.UV_SIZE: R, "n_texels": layout.n_texels, "n_grid_triangles": len(layout.triangles)}
        if Names.LM_VERTICES in m.arrays:  # phases 2 and 3 fit to landmarks: only with an embedding
            spec, errors[detail_fit_graph.NAME] = _add_fit_detail(work, bundle, layout, rng)
            graphs[detail_fit_graph.NAME] = spec
            new_files.append(spec.file)
        files = {rel: sha256_file(work / rel) for rel in new_files}
        detail.update(resolution=R, generators=generators)
        manifest = Manifest(CONTRACT_VERSION, {**m.model, "detail": detail}, dims, {**m.arrays, **arrays},
                            {**m.graphs, **graphs}, {**m.files, **files}, m.licences,
                            {**m.provenance, "detail_model": {"errors": errors, "versions": export_versions()}})
        (root / ARRAY_DIR).mkdir(exist_ok=True)
        for rel in new_files:  # all checked: move in, then the manifest that lists them
            os.replace(work / rel, root / rel)
        write_text_atomic(root / MANIFEST_NAME, manifest.to_json())
    finally:
        shutil.rmtree(work, ignore_errors=True)
    load_bundle(root).check_graphs()
    log.info("added the %s generator(s) to %s (R = %d; parity %s)", ", ".join(loaded), root, R,
             ", ".join(f"{k} {v:.1e}" for k, v in errors.items()))
    return errors


def remove_detail_model(bundle_dir: Path | str) -> list[str]:
    """Take the detail model out of the bundle at ``bundle_dir``: ``model["detail"]``, the
    generators' graphs and weights, the UV mask and mean geometry map, ``fit_detail``, their
    dims and provenance. The manifest is replaced first, then the files it no longer names are
    deleted (a crash in between leaves unlisted files, never a manifest naming missing ones).
    Returns the files deleted; a bundle without a detail model is left as it was.
    """
    bundle = load_bundle(bundle_dir)
    root, m = bundle.root, bundle.manifest
    if "detail" not in m.model:
        return []
    graph_names_ = {DetailNames.graph(k, w) for k in DetailNames.KINDS for w in ("encoder", "forward", "vjp", "step")}
    graph_names_.add(detail_fit_graph.NAME)
    array_names = {DetailNames.MASK, DetailNames.MEAN_GEOMETRY, *(DetailNames.weights(k) for k in DetailNames.KINDS)}
    gone = sorted({g.file for n, g in m.graphs.items() if n in graph_names_}
                  | {a.file for n, a in m.arrays.items() if n in array_names})
    manifest = Manifest(m.contract_version, {k: v for k, v in m.model.items() if k != "detail"},
                        {k: v for k, v in m.dims.items() if k not in (DetailNames.UV_SIZE, "n_texels", "n_grid_triangles")},
                        {n: a for n, a in m.arrays.items() if n not in array_names},
                        {n: g for n, g in m.graphs.items() if n not in graph_names_},
                        {f: h for f, h in m.files.items() if f not in gone}, m.licences,
                        {k: v for k, v in m.provenance.items() if k != "detail_model"})
    write_text_atomic(root / MANIFEST_NAME, manifest.to_json())
    for rel in gone:
        (root / rel).unlink(missing_ok=True)
    load_bundle(root).check_graphs()
    return gone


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


def add_step_graphs(bundle_dir: Path | str, seed: int = 0) -> dict:
    """Put the fused step graphs of phases 2 and 3 (``g_<kind>_step``, contract 1.5:
    :mod:`fv_export.detail_step_graphs`) into a bundle that has a detail model and a landmark
    embedding, traced from the generators' weights in the bundle (its other files are left as
    they are; the manifest gains the graphs and says contract 1.5). Returns the parity errors.

    Raises:
        ExportError: the bundle has no detail model or no landmark embedding, or a graph differs
            from torch autograd (the bundle is then left as it was).
    """
    bundle = load_bundle(bundle_dir)
    root, m = bundle.root, bundle.manifest
    detail = m.model.get("detail", {})
    if not detail.get("generators"):
        raise ExportError(f"bundle {root} has no detail model (fv-export detail --detail ... first)")
    if Names.LM_VERTICES not in m.arrays:
        raise ExportError(f"bundle {root} has no landmark embedding: phases 2-3 do not fit without one")
    layout = bundle_layout(bundle, int(detail["resolution"]))
    mean_geometry = np.asarray(bundle.array(DetailNames.MEAN_GEOMETRY), np.float32)
    rng = np.random.default_rng(seed)
    work = Path(tempfile.mkdtemp(prefix=f".{root.name}.steps.", dir=root.parent))
    try:
        graphs, errors = {}, {}
        for kind in detail["generators"]:
            g = generator_from_bundle(bundle, kind)
            rel = m.arrays[DetailNames.weights(kind)].file
            (work / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(root / rel, work / rel)  # the graph's external data while it is checked here
            spec, step_errors = build_step_graph(work, g, kind, layout, mean_geometry,
                                                 float(detail["map_units"]["geometry_scale"]), (rel, work / rel),
                                                 _fit_arrays(bundle), _tensor_specs(g, kind), rng)
            graphs[DetailNames.graph(kind, "step")] = spec
            errors.update({f"{kind}_step_{k}": v for k, v in step_errors.items()})
        files = {spec.file: sha256_file(work / spec.file) for spec in graphs.values()}
        prov = dict(m.provenance.get("detail_model", {}))
        prov["step_graphs"] = {"errors": errors, "versions": export_versions()}
        manifest = Manifest(CONTRACT_VERSION, m.model, m.dims, m.arrays, {**m.graphs, **graphs}, {**m.files, **files},
                            m.licences, {**m.provenance, "detail_model": prov})
        for spec in graphs.values():
            os.replace(work / spec.file, root / spec.file)
        write_text_atomic(root / MANIFEST_NAME, manifest.to_json())
    finally:
        shutil.rmtree(work, ignore_errors=True)
    load_bundle(root).check_graphs()
    log.info("added the step graphs %s to %s (parity %s)", ", ".join(graphs), root,
             ", ".join(f"{k} {v:.1e}" for k, v in errors.items()))
    return errors
