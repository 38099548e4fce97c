"""Tune ``fv-runtime track``'s One-Euro filter on tuning videos: still-head jitter against lag.

    python benchmarks/track_tuning.py [--videos 2] [--frames 300] [--out results.json]

Videos: :func:`fv_training.synth.talking_video.make_talking_video` with seeds 2000, 2001, ...
(``benchmarks/track_eval.py`` evaluates on 1000 on, which this never sees). The tracker runs
once per video unsmoothed (``smooth=False``); the filter only reads the fits and never feeds
back, so each setting is applied to those fits afterwards, exactly as the tracker would.

The pose filter (``min_cutoff``, ``beta_angle``, ``beta_translation``) is searched with the
expression unfiltered, then the expression filter (``exp_min_cutoff``, ``beta_exp``) with the
chosen pose filter. Reported per setting, over the videos: the still-head jitter (camera-frame
vertices, mm per frame, as track_eval measures it), the yaw's RMS error on the moving frames
(degrees) and its lag behind the truth (frames, 0.1 steps), the RMS error of the head's
translation about its mean on the moving frames, across the image (x, y) and in depth (mm: the
swaying head's noise and lag; the mean is the fitted identity's size and depth), and the
expression error on all frames (mm). Chosen: the lowest jitter whose yaw RMS error is at most
``--yaw-slack`` degrees, and whose expression and x, y errors at most ``--exp-slack`` and
``--translation-slack`` (fractions) above the unsmoothed fits'; where no setting keeps within
them, the least expression error.

Not a test. Prints Markdown tables.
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
from fv_runtime.one_euro import OneEuroFilter
from fv_runtime.track_config import TrackConfig
from fv_training.synth.synthetic_video import write_video
from fv_training.synth.talking_video import make_talking_video
sys.path.insert(0, str(Path(__file__).resolve().parent))  # its sibling script, however it is run
from track_eval import Metrics, machine_info, still_frames, track_fits  # noqa: E402
from track_speed import lag_frames  # noqa: E402

log = logging.getLogger("track_tuning")
TUNING_SEED = 2000
POSE_GRID = {"min_cutoff": (0.05, 0.2, 1.0), "beta_angle": (2.0, 5.0, 10.0), "beta_translation": (0.5, 1.0, 2.0),
             "beta_depth": (0.02, 0.05, 0.2)}
EXP_GRID = {"exp_min_cutoff": (1.0, 2.0, 4.0, 8.0), "beta_exp": (1.0, 3.0, 10.0)}


def raw_fits(fitter: Fitter, root: Path, seed: int, n_frames: int) -> dict:
    video = make_talking_video(fitter.model, n_frames, seed=seed)
    path = root / f"tune{seed}.mp4"
    write_video(video, path)
    _, recs, shape = track_fits(fitter, path, root / f"tune{seed}", overlay=False, smooth=False)
    ok = np.array([r["face"] for r in recs])
    if not ok.all():
        raise RuntimeError(f"seed {seed}: the track lost the face on {int((~ok).sum())} frame(s)")
    return {"video": video, "shape": shape, "metrics": Metrics(fitter, video),
            "t": np.array([r["time"] for r in recs]), "pose": np.array([r["pose"] for r in recs]),
            "exp": np.array([r["exp"] for r in recs], np.float32)}


def smoothed(values: np.ndarray, t: np.ndarray, min_cutoff, beta, d_cutoff: float = 1.0) -> np.ndarray:
    f = OneEuroFilter(min_cutoff, beta, d_cutoff)
    return np.array([f(v, s) for v, s in zip(values, t)])


def translation_error_mm(fitted: np.ndarray, truth: np.ndarray) -> float:
    """RMS (mm) of the error of fitted translations ``[k, m]`` (model units) about its mean (the
    mean is the fitted identity's size and depth, which no filter changes; what is left is noise
    and lag)."""
    d = fitted - truth
    return float(10 * np.sqrt(((d - d.mean(0)) ** 2).sum(1).mean()))


def score(runs: list[dict], pose_options: dict | None, exp_options: dict | None) -> dict:
    """Jitter, yaw RMS error, lag and expression error over ``runs`` with the filters given
    (``None``: that group unfiltered)."""
    rows = []
    for r in runs:
        pose, exp = r["pose"], r["exp"]
        if pose_options is not None:
            o = pose_options
            pose = smoothed(pose, r["t"], o["min_cutoff"],
                            [o["beta_angle"]] * 3 + [o["beta_translation"]] * 2 + [o["beta_depth"]])
        if exp_options is not None:
            exp = smoothed(exp, r["t"], exp_options["exp_min_cutoff"], exp_options["beta_exp"]).astype(np.float32)
        video, m = r["video"], r["metrics"]
        moving = np.flatnonzero(~video.still)
        yaw, truth = np.degrees(pose[:, 1]), np.degrees(video.poses[:, 1])
        rows.append({"jitter_mm": m.jitter_mm(r["shape"], exp, pose, still_frames(video)),
                     "yaw_rms_deg": float(np.sqrt(np.mean((yaw[moving] - truth[moving]) ** 2))),
                     "lag_frames": lag_frames(yaw[moving], truth[moving]),
                     "exp_mm": float(m.exp_error_mm(exp, np.arange(len(exp))).mean()),
                     "lateral_mm": translation_error_mm(pose[moving, 3:5], video.poses[moving, 3:5]),
                     "depth_mm": translation_error_mm(pose[moving, 5:], video.poses[moving, 5:])})
    return {k: float(np.mean([row[k] for row in rows])) for k in rows[0]}


def search(runs, grid: dict, fixed: dict, group: str, base: dict, yaw_slack: float, exp_slack: float,
           translation_slack: float):
    """Every setting of ``grid`` scored; the chosen one (see the module's docstring)."""
    table = []
    for values in itertools.product(*grid.values()):
        options = dict(zip(grid, values))
        if group == "pose":
            s = score(runs, options, None)
        else:
            s = score(runs, fixed, options)
        table.append((options, s))
    ok = [(o, s) for o, s in table if s["yaw_rms_deg"] <= base["yaw_rms_deg"] + yaw_slack
          and s["exp_mm"] <= base["exp_mm"] * (1 + exp_slack) and s["lateral_mm"] <= base["lateral_mm"] * (1 + translation_slack)]
    if ok:
        return table, min(ok, key=lambda os: os[1]["jitter_mm"])
    log.warning("no %s setting keeps within the slack: taking the one with the least expression error", group)
    return table, min(table, key=lambda os: os[1]["exp_mm"])


def row(label: str, options: dict, s: dict) -> str:
    o = ", ".join(f"{k} {v:g}" for k, v in options.items())
    return (f"| {label} | {o} | {s['jitter_mm']:.3f} | {s['yaw_rms_deg']:.2f} | {s['lag_frames']:.1f} | "
            f"{s['lateral_mm']:.2f} | {s['depth_mm']:.2f} | {s['exp_mm']:.3f} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--videos", type=int, default=2)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--yaw-slack", type=float, default=0.1, help="degrees of yaw RMS error the filter may add")
    ap.add_argument("--exp-slack", type=float, default=0.02, help="fraction of expression error it may add")
    ap.add_argument("--translation-slack", type=float, default=0.1,
                    help="fraction of x, y translation error on the moving frames it may add")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    fitter = Fitter(config=FitConfig(stages="base"))
    with tempfile.TemporaryDirectory() as tmp:
        runs = [raw_fits(fitter, Path(tmp), TUNING_SEED + k, args.frames) for k in range(args.videos)]
    base = score(runs, None, None)
    d = TrackConfig()
    default_pose = {"min_cutoff": d.min_cutoff, "beta_angle": d.beta_angle, "beta_translation": d.beta_translation,
                    "beta_depth": d.beta_depth}
    default_exp = {"exp_min_cutoff": d.exp_min_cutoff or d.min_cutoff, "beta_exp": d.beta_exp}
    pose_table, (pose_best, pose_s) = search(runs, POSE_GRID, {}, "pose", base, args.yaw_slack, args.exp_slack,
                                             args.translation_slack)
    exp_table, (exp_best, exp_s) = search(runs, EXP_GRID, pose_best, "exp", base, args.yaw_slack, args.exp_slack,
                                          args.translation_slack)
    info = machine_info()
    print(f"Tuning videos: seeds {', '.join(str(TUNING_SEED + k) for k in range(args.videos))}, {args.frames} frames; "
          f"{info['machine']}, onnxruntime {info['onnxruntime']}\n")
    print("| filter | setting | still-head jitter (mm/frame) | yaw RMS error (deg) | yaw lag (frames) | "
          "x, y error, moving (mm) | depth error, moving (mm) | expression error (mm) |")
    print("|---|---|---|---|---|---|---|---|")
    print(row("none", {}, base))
    print(row("TrackConfig defaults", {**default_pose, **default_exp}, score(runs, default_pose, default_exp)))
    for options, s in sorted(pose_table, key=lambda os: os[1]["jitter_mm"])[:3]:
        print(row("pose only, lowest jitter", options, s))
    print(row("pose only, chosen", pose_best, pose_s))
    print(row("pose + expression, chosen", {**pose_best, **exp_best}, exp_s))
    if args.out:
        args.out.write_text(json.dumps({"info": info, "base": base, "pose": [[o, s] for o, s in pose_table],
                                        "exp": [[o, s] for o, s in exp_table],
                                        "chosen": {**pose_best, **exp_best}}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
