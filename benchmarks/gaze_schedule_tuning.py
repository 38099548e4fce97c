"""Tune ``fv-runtime track``'s refinement schedule and gaze calibration on tuning videos.

    python benchmarks/gaze_schedule_tuning.py [--videos 2] [--frames 300] [--seed 2000] [--keep DIR] [--out results.json]

Videos: :func:`fv_training.synth.talking_video.make_talking_video` with ``eyes=True``, the tuning
seeds of ``benchmarks/gaze_tuning.py`` (2000, 2001, ...; ``track_eval.py`` evaluates on 1000 on).
Each is tracked once with ``gaze_photometric`` (the photometric refinement on every frame, from
the frame's uncorrected iris step); its ``params.jsonl`` records per frame and eye the iris
model's centre, radius, lid opening, the smoothed pose and the refinement's angles
(``refined``), so every schedule and calibration is replayed on the same inputs
(:meth:`fv_runtime.track_gaze.GazeTracker.update` with ``refine`` returning the recorded
refinement on the frames the schedule picks) without tracking again. The replay starts each
refinement from the uncorrected iris step (the track's own runs start it from the calibrated
one; how much that changes the refinement is not measured here: ``track_eval.py`` scores the
track itself).

Scores as ``gaze_tuning.py`` (open-eye error median / mean / p95, closing eyes, after saccades,
still-gaze jitter). Not a test.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from fv_runtime import FitConfig, Fitter
from fv_runtime.arkit import readout_of
from fv_runtime.gaze_calibration import CalibrationConfig
from fv_runtime.track_config import TrackConfig
from fv_runtime.track_gaze import GazeTracker
from fv_training.synth.synthetic_video import write_video
from fv_training.synth.talking_video import make_talking_video

sys.path.insert(0, str(Path(__file__).resolve().parent))  # its sibling scripts, however it is run
from gaze_tuning import EYES, TUNING_SEED, scores  # noqa: E402
from track_eval import machine_info, track_fits  # noqa: E402

log = logging.getLogger("gaze_schedule_tuning")


def replay(bundle, neutral, camera, records, every: int, calibration: CalibrationConfig | None,
           keep_refined: bool = True) -> np.ndarray:
    """``[n_frames, 2, 2]`` the tracked gaze of ``records`` (a ``gaze_photometric`` track's)
    refined every ``every``-th open-eyed frame (0: never) and calibrated by ``calibration``
    (``None``: not), with the default filter and blink rule (NaN without a face)."""
    c = TrackConfig()
    tracker = GazeTracker(bundle, neutral, c.gaze_min_cutoff, c.gaze_beta, c.d_cutoff, c.blink, c.blink_openness,
                          refine_every=max(every, 1), calibration=calibration, keep_refined=keep_refined)
    out = np.full((len(records), 2, 2), np.nan)
    for i, r in enumerate(records):
        if not r["face"]:
            tracker.reset()
            continue
        g = r["gaze"]
        target = np.array([g[n]["iris_px"] for n in EYES])
        radius = np.array([g[n]["iris_radius_px"] for n in EYES])
        openness = np.array([g[n]["openness"] for n in EYES])
        recorded = [g[n].get("refined") for n in EYES]

        def refine(start, recorded=recorded):
            angles = np.array([start.angles[e] if recorded[e] is None else recorded[e] for e in range(2)], np.float64)
            return replace(start, angles=angles)

        out[i] = tracker.update(target, radius, openness, np.asarray(r["pose"]), camera, r["time"],
                                refine=refine if every else None).angles
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--videos", type=int, default=2)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=TUNING_SEED)
    ap.add_argument("--keep", type=Path, default=None, help="keep the tracks here (and reuse them)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    fitter = Fitter(config=FitConfig(stages="base"))
    base = CalibrationConfig()
    calibrations = {"none": None}
    for sg, so, sr, mem, hub in itertools.product((0.5, 1.0, 2.0), (5.0, 10.0), (2.0, 5.0, 10.0), (0.0, 30.0, 100.0),
                                                  (4.0, 8.0, math.inf)):
        calibrations[f"gain {sg}, offset {so}, refined {sr}, memory {mem:g}, huber {hub:g}"] = replace(
            base, sigma_gain=sg, sigma_offset_deg=so, sigma_refined_deg=sr, memory=mem, huber_deg=hub)
    schedules = (0, 1, 2, 3, 5, 10, 15, 20, 30)
    results: dict[str, list] = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) if args.keep is None else args.keep
        root.mkdir(parents=True, exist_ok=True)
        for k in range(args.videos):
            seed = args.seed + k
            video = make_talking_video(fitter.model, args.frames, seed=seed, eyes=True)
            path, out = root / f"talk{seed}_{args.frames}.mp4", root / f"photometric{seed}_{args.frames}"
            if (out / "params.jsonl").is_file():
                records = [json.loads(line) for line in (out / "params.jsonl").read_text().splitlines()]
                shape = np.asarray(json.loads((out / "identity" / "params.json").read_text())["params"]["shape"],
                                   np.float32)
            else:
                write_video(video, path)
                _, records, shape = track_fits(fitter, path, out, overlay=False, gaze_photometric=True)
            neutral = fitter.model.evaluate(shape).vertices
            camera = fitter.camera(*video.frames.shape[2:0:-1])
            names = readout_of(fitter.bundle).names
            blink = video.weights[:, [names.index("eyeBlinkLeft"), names.index("eyeBlinkRight")]]
            for every in schedules:
                for cname, cal in calibrations.items():
                    if every in (0, 1) and cal is not None:
                        continue  # nothing to calibrate from / every frame refined: the calibration is moot
                    if every not in (0, 1, 10, 20) and cal not in (None, base):
                        continue  # the whole calibration grid at 10 and 20 frames, the default elsewhere
                    name = f"every {every}, calibration {cname}" if every else "iris step only"
                    angles = replay(fitter.bundle, neutral, camera, records, every, cal)
                    results.setdefault(name, []).append(scores(video, angles, blink))
                    if cal == base:  # the refined frames through the calibration instead of as refined
                        angles = replay(fitter.bundle, neutral, camera, records, every, cal, keep_refined=False)
                        results.setdefault(name + ", refined frames calibrated", []).append(
                            scores(video, angles, blink))
            zeros = np.where(np.array([r["face"] for r in records])[:, None, None], 0.0, np.nan) * np.ones((1, 2, 2))
            results.setdefault("the rest gaze", []).append(scores(video, zeros, blink))
            log.warning("seed %d tracked and replayed", seed)
    print(f"Machine: {machine_info()['machine']}; {args.videos} tuning video(s) of {args.frames} frames, seeds "
          f"{args.seed}...{args.seed + args.videos - 1}; default calibration: {base}\n")
    print("| setting | open eyes: median / mean / p95 (deg) | closing or closed: median (deg) | "
          "0.1-0.4 s after a saccade: median (deg) | still jitter (deg/frame) |")
    print("|---|---|---|---|---|")
    rows = []
    for name, per_video in results.items():
        o = np.concatenate([v["open"] for v in per_video])
        cl = np.concatenate([v["closed"] for v in per_video])
        sac = np.concatenate([v["saccade"] for v in per_video])
        rows.append((name, np.median(o), o.mean(), np.percentile(o, 95), np.median(cl) if len(cl) else np.nan,
                     np.median(sac) if len(sac) else np.nan, float(np.mean([v["jitter"] for v in per_video]))))
    for r in sorted(rows, key=lambda r: r[2]):
        print(f"| {r[0]} | {r[1]:.2f} / {r[2]:.2f} / {r[3]:.2f} | {r[4]:.2f} | {r[5]:.2f} | {r[6]:.3f} |")
    if args.out:
        args.out.write_text(json.dumps([dict(zip(("setting", "median", "mean", "p95", "closed_median", "saccade_median",
                                                  "jitter"), r)) for r in rows], indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
