"""Accuracy of the runtime's fit on held-out synthetic photos from the ICT prior.

    python benchmarks/fit_accuracy.py [--n 50] [--seed 1000] [--ict DIR] [--bundle DIR]
                                      [--size 512] [--region narrow|face] [--out results.json]
                                      [--landmarks detected|oracle] [--error-scale A] [--decompose]
                                      [--set NAME=VALUE ...]

Face ``i`` is :func:`fv_training.synth.synthetic_faces.make_test_face` drawn from
``default_rng(seed + i)`` (seeds training never uses). Each is fitted with the runtime
(:class:`fv_runtime.Fitter`, the sessions of :func:`fv_runtime.fit` kept for all faces, default
:class:`~fv_runtime.FitConfig`), and compared with its ground truth:

- 3-D error (docs/design.md §7, :func:`fv_training.evaluation.face_metric.face_error_mm`): the ground-truth region
  (``narrow``: ICT's forehead-to-chin face, vertices 0..6705; ``face``: the whole face area) scaled
  to 200 mm, the prediction aligned by ICP with one global scale, distances from the ground-truth
  vertices to the predicted surface; the ICP starts from the corresponding vertices when the
  bundle has the prior's topology. The baseline is the bundle's mean face.
- landmark error: the ground-truth projections of the 68 landmark vertices against the fitted
  model's 68 landmark vertices projected with the fitted pose and camera, in % of the
  ground-truth outer-eye-corner distance (Multi-PIE 36-45). The other rows (the mean face,
  ``--decompose``'s) project their face with the same fitted pose and camera.

The landmarks the fit is given (MediaPipe's, moved by the bundle's landmark refiner when it has
one; ``--set refine_landmarks=false`` turns it off) are also scored against their ground truth,
weighted as the fit weighs them.

``--landmarks oracle`` replaces the detected landmarks by the ground truth (the projections of
the bundle's landmark embedding on the true surface, with their true relative depth), which
separates the detector's error from the fitter's: the face is still detected, and the fit still
sees the photo. ``--error-scale A`` keeps the fraction ``A`` of the detector's error: the fit is given
``truth + A * (detected - truth)`` (``0`` is the oracle, ``1`` the detector), which measures how good
the landmarks must be for a given 3-D error.

``--decompose`` (bundles with the prior's topology) also scores the fit's identity and expression
apart: the true face is projected (least squares) onto the bundle's shape basis (its identity) and
expression basis (its expression offset), and the rows "fit shape + true exp" and "true shape + fit
exp" swap one of the fitted coefficient vectors for the truth's; "true shape + true exp" is what
the bases can represent.

Faces where no face is detected (or the fit raises) are failures: counted, listed, and left out
of the averages. Table columns are averages over the fitted faces of the per-face mean, median
and 95th percentile. Needs no display (EGL headless, numpy fallback). Not a test.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

import fv_runtime
import numpy as np
import onnxruntime as ort
from fv_runtime import FaceModel, FitConfig, Fitter, NoFaceError
from fv_runtime.camera import model_to_screen
from fv_runtime.image_io import as_rgb_image
from fv_training.evaluation.face_metric import face_error_mm
from fv_training.models.ict_prior import PriorError, load_face_prior
from fv_training.refiner.landmark_refiner import landmark_error
from fv_training.refiner.refiner_data import truth_landmarks
from fv_training.synth.synthetic_faces import NARROW_FACE_VERTICES, make_test_face

REPO = Path(__file__).resolve().parents[1]
DEFAULT_ICT = REPO.parent / "shared" / "data" / "ict-facekit-light"
METHODS = ("fv fit", "mean face")
DECOMPOSED = ("fit shape + true exp", "true shape + fit exp", "true shape + true exp")


def landmark_error_iod(gt_2d: np.ndarray, pred_2d: np.ndarray) -> float:
    """Mean distance between ``[68, 2]`` landmark sets in % of the ground truth's 36-45 distance."""
    iod = float(np.linalg.norm(gt_2d[45] - gt_2d[36]))
    return float(100.0 * np.linalg.norm(pred_2d - gt_2d, axis=1).mean() / iod)


