"""Where the time of ``fv-runtime track``'s per-frame pass goes, step by step, with the earlier
ways of doing a step timed beside the current ones in the same run (issue 18, docs/tracking.md).

    python benchmarks/track_profile.py [--frames 90] [--repeat 3] [--threads 0,1,2]

On a held-out talking head (:func:`fv_training.synth.talking_video.make_talking_video`, seed
1000, 640 x 480) the landmarks are tracked once, the frames fitted once, and then each step is
timed over all frames, ``--repeat`` times in turn (the best of the repeats is reported: the shared
machine's other jobs only ever add time):

- landmarks: MediaPipe's landmark model on the tracked crop; the bundle's refiner;
- the frame fit's set-up: ``Fitter.prepare_view`` (resamples the frame, as before) against
  ``Fitter.landmark_targets`` (geometry only); the landmark points from the whole mesh
  (``FaceModel.evaluate``) against :class:`fv_runtime.track.IdentityLandmarks`; ``solvePnP``;
- the frame fit: with the first version's 10 Adam steps (one ``fit_landmarks`` graph run each,
  also timed alone) against the default Gauss-Newton solver's iterations (one residual and
  Jacobian evaluation each, also timed alone; :mod:`fv_runtime.frame_solver`);
- the ARKit readout; the quality block;
- the overlay: the whole frame rendered and blended with numpy (before) against the mesh's
  bounding box at scale 1 and at :data:`~fv_runtime.track_outputs.OVERLAY_SCALE` (now), and the
  MPEG-4 encoding of a frame.

``--threads``: onnxruntime intra-op threads of the bundle's sessions (0: onnxruntime's default);
the graph steps are timed with each. Not a test. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from fv_runtime import FitConfig, Fitter
from fv_runtime.arkit import readout_of
from fv_runtime.bundle import load_bundle
from fv_runtime.camera import euler_to_matrix, model_to_screen
from fv_runtime.contract import Names
from fv_runtime.detect import LANDMARK_SIZE, detect_landmarks, landmarks_to_crop
from fv_runtime.face_tracking import LandmarkTracker
from fv_runtime.fitting import initial_pose
from fv_runtime.frame_solver import DEFAULT_ITERATIONS, FrameObjective, linear_landmarks
from fv_runtime.quality import assess_quality
from fv_runtime.refine import refine_landmarks
from fv_runtime.render import render_colours, vertex_normals
from fv_runtime.track import IdentityLandmarks, Tracker, fit_frame
from fv_runtime.track_config import TrackConfig
from fv_runtime.track_outputs import OVERLAY_OPACITY, OVERLAY_SCALE, overlay_frame
from fv_runtime.video_io import OverlayWriter
from fv_training.synth.talking_video import make_talking_video

log = logging.getLogger("track_profile")
ADAM, GAUSS_NEWTON = DEFAULT_ITERATIONS["adam"], DEFAULT_ITERATIONS["gauss-newton"]


def full_frame_overlay(rgb, vertices, pose, camera, triangles):
    """The overlay as the first version drew it: the whole frame rendered, blended with numpy."""
    h, w = rgb.shape[:2]
    screen = model_to_screen(vertices, pose, camera)
    normals = (vertex_normals(vertices, triangles) @ euler_to_matrix(pose[:3]).T).astype(np.float32)
    grey = render_colours(screen, triangles, w, h, normals=normals, light_dir=(0.3, 0.4, 1.0))
    out = rgb.copy()
    on = grey[..., 3] > 0
    out[on] = np.round(OVERLAY_OPACITY * grey[on, :3] + (1 - OVERLAY_OPACITY) * rgb[on]).astype(np.uint8)
    return out


def best_ms(fn, items, repeat: int) -> float:
    """Best over ``repeat`` passes of the mean ms of ``fn(item)`` over ``items``."""
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for item in items:
            fn(item)
        best = min(best, (time.perf_counter() - t0) / len(items))
    return 1000 * best


def profile(fitter: Fitter, video, repeat: int, tmp: Path) -> dict[str, float]:
    cfg = TrackConfig()
    frames = list(video.frames)
    size = (frames[0].shape[1], frames[0].shape[0])
    tracker = LandmarkTracker(fitter)
    faces = [tracker(rgb)[0] for rgb in frames]
    shape = video.shape  # the per-frame steps do not depend on which identity is held
    points = IdentityLandmarks(fitter, shape)
    camera = fitter.camera(*size)
    fits, exp = [], np.zeros(fitter.model.dims["exp"], np.float32)
    for face in faces:
        params, report = fit_frame(fitter, face, size, points, exp, cfg.frame_iterations)
        exp = params["exp"]
        fits.append((params, report))
    items = list(zip(frames, faces, fits, [np.zeros_like(exp)] + [p["exp"] for p, _ in fits[:-1]]))
    session = fitter.bundle.session(Names.FACE_LANDMARKS)
    refiner = fitter.bundle.session(Names.LANDMARK_REFINER) if fitter.refines_landmarks else None
    use = fitter.lm_weight >= np.median(fitter.lm_weight)
    readout = readout_of(fitter.bundle)
    coefficients = readout.coefficients(fitter.model.evaluate(shape).vertices)
    tri = fitter.model.triangles
    verts = {id(face): fitter.model.evaluate(shape, p["exp"]).vertices for _, face, (p, _), _ in items}
    writer = OverlayWriter(tmp / "o.mp4", 30.0, size)

    def stage_only(it):
        rgb, face, _, prev = it
        target, depth, cam = fitter.landmark_targets(face, *size)
        feeds = fitter.landmark_feeds(target, depth, cam)
        p = {"shape": points.shape, "exp": prev, "pose": np.zeros(6, np.float32)}
        for _ in range(ADAM):
            fitter.landmark_gradient(feeds, p)

    def jacobian_only(it):
        _, face, (params, _), prev = it
        target, depth, cam = fitter.landmark_targets(face, *size)
        objective = FrameObjective(*linear_landmarks(points), fitter.landmark_feeds(target, depth, cam), points.shape)
        objective.residuals(np.concatenate([prev, params["pose"]]).astype(np.float64))

    steps = {
        "landmark model (tracked crop)": lambda it: detect_landmarks(
            it[0], landmarks_to_crop(it[1].landmarks, LANDMARK_SIZE), session),
        "landmark refiner": (lambda it: refine_landmarks(it[0], it[1], refiner)) if refiner else None,
        "set-up: Fitter.prepare_view (before)": lambda it: fitter.prepare_view(it[0], it[1]),
        "set-up: Fitter.landmark_targets (now)": lambda it: fitter.landmark_targets(it[1], *size),
        "landmark points: whole mesh (before)": lambda it: fitter._landmark_points(
            fitter.model.evaluate(shape, it[3]).vertices),
        "landmark points: IdentityLandmarks (now)": lambda it: points.points(it[3]),
        "solvePnP start": lambda it: initial_pose(points.points(it[3])[use],
                                                  fitter.landmark_targets(it[1], *size)[0][use],
                                                  fitter.landmark_targets(it[1], *size)[2]),
        f"{ADAM} fit_landmarks graph runs": stage_only,
        f"whole frame fit (fit_frame, {ADAM} Adam steps: before)": lambda it: fit_frame(
            fitter, it[1], size, points, it[3], ADAM, solver="adam"),
        "Gauss-Newton: one residual and Jacobian evaluation": jacobian_only,
        f"whole frame fit (fit_frame, {GAUSS_NEWTON} Gauss-Newton iterations: now)": lambda it: fit_frame(
            fitter, it[1], size, points, it[3], GAUSS_NEWTON, solver="gauss-newton"),
        "ARKit readout": lambda it: readout.weights(it[2][0]["exp"], coefficients=coefficients),
        "mesh for the overlay (FaceModel.evaluate)": lambda it: fitter.model.evaluate(shape, it[2][0]["exp"]),
        "overlay: whole frame, numpy blend (before)": lambda it: full_frame_overlay(
            it[0], verts[id(it[1])], it[2][0]["pose"], camera, tri),
        "overlay: bounding box, scale 1": lambda it: overlay_frame(
            it[0], verts[id(it[1])], it[2][0]["pose"], camera, tri, scale=1.0),
        f"overlay: bounding box, scale {OVERLAY_SCALE} (now)": lambda it: overlay_frame(
            it[0], verts[id(it[1])], it[2][0]["pose"], camera, tri),
        "overlay: MPEG-4 encode": lambda it: writer.write(it[0]),
    }
    tr = Tracker(fitter, cfg)
    identity = SimpleNamespace(shape=shape, tex=video.tex, light=np.zeros(27, np.float32),
                               result=SimpleNamespace(colours=None))  # what _frame_result reads

    def quality(it):
        rgb, face, (p, report), _ = it
        lm2d = model_to_screen(points.points(p["exp"]), p["pose"], camera)[:, :2].astype(np.float32)
        assess_quality(tr._frame_result(face, identity, p["pose"], p["exp"], lm2d, camera, report, 0, size), rgb)

    steps["quality block"] = quality
    out = {name: best_ms(fn, items, repeat) for name, fn in steps.items() if fn is not None}
    writer.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", default="0", help="comma-separated intra-op thread counts (0: default)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    base = Fitter(config=FitConfig(stages="base"))
    video = make_talking_video(base.model, args.frames, seed=1000)
    columns = {}
    with tempfile.TemporaryDirectory() as tmp:
        for threads in (int(t) for t in args.threads.split(",")):
            bundle = load_bundle(None)
            bundle.threads = threads or None
            fitter = Fitter(bundle, FitConfig(stages="base"))
            columns[threads] = profile(fitter, video, args.repeat, Path(tmp))
    names = list(next(iter(columns.values())))
    heads = [f"ms/frame ({'default' if t == 0 else t} thread{'s' if t != 1 else ''})" for t in columns]
    print(f"{args.frames} frames, 640 x 480, best of {args.repeat}\n")
    print("| step | " + " | ".join(heads) + " |")
    print("|---|" + "---|" * len(heads))
    for n in names:
        print(f"| {n} | " + " | ".join(f"{columns[t][n]:.2f}" for t in columns) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
