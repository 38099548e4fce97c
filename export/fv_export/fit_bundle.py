"""The fitting part of a bundle (contract 1.1): landmark embedding arrays, the two gradient
graphs, and the converted MediaPipe detector and landmark models with their licence.

:func:`write_fit_assets` runs inside :func:`fv_export.bundle_writer.write_base_bundle`'s staging
directory; :func:`check_grad_parity` compares each gradient graph with torch autograd at a
realistic point before the bundle is moved into place.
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
from fv_runtime.contract import MANIFEST_NAME, META_CONTRACT_VERSION, CONTRACT_VERSION, GraphSpec, Names, TensorSpec

from . import fit_losses as fl
from .grad_graphs import STAGES, Stage, inputs_to_external, trace_stage
from .onnx_graphs import ExportError, amend_manifest, export_versions, finish_graph
from .tflite_to_onnx import convert_tflite

log = logging.getLogger(__name__)

GRAD_TOLERANCE = 1e-4
MEDIAPIPE_LICENCE = "LICENSE.mediapipe.txt"
MEDIAPIPE_MODELS = {
    Names.FACE_DETECTOR: "face_detection_short_range.tflite",
    Names.FACE_LANDMARKS: "face_landmark.tflite",
}
#: array name -> (stored dtype, symbolic shape) of the landmark embedding
EMBEDDING_LAYOUT = {
    Names.LM_VERTICES: ("int32", ("n_landmarks", 3)),
    Names.LM_BARY: ("float32", ("n_landmarks", 3)),
    Names.LM_WEIGHT: ("float32", ("n_landmarks",)),
    Names.LM_DEPTH_OFFSET: ("float32", ("n_landmarks",)),
}
#: the default pinhole camera, recorded in the manifest: f = focal_factor * max(width, height)
DEFAULT_FOCAL_FACTOR = 2.0

F32, I32 = "float32", "int32"
# graph input -> (dtype, symbolic shape); scalars are loss weights
_TENSORS = {
    "shape": (F32, ("n_shape",)), "exp": (F32, ("n_exp",)), "tex": (F32, ("n_tex",)),
    "pose": (F32, (6,)), "light": (F32, (27,)),
    "pixel_xy": (F32, ("n_pixels", 2)), "pixel_tri": (I32, ("n_pixels",)), "pixel_rgb": (F32, ("n_pixels", 3)),
    "pixel_weight": (F32, ("n_pixels",)), "lm_target": (F32, ("n_landmarks", 2)), "lm_weight": (F32, ("n_landmarks",)),
    "lm_depth": (F32, ("n_landmarks",)),
    "camera": (F32, (3,)), "loss": (F32, ()), "rendered": (F32, ("n_pixels", 3)),
    "landmarks_2d": (F32, ("n_landmarks", 2)),
    # fit_detail (fv_export.detail_fit_graph): the UV-grid mesh of the detail model
    "texel_positions": (F32, ("n_texels", 3)), "texel_albedo": (F32, ("n_texels", 3)),
    "grid_triangles": (I32, ("n_grid_triangles", 3)), "lm_grid_vertices": (I32, ("n_landmarks", 3)),
    "lm_grid_bary": (F32, ("n_landmarks", 3)),
}


def tensor_spec(name: str) -> TensorSpec:
    """The manifest spec of a gradient-graph input or output (``w_*`` are float32 scalars,
    ``grad_p`` is shaped like ``p``)."""
    key = name.removeprefix("grad_")
    dtype, shape = _TENSORS.get(key, (F32, ()))
    return TensorSpec(name, dtype, shape)


def grad_graph_spec(stage: Stage, file: str) -> GraphSpec:
    return GraphSpec(file=file, role="grad",
                     inputs=tuple(tensor_spec(n) for n in stage.params + stage.data),
                     outputs=tuple(tensor_spec(n) for n in stage.outputs))


def realistic_inputs(stage: Stage, arrays: dict[str, np.ndarray], rng: np.random.Generator,
                     n_pixels: int = 500) -> dict[str, np.ndarray]:
    """Per-call inputs of ``stage``: a random face (coefficients N(0, 0.5^2)) seen from about
    the front at 60 units, pixels at random points of random triangles that cover at least a pixel
    (as a rasterizer gives), random targets. Used to trace the graphs and to check them against autograd."""
    dims = {k: len(arrays[std]) for k, (_, std, _) in Names.COEFFICIENTS.items()}
    verts = arrays[Names.MEAN_SHAPE].astype(np.float64)
    centre = verts.mean(0)
    pose = np.array([*rng.normal(0, 0.1, 3), -centre[0], -centre[1], -centre[2] - 60.0], np.float32)
    camera = np.array([1000.0, 256.0, 256.0], np.float32)
    shape, exp = rng.normal(0, 0.5, dims["shape"]), rng.normal(0, 0.5, dims["exp"])
    t = {k: torch.from_numpy(np.asarray(v)) for k, v in arrays.items()}
    with torch.no_grad():
        verts = fl.face_vertices(torch.tensor(shape, dtype=torch.float32), torch.tensor(exp, dtype=torch.float32),
                                 *(t[k] for k in ("mean_shape", "shape_basis", "shape_std", "exp_basis", "exp_std")))
        screen, _ = fl.camera_to_screen(fl.model_to_camera(verts, torch.from_numpy(pose)), torch.from_numpy(camera))
    tris = arrays[Names.TRIANGLES]
    corners = screen.numpy()[tris]  # [t, 3, 2]
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    # a rasterizer only reports triangles that cover pixel centres: leave out edge-on slivers
    candidates = np.flatnonzero(area >= min(1.0, float(np.median(area))))
    tri = candidates[rng.integers(0, len(candidates), n_pixels)]
    xy = (corners[tri] * rng.dirichlet([3, 3, 3], n_pixels)[..., None]).sum(1)
    light = np.zeros(27, np.float32)
    light[[0, 9, 18]] = 0.8
    light += rng.normal(0, 0.05, 27).astype(np.float32)
    n_lms = len(arrays[Names.LM_WEIGHT])
    f32 = np.float32
    values = {
        "shape": shape, "exp": exp, "tex": rng.normal(0, 0.5, dims["tex"]), "pose": pose, "light": light,
        "pixel_xy": xy, "pixel_tri": tri.astype(np.int32), "pixel_rgb": rng.uniform(0, 1, (n_pixels, 3)),
        "pixel_weight": rng.uniform(0.5, 1, n_pixels), "lm_target": rng.uniform(150, 350, (n_lms, 2)),
        "lm_weight": rng.uniform(0.2, 1, n_lms), "lm_depth": rng.normal(0, 20, n_lms), "camera": camera,
        "w_photo": 1.0, "w_lms": rng.uniform(0.5, 2), "w_depth": rng.uniform(0.1, 1), "w_shape": 0.01, "w_exp": 0.02,
        "w_tex": 0.03,
    }
    out = {}
    for name in stage.params + stage.data:
        v = np.asarray(values[name])
        out[name] = v.astype(np.int32) if v.dtype.kind == "i" else v.astype(f32)
    return out


def autograd_reference(stage: Stage, feeds: dict[str, np.ndarray], arrays: dict[str, np.ndarray]) -> list[np.ndarray]:
    """``[loss, *grads]`` of ``stage`` through plain torch autograd (float32)."""
    t = {k: torch.from_numpy(np.asarray(v)) for k, v in {**feeds, **{a: arrays[a] for a in stage.arrays}}.items()}
    params = [t[p].clone().requires_grad_(True) for p in stage.params]
    loss, _ = stage.loss(*params, *(t[k] for k in stage.data + stage.arrays))
    grads = torch.autograd.grad(loss, params)
    return [loss.detach().numpy()] + [g.numpy() for g in grads]


def check_grad_parity(path: Path, stage: Stage, arrays: dict[str, np.ndarray], rng: np.random.Generator,
                      n: int = 2) -> float:
    """Largest relative error of the graph at ``path`` against autograd over ``n`` random
    points (``arrays``: every bundle array by name); raises :class:`ExportError` above :data:`GRAD_TOLERANCE`."""
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    worst = 0.0
    for _ in range(n):
        feeds = realistic_inputs(stage, arrays, rng)
        got = sess.run(None, feeds)
        for name, g, w in zip(stage.outputs, got, autograd_reference(stage, feeds, arrays)):
            err = float(np.abs(g - w).max()) / max(float(np.abs(w).max()), 1e-12)
            worst = max(worst, err)
            if not err <= GRAD_TOLERANCE:
                raise ExportError(f"graph {stage.name}: {name} differs from torch autograd (relative error {err:.2e})")
    return worst


def write_grad_graphs(stage_dir: Path, array_files: dict[str, str], rng: np.random.Generator,
                      prefix: str = "") -> dict[str, GraphSpec]:
    """Trace every stage of :data:`~fv_export.grad_graphs.STAGES` into ``stage_dir`` (files
    ``{prefix}{graph}.onnx``) with its constant arrays as external data in the bundle's ``.npy``
    files (``array_files``: array name -> path relative to the bundle). Returns graph name -> spec."""
    arrays = {name: np.load(stage_dir / f, allow_pickle=False) for name, f in array_files.items()}
    specs = {}
    for name, stage in STAGES.items():
        example = {k: torch.from_numpy(v) for k, v in {**realistic_inputs(stage, arrays, rng, 64),
                                                        **{a: arrays[a] for a in stage.arrays}}.items()}
        proto = trace_stage(stage, example)
        inputs_to_external(proto, {a: (array_files[a], stage_dir / array_files[a]) for a in stage.arrays})
        file = f"{prefix}{name}.onnx"
        finish_graph(proto, name, stage_dir / file)
        err = check_grad_parity(stage_dir / file, stage, arrays, rng)
        log.info("graph %s: loss and gradients match torch autograd to %.1e", name, err)
        specs[name] = grad_graph_spec(stage, file)
    return specs


SCRATCH_PREFIX = ".retrace."  # graphs being traced again, next to the bundle's own


def retrace_grad_graphs(bundle_dir: Path | str, seed: int = 0) -> list[str]:
    """Trace the gradient graphs of an existing bundle again with this exporter's losses (same
    inputs and outputs, so any runtime of the same contract runs them) and put them in place
    of the old ones: for bundles written before a change to :mod:`fv_export.fit_losses`.

    The new graphs are traced next to the old ones under scratch names
    (:data:`SCRATCH_PREFIX`) and checked against torch autograd (:func:`check_grad_parity`);
    only then are they renamed over the old files, right before the new manifest (file
    sha256s) is renamed over the old one. A run interrupted while tracing leaves scratch files,
    which the next run removes first.

    Returns the names of the graphs written.

    Raises:
        ExportError: the bundle has no fitting part (no landmark embedding), or a traced graph
            differs from autograd.
    """
    root = Path(bundle_dir)
    if root.is_dir():
        for left in root.glob(f"{SCRATCH_PREFIX}*"):  # an interrupted earlier run
            left.unlink()
    bundle = load_bundle(root)
    m = bundle.manifest
    missing = [name for name in STAGES if name not in m.graphs]
    if missing:
        raise ExportError(f"{root} lacks the gradient graphs {', '.join(missing)}: a bundle without a landmark "
                          "embedding has none to trace again")
    array_files = {name: spec.file for name, spec in m.arrays.items()}
    try:
        scratch = write_grad_graphs(root, array_files, np.random.default_rng(seed), prefix=SCRATCH_PREFIX)
        specs = {name: grad_graph_spec(STAGES[name], spec.file.removeprefix(SCRATCH_PREFIX))
                 for name, spec in scratch.items()}
        digests = {specs[name].file: sha256_file(root / spec.file) for name, spec in scratch.items()}
        manifest = amend_manifest(m, specs, digests, {"grad_graphs_retraced_with": export_versions()})
        for name, spec in specs.items():
            os.replace(root / scratch[name].file, root / spec.file)
        write_text_atomic(root / MANIFEST_NAME, manifest.to_json())
    finally:
        for left in root.glob(f"{SCRATCH_PREFIX}*"):
            left.unlink()
    load_bundle(root).check_graphs()
    return sorted(specs)


def write_detection_graphs(stage_dir: Path, mediapipe_dir: Path) -> dict[str, GraphSpec]:
    """Convert the MediaPipe models into ``stage_dir`` and copy their Apache-2.0 licence
    (``LICENSE`` of ``mediapipe_dir``) to :data:`MEDIAPIPE_LICENCE`. Returns graph name -> spec."""
    licence = mediapipe_dir / "LICENSE"
    if not licence.is_file():
        raise ExportError(f"{mediapipe_dir} has no LICENSE: the MediaPipe models ship only with their licence")
    (stage_dir / MEDIAPIPE_LICENCE).write_text(licence.read_text(encoding="utf-8"), encoding="utf-8")
    specs = {}
    for name, source in MEDIAPIPE_MODELS.items():
        src = mediapipe_dir / source
        if not src.is_file():
            raise ExportError(f"{src} does not exist")
        out = convert_tflite(src, stage_dir / f"{name}.onnx", name,
                             {META_CONTRACT_VERSION: CONTRACT_VERSION, "fv.source": source})
        specs[name] = GraphSpec(
            file=f"{name}.onnx", role="forward",
            inputs=tuple(TensorSpec(n, F32, s) for n, s in zip(out.input_names, out.input_shapes)),
            outputs=tuple(TensorSpec(n, F32, s) for n, s in zip(out.output_names, out.output_shapes)),
        )
    return specs
