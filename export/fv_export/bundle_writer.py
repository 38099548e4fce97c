"""Writing a bundle (docs/design.md §3): arrays, the forward graph, licences, manifest, and where the
model has a landmark embedding, the fitting graphs (:mod:`fv_export.fit_bundle`).

The bundle is assembled in a staging directory and moved into place only after the runtime
has loaded it and its ONNX forward graph has matched the numpy evaluation of the same arrays;
a failed export leaves nothing behind.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from fv_runtime.atomic import staged_directory
from fv_runtime.bundle import sha256_file
from fv_runtime.contract import CONTRACT_VERSION, MANIFEST_NAME, ArraySpec, GraphSpec, Manifest, Names, TensorSpec
from fv_runtime.model import FaceModel

from .base_graphs import BASE_ARRAYS, BaseForward
from .base_model_file import BaseModelArrays
from .fit_bundle import DEFAULT_FOCAL_FACTOR, EMBEDDING_LAYOUT, write_detection_graphs, write_grad_graphs
from .onnx_graphs import ExportError, export_module, export_versions, finish_graph, link_arrays

log = logging.getLogger(__name__)

PARITY_TOLERANCE = 1e-5
ARRAY_DIR = "arrays"
FORWARD_FILE = "base_forward.onnx"

# array name -> (stored dtype, symbolic shape); landmarks_68 only where the model has them
ARRAY_LAYOUT = {
    Names.MEAN_SHAPE: ("float32", ("n_vertices", 3)),
    Names.SHAPE_BASIS: ("float16", ("n_shape", "n_coords")),
    Names.SHAPE_STD: ("float32", ("n_shape",)),
    Names.EXP_BASIS: ("float16", ("n_exp", "n_coords")),
    Names.EXP_STD: ("float32", ("n_exp",)),
    Names.MEAN_TEX: ("float32", ("n_vertices", 3)),
    Names.TEX_BASIS: ("float16", ("n_tex", "n_coords")),
    Names.TEX_STD: ("float32", ("n_tex",)),
    Names.TRIANGLES: ("int32", ("n_triangles", 3)),
    Names.UV: ("float32", ("n_uv", 2)),
    Names.TRI_UV: ("int32", ("n_triangles", 3)),
    Names.LANDMARKS_68: ("int32", (68,)),
}


def array_layout(model: BaseModelArrays) -> dict[str, tuple[str, tuple]]:
    """The arrays the bundle of ``model`` stores: :data:`ARRAY_LAYOUT`, less ``landmarks_68``
    where the model has none (a FaceVerse v3 import), plus the embedding's where it has one."""
    layout = {n: spec for n, spec in ARRAY_LAYOUT.items() if n != Names.LANDMARKS_68 or model.has_landmarks_68}
    return layout | (EMBEDDING_LAYOUT if model.has_embedding else {})


def relative_error(a: np.ndarray, b: np.ndarray) -> float:
    """``max|a - b| / max|b|`` (0 when both are zero)."""
    scale = float(np.abs(b).max())
    return float(np.abs(a - b).max()) / scale if scale > 0 else float(np.abs(a).max())


def _dims(model: BaseModelArrays) -> dict[str, int]:
    d = model.dims()
    extra = {"n_landmarks": int(model.lm_weight.shape[0])} if model.has_embedding else {}
    return extra | {
        "n_vertices": model.n_vertices,
        "n_coords": 3 * model.n_vertices,
        "n_triangles": int(model.triangles.shape[0]),
        "n_uv": int(model.uv.shape[0]),
        "n_shape": d["shape"],
        "n_exp": d["exp"],
        "n_tex": d["tex"],
    }


def _storage_error(model: BaseModelArrays, stored: dict[str, np.ndarray], rng: np.random.Generator) -> dict:
    """Largest vertex and colour deviation that float16 storage of the bases causes over 16
    random unit-variance faces (vertices in the model's units)."""
    worst = {"shape": 0.0, "exp": 0.0, "tex": 0.0}
    for _ in range(16):
        for name in worst:
            basis, std, _ = Names.COEFFICIENTS[name]
            c = rng.standard_normal(len(stored[std])).astype(np.float32) * stored[std]
            exact = c @ getattr(model, basis)
            approx = c @ stored[basis].astype(np.float32)
            worst[name] = max(worst[name], float(np.abs(exact - approx).max()))
    return {"bases_dtype": "float16", "max_abs_error": worst}