def true_landmarks(test, fitter: Fitter) -> np.ndarray:
    """``[468, 3]`` the ground truth of the detector's landmarks: the embedding's points on the
    true surface projected with the true pose (x, y in OpenCV pixel indices, as the detector
    gives them) and their relative depth in the detector's convention (pixels, negative towards
    the camera, plus the embedding's per-landmark depth offset that the fitter removes)."""
    return truth_landmarks(test.vertices, test.pose, test.camera, fitter.lm_vertices, fitter.lm_bary,
                           fitter.lm_depth_offset)


def scaled_landmarks(test, fitter: Fitter, face, error_scale: float):
    """``face`` with the 468 landmarks the fit matches moved to ``truth + error_scale * (detected
    - truth)`` (:func:`true_landmarks`; ``0``: the ground truth itself)."""
    truth = true_landmarks(test, fitter)
    lm = (truth + error_scale * (face.target.astype(np.float64) - truth)).astype(np.float32)
    return dataclasses.replace(face, refined=lm) if face.refined is not None else dataclasses.replace(face, landmarks=lm)


class Decomposer:
    """Least-squares projections onto the bundle's bases, for ``--decompose``.

    Args:
        model: the bundle's model (the prior's topology).
        prior: the face prior the test faces come from.
    """

    def __init__(self, model: FaceModel, prior):
        self.prior = prior
        self.mean = model.evaluate().vertices.reshape(-1).astype(np.float64)
        self.bases = {}
        for name in ("shape", "exp"):
            unit = np.eye(model.dims[name], dtype=np.float32)
            rows = [model.evaluate(**{name: u}).vertices.reshape(-1) - self.mean for u in unit]
            self.bases[name] = np.asarray(rows, np.float64)  # [k, 3n]: one unit coefficient each

    def truth(self, test) -> dict[str, np.ndarray]:
        """``{"shape": [n_shape], "exp": [n_exp]}``: the identity (the prior's neutral plus the
        test face's identity modes) and the expression offset projected onto the two bases."""
        identity = self.prior.neutral + np.einsum("k,kvc->vc", test.id_coeffs, self.prior.id_deltas)
        shape = np.linalg.lstsq(self.bases["shape"].T, identity.reshape(-1) - self.mean, rcond=None)[0]
        exp = np.linalg.lstsq(self.bases["exp"].T, (test.vertices - identity).reshape(-1), rcond=None)[0]
        return {"shape": shape, "exp": exp}

    def vertices(self, shape: np.ndarray, exp: np.ndarray) -> np.ndarray:
        """``[n, 3]`` the linear model at the given coefficients."""
        return (self.mean + shape @ self.bases["shape"] + exp @ self.bases["exp"]).reshape(-1, 3)


def evaluate_face(i: int, seed: int, prior, fitter: Fitter, model: FaceModel, mean_vertices: np.ndarray,
                  region: np.ndarray, size: int, impl: str, error_scale: float | None = None,
                  decomposer: Decomposer | None = None) -> dict:
    """Render, fit and score one face; returns its record (``"failure"`` set when it failed).
    ``error_scale``: fit to :func:`scaled_landmarks` (``None``: the detected ones as they are).
    ``decomposer``: also score the :data:`DECOMPOSED` rows."""
    test = make_test_face(prior, np.random.default_rng(seed), size=size, impl=impl)
    record = {"index": i, "seed": seed, "pose_deg": np.degrees(test.pose[:3]).round(2).tolist()}
    t0 = time.perf_counter()
    try:
        image = as_rgb_image(test.image, f"face{i}")
        if error_scale is not None:
            result = fitter.fit_face(image, scaled_landmarks(test, fitter, fitter.find_faces(image)[0], error_scale))
        else:
            result = fitter.fit_image(image)[0]
    except NoFaceError as exc:
        return {**record, "failure": f"no face detected: {exc}"}
    except Exception as exc:  # noqa: BLE001 - a benchmark reports every failed fit and goes on
        return {**record, "failure": f"{type(exc).__name__}: {exc}"}
    record["fit_s"] = time.perf_counter() - t0
    # the 468 points the fit was given (MediaPipe's, refined or not) against their ground truth
    given = result.landmarks_target - 0.5  # continuous -> OpenCV indices
    record["input_landmark_iod_pct"] = float(landmark_error(given[None], true_landmarks(test, fitter)[None],
                                                            fitter.lm_weight)[0])
    record["fit_pose_deg"] = np.degrees(result.params["pose"][:3]).round(2).tolist()
    same_topology = len(result.vertices) == len(test.vertices) and np.array_equal(model.triangles, test.triangles)
    lm_idx = model.landmarks_68
    pose, camera = result.params["pose"], result.camera
    rows = [("fv fit", result.vertices), ("mean face", mean_vertices)]
    if decomposer is not None and same_topology:
        truth, fitted = decomposer.truth(test), result.params
        rows += [("fit shape + true exp", decomposer.vertices(fitted["shape"], truth["exp"])),
                 ("true shape + fit exp", decomposer.vertices(truth["shape"], fitted["exp"])),
                 ("true shape + true exp", decomposer.vertices(truth["shape"], truth["exp"]))]
    for name, verts in rows:
        t1 = time.perf_counter()
        err = face_error_mm(test.vertices, test.triangles, verts, model.triangles, region=region,
                            correspondence=same_topology)
        err["metric_s"] = time.perf_counter() - t1
        err["landmark_iod_pct"] = landmark_error_iod(test.landmarks_2d,
                                                     model_to_screen(verts[lm_idx], pose, camera)[:, :2])
        record[name] = err
    return record


