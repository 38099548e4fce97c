"""Video tracking (``fv-runtime track``; docs/tracking.md): per-frame head pose and expression of
one face, with one identity for the whole video.

Two passes over the frames:

1. **identity**: the landmarks are tracked (:class:`~fv_runtime.face_tracking.LandmarkTracker`)
   over the first ``keyframe_window`` frames with a face; each gets a rough head pose
   (``solvePnP`` on the mean face) and :class:`~fv_runtime.face_tracking.KeyframePicker` keeps
   ``keyframes`` of them spread over yaw and pitch; the identity (shape, albedo) is fitted on
   them (:func:`fit_identity`) and then held for the whole video: the expression coefficients of
   every frame are then offsets of one face, ``identity/`` is the face every frame's expression
   applies to, and nothing pops when a new view arrives. (Updating it as views arrive would
   change the meaning of the frames already written.)
2. **frames**: the landmarks are tracked again from the first frame, a frame or two ahead in a
   second thread (:func:`~fv_runtime.face_tracking.tracked_frames`); each frame with a face
   fits expression and pose (:func:`fit_frame`: ``frame_iterations`` landmark steps, the
   identity held, warm-started from the previous frame's expression, the pose from ``solvePnP``
   on the current model), smoothed by a One-Euro filter (:mod:`fv_runtime.one_euro`) whose
   memory is cleared when the face is lost, and written (:mod:`fv_runtime.track_outputs`).

Everything is written into a staged folder (:func:`~fv_runtime.atomic.staged_directory`): an
interrupted or failed track leaves no partial output folder.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .arkit import readout_of
from .atomic import staged_directory
from .camera import model_to_screen
from .config import ConfigError
from .contract import Names
from .face_tracking import KeyframePicker, Keyframe, LandmarkTracker, in_thread, tracked_frames
from .fit_outputs import write_fit_outputs
from .fit_result import FitResult, StageReport
from .eyes import eye_model_of
from .fitting import Fitter, initial_pose, run_stage
from .frame_solver import DEFAULT_ITERATIONS, FRAME_SOLVERS, FrameObjective, linear_landmarks, solve_frame
from .gaze import with_eye_look
from .gaze_calibration import CalibrationConfig
from .image_io import as_rgb_image
from .one_euro import OneEuroFilter
from .quality import assess_quality
from .track_config import TrackConfig
from .gaze_photometric import refine_gaze
from .track_gaze import TRACK_PHOTO_CONFIG, GazeTracker, gaze_available, gaze_record, with_eyes
from .track_outputs import IDENTITY_DIR, TrackFiles, eye_vertex_colours, frame_record, overlay_frame
from .video_io import FrameSource, VideoError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Identity:
    """The face a video's frames are fitted with.

    Attributes:
        shape: ``[n_shape] float32``; tex: ``[n_tex] float32``; light ``[27]`` (of the fit).
        neutral: ``[n_vertices, 3] float32`` the neutral face (model frame).
        result: the fit it came from, with the expression removed (``identity/`` is written from
            it); image: ``[H, W, 3] uint8`` that fit's frame.
        keyframes: indices of the frames it was fitted on; method: how (``"single keyframe"``).
    """

    shape: np.ndarray
    tex: np.ndarray
    light: np.ndarray
    neutral: np.ndarray
    result: FitResult
    image: np.ndarray
    keyframes: tuple[int, ...]
    method: str


@dataclass(frozen=True)
class TrackSummary:
    """What a track did: frames read, frames with a face, detector runs (second pass), the
    identity's keyframes, seconds of each pass and frames per second of the second."""

    frames: int
    faces: int
    detector_runs: int
    keyframes: tuple[int, ...]
    identity_s: float
    frames_s: float

    @property
    def fps(self) -> float:
        return self.frames / max(self.frames_s, 1e-9)


def fit_identity(fitter: Fitter, keyframes: list[Keyframe]) -> Identity:
    """The identity of a video from its keyframes (most frontal first): one shape and albedo fitted
    jointly to all of them (:func:`fv_runtime.multi_view.fit_same_person`, with each keyframe's
    tracked landmarks), the single keyframe's own fit when there is one keyframe. It is held for
    the whole video (docs/tracking.md says why)."""
    if len(keyframes) == 1:
        return _single_keyframe_identity(fitter, keyframes)
    return _joint_keyframe_identity(fitter, keyframes)


