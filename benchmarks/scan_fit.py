"""Scan-fitting accuracy of base models on the detailed test scans (the paper's base-model table).

    python benchmarks/scan_fit.py --detailed DIR --model "ours=base_paper.npz" \\
        --model "ours w/o coarse=base_paper_wo_coarse.npz" [--ict DIR] [--ids N] [--expressions N]
        [--iterations 10] [--points 4000] [--solver gn|lbfgs] [--impl knn|grid] [--jobs 2]
        [--out results.json]

Each model (``--model NAME=PATH``, base-model ``.npz`` files in the template topology) is fitted
to every test scan of the ``detailed`` dataset (18 identities x 21 expressions in the paper) by
:func:`fv_training.evaluation.scan_fitting.fit_scan`: a landmark-free rigid start (principal axes, four
sign hypotheses, rigid ICP against the mean face) then shape, expression and pose by Gauss-Newton
through closest-point correspondences refreshed every iteration. Two reference rows: "mean face"
(the first model's mean, only the rigid pose fitted) and "ICT PCA" (the raw ICT prior: neutral +
100 identity modes + its expression blendshapes as a linear model; left out when ``--ict`` is
missing). Scoring (:mod:`fv_training.evaluation.scan_eval`): the scan cropped to the narrow face through its
ground-truth correspondences is both the fitting target and the ground truth; docs/design.md §7 error
(200 mm scale, rigid ICP); MAE and Var pool the distances of all scans' region vertices.

BLAS runs one thread per process unless OPENBLAS_NUM_THREADS / OMP_NUM_THREADS say otherwise (the
matrices are small; extra threads only contend); ``--jobs`` runs scans in parallel processes.
Not a test: the numbers depend on the data and the machine.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import hashlib
import json
import logging
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np
import scipy
import torch

import fv_runtime
from fv_export.base_model_file import BaseModelArrays, ModelFileError
from fv_training.synth.hybrid_dataset import DatasetError, open_dataset
from fv_training.models.ict_prior import PriorError, load_face_prior
from fv_training.evaluation.scan_eval import evaluate_scan, select_scans, summarise
from fv_training.evaluation.scan_fitting import LinearFaceModel, ScanFitConfig, ScanFitError, SurfaceQuery

REPO = Path(__file__).resolve().parents[1]
DEFAULT_ICT = REPO.parent / "shared" / "data" / "ict-facekit-light"
PAPER = {"Our base model": (0.69, 0.47), "Ours w/o coarse": (1.08, 1.26)}

_STATE: dict = {}  # per process: models, queries, template triangles, config, dataset


def load_methods(model_args: list[str], ict: Path | None) -> tuple[list[LinearFaceModel], np.ndarray, dict]:
    """The table's rows in order: every ``NAME=PATH`` model, "mean face" (the first model's mean,
    or ICT's neutral without models), "ICT PCA" when ``ict`` is given. Returns ``(models,
    template triangles, sha256 of each model file)``."""
    models, sha = [], {}
    for item in model_args:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--model takes NAME=PATH, got {item!r}")
        if name in ("mean face", "ICT PCA") or name in sha:
            raise ValueError(f"--model name {name!r} is taken")
        models.append(LinearFaceModel.from_base_model(BaseModelArrays.load(path), name))
        sha[name] = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        if not np.array_equal(models[-1].triangles, models[0].triangles):
            raise ValueError(f"model {name!r} is not in the first model's topology")
    ict_model = LinearFaceModel.from_prior(load_face_prior(ict)) if ict is not None else None
    first = models[0] if models else ict_model
    if first is None:
        raise ValueError("nothing to evaluate: give --model NAME=PATH and/or --ict DIR")
    if ict_model is not None and not np.array_equal(ict_model.triangles, first.triangles):
        raise ValueError("the models are not in the ICT face topology")
    rows = models + [first.mean_only("mean face")] + ([ict_model] if ict_model is not None else [])
    return rows, first.triangles, sha


def _init_worker(model_args, ict, detailed, config_dict, threads):
    torch.set_num_threads(threads)
    models, triangles, _ = load_methods(model_args, ict)
    config = ScanFitConfig(**config_dict)
    _STATE.update(models=models, triangles=triangles, config=config, dataset=open_dataset(detailed, "detailed"),
                  queries={m.name: SurfaceQuery(m.triangles, m.n_vertices, config.impl, config.knn) for m in models})


def _evaluate(name: str) -> dict:
    s = _STATE
    return evaluate_scan(s["dataset"].load(name), s["models"], s["triangles"], s["config"], s["queries"])


def machine_info() -> dict:
    return {"platform": platform.platform(), "machine": platform.machine(), "cpu_count": os.cpu_count(),
            "python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
            "torch": torch.__version__, "fv": fv_runtime.__version__}


def print_table(info: dict, summary: dict, n_scans: int, args, config: ScanFitConfig, seconds: float) -> None:
    print(f"\nmachine: {info['platform']} ({info['machine']}), {info['cpu_count']} CPUs; python {info['python']}, "
          f"numpy {info['numpy']}, scipy {info['scipy']}, torch {info['torch']}, fv {info['fv']}")
    print(f"scans: {n_scans} ({args.split} split of {args.detailed}); narrow-face region; solver {config.solver}, "
          f"{config.iterations} iterations, {config.n_points} points, closest points {config.impl}; "
          f"{args.jobs} process(es), {seconds:.0f} s in all\n")
    print("| method | MAE mm | Var mm² | median mm | p95 mm | worst scan mm | scans | failures | fit s | fit CPU s "
          "| metric s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, s in summary.items():
        print(f"| {name} | {s['mae_mm']:.3f} | {s['var_mm2']:.3f} | {s['median_mm']:.3f} | {s['p95_mm']:.3f} | "
              f"{s['scan_worst_mm']:.3f} | {s['scans']} | {s['failures']} | {s['median_fit_s']:.2f} | "
              f"{s['median_fit_cpu_s']:.2f} | {s['median_metric_s']:.2f} |")
    print("\n(median, mm, median mm, p95 mm: means over the scans of the per-scan values; times: medians per fit, "
          "wall and process CPU, and per docs/design.md §7 evaluation)")
    print("\npaper (FaceVerse, real scans, 200 mm): " + "; ".join(f"{k} {m:.2f} mm / {v:.2f} mm²"
                                                          for k, (m, v) in PAPER.items()))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--detailed", type=Path, required=True, help="detailed dataset folder (fv-train synth detailed)")
    p.add_argument("--model", action="append", default=[], metavar="NAME=PATH",
                   help="a base model file to evaluate under NAME (repeatable; the first also gives the mean face)")
    p.add_argument("--ict", type=Path, default=DEFAULT_ICT, help=f"ICT FaceKit Light for the ICT PCA row "
                   f"(default {DEFAULT_ICT}; left out when missing)")
    p.add_argument("--no-ict", action="store_true", help="leave out the ICT PCA row")
    p.add_argument("--split", default="test", help="which split to fit (default test)")
    p.add_argument("--ids", type=int, default=None, help="only the first N identities")
    p.add_argument("--expressions", type=int, default=None, help="only expressions 0..N-1")
    p.add_argument("--iterations", type=int, default=None, help="solver iterations (default 20)")
    p.add_argument("--points", type=int, default=None, help="scan points per fit (default 4000)")
    p.add_argument("--solver", choices=("gn", "lbfgs"), default=None, help="default gn")
    p.add_argument("--impl", choices=("knn", "grid"), default=None, help="closest points (default knn)")
    p.add_argument("--jobs", type=int, default=1, help="parallel processes (default 1)")
    p.add_argument("--out", type=Path, default=None, help="write per-scan records and the summary as JSON")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.jobs < 1:
        sys.exit("--jobs must be at least 1")
    ict = None if args.no_ict or not args.ict.is_dir() else args.ict
    if ict is None and not args.no_ict:
        print(f"note: no ICT FaceKit Light at {args.ict}: the ICT PCA row is left out", file=sys.stderr)
    try:
        config = ScanFitConfig.from_options(iterations=args.iterations, n_points=args.points, solver=args.solver,
                                            impl=args.impl)
        models, _, sha = load_methods(args.model, ict)
        names = select_scans(open_dataset(args.detailed, "detailed"), args.split, args.ids, args.expressions)
    except (ScanFitError, ModelFileError, DatasetError, PriorError, ValueError, OSError) as exc:
        sys.exit(f"scan_fit: {exc}")
    if not names:
        sys.exit(f"no {args.split} scans in {args.detailed}")
    methods = [m.name for m in models]
    print(f"{len(names)} scans x {len(methods)} methods ({', '.join(methods)})", flush=True)
    init = (args.model, ict, args.detailed, asdict(config), 1 if args.jobs > 1 else torch.get_num_threads())
    t0 = time.perf_counter()
    records = []
    if args.jobs == 1:
        _init_worker(*init)
        results = map(_evaluate, names)
    else:
        pool = ProcessPoolExecutor(args.jobs, initializer=_init_worker, initargs=init)
        results = pool.map(_evaluate, names)
    for i, rec in enumerate(results):
        records.append(rec)
        cells = [f"{m} {rec[m]['mean_mm']:.3f}" if "failure" not in rec[m] else f"{m} FAILED" for m in methods]
        print(f"[{i + 1}/{len(names)}] {rec['name']}: " + ", ".join(cells) + " mm", flush=True)
    if args.jobs > 1:
        pool.shutdown()
    seconds = time.perf_counter() - t0
    summary = {m: summarise(records, m) for m in methods}
    info = machine_info()
    print_table(info, summary, len(records), args, config, seconds)
    for rec in records:
        for m in methods:
            if "failure" in rec[m]:
                print(f"  {rec['name']} / {m}: {rec[m]['failure']}")
    if args.out is not None:
        payload = {"machine": info, "options": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                   "config": asdict(config), "model_sha256": sha, "seconds": seconds, "summary": summary,
                   "scans": records}
        args.out.write_text(json.dumps(payload, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
