"""Speed of ``fv-runtime track`` and the One-Euro filter's lag and jitter, on synthetic videos.

    python benchmarks/track_speed.py [--frames 60] [--sizes 384,640] [--out results.json]

Videos: :func:`fv_training.synth.synthetic_video.make_video` (one random face of the default
model turning +-30 degrees of yaw and changing expression, 30 frames per second, camera noise
of 2 levels), rendered square at each size.

1. Speed: frames per second of the second pass of :class:`fv_runtime.track.Tracker` (landmarks,
   refiner, per-frame fit, ARKit readout, quality, writing; with and without ``overlay.mp4``),
   with the detector on every frame (``detect_every=1``) and with tracked landmarks (``0``); and
   of the whole command (the keyframe pass and the identity fit included).
2. Smoothing: the tracker run unsmoothed (``smooth=False``) on a moving head and on a still head
   (same face, no motion, no expression change, camera noise only); the default
   :class:`~fv_runtime.track_config.TrackConfig` filter applied to those per-frame fits (what the
   tracker does: the filter only reads the fits). Reported: the yaw's RMS error against the
   truth, its lag (the shift in frames, to 0.1, that best aligns the fitted yaw with the truth),
   and the still head's jitter (mean frame-to-frame change of yaw in degrees, of the head's
   translation in model units, and of the fitted vertices in mm).

Not a test. Prints a Markdown table (machine and versions first).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from fv_runtime import FitConfig, Fitter
from fv_runtime.camera import model_to_camera
from fv_runtime.one_euro import OneEuroFilter
from fv_runtime.track import Tracker
from fv_runtime.track_config import TrackConfig
from fv_runtime.video_io import open_frames
from fv_training.synth.synthetic_video import make_video, write_video

log = logging.getLogger("track_speed")


def records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "params.jsonl").read_text().splitlines()]


def track(fitter, video_path, out, **options):
    t0 = time.perf_counter()
    summary = Tracker(fitter, TrackConfig(**options)).run(open_frames(video_path), out)
    return summary, time.perf_counter() - t0


def lag_frames(fitted: np.ndarray, truth: np.ndarray) -> float:
    """The shift (frames, 0.1 steps, in [-5, 5]) of ``truth`` that best matches ``fitted``
    (positive: the fit is late), by linear interpolation."""
    k = np.arange(len(truth))
    shifts = np.arange(-50, 51) / 10
    err = [np.nanmean((fitted[10:-10] - np.interp(k[10:-10] - s, k, truth)[:]) ** 2) for s in shifts]
    return float(shifts[int(np.argmin(err))])


def smoothing_rows(fitter, root: Path, frames: int, size: int) -> list[dict]:
    cfg = TrackConfig()
    rows = []
    for name, options in (("moving head", {}), ("still head", {"yaw_amplitude": 0.0, "pitch_amplitude": 0.0,
                                                                "exp_scale": 0.0})):
        video = make_video(fitter.model, frames, size, seed=11, noise=2.0, **options)
        path = root / f"{name.replace(' ', '_')}.mp4"
        write_video(video, path)
        track(fitter, path, root / f"out_{path.stem}", smooth=False, overlay=False)
        recs = records(root / f"out_{path.stem}")
        ok = [r for r in recs if r["face"]]
        t = np.array([r["time"] for r in ok])
        raw_pose = np.array([r["pose"] for r in ok])
        raw_exp = np.array([r["exp"] for r in ok])
        pose_f = OneEuroFilter(cfg.min_cutoff, [cfg.beta_angle] * 3 + [cfg.beta_translation] * 2 + [cfg.beta_depth],
                               cfg.d_cutoff)
        exp_f = OneEuroFilter(cfg.min_cutoff if cfg.exp_min_cutoff is None else cfg.exp_min_cutoff, cfg.beta_exp,
                              cfg.d_cutoff)
        smooth_pose = np.array([pose_f(p, s) for p, s in zip(raw_pose, t)])
        smooth_exp = np.array([exp_f(e, s) for e, s in zip(raw_exp, t)])
        truth = np.degrees(video.poses[[r["frame"] for r in ok], 1])
        shape = np.asarray(json.loads((root / f"out_{path.stem}" / "identity" / "params.json").read_text())
                           ["params"]["shape"], np.float32)
        for label, pose, exp in (("none", raw_pose, raw_exp), ("One-Euro", smooth_pose, smooth_exp)):
            yaw = np.degrees(pose[:, 1])
            verts = np.stack([model_to_camera(fitter.model.evaluate(shape, e.astype(np.float32)).vertices, p)
                              for e, p in zip(exp, pose)]) if name == "still head" else None
            row = {"sequence": name, "smoothing": label, "yaw_rms_deg": float(np.sqrt(np.mean((yaw - truth) ** 2))),
                   "yaw_jitter_deg": float(np.abs(np.diff(yaw)).mean()),
                   "translation_jitter": float(np.linalg.norm(np.diff(pose[:, 3:], axis=0), axis=1).mean())}
            if name == "moving head":
                row["lag_frames"] = lag_frames(yaw, truth)
            else:  # camera-frame vertices, cm (the model's unit) -> mm
                row["vertex_jitter_mm"] = float(10 * np.linalg.norm(np.diff(verts, axis=0), axis=2).mean())
            rows.append(row)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--sizes", default="384,640")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    fitter = Fitter(config=FitConfig(stages="base"))
    speed = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for size in (int(s) for s in args.sizes.split(",")):
            video = make_video(fitter.model, args.frames, size, seed=5, noise=2.0)
            path = root / f"v{size}.mp4"
            write_video(video, path)
            for detect_every in (1, 0):
                for overlay in (True, False):
                    summary, total = track(fitter, path, root / f"o{size}_{detect_every}_{overlay}",
                                           detect_every=detect_every, overlay=overlay)
                    speed.append({"size": size, "detector": "every frame" if detect_every else "tracked",
                                  "overlay": overlay, "frames_fps": summary.fps,
                                  "command_fps": summary.frames / total, "detector_runs": summary.detector_runs})
                    log.warning("%s", speed[-1])
        smooth = smoothing_rows(fitter, root, max(args.frames, 60), 384)
    info = {"machine": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
            "onnxruntime": ort.__version__, "opencv": cv2.__version__, "numpy": np.__version__,
            "frames": args.frames}
    print(f"Machine: {info['machine']}, {info['cpus']} CPUs; Python {info['python']}, onnxruntime "
          f"{info['onnxruntime']}, OpenCV {info['opencv']}, numpy {info['numpy']}; {args.frames} frames\n")
    print("| frame size | landmarks | overlay.mp4 | detector runs | frames/s (per-frame pass) | frames/s (whole command) |")
    print("|---|---|---|---|---|---|")
    for r in speed:
        print(f"| {r['size']} x {r['size']} | {r['detector']} | {'yes' if r['overlay'] else 'no'} | "
              f"{r['detector_runs']} | {r['frames_fps']:.1f} | {r['command_fps']:.1f} |")
    print("\n| sequence | smoothing | yaw RMS error (deg) | lag (frames) | yaw jitter (deg/frame) | "
          "translation jitter (cm/frame) | vertex jitter, camera frame (mm/frame) |")
    print("|---|---|---|---|---|---|---|")
    for r in smooth:
        print(f"| {r['sequence']} | {r['smoothing']} | {r['yaw_rms_deg']:.2f} | {r.get('lag_frames', '')} | "
              f"{r['yaw_jitter_deg']:.3f} | {r['translation_jitter']:.3f} | "
              f"{'' if 'vertex_jitter_mm' not in r else format(r['vertex_jitter_mm'], '.3f')} |")
    if args.out:
        args.out.write_text(json.dumps({"info": info, "speed": speed, "smoothing": smooth}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
