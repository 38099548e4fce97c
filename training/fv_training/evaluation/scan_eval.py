"""The scan-fitting evaluation of the paper's base-model table (§5.2): fit linear models to the
detailed test scans (:func:`fv_training.evaluation.scan_fitting.fit_scan`) and score them by docs/design.md §7.

Ground truth and fitting target are the same: a scan restricted to the face region, i.e. the
scan vertices whose ground-truth correspondence (``gt_triangle``, a template triangle) has its
three corners in ICT's narrow face (template vertices 0..6705), and the scan triangles among
them. The ground truth's correspondences serve only to crop the scan, as a real benchmark crops
its scans to the face; the fit itself sees nothing but the cropped surface in its random pose.
Error: :func:`fv_training.evaluation.face_metric.face_error_mm` (region scaled to 200 mm, the fitted mesh
aligned by rigid ICP, no scale: the models are metric; distances from the region's scan vertices
to the fitted surface). A table row pools the distances of all the scans' region vertices:
``MAE`` is their mean and ``Var`` their variance (the paper's columns), both in mm / mm^2.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from .face_metric import face_error_mm
from ..synth.hybrid_dataset import DatasetInfo, DetailedScan
from ..synth.identity_variation import NARROW_FACE_VERTICES
from .scan_fitting import LinearFaceModel, ScanFitConfig, ScanFitError, SurfaceQuery, fit_scan

log = logging.getLogger(__name__)


def face_region_mask(gt_triangle: np.ndarray, template_triangles: np.ndarray,
                     region_vertices: int = NARROW_FACE_VERTICES) -> np.ndarray:
    """``[m] bool``: the scan vertices whose ground-truth correspondence (``gt_triangle [m]``, a
    template triangle) has its three corners among the first ``region_vertices`` template
    vertices (ICT's narrow face by default)."""
    tri = np.asarray(gt_triangle, np.int64)
    template_triangles = np.asarray(template_triangles, np.int64)
    if tri.size and (tri.min() < 0 or tri.max() >= len(template_triangles)):
        raise ScanFitError("gt_triangle refers to triangles the template does not have")
    return (template_triangles[tri] < region_vertices).all(1)


def select_scans(dataset: DatasetInfo, split: str = "test", n_ids: int | None = None,
                 n_expressions: int | None = None) -> list[str]:
    """Names of the ``split`` scans of the first ``n_ids`` identities (sorted by name) in their
    first ``n_expressions`` expressions (indices ``0 .. n_expressions - 1``; ``None`` = all),
    ordered by identity then expression."""
    keep = []
    for name in dataset.names():
        identity, expression, sample_split = _header(dataset, name)
        if sample_split == split and (n_expressions is None or expression < n_expressions):
            keep.append((identity, expression, name))
    ids = sorted({k[0] for k in keep})[:n_ids]
    return [name for ident, _, name in sorted(keep) if ident in set(ids)]


def _header(dataset: DatasetInfo, name: str) -> tuple[str, int, str]:
    """``(identity, expression, split)`` of a detailed sample, read without decoding the rest
    (every field is a key of the sample's ``.npz``, see :mod:`fv_training.synth.hybrid_dataset`)."""
    try:
        with np.load(dataset.sample_path(name), allow_pickle=False) as npz:
            return str(npz["identity"]), int(npz["expression"]), str(npz["split"])
    except (KeyError, OSError, ValueError):
        s = dataset.load(name)  # raises the dataset's own error for a malformed file
        return s.identity, int(s.expression), s.split


def evaluate_scan(scan: DetailedScan, models: list[LinearFaceModel], template_triangles: np.ndarray,
                  config: ScanFitConfig, queries: dict[str, SurfaceQuery] | None = None,
                  region_vertices: int = NARROW_FACE_VERTICES) -> dict:
    """Fit every model to one scan and score it.

    Returns ``{"name", "identity", "expression", "region_vertices", model name: {"mean_mm",
    "var_mm2", "median_mm", "p95_mm", "fit_s", "fit_cpu_s", "metric_s", "fit_rms_mm", "init_mm"} or
    {"failure": message}}``.
    """
    mask = face_region_mask(scan.gt_triangle, template_triangles, region_vertices)
    tris = np.asarray(scan.triangles)[mask[scan.triangles].all(1)]
    record = {"name": scan.name, "identity": scan.identity, "expression": int(scan.expression),
              "region_vertices": int(mask.sum())}
    for model in models:
        if not len(tris):
            record[model.name] = {"failure": "the scan has no face-region triangle"}
            continue
        try:
            fit = fit_scan(model, scan.vertices, tris, config, (queries or {}).get(model.name))
            t0 = time.perf_counter()
            err = face_error_mm(scan.vertices, scan.triangles, fit.vertices, model.triangles, region=mask,
                                scale_align=False)
        except (ScanFitError, ValueError, np.linalg.LinAlgError) as exc:
            record[model.name] = {"failure": f"{type(exc).__name__}: {exc}"}
            continue
        err.pop("scale", None)
        record[model.name] = {**err, "fit_s": fit.seconds, "fit_cpu_s": fit.cpu_seconds,
                              "metric_s": time.perf_counter() - t0, "fit_rms_mm": fit.rms_mm, "init_mm": fit.init_mm}
    return record


def summarise(records: list[dict], method: str) -> dict:
    """Pooled statistics of ``method`` over the scans of ``records`` (module docstring).

    Returns ``{"mae_mm", "var_mm2", "scan_mean_mm" (mean of the per-scan means), "scan_worst_mm",
    "median_mm", "p95_mm" (means of the per-scan values), "scans", "failures", "median_fit_s",
    "median_fit_cpu_s", "median_metric_s"}``.
    """
    ok = [(r[method], r["region_vertices"]) for r in records if "failure" not in r.get(method, {"failure": 1})]
    out = {"scans": len(ok), "failures": len(records) - len(ok)}
    if not ok:
        nan = float("nan")
        return {**out, **{k: nan for k in ("mae_mm", "var_mm2", "scan_mean_mm", "scan_worst_mm", "median_mm", "p95_mm",
                                           "median_fit_s", "median_fit_cpu_s", "median_metric_s")}}
    n = np.array([c for _, c in ok], np.float64)
    mu = np.array([e["mean_mm"] for e, _ in ok])
    var = np.array([e["var_mm2"] for e, _ in ok])
    mae = float((n * mu).sum() / n.sum())
    second = float((n * (var + mu * mu)).sum() / n.sum())
    return {**out, "mae_mm": mae, "var_mm2": max(second - mae * mae, 0.0), "scan_mean_mm": float(mu.mean()),
            "scan_worst_mm": float(mu.max()), "median_mm": float(np.mean([e["median_mm"] for e, _ in ok])),
            "p95_mm": float(np.mean([e["p95_mm"] for e, _ in ok])),
            **{f"median_{k}": float(np.median([e.get(k, np.nan) for e, _ in ok]))
               for k in ("fit_s", "fit_cpu_s", "metric_s")}}
