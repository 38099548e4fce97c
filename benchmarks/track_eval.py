"""Accuracy and speed of ``fv-runtime track`` on held-out synthetic talking heads (issue 18).

    python benchmarks/track_eval.py [--videos 2] [--frames 300] [--fit-every 10] [--no-eyes] [--out results.json]

Videos: :func:`fv_training.synth.talking_video.make_talking_video`, seeds 1000, 1001, ... (the
One-Euro tuning of ``benchmarks/track_tuning.py`` uses 2000 on): one random face of the default
model turning its head +-40 degrees of yaw (+-10 pitch, +-5 roll), talking, smiling and blinking
(expressions drawn as ARKit weights), then still for the last 2 s; 640 x 480, 30 frames/s, camera
noise of 3 levels, written as MPEG-4 (``mp4v``) and read back as ``track`` reads a video. The
faces have eyes (``eyes=True``: the bundle's eyeballs with a known moving gaze, drawn from their
own random stream, so pose, expression and noise are a seed's as before); ``--no-eyes`` renders
the videos of the first measurements, with holes for eyes.

Measured, per video and over all of them:

1. Speed, frames per second on this machine: ``Tracker.run`` (what ``fv-runtime track`` runs:
   landmarks tracked, the refiner, the per-frame fit, ARKit readout, quality, writing) without and
   with ``overlay.mp4`` (its per-frame pass, and the whole command with the keyframe pass and the
   identity fit), with ``--frame-solver adam`` (the first version's per-frame solver, 10 Adam steps) and
   with ``--more-iterations`` Adam steps; the single-photo fit ``Fitter.fit_image`` (``stages="base"``: detection, 100
   landmark and 20 photometric steps) run on every ``--fit-every``-th frame; MediaPipe alone (the
   floor): the detector and the landmark model on every frame, and the landmark model on the
   previous frame's crop (tracked).
2. Expression error per frame: the mean over the model's vertices of the distance between the
   fitted expression's vertex offsets (``(exp * exp_std) @ exp_basis``) and the truth's, mm; mean
   and 95th percentile over frames. Both fits are compared on the single-photo fit's frames.
3. ARKit weight error: mean absolute error over the 52 weights per frame against the weights that
   made the frame (with eyes, the eyeLook weights of the true gaze); ``truth's readout`` is the readout of the true expression on the true identity
   (the readout's own error: the floor of any fit's).
4. Jitter: the mean frame-to-frame motion of the fitted vertices in the camera frame (pose
   applied) on the still segment (its first 10 frames skipped), mm per frame; the truth's is 0.
   Also the yaw's RMS error (degrees) on the moving frames.
5. Gaze (videos with eyes): per eye and frame the angle between the tracked and the true gaze
   directions (degrees) on the frames whose eye is open in the truth (ARKit ``eyeBlink`` under
   0.3), median and 95th percentile, against the single-photo fit's gaze on the same frames (and
   the rest gaze), and of ``track --gaze-photometric`` and (where the default refines on a
   schedule) ``track --gaze-refine-every 0`` (the iris step alone); frames per second of
   ``track --no-gaze`` and those beside ``track`` in the same run.

Not a test. Prints Markdown tables (machine and versions first); ``--out`` writes JSON.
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
from fv_runtime.arkit import readout_of
from fv_runtime.camera import model_to_camera
from fv_runtime.contract import Names
from fv_runtime.detect import LANDMARK_SIZE, NoFaceError, detect_landmarks, find_faces, landmarks_to_crop
from fv_runtime.eyes import gaze_rotation
from fv_runtime.gaze import eye_look_weights
from fv_runtime.frame_solver import DEFAULT_ITERATIONS
from fv_runtime.track import Tracker
from fv_runtime.track_config import TrackConfig
from fv_runtime.video_io import open_frames
from fv_training.synth.synthetic_video import write_video
from fv_training.synth.talking_video import make_talking_video

log = logging.getLogger("track_eval")
EVAL_SEED, SETTLE, BLINK_LIMIT = 1000, 10, 0.3


def machine_info() -> dict:
    return {"machine": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
            "onnxruntime": ort.__version__, "opencv": cv2.__version__, "numpy": np.__version__}


def records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "params.jsonl").read_text().splitlines()]


class Metrics:
    """The error measures of fits against a :class:`~fv_training.synth.talking_video.TalkingVideo`
    (model units are cm; every distance is reported in mm)."""

    def __init__(self, fitter: Fitter, video):
        a = fitter.bundle.array
        self.model, self.video = fitter.model, video
        self.std = a(Names.EXP_STD).astype(np.float32)
        self.basis = a(Names.EXP_BASIS).astype(np.float32)
        self.readout = readout_of(fitter.bundle)
        self._truth = self.true_weights()

    def exp_error_mm(self, exp: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """``[k]`` per frame: mean vertex distance of ``exp [k, n_exp]``'s offsets to the truth's."""
        d = ((np.asarray(exp, np.float32) - self.video.exps[frames]) * self.std) @ self.basis
        return 10 * np.linalg.norm(d.reshape(len(frames), -1, 3), axis=2).mean(1)

    def true_weights(self) -> np.ndarray:
        """``[n, 52]`` the weights that made the frames; with eyes, the 8 eyeLook weights are the
        true gaze's (:func:`fv_runtime.gaze.eye_look_weights`: the expression drew none)."""
        w = self.video.weights.copy()
        if self.video.gaze is not None:
            names = list(self.readout.names)
            for i, g in enumerate(self.video.gaze):
                for k, v in eye_look_weights(np.array([g, g])).items():
                    w[i, names.index(k)] = v
        return w

    def arkit_error(self, weights: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """``[k]`` per frame: mean absolute error of ``weights [k, 52]`` (against :meth:`true_weights`)."""
        return np.abs(np.asarray(weights) - self._truth[frames]).mean(1)

    def truth_readout_error(self) -> np.ndarray:
        neutral = self.model.evaluate(self.video.shape).vertices
        c = self.readout.coefficients(neutral)
        w = np.stack([self.readout.weights(e, coefficients=c) for e in self.video.exps])
        return self.arkit_error(w, np.arange(len(w)))

    def camera_vertices(self, shape: np.ndarray, exp: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """``[k, n, 3]`` the fitted faces in the camera frame."""
        return np.stack([model_to_camera(self.model.evaluate(shape, e.astype(np.float32)).vertices, p)
                         for e, p in zip(exp, pose)])

    def jitter_mm(self, shape, exp, pose, frames) -> float:
        """Mean frame-to-frame vertex motion (camera frame, mm) over consecutive ``frames``."""
        v = self.camera_vertices(shape, exp[frames], pose[frames])
        return float(10 * np.linalg.norm(np.diff(v, axis=0), axis=2).mean())


def gaze_error_deg(angles: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``[k, 2]`` degrees between the gaze directions of ``angles [k, 2, 2]`` (per eye) and the
    true ``truth [k, 2]`` (both eyes)."""
    def direction(a):
        return np.array([gaze_rotation(*x)[:, 2] for x in np.asarray(a, np.float64).reshape(-1, 2)])

    d = direction(angles).reshape(len(truth), 2, 3)
    t = direction(truth)[:, None]
    return np.degrees(np.arccos(np.clip((d * t).sum(-1), -1, 1)))


def open_eyes(m: Metrics, frames: np.ndarray) -> np.ndarray:
    """``[k, 2] bool`` whether each eye is open in the truth (eyeBlink under :data:`BLINK_LIMIT`)."""
    names = m.readout.names
    return m.video.weights[np.asarray(frames)][:, [names.index("eyeBlinkLeft"), names.index("eyeBlinkRight")]] < BLINK_LIMIT


def record_gaze(r: dict) -> np.ndarray:
    return np.array([[r["gaze"][n]["yaw"], r["gaze"][n]["pitch"]] for n in ("left", "right")])


def still_frames(video) -> np.ndarray:
    """The still segment's frames, its first :data:`SETTLE` skipped."""
    return np.flatnonzero(video.still)[SETTLE:]


def track_fits(fitter: Fitter, path: Path, out: Path, **options) -> tuple[dict, list[dict], np.ndarray]:
    """Run the tracker; ``(speed, records, identity shape)``."""
    t0 = time.perf_counter()
    summary = Tracker(fitter, TrackConfig(**options)).run(open_frames(path), out)
    total = time.perf_counter() - t0
    shape = np.asarray(json.loads((out / "identity" / "params.json").read_text())["params"]["shape"], np.float32)
    speed = {"frames_fps": summary.fps, "command_fps": summary.frames / total, "identity_s": summary.identity_s,
             "detector_runs": summary.detector_runs}
    return speed, records(out), shape


def decoded_frames(path: Path) -> list[np.ndarray]:
    return [rgb for _, rgb in open_frames(path)]


def floor_speed(fitter: Fitter, frames: list[np.ndarray]) -> dict:
    """Frames per second of MediaPipe's models alone: detector + landmark model on every frame,
    and the landmark model on the previous frame's crop (tracked)."""
    det, lms = fitter.bundle.session(Names.FACE_DETECTOR), fitter.bundle.session(Names.FACE_LANDMARKS)
    find_faces(frames[0], det, lms, second_pass=False)  # warm-up
    t0 = time.perf_counter()
    for rgb in frames:
        find_faces(rgb, det, lms, second_pass=False)
    detect_fps = len(frames) / (time.perf_counter() - t0)
    landmarks = find_faces(frames[0], det, lms)[0].landmarks
    t0 = time.perf_counter()
    for rgb in frames:
        landmarks, _ = detect_landmarks(rgb, landmarks_to_crop(landmarks, LANDMARK_SIZE), lms)
    return {"detect_fps": detect_fps, "tracked_fps": len(frames) / (time.perf_counter() - t0)}


def per_frame_fits(fitter: Fitter, frames: list[np.ndarray], picks: np.ndarray) -> tuple[float, dict]:
    """``Fitter.fit_image`` on ``frames[picks]``: ``(frames per second, {frame: result})``."""
    results = {}
    t0 = time.perf_counter()
    for i in picks:
        try:
            results[int(i)] = fitter.fit_image(frames[i])[0]
        except NoFaceError:
            log.warning("single-photo fit: no face in frame %d", i)
    return len(picks) / (time.perf_counter() - t0), results


def weights_of(readout, arkit: dict) -> np.ndarray:
    return np.array([arkit[n] for n in readout.names], np.float32)


def track_errors(m: Metrics, video, recs: list[dict], shape: np.ndarray) -> dict:
    """Per-frame expression and ARKit errors (``{frame: value}``), still-head jitter and yaw RMS
    error of one track's records."""
    n_frames = len(video.frames)
    ok = np.array([r["face"] for r in recs])
    idx = np.flatnonzero(ok)
    exp = np.array([recs[i]["exp"] for i in idx], np.float32)
    pose = np.array([recs[i]["pose"] for i in idx], np.float64)
    arkit = np.stack([weights_of(m.readout, recs[i]["arkit"]) for i in idx])
    still = [i for i in still_frames(video) if ok[i]]
    full_exp, full_pose = np.zeros((n_frames, exp.shape[1]), np.float32), np.zeros((n_frames, 6))
    full_exp[idx], full_pose[idx] = exp, pose
    moving = [k for k, i in enumerate(idx) if not video.still[i]]
    gaze = {}
    if video.gaze is not None and all("gaze" in recs[i] for i in idx):
        err = gaze_error_deg(np.stack([record_gaze(recs[i]) for i in idx]), video.gaze[idx])
        gaze = {int(i): [float(v) for v in e[o]] for i, e, o in zip(idx, err, open_eyes(m, idx))}
    return {"faces": int(ok.sum()), "exp": dict(zip(idx.tolist(), m.exp_error_mm(exp, idx))), "gaze": gaze,
            "arkit": dict(zip(idx.tolist(), m.arkit_error(arkit, idx))),
            "jitter_mm": m.jitter_mm(shape, full_exp, full_pose, np.array(still)) if len(still) > 1 else float("nan"),
            "yaw_rms_deg": float(np.degrees(np.sqrt(np.mean((pose[moving, 1] - video.poses[idx[moving], 1]) ** 2))))}


def evaluate_video(fitter: Fitter, single: Fitter, root: Path, seed: int, n_frames: int, fit_every: int,
                   with_overlay: bool, more_iterations: int, eyes: bool = True) -> dict:
    video = make_talking_video(fitter.model, n_frames, seed=seed, eyes=eyes)
    path = root / f"talk{seed}.mp4"
    write_video(video, path)
    m = Metrics(fitter, video)
    row = {"seed": seed, "frames": n_frames, "truth_readout_arkit": float(m.truth_readout_error().mean())}
    runs = {"track": {"overlay": False}, "track_adam": {"overlay": False, "frame_solver": "adam"}}
    if eyes:
        runs["track_no_gaze"] = {"overlay": False, "gaze": False}
        runs["track_photometric"] = {"overlay": False, "gaze_photometric": True}
        if TrackConfig().gaze_refine_every:
            runs["track_iris_only"] = {"overlay": False, "gaze_refine_every": 0}
    if more_iterations:
        runs["track_more"] = {"overlay": False, "frame_solver": "adam", "frame_iterations": more_iterations}
    errors = {}
    for name, options in runs.items():
        row[name], recs, shape = track_fits(fitter, path, root / f"{name}{seed}", **options)
        errors[name] = track_errors(m, video, recs, shape)
        for key in ("faces", "jitter_mm", "yaw_rms_deg"):
            row[name][key] = errors[name][key]
    if with_overlay:
        row["track_overlay"], *_ = track_fits(fitter, path, root / f"track{seed}_overlay", overlay=True)
    frames = decoded_frames(path)
    row["floor"] = floor_speed(fitter, frames)
    picks = np.arange(0, n_frames, fit_every)
    row["single_fps"], singles = per_frame_fits(single, frames, picks)
    both = np.array([i for i in singles if all(i in e["exp"] for e in errors.values())])
    s_exp = np.stack([singles[i].params["exp"] for i in both])
    s_arkit = np.stack([weights_of(m.readout, singles[i].arkit) for i in both])
    row["single_exp_mm"] = m.exp_error_mm(s_exp, both).tolist()
    row["single_arkit"] = m.arkit_error(s_arkit, both).tolist()
    s_pose = np.stack([singles[i].params["pose"] for i in both])
    row["single_yaw_rms_deg"] = float(np.degrees(np.sqrt(np.mean((s_pose[:, 1] - video.poses[both, 1]) ** 2))))
    if eyes and errors["track"]["gaze"]:
        g_both = [i for i in both if singles[i].gaze is not None and i in errors["track"]["gaze"]]
        open_ = open_eyes(m, np.array(g_both))
        s_err = gaze_error_deg(np.stack([singles[i].gaze.angles for i in g_both]), video.gaze[g_both])
        rest = gaze_error_deg(np.zeros((len(g_both), 2, 2)), video.gaze[g_both])
        row["gaze"] = {"track": [v for vals in errors["track"]["gaze"].values() for v in vals],
                       "track_on_single": [v for i in g_both for v in errors["track"]["gaze"][i]],
                       "photometric": [v for vals in errors["track_photometric"]["gaze"].values() for v in vals],
                       "photometric_on_single": [v for i in g_both for v in errors["track_photometric"]["gaze"][i]],
                       **({"iris_only": [v for vals in errors["track_iris_only"]["gaze"].values() for v in vals],
                           "iris_only_on_single": [v for i in g_both for v in errors["track_iris_only"]["gaze"][i]]}
                          if "track_iris_only" in errors else {}),
                       "single": s_err[open_].tolist(), "rest_on_single": rest[open_].tolist(),
                       "rest": gaze_error_deg(np.zeros((len(video.gaze), 2, 2)), video.gaze)[
                           open_eyes(m, np.arange(len(video.gaze)))].tolist()}
    for name, e in errors.items():
        row[name].update(exp_mm=[float(v) for v in e["exp"].values()], arkit=[float(v) for v in e["arkit"].values()],
                         exp_mm_on_single=[float(e["exp"][i]) for i in both],
                         arkit_on_single=[float(e["arkit"][i]) for i in both])
    log.warning("seed %d: track %.1f frames/s, exp %.3f mm (single %.3f), jitter %.3f mm", seed,
                row["track"]["frames_fps"], np.mean(row["track"]["exp_mm"]), np.mean(row["single_exp_mm"]),
                row["track"]["jitter_mm"])
    return row


def mean_p95(values) -> str:
    v = np.asarray(values, np.float64)
    return f"{v.mean():.3f} / {np.percentile(v, 95):.3f}"


def print_tables(info: dict, rows: list[dict]) -> None:
    print(f"Machine: {info['machine']}, {info['cpus']} CPUs; Python {info['python']}, onnxruntime "
          f"{info['onnxruntime']}, OpenCV {info['opencv']}, numpy {info['numpy']}; {len(rows)} video(s) of "
          f"{rows[0]['frames']} frames, 640 x 480 (seeds {', '.join(str(r['seed']) for r in rows)})\n")

    def mean(key, sub=None):
        return float(np.mean([r[key] if sub is None else r[key][sub] for r in rows if key in r]))

    def cat(key, sub=None):
        return np.concatenate([r[key] if sub is None else r[key][sub] for r in rows])

    solver = TrackConfig().frame_solver
    label = {"track": f"`track --no-overlay` ({DEFAULT_ITERATIONS[solver]} {solver} iterations)",
             "track_adam": f"`track --no-overlay --frame-solver adam` ({DEFAULT_ITERATIONS['adam']} steps)"}
    if "track_no_gaze" in rows[0]:
        label["track_no_gaze"] = "`track --no-overlay --no-gaze`"
        label["track_photometric"] = "`track --no-overlay --gaze-photometric`"
    if "track_iris_only" in rows[0]:
        label["track_iris_only"] = "`track --no-overlay --gaze-refine-every 0` (the iris step alone)"
    if "track_more" in rows[0]:
        label["track_more"] = (f"`track --no-overlay --frame-solver adam --frame-iterations "
                               f"{rows[0]['track_more']['frame_iterations_used']}`")
    print("| what runs on each frame | frames/s |")
    print("|---|---|")
    print(f"| MediaPipe detector + landmark model (the floor) | {mean('floor', 'detect_fps'):.1f} |")
    print(f"| MediaPipe landmark model, tracked crop (the tracking floor) | {mean('floor', 'tracked_fps'):.1f} |")
    for name in label:
        print(f"| {label[name]}, per-frame pass | {mean(name, 'frames_fps'):.1f} |")
        print(f"| {label[name]}, whole command (keyframes, identity) | {mean(name, 'command_fps'):.1f} |")
    if any("track_overlay" in r for r in rows):
        print(f"| `track` with overlay.mp4, per-frame pass | {mean('track_overlay', 'frames_fps'):.1f} |")
        print(f"| `track` with overlay.mp4, whole command | {mean('track_overlay', 'command_fps'):.1f} |")
    print(f"| single-photo fit (`Fitter.fit_image`, base) | {mean('single_fps'):.2f} |")
    print("\n| fit | frames | expression error, mm (mean / p95) | ARKit weight error (mean / p95) | "
          "yaw RMS error (deg) | still-head jitter (mm/frame) |")
    print("|---|---|---|---|---|---|")
    n_single = len(cat("single_exp_mm"))
    for name in label:
        print(f"| {label[name]} | all {len(cat(name, 'exp_mm'))} | {mean_p95(cat(name, 'exp_mm'))} | "
              f"{mean_p95(cat(name, 'arkit'))} | {mean(name, 'yaw_rms_deg'):.2f} | {mean(name, 'jitter_mm'):.3f} |")
        print(f"| {label[name]} | the single fit's {n_single} | {mean_p95(cat(name, 'exp_mm_on_single'))} | "
              f"{mean_p95(cat(name, 'arkit_on_single'))} | | |")
    print(f"| single-photo fit per frame | the same {n_single} | {mean_p95(cat('single_exp_mm'))} | "
          f"{mean_p95(cat('single_arkit'))} | {mean('single_yaw_rms_deg'):.2f} | |")
    print(f"| the truth's own readout | all | 0 | {mean('truth_readout_arkit'):.3f} | | |")
    if all("gaze" in r for r in rows):
        def med_p95(key):
            v = cat("gaze", key)
            return f"{np.median(v):.2f} / {np.percentile(v, 95):.2f}"

        print("\n| gaze (open eyes) | eyes x frames | error, deg (median / p95) |")
        print("|---|---|---|")
        every = TrackConfig().gaze_refine_every
        name = f"`track` (refined every {every}th frame, calibrated)" if every else "`track` (the iris step)"
        print(f"| {name} | all {len(cat('gaze', 'track'))} | {med_p95('track')} |")
        print(f"| {name} | the single fit's {len(cat('gaze', 'single'))} | {med_p95('track_on_single')} |")
        if "iris_only" in rows[0]["gaze"]:
            print(f"| `track --gaze-refine-every 0` (the iris step) | all {len(cat('gaze', 'iris_only'))} | "
                  f"{med_p95('iris_only')} |")
            print(f"| `track --gaze-refine-every 0` | the single fit's {len(cat('gaze', 'single'))} | "
                  f"{med_p95('iris_only_on_single')} |")
        print(f"| `track --gaze-photometric` | all {len(cat('gaze', 'photometric'))} | {med_p95('photometric')} |")
        print(f"| `track --gaze-photometric` | the single fit's {len(cat('gaze', 'single'))} | "
              f"{med_p95('photometric_on_single')} |")
        print(f"| single-photo fit (`fit`) per frame | the same {len(cat('gaze', 'single'))} | {med_p95('single')} |")
        print(f"| the rest gaze (0, 0) | the same | {med_p95('rest_on_single')} |")
        print(f"| the rest gaze (0, 0) | all | {med_p95('rest')} |")
    print("\nStill-head jitter per video (mm/frame): " + ", ".join(format(r["track"]["jitter_mm"], ".3f") for r in rows))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--videos", type=int, default=2)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--fit-every", type=int, default=10, help="the single-photo fit runs on every N-th frame")
    ap.add_argument("--more-iterations", type=int, default=30,
                    help="also track with this many Adam steps per frame (0: not)")
    ap.add_argument("--no-eyes", dest="eyes", action="store_false",
                    help="the videos without eyes (the first measurements'): no gaze is measured")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    fitter = Fitter(config=FitConfig(stages="base"))
    single = Fitter(fitter.bundle, FitConfig(stages="base"))
    with tempfile.TemporaryDirectory() as tmp:
        rows = [evaluate_video(fitter, single, Path(tmp), EVAL_SEED + k, args.frames, args.fit_every, k == 0,
                               args.more_iterations, args.eyes) for k in range(args.videos)]
    for r in rows:
        if "track_more" in r:
            r["track_more"]["frame_iterations_used"] = args.more_iterations
    info = machine_info()
    print_tables(info, rows)
    if args.out:
        args.out.write_text(json.dumps({"info": info, "videos": rows}, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
