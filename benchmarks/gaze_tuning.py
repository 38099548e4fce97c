"""Tune the gaze's One-Euro filter and blink rule of ``fv-runtime track`` on tuning videos.

    python benchmarks/gaze_tuning.py [--videos 2] [--frames 300] [--seed 2000] [--keep DIR] [--out results.json]

Videos: :func:`fv_training.synth.talking_video.make_talking_video` with ``eyes=True`` (the
bundle's eyeballs on the true identity, a known gaze of fixations, saccades and smooth pursuit),
seeds 2000, 2001, ... (the tuning seeds of ``benchmarks/track_tuning.py``; ``track_eval.py``
evaluates on 1000 on). Each is tracked once with the default settings (``Tracker.run``); its
``params.jsonl`` records per frame and eye the iris model's centre, iris radius and eyelid
opening and the smoothed head pose, so every setting is replayed on the same inputs
(:meth:`fv_runtime.track_gaze.GazeTracker.update`) without tracking again.

Measured per setting, per eye and frame: the angle between the tracked and the true gaze
directions (degrees) on the frames whose eye is open in the truth (its ARKit ``eyeBlink`` weight
under 0.3): median, mean and 95th percentile; the same on the frames the truth's eye is closing
or closed (where the iris model sees an eyelid); the median on the open frames 0.1-0.4 s after a
saccade's start (how fast a jump is followed); and the still gaze's jitter (the mean
frame-to-frame change of the tracked direction on the still segment, degrees per frame, where the
true gaze does not move). ``--keep DIR`` keeps the tracks there and reuses them. Not a test.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import sys
import tempfile
from pathlib import Path

import numpy as np

from fv_runtime import FitConfig, Fitter
from fv_runtime.arkit import readout_of
from fv_runtime.eyes import gaze_rotation
from fv_runtime.track_config import TrackConfig
from fv_runtime.track_gaze import GazeTracker
from fv_training.synth.synthetic_video import write_video
from fv_training.synth.talking_video import make_talking_video

sys.path.insert(0, str(Path(__file__).resolve().parent))  # its sibling script, however it is run
from track_eval import machine_info, still_frames, track_fits  # noqa: E402

TUNING_SEED, BLINK_LIMIT = 2000, 0.3
EYES = ("left", "right")


def directions(angles: np.ndarray) -> np.ndarray:
    """``[..., 3]`` the gaze directions of ``angles [..., 2]`` (yaw, pitch degrees)."""
    flat = np.asarray(angles, np.float64).reshape(-1, 2)
    return np.array([gaze_rotation(*a)[:, 2] for a in flat]).reshape(*np.shape(angles)[:-1], 3)


def angle_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Degrees between the gaze directions of ``a`` and ``b`` (``[..., 2]`` each)."""
    return np.degrees(np.arccos(np.clip((directions(a) * directions(b)).sum(-1), -1, 1)))


def replay(bundle, neutral, camera, records, settings: dict, smooth: bool = True) -> np.ndarray:
    """``[n_frames, 2, 2]`` the gaze angles of ``records`` (a track's params.jsonl) with the
    :class:`GazeTracker` ``settings`` (NaN on frames without a face)."""
    tracker = GazeTracker(bundle, neutral, smooth=smooth, **settings)
    out = np.full((len(records), 2, 2), np.nan)
    for i, r in enumerate(records):
        if not r["face"]:
            tracker.reset()
            continue
        out[i] = tracker.update(*eye_inputs(r), np.asarray(r["pose"]), camera, r["time"]).angles
    return out


