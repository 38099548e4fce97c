"""The per-frame solver of ``fv-runtime track`` and its iterations, on the tuning videos.

    python benchmarks/frame_solver_tuning.py [--videos 2] [--frames 300] [--settings adam:10,gauss-newton:1,...]

Videos: those of ``benchmarks/track_tuning.py`` (seeds 2000, 2001, ...; ``benchmarks/track_eval.py``
evaluates on 1000 on, which this never sees). Each setting (``solver:iterations``) tracks every
video once unsmoothed; the One-Euro filter with :class:`~fv_runtime.track_config.TrackConfig`'s
settings is then applied to those fits, as the tracker applies it (it never feeds back), so
the raw and the smoothed fits of one run are both scored. Reported per setting, over the videos:
the mean landmark loss of the frames' fits (the objective both solvers minimise), the
expression error on all frames (mm), the still-head jitter (mm per frame), the yaw's RMS error
(degrees), raw and smoothed, and the per-frame pass's frames per second (a lower bound on
shared cores). The default iterations are the fewest whose loss is within 0.1 % of the
converged one.

Not a test. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

import numpy as np

from fv_runtime import FitConfig, Fitter
from fv_runtime.track_config import TrackConfig
from fv_training.synth.synthetic_video import write_video
from fv_training.synth.talking_video import make_talking_video
sys.path.insert(0, str(Path(__file__).resolve().parent))  # its sibling scripts, however it is run
from track_eval import Metrics, machine_info, track_fits  # noqa: E402
from track_tuning import TUNING_SEED, score  # noqa: E402

log = logging.getLogger("frame_solver_tuning")
DEFAULT_SETTINGS = "adam:10,adam:30,gauss-newton:1,gauss-newton:2,gauss-newton:3,gauss-newton:5"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--videos", type=int, default=2)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--settings", default=DEFAULT_SETTINGS, help="solver:iterations, comma-separated")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    settings = [(s.split(":")[0], int(s.split(":")[1])) for s in args.settings.split(",")]
    fitter = Fitter(config=FitConfig(stages="base"))
    d = TrackConfig()
    pose_filter = {"min_cutoff": d.min_cutoff, "beta_angle": d.beta_angle, "beta_translation": d.beta_translation,
                   "beta_depth": d.beta_depth}
    exp_filter = {"exp_min_cutoff": d.exp_min_cutoff or d.min_cutoff, "beta_exp": d.beta_exp}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        videos = []
        for k in range(args.videos):
            video = make_talking_video(fitter.model, args.frames, seed=TUNING_SEED + k)
            path = Path(tmp) / f"tune{TUNING_SEED + k}.mp4"
            write_video(video, path)
            videos.append((video, path, Metrics(fitter, video)))
        for solver, iterations in settings:
            runs, losses, fps = [], [], []
            for k, (video, path, m) in enumerate(videos):
                speed, recs, shape = track_fits(fitter, path, Path(tmp) / f"{solver}{iterations}_{k}", overlay=False,
                                                smooth=False, frame_solver=solver, frame_iterations=iterations)
                if not all(r["face"] for r in recs):
                    raise RuntimeError(f"seed {TUNING_SEED + k}: the track lost the face")
                runs.append({"video": video, "shape": shape, "metrics": m, "t": np.array([r["time"] for r in recs]),
                             "pose": np.array([r["pose"] for r in recs]),
                             "exp": np.array([r["exp"] for r in recs], np.float32)})
                losses.append(np.mean([r["loss"] for r in recs]))
                fps.append(speed["frames_fps"])
            rows.append((solver, iterations, float(np.mean(losses)), score(runs, None, None),
                         score(runs, pose_filter, exp_filter), float(np.mean(fps))))
            log.warning("%s %d: loss %.4f, expression %.3f mm", solver, iterations, rows[-1][2], rows[-1][3]["exp_mm"])
    info = machine_info()
    print(f"Tuning videos: seeds {', '.join(str(TUNING_SEED + k) for k in range(args.videos))}, {args.frames} frames; "
          f"{info['machine']}, {info['cpus']} CPUs, numpy {info['numpy']}, onnxruntime {info['onnxruntime']}\n")
    print("| solver | iterations | landmark loss | expression error, raw / smoothed (mm) | "
          "still-head jitter, raw / smoothed (mm/frame) | yaw RMS error, raw / smoothed (deg) | frames/s |")
    print("|---|---|---|---|---|---|---|")
    for solver, iterations, loss, raw, smooth, fps in rows:
        print(f"| {solver} | {iterations} | {loss:.4f} | {raw['exp_mm']:.3f} / {smooth['exp_mm']:.3f} | "
              f"{raw['jitter_mm']:.3f} / {smooth['jitter_mm']:.3f} | {raw['yaw_rms_deg']:.2f} / "
              f"{smooth['yaw_rms_deg']:.2f} | {fps:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