def keyframe_joint_config():
    """The joint stage of the keyframes' identity: :class:`~fv_runtime.multi_view.JointConfig`'s
    defaults with its steps and shape prior of before session 25 (60 steps, ``w_shape`` 0.003).
    The defaults since (200 steps, 0.001) were chosen on 8 varied photos of a person and take
    about 3x the joint stage's time; the tracker's 5 keyframes of one turning head were measured
    with these (docs/tracking.md)."""
    from .multi_view import JointConfig

    return JointConfig(iterations=60, w_shape=0.003)


def _joint_keyframe_identity(fitter: Fitter, keyframes: list[Keyframe]) -> Identity:
    from .multi_view import fit_same_person

    joint = fit_same_person(fitter, [k.rgb for k in keyframes], names=[f"frame {k.index}" for k in keyframes],
                            config=keyframe_joint_config(), faces=[k.face for k in keyframes])
    used = [(k, r) for k, r in zip(keyframes, joint.per_photo) if isinstance(r, FitResult)]
    key, fitted = used[0]  # the most frontal keyframe that fitted: identity/ is written over its frame
    params = {**fitted.params, "exp": np.zeros_like(fitted.params["exp"])}
    result = dataclasses.replace(fitted, params=params, vertices=joint.identity_vertices,
                                 colours=joint.identity_colours)
    return Identity(joint.shape, joint.tex, params["light"], joint.identity_vertices, result, key.rgb,
                    tuple(k.index for k, _ in used), f"joint fit of {len(used)} keyframes")


def _single_keyframe_identity(fitter: Fitter, keyframes: list[Keyframe]) -> Identity:
    key = keyframes[0]
    image = as_rgb_image(key.rgb, f"frame {key.index}")
    fitted = fitter.fit_face(image, key.face)
    params = {**fitted.params, "exp": np.zeros_like(fitted.params["exp"])}
    neutral = fitter.model.evaluate(params["shape"], None, params["tex"])
    result = dataclasses.replace(fitted, params=params, vertices=neutral.vertices, colours=neutral.colours)
    return Identity(params["shape"], params["tex"], params["light"], neutral.vertices, result, key.rgb,
                    (key.index,), "single keyframe")


def rough_pose(fitter: Fitter, rgb: np.ndarray, face) -> tuple[float, float]:
    """``(yaw, pitch)`` degrees of a face from ``solvePnP`` on the mean face's landmarks (the fit's
    starting pose): what keyframes are picked by."""
    h, w = rgb.shape[:2]
    target, _, camera = fitter.landmark_targets(face, w, h)
    pose = fitter._initial_pose(target, camera)
    return float(np.degrees(pose[1])), float(np.degrees(pose[0]))


class IdentityLandmarks:
    """The model's 468 landmark points of one identity with any expression, without evaluating
    the whole mesh (each frame's fit needs only them): the identity's vertices under the
    landmarks and their rows of the expression basis, taken once.

    Args:
        fitter: the :class:`~fv_runtime.fitting.Fitter`; shape: ``[n_shape]`` the identity.
    """

    def __init__(self, fitter: Fitter, shape: np.ndarray):
        self.shape = np.array(shape, np.float32)
        used, self._index = np.unique(fitter.lm_vertices, return_inverse=True)
        self._bary = fitter.lm_bary[..., None].astype(np.float32)
        n_exp = fitter.model.dims["exp"]
        a = fitter.bundle.array
        self._neutral = fitter.model.evaluate(shape).vertices[used]
        basis = a(Names.EXP_BASIS).reshape(n_exp, -1, 3)[:, used].astype(np.float32)
        self._basis = (basis * a(Names.EXP_STD).astype(np.float32)[:, None, None]).reshape(n_exp, -1)

    def points(self, exp: np.ndarray) -> np.ndarray:
        """``[468, 3] float32`` the landmark points (model frame) with the expression ``exp [n_exp]``."""
        v = self._neutral + (np.asarray(exp, np.float32) @ self._basis).reshape(-1, 3)
        return (v[self._index] * self._bary).sum(1)