def eye_inputs(record: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(iris centre [2, 2] px, iris radius [2] px, openness [2])`` of both eyes in a track's
    params.jsonl ``record`` (a frame with a face): what :meth:`GazeTracker.update` replays."""
    g = record["gaze"]
    return tuple(np.array([g[n][key] for n in EYES]) for key in ("iris_px", "iris_radius_px", "openness"))


def tracked(fitter, video, root: Path, seed: int, frames: int, name: str, **options) -> tuple[list, np.ndarray]:
    """``(params.jsonl records, identity shape)`` of ``video`` tracked with ``options``
    (:func:`track_eval.track_fits`) into ``root/<name><seed>_<frames>``, or read back from there
    when an earlier run left it (``--keep``)."""
    path, out = root / f"talk{seed}_{frames}.mp4", root / f"{name}{seed}_{frames}"
    if (out / "params.jsonl").is_file():
        records = [json.loads(line) for line in (out / "params.jsonl").read_text().splitlines()]
        shape = np.asarray(json.loads((out / "identity" / "params.json").read_text())["params"]["shape"], np.float32)
        return records, shape
    write_video(video, path)
    _, records, shape = track_fits(fitter, path, out, overlay=False, **options)
    return records, shape


def tuning_arguments(description: str) -> argparse.Namespace:
    """The tuning scripts' command line (videos, frames, first seed, ``--keep``, ``--out``)."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--videos", type=int, default=2)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=TUNING_SEED)
    ap.add_argument("--keep", type=Path, default=None, help="keep the tracks here (and reuse them)")
    ap.add_argument("--out", type=Path, default=None)
    return ap.parse_args()


def summary_rows(results: dict[str, list]) -> list[tuple]:
    """Per setting (``results``: name -> one :func:`scores` dict per video) ``(name, open median,
    mean, p95, closed median, after-saccade median, jitter)`` over all the videos."""
    rows = []
    for name, per_video in results.items():
        o = np.concatenate([v["open"] for v in per_video])
        cl = np.concatenate([v["closed"] for v in per_video])
        sac = np.concatenate([v["saccade"] for v in per_video])
        rows.append((name, np.median(o), o.mean(), np.percentile(o, 95), np.median(cl) if len(cl) else np.nan,
                     np.median(sac) if len(sac) else np.nan, float(np.mean([v["jitter"] for v in per_video]))))
    return rows


def print_rows(rows: list[tuple], out: Path | None, best=None) -> None:
    """The Markdown table of :func:`summary_rows`, lowest mean first (``best`` marked), and with
    ``out`` the rows as JSON there."""
    print("| setting | open eyes: median / mean / p95 (deg) | closing or closed: median (deg) | "
          "0.1-0.4 s after a saccade: median (deg) | still jitter (deg/frame) |")
    print("|---|---|---|---|---|")
    for r in sorted(rows, key=lambda r: r[2]):
        mark = " (lowest mean)" if r is best else ""
        print(f"| {r[0]}{mark} | {r[1]:.2f} / {r[2]:.2f} / {r[3]:.2f} | {r[4]:.2f} | {r[5]:.2f} | {r[6]:.3f} |")
    if out:
        out.write_text(json.dumps([dict(zip(("setting", "median", "mean", "p95", "closed_median", "saccade_median",
                                             "jitter"), r)) for r in rows], indent=2, default=float))


def scores(video, angles: np.ndarray, blink: np.ndarray) -> dict:
    """The error measures (module docstring) of tracked ``angles [n, 2, 2]`` against the video's
    gaze; ``blink [n, 2]`` the truth's eyeBlink weights."""
    truth = np.repeat(video.gaze[:, None], 2, 1)
    ok = ~np.isnan(angles[..., 0])
    err = np.where(ok, angle_error(np.nan_to_num(angles), truth), np.nan)
    open_ = ok & (blink < BLINK_LIMIT)
    closed = ok & (blink >= BLINK_LIMIT)
    speed = np.r_[0.0, np.linalg.norm(np.diff(video.gaze, axis=0), axis=1)] * video.fps
    onsets = np.flatnonzero((speed > 100) & (np.r_[0.0, speed[:-1]] <= 100))
    after = np.zeros(len(video.gaze), bool)
    for o in onsets:
        after[o + int(0.1 * video.fps):o + int(0.4 * video.fps) + 1] = True
    still = still_frames(video)
    d = directions(np.nan_to_num(angles[still]))
    jitter = np.degrees(np.arccos(np.clip((d[1:] * d[:-1]).sum(-1), -1, 1))).mean()
    return {"open": err[open_], "closed": err[closed], "saccade": err[open_ & after[:, None]], "jitter": float(jitter)}


def main() -> int:
    args = tuning_arguments(__doc__.split("\n\n")[0])
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    fitter = Fitter(config=FitConfig(stages="base"))
    grid = [{"min_cutoff": mc, "beta": b, "blink": bl, "blink_openness": th}
            for mc, b, bl, th in itertools.product((0.25, 0.5, 1.0, 2.0), (0.0, 0.01, 0.03, 0.1, 0.3),
                                                    ("hold", "rest"), (0.08, 0.12, 0.16))]
    results = {"raw": [], **{json.dumps(s): [] for s in grid}, "rest gaze": []}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) if args.keep is None else args.keep
        root.mkdir(parents=True, exist_ok=True)
        for k in range(args.videos):
            seed = args.seed + k
            video = make_talking_video(fitter.model, args.frames, seed=seed, eyes=True)
            records, shape = tracked(fitter, video, root, seed, args.frames, "out")
            neutral = fitter.model.evaluate(shape).vertices
            camera = fitter.camera(*video.frames.shape[2:0:-1])
            names = readout_of(fitter.bundle).names
            blink = video.weights[:, [names.index("eyeBlinkLeft"), names.index("eyeBlinkRight")]]
            c = TrackConfig()
            base = {"min_cutoff": c.gaze_min_cutoff, "beta": c.gaze_beta, "blink": c.blink,
                    "blink_openness": c.blink_openness}
            results["raw"].append(scores(video, replay(fitter.bundle, neutral, camera, records, base, smooth=False),
                                         blink))
            for s in grid:
                results[json.dumps(s)].append(scores(video, replay(fitter.bundle, neutral, camera, records, s), blink))
            zeros = np.where(np.array([r["face"] for r in records])[:, None, None], 0.0, np.nan) * np.ones((1, 2, 2))
            results["rest gaze"].append(scores(video, zeros, blink))
            logging.getLogger("gaze_tuning").warning("seed %d tracked and replayed", seed)
    print(f"Machine: {machine_info()['machine']}; {args.videos} tuning video(s) of {args.frames} frames, seeds "
          f"{args.seed}...{args.seed + args.videos - 1}\n")
    rows = summary_rows(results)
    print_rows(rows, args.out, best=min((r for r in rows if r[0].startswith("{")), key=lambda r: r[2]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
