"""Speed of ``fv-runtime track``'s per-frame pass with each per-frame solver, run alternately.

    python benchmarks/frame_solver_speed.py [--frames 150] [--repeat 2] [--solvers adam,gauss-newton] [--no-gaze]

One held-out talking head (:func:`fv_training.synth.talking_video.make_talking_video`, seed
1000, 640 x 480, as ``benchmarks/track_eval.py``'s first video), written as MPEG-4; then
``Tracker.run`` (``--no-overlay``) with each solver in turn, ``--repeat`` rounds, so that the
shared machine's load falls on both alike. Reported per run: the per-frame pass's frames per
second (wall clock) and its CPU time per frame (the process's, every thread: the landmark
thread, onnxruntime's and BLAS's threads included), which other jobs' load changes far less than
the wall clock; the per-frame pass is timed from its first frame to its last. ``--no-gaze``:
without the per-frame gaze (the iris model on every frame's eye crops), as ``track --no-gaze``.

Not a test. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fv_runtime import FitConfig, Fitter
from fv_runtime.frame_solver import DEFAULT_ITERATIONS
from fv_runtime.track import Tracker
from fv_runtime.track_config import TrackConfig
from fv_runtime.video_io import open_frames
from fv_training.synth.synthetic_video import write_video
from fv_training.synth.talking_video import make_talking_video
sys.path.insert(0, str(Path(__file__).resolve().parent))  # its sibling script, however it is run
from track_eval import EVAL_SEED, machine_info  # noqa: E402


class PassClock:
    """A progress callback that notes wall and CPU time at the per-frame pass's first and last frame."""

    def __init__(self):
        self.first = self.last = None
        self.frames = 0

    def __call__(self, name: str, done: int, fps: float) -> None:
        if name != "track":
            return
        now = (time.perf_counter(), time.process_time())
        if self.first is None:
            self.first = now
        self.last, self.frames = now, done


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--solvers", default="adam,gauss-newton")
    ap.add_argument("--no-gaze", dest="gaze", action="store_false", help="track without the per-frame gaze")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    fitter = Fitter(config=FitConfig(stages="base"))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "talk.mp4"
        write_video(make_talking_video(fitter.model, args.frames, seed=EVAL_SEED), path)
        for round_ in range(args.repeat):
            for solver in args.solvers.split(","):
                clock = PassClock()
                Tracker(fitter, TrackConfig(overlay=False, frame_solver=solver, gaze=args.gaze), clock).run(
                    open_frames(path), Path(tmp) / f"{solver}{round_}")
                n = clock.frames - 1  # frames after the first tick
                wall, cpu = (b - a for a, b in zip(clock.first, clock.last))
                rows.append((round_ + 1, solver, n / wall, 1e3 * cpu / n))
    info = machine_info()
    print(f"{info['machine']}, {info['cpus']} CPUs shared with other jobs; numpy {info['numpy']}, onnxruntime "
          f"{info['onnxruntime']}; seed {EVAL_SEED}, {args.frames} frames, 640 x 480, `--no-overlay`"
          f"{'' if args.gaze else ' --no-gaze'}\n")
    print("| round | per-frame solver | frames/s (per-frame pass) | CPU ms per frame (all threads) |")
    print("|---|---|---|---|")
    for round_, solver, fps, cpu in rows:
        print(f"| {round_} | {solver} ({DEFAULT_ITERATIONS[solver]} iterations) | {fps:.1f} | {cpu:.1f} |")
    for solver in args.solvers.split(","):
        mine = [r for r in rows if r[1] == solver]
        print(f"\n{solver}: median {np.median([r[2] for r in mine]):.1f} frames/s, "
              f"{np.median([r[3] for r in mine]):.1f} CPU ms per frame", end="")
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