def summarise(records: list[dict]) -> dict:
    """Averages over the fitted faces: ``{method: {mean_mm, median_mm, p95_mm, landmark_iod_pct}}``
    (the :data:`DECOMPOSED` rows too where every fitted face has them)."""
    ok = [r for r in records if "failure" not in r]
    keys = ("mean_mm", "median_mm", "p95_mm", "landmark_iod_pct")
    methods = METHODS + tuple(m for m in DECOMPOSED if ok and all(m in r for r in ok))
    out = {m: {k: float(np.mean([r[m][k] for r in ok])) if ok else float("nan") for k in keys} for m in methods}
    out["methods"] = list(methods)
    out["ratio_fit_to_mean_face"] = out["fv fit"]["mean_mm"] / out["mean face"]["mean_mm"] if ok else float("nan")
    out["fitted"], out["failures"] = len(ok), len(records) - len(ok)
    out["input_landmark_iod_pct"] = float(np.mean([r["input_landmark_iod_pct"] for r in ok])) if ok else float("nan")
    out["median_fit_s"] = float(np.median([r["fit_s"] for r in ok])) if ok else float("nan")
    out["median_metric_s"] = float(np.median([r[m]["metric_s"] for r in ok for m in METHODS])) if ok else float("nan")
    out["pose_error_deg"] = (np.mean([np.abs(np.subtract(r["fit_pose_deg"], r["pose_deg"])) for r in ok], 0).round(2)
                             .tolist() if ok else [])
    return out


def prior_or_exit(path: Path):
    """The ICT prior at ``path``, or exit with a message naming what is wrong."""
    if not path.is_dir():
        sys.exit(f"ICT FaceKit Light not found at {path} (give its directory with --ict)")
    try:
        return load_face_prior(path)
    except PriorError as exc:
        sys.exit(f"cannot load the ICT prior: {exc}")


def machine_info() -> dict:
    """Platform, CPU count and the versions that matter."""
    return {"platform": platform.platform(), "machine": platform.machine(), "cpu_count": os.cpu_count(),
            "python": platform.python_version(), "numpy": np.__version__, "onnxruntime": ort.__version__,
            "fv": fv_runtime.__version__}


