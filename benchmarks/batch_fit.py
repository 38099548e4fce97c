"""Faces per second of batch fitting: the local ``fit`` loop against ``fit --ray`` with 1 and 2
actors on this machine, in one run, and what Ray adds per face (docs/ray.md).

    python benchmarks/batch_fit.py [--photos 8] [--stages base] [--bundle DIR] [--repeats 3]

Photos: ``examples/face.jpg`` and mirrored and rescaled copies, written to a temporary folder.
Every row fits all of them with the same options (the bundle's defaults but ``--stages``) into a
fresh output folder and writes every output, and is timed by its wall clock:

- ``local fit loop``: ``fv-runtime fit`` (in this process: bundle, Fitter, then the photos);
- ``local loop, 1 thread``: the same loop with one onnxruntime thread a session (what an actor
  of one CPU runs);
- ``ray, k actor(s) of c CPU(s)``: ``fv-runtime fit --ray --actors k --actor-cpus c`` on a local
  Ray instance of all the machine's CPUs, started once before (its start is reported apart): the
  resume check, actor start (bundle, sessions), scheduling and results;
- ``ray, resume only``: the same command again, every folder complete: what skipping costs.

Rows are timed interleaved (run r of every row, then run r + 1) and the best run is kept. There
is no local process pool for fitting: ``--ray`` without ADDRESS is that pool. Also measured: Ray's
overhead per face (one actor fits the photos one at a time: the driver's wall time of each call
less the actor's own time for it), an actor's start, the round trip of an empty actor call (the
scheduler's share per photo) and the bytes written per face (what shared storage must take). Not a test: the numbers depend on the machine
and on what else runs on it.
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
import ray

import fv_runtime
from fv_runtime.batch import FitWorker
from fv_runtime.bundle import load_bundle
from fv_runtime.cli import main as fv_main
from fv_runtime.fit_config import FitConfig
from fv_runtime.fit_job import fit_photo
from fv_runtime.fitting import Fitter

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "face.jpg"
FORMATS = ("obj", "glb")  # fit's default


def make_photos(folder: Path, n: int) -> list[Path]:
    """``n`` variants of the example: mirrored or not, scaled by 1, 0.9, 0.8, 0.7"""
    img = cv2.imread(str(EXAMPLE))
    paths = []
    for k in range(n):
        scale = 1.0 - 0.1 * (k // 2 % 4)
        v = img[:, ::-1] if k % 2 else img
        if scale != 1.0:
            v = cv2.resize(v, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        paths.append(folder / f"face{k:02d}.jpg")
        cv2.imwrite(str(paths[-1]), v, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return paths


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def timed_cpu(fn) -> tuple[float, float]:
    """Wall and CPU seconds (this process, every thread) of ``fn()``."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


class _Echo:
    def call(self, x):
        return x


def call_overhead(n: int = 200) -> tuple[float, float]:
    """Seconds per empty actor call: one at a time (round trip), and 2 in flight (pipelined)."""
    actor = ray.remote(num_cpus=1)(_Echo).remote()
    ray.get(actor.call.remote(0))
    t0 = time.perf_counter()
    for k in range(n):
        ray.get(actor.call.remote(k))
    serial = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    ray.get([actor.call.remote(k) for k in range(n)])
    piped = (time.perf_counter() - t0) / n
    ray.kill(actor)
    return serial, piped