def fit_frame(fitter: Fitter, face, size: tuple[int, int], landmarks: IdentityLandmarks, exp: np.ndarray,
              iterations: int | None, previous_pose: np.ndarray | None = None, solver: str = FRAME_SOLVERS[0]
              ) -> tuple[dict[str, np.ndarray], StageReport]:
    """Expression and pose of one ``size = (width, height)`` frame's ``face`` with the identity
    held (``landmarks``: its :class:`IdentityLandmarks`, whose shape the parameters carry).

    The pose starts from ``solvePnP`` between the current model's landmarks (the identity with the
    starting expression ``exp``, the previous frame's) and the frame's, so fast head motion does
    not have to be caught up by the optimiser, or from ``previous_pose`` (the previous frame's
    fit) where that has the lower loss: on a still head ``solvePnP`` on noisy landmarks moves by
    about a millimetre from frame to frame, three times the fits' jitter from the previous pose
    (docs/tracking.md). Then ``iterations`` (``None``: the solver's default,
    :data:`~fv_runtime.frame_solver.DEFAULT_ITERATIONS`) of the ``solver`` minimise the landmark
    stage's objective over expression and pose: ``"gauss-newton"``
    (:func:`~fv_runtime.frame_solver.solve_frame`, Levenberg-Marquardt iterations on the same
    objective in numpy) or ``"adam"`` (Adam steps of the ``fit_landmarks`` graph). Only the
    landmark term is fitted, so the frame is never resampled
    (:meth:`~fv_runtime.fitting.Fitter.landmark_targets`). Returns the parameters (``shape``,
    ``exp``, ``pose``) and the stage's report.

    Raises:
        ConfigError: an unknown ``solver``."""
    if solver not in FRAME_SOLVERS:
        raise ConfigError(f"frame-solver must be one of {', '.join(FRAME_SOLVERS)}, got {solver!r}")
    iterations = DEFAULT_ITERATIONS[solver] if iterations is None else iterations
    target, depth, camera = fitter.landmark_targets(face, *size)
    use = fitter.lm_weight >= np.median(fitter.lm_weight)
    params = {"shape": landmarks.shape.copy(), "exp": np.array(exp, np.float32),
              "pose": initial_pose(landmarks.points(exp)[use], target[use], camera)}
    feeds = fitter.landmark_feeds(target, depth, camera)
    objective = FrameObjective(*linear_landmarks(landmarks), feeds, landmarks.shape) if solver == "gauss-newton" else None
    if previous_pose is not None:
        held = {**params, "pose": np.array(previous_pose, np.float32)}
        if objective is not None:
            if objective.loss(held["exp"], held["pose"]) < objective.loss(params["exp"], params["pose"]):
                params = held
        elif fitter.landmark_gradient(feeds, held)[0] < fitter.landmark_gradient(feeds, params)[0]:
            params = held
    if objective is not None:
        return params, solve_frame(objective, params, iterations)

    def step(p, it):
        loss, grads, _ = fitter.landmark_gradient(feeds, p)
        return loss, grads, ()

    report, _ = run_stage(Names.FIT_LANDMARKS, step, params, fitter._lr(("shape", "exp", "pose")), iterations,
                          fitter.config.divergence_factor, lambda it: ("shape",))
    return params, report


