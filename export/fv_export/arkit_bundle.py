"""The ARKit readout part of a bundle (contract 1.3; docs/arkit.md): ``fv-export arkit --bundle
DIR --prior ICT_DIR`` maps the ICT FaceKit expression blendshapes, which carry ARKit's names, onto
ARKit's 52 and stores their vertex offsets (float16, like the bases).

ICT -> ARKit: ``name_L`` / ``name_R`` become ``nameLeft`` / ``nameRight`` (``_L`` is the
subject's own left, +x in the model frame, as ARKit's ``Left``); ARKit's one-piece
``browInnerUp`` and ``cheekPuff`` are the sum of ICT's two halves; ICT's ``cheekRaiser_L/_R``
(FACS AU 6) and ``PupilDilate_L/_R`` (the eyeballs, outside the face area) have no ARKit
counterpart and are left out; ARKit's ``tongueOut`` has no ICT shape and gets a zero row (its
weight is always 0).

The offsets are ICT's, on the ICT neutral face (the default model's mean face to 0.17 mm RMS).
The runtime (:mod:`fv_runtime.arkit`) moves them onto each fitted identity, projects them onto the
expression space and reads the weights out by bounded least squares. The provenance records how
much of each shape the expression space holds (:func:`project_shapes`). The array is written
beside the bundle, checked, moved in, and the manifest replaced last: a failure leaves the
bundle as it was.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from fv_runtime.atomic import write_text_atomic
from fv_runtime.bundle import load_bundle, read_npy_header, sha256_file
from fv_runtime.contract import CONTRACT_VERSION, MANIFEST_NAME, ArkitNames, ArraySpec, Manifest, Names
from fv_runtime.gltf_io import METRES_PER_UNIT

from .onnx_graphs import ExportError, export_versions

log = logging.getLogger(__name__)

ARRAY_FILE = f"arrays/{ArkitNames.SHAPES}.npy"
ICT_FILE = "ict_face_model.npz"
#: ICT blendshapes without an ARKit counterpart
ICT_WITHOUT_ARKIT = ("PupilDilate_L", "PupilDilate_R", "cheekRaiser_L", "cheekRaiser_R")
#: ARKit blendshapes without an ICT shape (a zero row: weight always 0)
ARKIT_WITHOUT_ICT = ("tongueOut",)
#: ARKit shapes that are one piece where ICT has two halves (the sum of both)
MERGED = ("browInnerUp", "cheekPuff")
#: largest RMS distance (cm) between the prior's neutral face and the bundle's mean face: more
#: means another topology or another model, on which the ICT offsets mean nothing
NEUTRAL_RMS_LIMIT_CM = 0.5


def arkit_name(ict_name: str) -> str | None:
    """ARKit's name of an ICT blendshape (``browDown_L`` -> ``browDownLeft``, ``browInnerUp_R`` ->
    ``browInnerUp``), ``None`` for one without a counterpart (:data:`ICT_WITHOUT_ARKIT`, or a name
    that is not ARKit's)."""
    if ict_name in ICT_WITHOUT_ARKIT:
        return None
    base, side = (ict_name[:-2], ict_name[-1]) if ict_name[-2:] in ("_L", "_R") else (ict_name, "")
    name = base if base in MERGED or not side else base + {"L": "Left", "R": "Right"}[side]
    return name if name in ArkitNames.ALL else None


def read_ict_expressions(prior_dir: Path | str, n_vertices: int) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The expression blendshapes of an ICT FaceKit prior folder (its ``ict_face_model.npz``, the
    file ``fv_training.models.ict_prior`` reads) on its first ``n_vertices`` vertices (the face
    area, in the vertex order the default model keeps): ``(names, deltas [k, n_vertices, 3]
    float32, neutral [n_vertices, 3] float32)``, centimetres."""
    path = Path(prior_dir) / ICT_FILE
    if not path.is_file():
        raise ExportError(f"{prior_dir} is not an ICT FaceKit prior folder: it has no {ICT_FILE}")
    try:
        with np.load(path, allow_pickle=False) as npz:
            names = [str(n) for n in npz["exp_names"]]
            deltas = np.asarray(npz["exp_deltas"][:, :n_vertices], np.float32)
            neutral = np.asarray(npz["neutral"][:n_vertices], np.float32)
    except (KeyError, ValueError, OSError) as exc:
        raise ExportError(f"{path}: not an ICT face model ({exc})") from None
    if deltas.shape != (len(names), n_vertices, 3) or neutral.shape != (n_vertices, 3):
        raise ExportError(f"{path}: has {deltas.shape[1]} vertices, the bundle {n_vertices}: another topology")
    return names, deltas, neutral


def arkit_shapes(ict_names: list[str], ict_deltas: np.ndarray) -> tuple[np.ndarray, dict[str, list[str]]]:
    """ARKit's 52 shapes from ICT's: ``([52, n, 3] float64 offsets in ArkitNames.ALL's order,
    {ARKit name: the ICT names summed into it})``; names of neither list are ignored."""
    deltas = np.asarray(ict_deltas, np.float64)
    shapes = np.zeros((len(ArkitNames.ALL), *deltas.shape[1:]))
    sources: dict[str, list[str]] = {}
    for name, delta in zip(ict_names, deltas):
        target = arkit_name(name)
        if target is not None:
            shapes[ArkitNames.ALL.index(target)] += delta
            sources.setdefault(target, []).append(name)
    if not sources:
        raise ExportError("none of the prior's blendshapes has an ARKit name")
    return shapes, sources


def project_shapes(shapes: np.ndarray, exp_basis: np.ndarray, exp_std: np.ndarray) -> np.ndarray:
    """``[k, n_exp] float64`` coefficients whose offsets ``(c * exp_std) @ exp_basis`` are the least
    squares approximations of ``shapes [k, n, 3]`` (any basis of full row rank)."""
    basis = np.asarray(exp_basis, np.float64)
    flat = np.asarray(shapes, np.float64).reshape(len(shapes), -1)
    scaled = np.linalg.solve(basis @ basis.T, basis @ flat.T).T  # c * std
    return scaled / np.asarray(exp_std, np.float64)[None, :]


def add_arkit_mapping(bundle_dir: Path | str, ict_names: list[str], ict_deltas: np.ndarray,
                      neutral: np.ndarray | None = None, source: str = "ICT FaceKit expression blendshapes") -> dict:
    """Add (or replace) the ARKit readout of the bundle at ``bundle_dir`` from ICT-named blendshape
    offsets ``ict_deltas [k, n_vertices, 3]`` in centimetres (``neutral [n_vertices, 3]``, the face
    they are defined on, is checked against the bundle's mean face where given). Returns the
    provenance recorded: per ARKit shape the fraction of its offsets' norm the expression space
    holds (``kept``).

    Raises:
        ExportError: offsets of another vertex count, a neutral face far from the bundle's mean
            face, no ARKit-named blendshape, or a bundle unit that is not a length unit.
    """
    bundle = load_bundle(bundle_dir)
    root, m = bundle.root, bundle.manifest
    n = m.dims["n_vertices"]
    deltas = np.asarray(ict_deltas, np.float32)
    if deltas.ndim != 3 or deltas.shape[1:] != (n, 3) or len(ict_names) != len(deltas):
        raise ExportError(f"blendshapes of shape {list(deltas.shape)} for {len(ict_names)} names do not fit the "
                          f"bundle's {n} vertices")
    units = m.model.get("units", "cm")
    if units not in METRES_PER_UNIT:
        raise ExportError(f"the bundle's unit {units!r} is none of {', '.join(METRES_PER_UNIT)}")
    to_units = 0.01 / METRES_PER_UNIT[units]
    if neutral is not None:
        rms = float(np.sqrt(((np.asarray(neutral, np.float64) * to_units - bundle.array(Names.MEAN_SHAPE)) ** 2)
                            .sum(1).mean())) / to_units
        if not rms <= NEUTRAL_RMS_LIMIT_CM:
            raise ExportError(f"the blendshapes' neutral face lies {rms:.2f} cm (RMS) from the bundle's mean face "
                              f"(limit {NEUTRAL_RMS_LIMIT_CM} cm): another model")
    shapes, sources = arkit_shapes(ict_names, deltas)
    shapes *= to_units
    stored = np.ascontiguousarray(shapes.reshape(len(shapes), -1), np.float16)
    if not np.isfinite(stored.astype(np.float32)).all():
        raise ExportError("the ARKit shapes' offsets do not fit in float16")
    mapping = project_shapes(stored.astype(np.float64), bundle.array(Names.EXP_BASIS), bundle.array(Names.EXP_STD))
    projected = (mapping * bundle.array(Names.EXP_STD)[None, :]) @ bundle.array(Names.EXP_BASIS).astype(np.float64)
    norms = np.linalg.norm(shapes.reshape(len(shapes), -1), axis=1)
    kept = {name: round(float(np.linalg.norm(p) / s), 4)
            for name, p, s in zip(ArkitNames.ALL, projected, norms) if s > 0}
    provenance = {"source": source, "ict_sources": sources, "ict_without_arkit": list(ICT_WITHOUT_ARKIT),
                  "arkit_without_ict": [a for a in ArkitNames.ALL if a not in sources],
                  "kept": kept, "exported_with": export_versions()}
    info = {"names": list(ArkitNames.ALL),
            "readout": "w = argmin over [0, 1]^n_arkit of |sum_k w_k P(J T_k) - (exp * exp_std) @ exp_basis| "
                       "(bounded least squares on the vertex offsets): T_k = arkit_shapes[k], the blendshape's "
                       "offsets on the mean face; J: first-order deformation transfer onto the fitted neutral face; "
                       "P: least squares projection onto the expression basis",
            "sides": "Left / Right: the subject's own (+x of the model frame is the face's left)"}
    work = Path(tempfile.mkdtemp(prefix=f".{root.name}.arkit.", dir=root.parent))
    try:
        (work / "arrays").mkdir()
        np.save(work / ARRAY_FILE, stored, allow_pickle=False)
        if read_npy_header(work / ARRAY_FILE)[:3] != (stored.shape, False, np.float16):
            raise ExportError(f"{ARRAY_FILE} was not written as float16 [{len(ArkitNames.ALL)}, n_coords]")
        manifest = Manifest(CONTRACT_VERSION, {**m.model, "arkit": info}, {**m.dims, ArkitNames.DIM: len(ArkitNames.ALL)},
                            {**m.arrays, ArkitNames.SHAPES: ArraySpec(ARRAY_FILE, "float16", (ArkitNames.DIM, "n_coords"))},
                            m.graphs, {**m.files, ARRAY_FILE: sha256_file(work / ARRAY_FILE)}, m.licences,
                            {**m.provenance, "arkit": provenance})
        Manifest.from_json(manifest.to_json())  # the contract's checks before anything moves
        (root / "arrays").mkdir(exist_ok=True)
        os.replace(work / ARRAY_FILE, root / ARRAY_FILE)
        write_text_atomic(root / MANIFEST_NAME, manifest.to_json())
    finally:
        shutil.rmtree(work, ignore_errors=True)
    load_bundle(root)
    low = sorted(kept, key=kept.get)[:3]
    log.info("added the ARKit readout to %s: %d shapes from %d ICT blendshapes; the expression space holds "
             "%s of their offsets' norm (least: %s)", root, len(sources), sum(map(len, sources.values())),
             f"{100 * float(np.median(list(kept.values()))):.0f} % (median)",
             ", ".join(f"{k} {100 * kept[k]:.0f} %" for k in low))
    return provenance


def add_arkit_from_prior(bundle_dir: Path | str, prior_dir: Path | str) -> dict:
    """:func:`add_arkit_mapping` with the blendshapes of the ICT prior folder ``prior_dir``."""
    bundle = load_bundle(bundle_dir)
    names, deltas, neutral = read_ict_expressions(prior_dir, bundle.manifest.dims["n_vertices"])
    return add_arkit_mapping(bundle_dir, names, deltas, neutral, source=f"ICT FaceKit Light expression blendshapes "
                                                                        f"({Path(prior_dir).name}, MIT licence)")