def print_table(info: dict, summary: dict, records: list[dict], args) -> None:
    """Print the markdown table and the failures."""
    print(f"\nmachine: {info['platform']} ({info['machine']}), {info['cpu_count']} CPUs; python {info['python']}, "
          f"numpy {info['numpy']}, onnxruntime {info['onnxruntime']}, fv {info['fv']}")
    print(f"faces: {len(records)} (seeds {args.seed}..{args.seed + len(records) - 1}), {args.size} px, "
          f"region {args.region}, bundle {args.bundle or 'default'}, {args.landmarks} landmarks"
          f"{f' (error scale {args.error_scale:g})' if args.error_scale is not None else ''}\n")
    print("| method | mean mm | median mm | p95 mm | landmark % IOD |")
    print("|---|---:|---:|---:|---:|")
    for m in summary["methods"]:
        s = summary[m]
        print(f"| {m} | {s['mean_mm']:.3f} | {s['median_mm']:.3f} | {s['p95_mm']:.3f} | {s['landmark_iod_pct']:.2f} |")
    print(f"\nfit / mean face (mean mm): {summary['ratio_fit_to_mean_face']:.3f}")
    print(f"landmarks given to the fit (refiner {'on' if args.refiner else 'off'}) vs their ground truth: "
          f"{summary['input_landmark_iod_pct']:.2f} % IOD (weighted as the fit weighs them)")
    print(f"failures: {summary['failures']} of {len(records)}")
    for r in records:
        if "failure" in r:
            print(f"  face {r['index']} (seed {r['seed']}, pose {r['pose_deg']} deg): {r['failure']}")
    print(f"mean |pose error| (pitch, yaw, roll): {summary['pose_error_deg']} deg")
    print(f"median fit time: {summary['median_fit_s']:.2f} s; median face_error_mm time: "
          f"{summary['median_metric_s']:.2f} s")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=50, help="number of test faces (default 50)")
    p.add_argument("--seed", type=int, default=1000, help="face i uses default_rng(seed + i) (default 1000)")
    p.add_argument("--ict", type=Path, default=DEFAULT_ICT, help=f"ICT FaceKit Light directory (default {DEFAULT_ICT})")
    p.add_argument("--bundle", default=None, help="bundle directory (default: the embedded one)")
    p.add_argument("--size", type=int, default=512, help="image side in pixels (default 512)")
    p.add_argument("--region", choices=("narrow", "face"), default="narrow", help="ground-truth region (default narrow)")
    p.add_argument("--impl", choices=("egl", "numpy"), default="egl", help="renderer of the test photos")
    p.add_argument("--landmarks", choices=("detected", "oracle"), default="detected",
                   help="fit to the detected landmarks (default) or to the ground truth's (separates the "
                        "detector's error from the fitter's)")
    p.add_argument("--error-scale", type=float, default=None, metavar="A",
                   help="fit to truth + A * (detected - truth): the fraction A of the detector's error "
                        "(0: --landmarks oracle)")
    p.add_argument("--decompose", action="store_true",
                   help="also score the fitted identity and expression apart (rows with the truth's "
                        "projection swapped in)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a FitConfig field, e.g. --set w_depth=0.1 (repeatable)")
    p.add_argument("--out", type=Path, default=None, help="write per-face records and the summary as JSON")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.n < 1:
        sys.exit("--n must be at least 1")
    if args.error_scale is not None and not (np.isfinite(args.error_scale) and args.error_scale >= 0):
        sys.exit("--error-scale must be a non-negative number")
    if args.landmarks == "oracle":
        if args.error_scale not in (None, 0.0):
            sys.exit("--landmarks oracle is --error-scale 0; give one of them")
        args.error_scale = 0.0
    prior = prior_or_exit(args.ict)
    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        key = key.replace("-", "_")
        field = FitConfig.__dataclass_fields__.get(key)
        kind = {"int": int, "str": str, "bool": lambda v: v.lower() in ("1", "true", "yes")}.get(
            str(field.type), float) if field else str
        overrides[key] = kind(value)
    fitter = Fitter(args.bundle, FitConfig.from_options(**overrides))
    args.refiner = fitter.refines_landmarks
    model = fitter.model
    mean_vertices = model.evaluate().vertices
    decomposer = Decomposer(model, prior) if args.decompose else None
    region = np.ones(prior.n_vertices, bool)
    if args.region == "narrow":
        region[NARROW_FACE_VERTICES:] = False
    records = []
    for i in range(args.n):
        t0 = time.perf_counter()
        rec = evaluate_face(i, args.seed + i, prior, fitter, model, mean_vertices, region, args.size, args.impl,
                            error_scale=args.error_scale, decomposer=decomposer)
        records.append(rec)
        if "failure" in rec:
            print(f"face {i:3d}: FAILED ({rec['failure']})", flush=True)
        else:
            print(f"face {i:3d}: fit {rec['fv fit']['mean_mm']:.3f} mm, mean face {rec['mean face']['mean_mm']:.3f} mm, "
                  f"landmarks {rec['fv fit']['landmark_iod_pct']:.2f} % IOD, fit {rec['fit_s']:.1f} s, "
                  f"total {time.perf_counter() - t0:.1f} s", flush=True)
    info, summary = machine_info(), summarise(records)
    print_table(info, summary, records, args)
    if args.out is not None:
        payload = {"machine": info, "options": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                   "bundle_sha256": fitter.bundle.sha256, "config": fitter.config.to_dict(),
                   "summary": summary, "faces": records}
        args.out.write_text(json.dumps(payload, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