def write_base_bundle(model: BaseModelArrays, out_dir: Path | str, seed: int = 0,
                      mediapipe_dir: Path | str | None = None) -> Path:
    """Write the bundle of ``model`` to ``out_dir`` (replaced only when complete) and return it.

    With a landmark embedding in ``model`` the bundle gets the gradient graphs; with
    ``mediapipe_dir`` (the folder of the MediaPipe ``.tflite`` models and their ``LICENSE``)
    also the face detector and landmark model that ``fv-runtime fit`` needs. Without 68-point
    landmarks in ``model`` (``landmarks_68`` is ``None``) the bundle has no ``landmarks_68``.
    """
    out_dir = Path(out_dir)
    if mediapipe_dir is not None and not model.has_embedding:
        raise ExportError("the model has no landmark embedding (run fv-train embed): detection models "
                          "without fitting graphs are of no use")
    licence_files = dict(model.meta.get("licence_files", {}))
    if not licence_files:
        raise ExportError("the model carries no licence notice of its data (meta['licence_files'])")
    dims = _dims(model)
    with staged_directory(out_dir) as stage:
        (stage / ARRAY_DIR).mkdir()
        stored = {}
        layout = array_layout(model)
        for name, (dtype, _) in layout.items():
            arr = np.ascontiguousarray(getattr(model, name).astype(dtype))
            if not np.isfinite(arr.astype(np.float64)).all():
                raise ExportError(f"array {name} has non-finite values in {dtype}")
            np.save(stage / ARRAY_DIR / f"{name}.npy", arr, allow_pickle=False)
            stored[name] = arr
        for fname, text in sorted(licence_files.items()):
            (stage / fname).write_text(text, encoding="utf-8")

        d = model.dims()
        example = tuple(torch.zeros(d[k]) for k in ("shape", "exp", "tex"))
        proto = export_module(BaseForward(stored), example, ["shape", "exp", "tex"], ["vertices", "colours"])
        link_arrays(proto, {n: (f"{ARRAY_DIR}/{n}.npy", stage / ARRAY_DIR / f"{n}.npy") for n in BASE_ARRAYS})
        finish_graph(proto, Names.BASE_FORWARD, stage / FORWARD_FILE)

        graphs = {}
        rng = np.random.default_rng(seed + 2)
        if model.has_embedding:
            graphs.update(write_grad_graphs(stage, {n: f"{ARRAY_DIR}/{n}.npy" for n in layout}, rng))
        if mediapipe_dir is not None:
            graphs.update(write_detection_graphs(stage, Path(mediapipe_dir)))
        licences = sorted(licence_files) + sorted(f.name for f in stage.glob("LICENSE.*") if f.name not in licence_files)

        f32 = "float32"
        graph = GraphSpec(
            file=FORWARD_FILE,
            role="forward",
            inputs=(TensorSpec("shape", f32, ("n_shape",)), TensorSpec("exp", f32, ("n_exp",)),
                    TensorSpec("tex", f32, ("n_tex",))),
            outputs=(TensorSpec("vertices", f32, ("n_vertices", 3)), TensorSpec("colours", f32, ("n_vertices", 3))),
        )
        provenance = {k: v for k, v in model.meta.items() if k not in ("licence_files", "name", "units")}
        provenance["storage"] = _storage_error(model, stored, np.random.default_rng(seed))
        provenance["exported_with"] = export_versions()
        files = sorted(p.relative_to(stage).as_posix() for p in stage.rglob("*") if p.is_file())
        manifest = Manifest(
            contract_version=CONTRACT_VERSION,
            model={
                "name": model.meta.get("name", "fv-base"),
                "units": model.meta.get("units", "cm"),
                "colour_space": "sRGB, nominally [0, 1]",
                "coefficients": "unit variance: N(0, 1) coefficients give plausible faces",
                "axes": "x to the face's left, y up, z out of the face (towards the viewer)",
                **({"landmarks_68": "Multi-PIE 68-point order"} if model.has_landmarks_68 else {}),
                "camera": {"projection": "pinhole, looking down -z, y up", "focal_factor": DEFAULT_FOCAL_FACTOR,
                           "focal": "f = focal_factor * max(width, height) pixels unless the user gives one"},
                **({"landmarks": "MediaPipe face mesh, 468 points"} if model.has_embedding else {}),
            },
            dims=dims,
            arrays={n: ArraySpec(f"{ARRAY_DIR}/{n}.npy", dt, shape) for n, (dt, shape) in layout.items()},
            graphs={Names.BASE_FORWARD: graph, **graphs},
            files={f: sha256_file(stage / f) for f in files},
            licences=tuple(licences),
            provenance=provenance,
        )
        (stage / MANIFEST_NAME).write_text(manifest.to_json(), encoding="utf-8")
        err = check_parity(stage, model, np.random.default_rng(seed + 1))
        log.info("parity onnx vs numpy: relative error %.2e (tolerance %.0e)", err, PARITY_TOLERANCE)
    return out_dir


def check_parity(bundle_dir: Path, model: BaseModelArrays, rng: np.random.Generator, n: int = 8) -> float:
    """Largest relative error between the ONNX and numpy evaluations over ``n`` random faces;
    raises :class:`ExportError` above :data:`PARITY_TOLERANCE`."""
    face_model = FaceModel.load(bundle_dir)
    face_model.bundle.check_graphs()
    worst = 0.0
    for _ in range(n):
        coeffs = face_model.random_coefficients(rng, 2.0)
        a = face_model.evaluate(**coeffs, engine="onnx")
        b = face_model.evaluate(**coeffs, engine="numpy")
        worst = max(worst, relative_error(a.vertices, b.vertices), relative_error(a.colours, b.colours))
    if worst > PARITY_TOLERANCE:
        raise ExportError(f"ONNX forward differs from the numpy model: relative error {worst:.2e}")
    return worst
