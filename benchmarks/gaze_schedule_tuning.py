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

import itertools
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
from fv_training.synth.talking_video import make_talking_video

sys.path.insert(0, str(Path(__file__).resolve().parent))  # its sibling scripts, however it is run
from gaze_tuning import EYES, eye_inputs, print_rows, scores, summary_rows, tracked, tuning_arguments  # noqa: E402
from track_eval import machine_info  # noqa: E402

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
        recorded = [r["gaze"][n].get("refined") for n in EYES]

        def refine(start, recorded=recorded):
            angles = np.array([start.angles[e] if recorded[e] is None else recorded[e] for e in range(2)], np.float64)
            return replace(start, angles=angles)

        out[i] = tracker.update(*eye_inputs(r), np.asarray(r["pose"]), camera, r["time"],
                                refine=refine if every else None).angles
    return out


def main() -> int:
    args = tuning_arguments(__doc__.split("\n\n")[0])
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
            records, shape = tracked(fitter, video, root, seed, args.frames, "photometric", gaze_photometric=True)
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
    print_rows(summary_rows(results), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
