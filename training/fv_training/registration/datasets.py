"""Registration of a whole coarse or detailed dataset folder (resumable, optionally with a
worker pool) and the summary of its errors."""

from __future__ import annotations

import logging
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from fv_runtime.bundle import Bundle, load_bundle

from ..synth.hybrid_dataset import Registration
from .register import register_capture, register_scan
from .template import RegisterConfig, RegistrationError, Template, template_sha256

log = logging.getLogger(__name__)


_WORKER: dict = {}


def _worker_init(bundle_root, config) -> None:
    import os

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    _WORKER["template"] = Template(bundle_root)
    _WORKER["config"] = config


def _register_one(args) -> tuple[str, Registration | None, str | None]:
    kind, path = args
    from ..synth.hybrid_dataset import load_sample

    sample = load_sample(path, kind)
    try:
        fn = register_capture if kind == "coarse" else register_scan
        return sample.name, fn(sample, _WORKER["template"], _WORKER["config"]), None
    except RegistrationError as exc:
        return sample.name, None, str(exc)


def register_dataset(in_dir, out_dir, config: RegisterConfig, bundle=None, workers: int = 1,
                     limit: int | None = None, ray_address: str | None = None) -> dict:
    """Register every sample of a coarse or detailed dataset folder into a "registered" dataset
    folder (resumable: samples already registered are skipped; the settings and what
    registration reads from the bundle, :func:`template_sha256`, must match).

    ``workers > 1`` registers in a local process pool; ``ray_address`` (``""``: a local
    instance) on Ray actors instead (:func:`fv_training.ray_pool.ray_imap`; the bundle and the
    dataset on storage every node sees). Either way this process writes every registration.

    Returns the summary also written to ``out_dir/summary.json``: counts, failures (name ->
    reason), and the error statistics against the ground truth (mm over the narrow face: the
    mean over samples of each sample's mean, and the 95th percentile over all vertices of all
    samples), per split for detailed data.
    """
    import json
    import multiprocessing as mp

    from fv_runtime.atomic import write_text_atomic

    from ..synth.hybrid_dataset import DatasetWriter, _duration, open_dataset

    src = open_dataset(in_dir)
    if src.kind not in ("coarse", "detailed"):
        raise RegistrationError(f"{in_dir} holds a {src.kind} dataset; register coarse or detailed data")
    bundle_obj = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
    writer = DatasetWriter(out_dir, "registered", {"source": str(Path(in_dir).resolve()), "source_kind": src.kind,
                                                   "template_sha256": template_sha256(bundle_obj),
                                                   "register": asdict(config)})
    names = src.names()[:limit] if limit else src.names()
    todo = [n for n in names if not writer.has(n)]
    log.info("register %s: %d samples, %d to do, %s", src.kind, len(names), len(todo),
             f"{workers} worker(s)" if ray_address is None else "on Ray")
    failures_path = Path(out_dir) / "failures.json"
    failures = json.loads(failures_path.read_text()) if failures_path.exists() else {}
    jobs = [(src.kind, src.sample_path(n)) for n in todo if n not in failures]
    t0 = last = time.monotonic()
    done = 0
    if ray_address is not None:
        from ..ray_pool import ray_imap

        # the default bundle: each node's own install (a path of this machine may not exist there)
        root = None if bundle is None else bundle_obj.root
        pool, results = None, ray_imap(_register_one, jobs, ray_address, _worker_init, (root, config))
    elif workers > 1:
        pool = mp.get_context("fork").Pool(workers, _worker_init, (bundle_obj.root, config))
        results = pool.imap(_register_one, jobs)
    else:
        _worker_init(bundle_obj.root, config)
        pool, results = None, map(_register_one, jobs)
    try:
        for name, reg, err in results:
            done += 1
            if reg is None:
                failures[name] = err
                write_text_atomic(failures_path, json.dumps(failures, indent=1) + "\n")
                log.warning("register %s: %s", name, err)
            else:
                _append_timings(out_dir, reg)
                writer.write(reg)
            now = time.monotonic()
            if now - last >= 10 or done == len(jobs):
                rate = done / max(now - t0, 1e-9)
                log.info("register: %d/%d (%.2f/s, %s left)", done, len(jobs), rate, _duration((len(jobs) - done) / rate))
                last = now
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    summary = summarize_registrations(out_dir)
    summary["failures"] = failures
    write_text_atomic(Path(out_dir) / "summary.json", json.dumps(summary, indent=1) + "\n")
    return summary


#: the registered folder's file of wall-clock timings, one JSON object a line (``name``, ``seconds_*``):
#: kept out of the registrations so that the same inputs and settings give the same files
TIMINGS_FILE = "timings.jsonl"


def _append_timings(out_dir, reg) -> None:
    """Move the ``seconds_*`` entries of ``reg.meta`` into ``out_dir/timings.jsonl``."""
    import json

    timings = {k: reg.meta.pop(k) for k in [k for k in reg.meta if k.startswith("seconds_")]}
    with open(Path(out_dir) / TIMINGS_FILE, "a") as f:
        f.write(json.dumps({"name": reg.name, **timings}) + "\n")


def read_timings(reg_dir) -> dict[str, dict]:
    """name -> ``{seconds_*: float}`` of a registered folder (the last line of each name; a line cut
    by an interrupted run is skipped)."""
    import json

    path, out = Path(reg_dir) / TIMINGS_FILE, {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                entry = json.loads(line)
                out[entry.pop("name")] = entry
            except (ValueError, KeyError, AttributeError):
                continue
    return out


def summarize_registrations(reg_dir) -> dict:
    """Error statistics of a registered dataset (see :func:`register_dataset`)."""
    from ..synth.hybrid_dataset import open_dataset

    reg = open_dataset(reg_dir, "registered")
    timings = read_timings(reg_dir)
    groups: dict[str, list] = {}
    for r in reg:
        seconds_nicp = timings.get(r.name, {}).get("seconds_nicp", r.meta.get("seconds_nicp", 0.0))
        groups.setdefault(r.split, []).append((r.error_mean, r.error_p95, seconds_nicp,
                                               r.meta.get("surface_error_mean_mm", np.nan),
                                               r.meta.get("surface_error_p95_mm", np.nan),
                                               r.meta.get("scan_distance_mm", np.nan),
                                               r.meta.get("scan_distance_detail_mm", np.nan)))
    out = {"samples": sum(len(g) for g in groups.values()), "splits": {}}
    for split, rows in sorted(groups.items()):
        a = np.asarray(rows, np.float64)
        out["splits"][split] = {"n": len(a), "error_mean_mm": float(np.nanmean(a[:, 0])),
                                "error_p95_mm_median": float(np.nanmedian(a[:, 1])),
                                "error_p95_mm_max": float(np.nanmax(a[:, 1])),
                                "surface_error_mean_mm": float(np.nanmean(a[:, 3])),
                                "surface_error_p95_mm_median": float(np.nanmedian(a[:, 4])),
                                "seconds_nicp_mean": float(a[:, 2].mean())}
        if np.isfinite(a[:, 5]).any():  # step 5 ran: how far the scan is from the registration, before and after
            out["splits"][split].update(scan_distance_mm=float(np.nanmean(a[:, 5])),
                                        scan_distance_detail_mm=float(np.nanmean(a[:, 6])))
    return out
