"""What the gaze costs ``fv-runtime track``: its per-frame pass with and without ``--no-gaze``, run
alternately on the same video on the same warm machine (the load of a shared machine changes
between runs; alternating puts both under the same).

    python benchmarks/track_gaze_speed.py [--frames 150] [--repeat 2] [--seed 1000] [--overlay]

The video is :func:`fv_training.synth.talking_video.make_talking_video` with eyes (seed 1000:
``track_eval.py``'s first), one keyframe (the identity pass is not what is timed). Prints, per
run, the per-frame pass's frames per second and the process's CPU milliseconds per frame (both
threads). Not a test.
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
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    fitter = Fitter(config=FitConfig(stages="base"))
    rows = {True: [], False: []}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "clip.mp4"
        write_video(make_talking_video(fitter.model, args.frames, seed=args.seed, eyes=True), path)
        for k in range(args.repeat):
            for gaze in (True, False):
                config = TrackConfig(gaze=gaze, overlay=args.overlay, keyframes=1, keyframe_window=1)
                c0 = time.process_time()
                summary = Tracker(fitter, config).run(open_frames(path), Path(tmp) / f"out{k}{gaze}")
                cpu_ms = 1000 * (time.process_time() - c0) / summary.frames
                rows[gaze].append((summary.fps, cpu_ms))
    info = machine_info()
    print(f"Machine: {info['machine']}, {info['cpus']} CPUs; onnxruntime {info['onnxruntime']}; seed {args.seed}, "
          f"{args.frames} frames of 640 x 480, overlay {'on' if args.overlay else 'off'}\n")
    print("| track | per-frame pass, frames/s (each run) | CPU ms per frame, whole command (each run) |")
    print("|---|---|---|")
    for gaze, name in ((True, "with the gaze (default)"), (False, "`--no-gaze`")):
        fps = ", ".join(f"{f:.1f}" for f, _ in rows[gaze])
        cpu = ", ".join(f"{c:.1f}" for _, c in rows[gaze])
        print(f"| {name} | {fps} | {cpu} |")
    print(f"\nmean frames/s: with the gaze {np.mean([f for f, _ in rows[True]]):.1f}, "
          f"without {np.mean([f for f, _ in rows[False]]):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