def fit_call_overhead(photos: list[Path], out: Path, args) -> tuple[float, list[float], list[float]]:
    """One :class:`~fv_runtime.batch.FitWorker` actor of 1 CPU: its start (seconds), and per photo
    (fitted one at a time, twice over) the driver's wall time of the call less the actor's own,
    and the actor's CPU seconds."""
    bundle = load_bundle(args.bundle)
    config = FitConfig(stages=args.stages)
    t0 = time.perf_counter()
    actor = ray.remote(num_cpus=1)(FitWorker).remote(args.bundle, bundle.sha256, config, FORMATS, False, 1)
    ray.get(actor.ready.remote())
    start = time.perf_counter() - t0
    overheads, cpu = [], []
    for k in range(2):
        for p in photos:
            t0 = time.perf_counter()
            reply = ray.get(actor.fit.remote(str(p), str(out / f"{p.stem}_{k}")))
            overheads.append(time.perf_counter() - t0 - reply["seconds"])
            cpu.append(reply["cpu_seconds"])
    ray.kill(actor)
    return start, overheads, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=int, default=8)
    parser.add_argument("--stages", default="base")
    parser.add_argument("--bundle", default=None)
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs per row")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    load_before = os.getloadavg()[0]
    root = Path(tempfile.mkdtemp(prefix="fv_batch_bench_"))
    try:
        (root / "photos").mkdir()
        photos = make_photos(root / "photos", args.photos)
        common = ["-q", "fit", *map(str, photos), "--stages", args.stages]
        if args.bundle:
            common += ["--bundle", args.bundle]
        n = len(photos)
        runs = []  # (label, fn(out)), timed interleaved: run r of every row, then run r + 1

        def local(out):
            assert fv_main([*common, "-o", str(out)]) == 0

        def local_1thread(out):
            bundle = load_bundle(args.bundle)
            bundle.threads = 1
            fitter = Fitter(bundle, FitConfig(stages=args.stages))
            for p in photos:
                fit_photo(fitter, p, out / p.stem, FORMATS)

        runs += [("local fit loop", local), ("local loop, 1 thread", local_1thread)]
        for k, c in ((1, 1), (2, 1), (1, 2)):
            def on_ray(out, k=k, c=c):
                assert fv_main([*common, "-o", str(out), "--ray", "--actors", str(k), "--actor-cpus", str(c)]) == 0
            runs.append((f"ray, {k} actor{'s' if k > 1 else ''} of {c} CPU{'s' if c > 1 else ''}", on_ray))
        t_init = timed(lambda: ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False,
                                        configure_logging=False))
        times: dict[str, list[tuple[float, float]]] = {label: [] for label, _ in runs}
        for r in range(args.repeats):
            for j, (label, fn) in enumerate(runs):
                times[label].append(timed_cpu(lambda: fn(root / f"out_{j}_{r}")))
        rows = [(label, min(t)[0], min(c for _, c in t)) for label, t in times.items()]
        last = root / f"out_{len(runs) - 1}_{args.repeats - 1}"
        t_resume = timed(lambda: fv_main([*common, "-o", str(last), "--ray"]))
        serial, piped = call_overhead()
        start_s, overheads, actor_cpu = fit_call_overhead(photos, root / "direct", args)
        ray.shutdown()
        per_face_bytes = sum(f.stat().st_size for f in last.rglob("*") if f.is_file()) / n
        files_per_face = sum(1 for f in last.rglob("*") if f.is_file()) / n

        print(f"machine   {platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores, "
              f"{platform.system()} {platform.release()}")
        print(f"versions  python {platform.python_version()}, fv {fv_runtime.__version__}, numpy {np.__version__}, "
              f"onnxruntime {ort.__version__}, ray {ray.__version__}")
        print(f"load      1-minute load average {load_before:.2f} before, {os.getloadavg()[0]:.2f} after "
              f"(others' work on the same cores slows every row)")
        print(f"workload  {n} photos ({EXAMPLE.name}, mirrored and rescaled), --stages {args.stages}, the bundle's "
              f"default iterations, every output written; best of {args.repeats} interleaved runs")
        print()
        base = rows[0][1]
        print(f"| {'run':<25} | {'seconds':>7} | {'faces/s':>7} | {'s/face':>6} | {'vs local loop':>13} "
              f"| {'CPU s/face, this process':>24} |")
        print(f"|{'-' * 27}|{'-' * 8}:|{'-' * 8}:|{'-' * 7}:|{'-' * 14}:|{'-' * 25}:|")
        for label, t, c in rows:
            print(f"| {label:<25} | {t:7.2f} | {n / t:7.2f} | {t / n:6.3f} | {base / t:12.2f}x | {c / n:24.3f} |")
        print(f"| {'ray, resume only':<25} | {t_resume:7.2f} | {'':>7} | {t_resume / n:6.3f} | {'':>13} | {'':>24} |")
        print(f"| {'local process pool':<25} | {'-':>7} | {'-':>7} | {'-':>6} | {'-':>13} | {'-':>24} |")
        print("\n(no local process pool for fit: --ray without ADDRESS is it; with Ray, 'this process' is the "
              "driver alone: its CPU per face is the scheduling cost that one driver pays for every face)")
        print()
        print(f"ray.init (local instance, {os.cpu_count()} CPUs): {t_init:.2f} s, once per run; an actor's start "
              f"(bundle, Fitter): {start_s:.2f} s, once per actor")
        print(f"Ray's overhead per face: {np.median(overheads) * 1000:.1f} ms median, {max(overheads) * 1000:.1f} ms "
              f"max over {len(overheads)} calls (a fit's wall time at the driver less the actor's own time for it)")
        print(f"an actor's CPU per face: {np.median(actor_cpu):.3f} s median (1 onnxruntime thread)")
        print(f"empty actor call: {serial * 1000:.2f} ms round trip, {piped * 1000:.2f} ms pipelined")
        print(f"written per face: {per_face_bytes / 1e6:.2f} MB in {files_per_face:.0f} files")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