class Tracker:
    """Tracks one face through a :class:`~fv_runtime.video_io.FrameSource`.

    Args:
        fitter: the :class:`~fv_runtime.fitting.Fitter` (its config fits the identity; phases 2
            and 3 are never run).
        config: a :class:`~fv_runtime.track_config.TrackConfig`.
        progress: ``progress(pass_name, frames_done, fps)`` after each frame, or ``None``.
    """

    def __init__(self, fitter: Fitter, config: TrackConfig | None = None, progress=None):
        self.fitter = fitter
        self.config = config or TrackConfig()
        self.progress = progress
        self.readout = readout_of(fitter.bundle)
        if self.readout is None:
            log.warning("bundle %s has no ARKit readout: arkit.csv gets the head rotation only "
                        "(fv-export arkit adds one)", fitter.bundle.root)
        self.gaze = self.config.gaze and gaze_available(fitter.bundle)
        if self.config.gaze and not self.gaze:
            log.warning("bundle %s has no eyes or no iris model: no gaze is tracked (fv-export eyes, fv-export iris "
                        "add them)", fitter.bundle.root)

    def _tick(self, name: str, done: int, t0: float) -> None:
        if self.progress:
            self.progress(name, done, done / max(time.perf_counter() - t0, 1e-9))

    def pick_keyframes(self, source: FrameSource) -> list[Keyframe]:
        """The first pass: keyframes among the first ``keyframe_window`` frames with a face.

        Raises:
            VideoError: no frame has a face."""
        c = self.config
        tracker = LandmarkTracker(self.fitter, c.detect_every, c.presence_threshold)
        picker = KeyframePicker(c.keyframes)
        seen = 0
        t0 = time.perf_counter()
        for index, rgb in source:
            face, _ = tracker(rgb, f"frame {index}")
            if face is not None:
                yaw, pitch = rough_pose(self.fitter, rgb, face)
                picker.offer(Keyframe(index, rgb, face, yaw, pitch))
                seen += 1
            self._tick("keyframes", index + 1, t0)
            if seen >= c.keyframe_window:
                break
        if not picker.kept:
            raise VideoError(f"no face found in any frame of {source.path}")
        frames = picker.frames()
        log.info("%s: keyframes %s (yaw/pitch %s degrees) from %d frame(s) with a face", source.name,
                 [f.index for f in frames], [(round(f.yaw), round(f.pitch)) for f in frames], seen)
        return frames

    def run(self, source: FrameSource, out: Path | str, formats=("obj", "glb")) -> TrackSummary:
        """Track ``source`` and write ``out`` (replacing it only once complete).

        Raises:
            VideoError: unreadable frames, or no face in any frame (nothing is written)."""
        fitter, c = self.fitter, self.config
        t0 = time.perf_counter()
        identity = fit_identity(fitter, self.pick_keyframes(source))
        identity_s = time.perf_counter() - t0
        coefficients = None if self.readout is None else self.readout.coefficients(identity.neutral)
        pose_filter = OneEuroFilter(c.min_cutoff, [c.beta_angle] * 3 + [c.beta_translation] * 2 + [c.beta_depth],
                                    c.d_cutoff)
        exp_filter = OneEuroFilter(c.min_cutoff if c.exp_min_cutoff is None else c.exp_min_cutoff, c.beta_exp,
                                   c.d_cutoff)
        tracker = LandmarkTracker(fitter, c.detect_every, c.presence_threshold)
        frames_in = tracked_frames(source, tracker)  # read and landmarked in a second thread
        if self.gaze:  # the iris model in a third, a frame or two behind (track_gaze.with_eyes)
            frames_in = in_thread(with_eyes(frames_in, fitter.bundle), name="fv-eyes")
        gazes = eyes_overlay = None
        if self.gaze:
            # --gaze-photometric refines every frame as it is; else every gaze_refine_every-th, calibrating the rest
            calibrated = c.gaze_refine_every > 0 and not c.gaze_photometric
            gazes = GazeTracker(fitter.bundle, identity.neutral, c.gaze_min_cutoff, c.gaze_beta, c.d_cutoff, c.blink,
                                c.blink_openness, c.smooth, refine_every=c.gaze_refine_every if calibrated else 1,
                                calibration=CalibrationConfig() if calibrated else None)
            eye_model = eye_model_of(fitter.bundle)
            eyes_overlay = (eye_model.triangles, eye_vertex_colours(eye_model))
        zero_exp = np.zeros(fitter.model.dims["exp"], np.float32)
        camera = fitter.camera(*source.size)
        points = IdentityLandmarks(fitter, identity.shape)
        frames = faces = 0
        with staged_directory(Path(out)) as stage:
            quality = assess_quality(identity.result, identity.image)
            write_fit_outputs(stage / IDENTITY_DIR, identity.result, identity.image, fitter.model, fitter.config.impl,
                              fitter.config.texture_size, formats, quality)
            t1 = time.perf_counter()
            with TrackFiles(stage, source.fps, source.size, c.overlay) as files, closing(frames_in):  # threads stop
                exp, previous_pose, weights = zero_exp, None, None
                for index, rgb, face, how in frames_in:
                    seconds = index / source.fps
                    frames += 1
                    if face is None:
                        pose_filter.reset()
                        exp_filter.reset()
                        if gazes is not None:
                            gazes.reset()
                        exp, previous_pose, weights = zero_exp, None, None
                        files.write(frame_record(index, seconds, how), rgb if c.overlay else None)
                        self._tick("track", frames, t1)
                        continue
                    faces += 1
                    params, report = fit_frame(fitter, face, source.size, points, exp, c.frame_iterations,
                                               previous_pose, c.frame_solver)
                    exp, previous_pose = params["exp"].copy(), params["pose"].copy()
                    pose, exp_out = params["pose"], params["exp"]
                    if c.smooth:
                        pose = pose_filter(pose, seconds).astype(np.float32)
                        exp_out = exp_filter(exp_out, seconds).astype(np.float32)
                    lm2d = model_to_screen(points.points(exp_out), pose, camera)[:, :2].astype(np.float32)
                    result = self._frame_result(face, identity, pose, exp_out, lm2d, camera, report, index,
                                                source.size)
                    arkit = None
                    if coefficients is not None:  # warm-started from the previous frame's weights
                        weights = self.readout.weights(exp_out, coefficients=coefficients, start=weights)
                        arkit = self.readout.as_dict(weights)
                    vertices = None
                    if c.overlay:
                        vertices = fitter.model.evaluate(identity.shape, exp_out).vertices
                    refine = None
                    if gazes is not None and (c.gaze_photometric or c.gaze_refine_every):
                        def refine(iris_step, rgb=rgb, vertices=vertices, pose=pose, exp_out=exp_out):
                            if vertices is None:  # only the refined frames need the mesh without an overlay
                                vertices = fitter.model.evaluate(identity.shape, exp_out).vertices
                            return refine_gaze(fitter.bundle, rgb, iris_step, vertices, fitter.model.triangles, pose,
                                               camera, identity.light, config=TRACK_PHOTO_CONFIG, impl=fitter.config.impl)
                    gaze = None if gazes is None else gazes(face.eyes, pose, camera, seconds, refine)
                    if gaze is not None:
                        arkit = with_eye_look(arkit, gaze[0])
                    record = frame_record(index, seconds, how, pose, exp_out, arkit, assess_quality(result, rgb),
                                          result.landmark_error(), report.loss_end,
                                          None if gaze is None else gaze_record(*gaze, c.blink_openness,
                                                                                gazes.refined_angles, gazes.refined_now))
                    overlay = None
                    if c.overlay:
                        eyes = None if gaze is None else (gaze[0].placed.vertices(gaze[0].angles), *eyes_overlay)
                        overlay = functools.partial(overlay_frame, rgb, vertices, pose, camera, fitter.model.triangles,
                                                    fitter.config.impl, eyes=eyes)  # drawn in the video's thread
                    files.write(record, overlay)
                    self._tick("track", frames, t1)
            frames_s = time.perf_counter() - t1
        summary = TrackSummary(frames, faces, tracker.detector_runs, identity.keyframes, identity_s, frames_s)
        log.info("%s: %d frame(s), %d with a face, detector on %d; %.1f frames/s; wrote %s", source.name, frames,
                 faces, tracker.detector_runs, summary.fps, out)
        return summary

    def _frame_result(self, face, identity, pose, exp, lm2d, camera, report, index, size):
        """The :class:`FitResult` of one frame (smoothed parameters, ``lm2d [468, 2]`` their
        projected landmarks) for its quality block and landmark error; its ``vertices`` are
        ``None`` (the frame's mesh is evaluated only for the overlay)."""
        fitter = self.fitter
        return FitResult(
            image_name=f"frame {index}", image_size=tuple(size),
            params={"shape": identity.shape, "exp": exp, "tex": identity.tex, "pose": pose, "light": identity.light},
            camera=camera, vertices=None, colours=identity.result.colours,
            landmarks_mediapipe=(face.landmarks[:, :2] + np.float32(0.5)).astype(np.float32),
            landmarks_refined=None if face.refined is None else (face.refined[:, :2] + np.float32(0.5)).astype(np.float32),
            landmarks_fitted=lm2d, landmark_weight=np.asarray(fitter.lm_weight, np.float32),
            detection_score=float(face.detection.score), presence=float(face.presence), stages=(report,),
            config=fitter.resolved_config(), bundle_sha256=fitter.bundle.sha256)
