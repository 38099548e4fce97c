"""What the gaze costs ``fv-runtime track``: its per-frame pass with and without ``--no-gaze``, run
alternately on the same video on the same warm machine (the load of a shared machine changes
between runs; alternating puts both under the same).

    python benchmarks/track_gaze_speed.py [--frames 150] [--repeat 2] [--seed 1000] [--overlay] [--refine-every 0,10]

The video is :func:`fv_training.synth.talking_video.make_talking_video` with eyes (seed 1000:
``track_eval.py``'s first), one keyframe (the identity pass is not what is timed). Each
``--refine-every`` value is a gaze setting (``TrackConfig.gaze_refine_every``: 0 the iris step
alone, N the photometric refinement every N-th frame calibrating the others), run in turn with
``--no-gaze``. Prints, per run, the per-frame pass's frames per second and the process's CPU
milliseconds per frame (both threads). Not a test.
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
from fv_runtime.track import Tracker
from fv_runtime.track_config import TrackConfig
from fv_runtime.video_io import open_frames
from fv_training.synth.synthetic_video import write_video
from fv_training.synth.talking_video import make_talking_video

sys.path.insert(0, str(Path(__file__).resolve().parent))  # its sibling script, however it is run
from track_eval import machine_info  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--overlay", action="store_true", help="also write overlay.mp4 (the eyes drawn in it)")
    ap.add_argument("--refine-every", default=str(TrackConfig().gaze_refine_every),
                    help="comma-separated gaze_refine_every settings to time (default: the default's)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    fitter = Fitter(config=FitConfig(stages="base"))
    default = TrackConfig().gaze_refine_every
    variants = {}
    for every in (int(v) for v in args.refine_every.split(",")):
        label = "iris step only" if every == 0 else f"refined every {every}th frame, calibrated"
        variants[f"with the gaze, {label}{' (default)' if every == default else ''}"] = {"gaze_refine_every": every}
    variants["`--no-gaze`"] = {"gaze": False}
    rows = {name: [] for name in variants}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "clip.mp4"
        write_video(make_talking_video(fitter.model, args.frames, seed=args.seed, eyes=True), path)
        for k in range(args.repeat):
            for i, (name, options) in enumerate(variants.items()):
                config = TrackConfig(overlay=args.overlay, keyframes=1, keyframe_window=1, **options)
                c0 = time.process_time()
                summary = Tracker(fitter, config).run(open_frames(path), Path(tmp) / f"out{k}_{i}")
                cpu_ms = 1000 * (time.process_time() - c0) / summary.frames
                rows[name].append((summary.fps, cpu_ms))
    info = machine_info()
    print(f"Machine: {info['machine']}, {info['cpus']} CPUs; onnxruntime {info['onnxruntime']}; seed {args.seed}, "
          f"{args.frames} frames of 640 x 480, overlay {'on' if args.overlay else 'off'}\n")
    print("| track | per-frame pass, frames/s (each run) | mean | CPU ms per frame, whole command (each run) |")
    print("|---|---|---|---|")
    for name, runs in rows.items():
        fps = ", ".join(f"{f:.1f}" for f, _ in runs)
        cpu = ", ".join(f"{c:.1f}" for _, c in runs)
        print(f"| {name} | {fps} | {np.mean([f for f, _ in runs]):.1f} | {cpu} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
