"""Per-frame gaze in ``fv-runtime track`` (docs/tracking.md, docs/eyes.md).

Where a bundle has eyes and the iris model (contract 1.4), each frame with a face gets two gaze
angles per eye, as ``fit`` fits them (:mod:`fv_runtime.gaze`), in two halves:

1. **the iris model** on the frame's two eye crops from its tracked landmarks (:func:`with_eyes`,
   which ``track`` runs in a thread of its own between the landmark thread of
   :func:`~fv_runtime.face_tracking.tracked_frames` and the fit, a frame or two ahead of the fit:
   docs/tracking.md measures it against the landmark thread), and how open each eye is
   (:func:`eye_openness`, from the iris model's eyelid contour);
2. **the angles** (:class:`GazeTracker`): :func:`~fv_runtime.gaze.fit_eye`'s Gauss-Newton with
   the frame's smoothed head pose and the identity's eyeballs (placed once: the identity is held),
   then a One-Euro filter per eye (degrees). An eye whose opening is under
   ``blink_openness`` is *closed*: the iris model's centre is then wherever the eyelid is, so the
   eye keeps its previous smoothed angles (``blink = "hold"``) or goes to the rest gaze
   (``"rest"``) until it opens again (docs/tracking.md measures both).

With ``gaze_refine_every`` N the open eyes' angles are refined photometrically
(:func:`fv_runtime.gaze_photometric.refine_gaze`, as ``fit`` does, with :data:`TRACK_PHOTO_CONFIG`:
fewer iterations) on every N-th frame with an open eye only (about 50 ms each), and every frame's
iris step is corrected by a gain and offset per eye and axis learnt online from those frames'
(iris step, refined) pairs (:mod:`fv_runtime.gaze_calibration`); a refined frame starts from its
corrected iris step and takes the refined angles. With ``gaze_photometric`` every frame is
refined, from its uncorrected iris step, and nothing is calibrated. Starting the refinement from
the previous frame's refined angles instead gave the same error and four times the still gaze's
jitter (docs/tracking.md).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from .detect import FaceLandmarks
from .eyes import N_EYES, eye_model_of
from .gaze import PIXEL_SIGMA_IRIS, GazeFit, fit_eye, iris_residuals
from .iris import EyeLandmarks, available as iris_available, eye_landmarks
from .gaze_calibration import CalibrationConfig, GazeCalibration, RefineSchedule
from .gaze_photometric import PhotoGazeConfig
from .one_euro import OneEuroFilter

log = logging.getLogger(__name__)

#: the iris model's eye-contour points (of its 71) facing each other across the eye: upper lid
#: 160, 159, 158 and lower lid 144, 145, 153 of the face mesh; the corners 33 and 133
LID_PAIRS = ((11, 3), (12, 4), (13, 5))
CORNERS = (0, 8)
#: the photometric refinement per frame: 3 iterations per stage (``fit``'s 10)
TRACK_PHOTO_CONFIG = PhotoGazeConfig(iterations=3)


def eye_openness(eye: EyeLandmarks) -> float:
    """How open an eye is: the mean distance between its upper and lower lid (three pairs of the
    iris model's contour points, :data:`LID_PAIRS`) over the distance between its corners; about
    0.3 for an open eye, under 0.1 for a closed one (docs/tracking.md)."""
    c = np.asarray(eye.contour[:, :2], np.float64)
    width = float(np.linalg.norm(c[CORNERS[0]] - c[CORNERS[1]]))
    if not width > 0:
        return 0.0
    return float(np.mean([np.linalg.norm(c[a] - c[b]) for a, b in LID_PAIRS]) / width)


@dataclass(frozen=True)
class FaceWithEyes(FaceLandmarks):
    """A tracked face with the iris model's points of its eyes (``eyes``: both
    :class:`~fv_runtime.iris.EyeLandmarks`, eye 0 the subject's left), as
    :func:`with_eyes` yields it."""

    eyes: tuple[EyeLandmarks, EyeLandmarks] | None = None


def with_eyes(frames: Iterable[tuple[int, np.ndarray, FaceLandmarks | None, str]], bundle
              ) -> Iterator[tuple[int, np.ndarray, FaceWithEyes | None, str]]:
    """The tracked frames ``(index, rgb, face, how)`` of
    :func:`~fv_runtime.face_tracking.tracked_frames` with each face found a :class:`FaceWithEyes`:
    the iris model run on its two eye crops (from MediaPipe's landmarks, as ``fit`` does);
    ``frames`` is closed when this ends, however it ends."""
    fields = [f.name for f in dataclasses.fields(FaceLandmarks)]
    try:
        for index, rgb, face, how in frames:
            if face is not None:
                face = FaceWithEyes(**{k: getattr(face, k) for k in fields},
                                    eyes=eye_landmarks(bundle, rgb, face.landmarks))
            yield index, rgb, face, how
    finally:  # an error here or an early close stops the landmark thread too, at once
        if hasattr(frames, "close"):
            frames.close()


def gaze_available(bundle) -> bool:
    """Whether ``bundle`` has what the gaze needs: eyeballs and the iris model."""
    return eye_model_of(bundle) is not None and iris_available(bundle)


class GazeTracker:
    """The smoothed gaze of one identity's eyes through a video.

    Args:
        bundle: with eyes and the iris model (:func:`gaze_available`).
        neutral: ``[n_vertices, 3]`` the identity's neutral face (its eyeballs are placed once).
        min_cutoff, beta, d_cutoff: the One-Euro filter's settings per eye (Hz; Hz per degree/s).
        blink: ``"hold"`` (a closed eye keeps its previous angles) or ``"rest"`` (it looks straight
            ahead) while closed.
        blink_openness: an eye whose :func:`eye_openness` is under this is closed.
        smooth: filter the angles (``False``: each frame's fit as it is).
        refine_every: with a ``refine`` given to :meth:`update`, refine every this many frames
            with an open eye (:class:`~fv_runtime.gaze_calibration.RefineSchedule`; 1: each).
        calibration: correct the iris step by a
            :class:`~fv_runtime.gaze_calibration.GazeCalibration` with these settings, learnt
            from the refined frames (``None``: not corrected).
        keep_refined: a refined frame takes the refinement's angles (``False``, with a
            calibration: its calibrated iris step, as the frames between).

    Attributes:
        closed_frames: ``[2]`` frames on which each eye was closed.
        refined_frames: frames the refinement ran on; refined_now: ``[2] bool`` the eyes it saw
            on the latest frame, refined_angles: ``[2, 2]`` its angles there (``None``: not run).
        calibration: the :class:`~fv_runtime.gaze_calibration.GazeCalibration`, or ``None``.
    """

    def __init__(self, bundle, neutral: np.ndarray, min_cutoff: float, beta: float, d_cutoff: float = 1.0,
                 blink: str = "hold", blink_openness: float = 0.12, smooth: bool = True, refine_every: int = 1,
                 calibration: CalibrationConfig | None = None, keep_refined: bool = True):
        if blink not in ("hold", "rest"):
            raise ValueError(f"blink must be 'hold' or 'rest', got {blink!r}")
        self.placed = eye_model_of(bundle).place(neutral)
        self.filters = [OneEuroFilter(min_cutoff, beta, d_cutoff) for _ in range(N_EYES)]
        self.blink, self.blink_openness, self.smooth = blink, float(blink_openness), bool(smooth)
        self.closed_frames = np.zeros(N_EYES, np.int64)
        self.schedule = RefineSchedule(refine_every)
        self.calibration = None if calibration is None else GazeCalibration(calibration, N_EYES)
        self.refined_frames, self.keep_refined = 0, bool(keep_refined)
        self.refined_now, self.refined_angles = np.zeros(N_EYES, bool), None
        self.reset()

    def reset(self) -> None:
        """Forget the past (the face was lost): the next frame's angles pass unfiltered."""
        for f in self.filters:
            f.reset()
        self._last = np.zeros((N_EYES, 2))

    def __call__(self, eyes: tuple[EyeLandmarks, EyeLandmarks], pose: np.ndarray, camera: np.ndarray,
                 seconds: float, refine=None) -> tuple[GazeFit, np.ndarray]:
        """The gaze of one frame: ``(GazeFit with the smoothed angles, openness [2])`` from its
        eyes (the iris model's points), the frame's smoothed head ``pose [6]`` and ``camera [3]``
        at time ``seconds``; ``refine``: see :meth:`update`."""
        target = np.array([e.centre + 0.5 for e in eyes])  # OpenCV indices -> continuous pixels
        radius = np.array([e.radius for e in eyes])
        openness = np.array([eye_openness(e) for e in eyes])
        return self.update(target, radius, openness, pose, camera, seconds, eyes, refine), openness

    def update(self, target: np.ndarray, radius: np.ndarray, openness: np.ndarray, pose: np.ndarray,
               camera: np.ndarray, seconds: float, eyes=None, refine=None) -> GazeFit:
        """:meth:`__call__` from the iris model's centres ``target [2, 2]`` (continuous pixels),
        iris radii ``radius [2]`` (pixels) and :func:`eye_openness` ``[2]`` (what
        ``params.jsonl`` records, so a track's gaze can be replayed with other settings).
        ``refine``: ``None``, or ``refine(GazeFit) -> GazeFit`` (the photometric refinement of
        this frame), given the iris step's fit (corrected by the calibration, where there is
        one): on the frames the schedule (``refine_every``) picks, its angles replace the iris
        step's (of the open eyes) before the filter, and with a calibration they are also the
        pairs it learns from (:class:`~fv_runtime.gaze_calibration.GazeCalibration`); on the
        other frames the calibrated iris step stands. ``refined_now [2]`` says which eyes the
        refinement saw on this frame."""
        p = self.placed
        target = np.asarray(target, np.float64)
        radius = np.maximum(np.asarray(radius, np.float64), 0.5)
        is_open = np.asarray(openness) >= self.blink_openness
        step = np.zeros((N_EYES, 2))
        for e in range(N_EYES):
            if is_open[e]:
                step[e] = fit_eye(p.centres[e], p.scales[e], p.iris[e], pose, camera, target[e],
                                  PIXEL_SIGMA_IRIS * radius[e])
        raw = step if self.calibration is None else np.where(is_open[:, None], self.calibration.apply(step), step)
        self.refined_now, self.refined_angles = np.zeros(N_EYES, bool), None
        if refine is not None and is_open.any() and self.schedule.due():
            start = GazeFit(angles=raw, iris_target=target, iris_fitted=target, iris_radius=radius,
                            eyes=None if eyes is None else tuple(eyes), placed=p)
            refined = np.asarray(refine(start).angles, np.float64)
            # an eye whose opening showed too little keeps its start: nothing was learnt from it
            self.refined_now = is_open & np.any(refined != raw, axis=1)
            self.refined_angles = refined
            self.refined_frames += 1
            if self.calibration is not None:
                self.calibration.add(step, refined, self.refined_now)
            if self.keep_refined or self.calibration is None:
                raw = np.where(is_open[:, None], refined, raw)
            else:  # the frame like the others: its iris step through the calibration just updated
                raw = np.where(is_open[:, None], self.calibration.apply(step), step)
        angles = np.zeros((N_EYES, 2))
        for e in range(N_EYES):
            if is_open[e]:
                angles[e] = self.filters[e](raw[e], seconds) if self.smooth else raw[e]
            else:
                self.closed_frames[e] += 1
                if self.blink == "rest":
                    self.filters[e].reset()
                angles[e] = self._last[e] if self.blink == "hold" else 0.0
        self._last = angles.copy()
        fitted = np.array([iris_residuals(angles[e], p.centres[e], p.scales[e], p.iris[e], pose, camera, target[e])[0]
                           for e in range(N_EYES)]) + target
        return GazeFit(angles=angles, iris_target=target, iris_fitted=fitted, iris_radius=radius,
                       eyes=None if eyes is None else tuple(eyes), placed=p)


def gaze_record(gaze: GazeFit, openness: np.ndarray, blink_openness: float, refined: np.ndarray | None = None,
                refined_mask: np.ndarray | None = None) -> dict:
    """``params.jsonl``'s ``gaze`` of a frame: :meth:`~fv_runtime.gaze.GazeFit.as_dict` (fit's
    ``params.json`` form) with, per eye, ``open`` (``false``: closed, its angles held or at
    rest), ``openness`` (:func:`eye_openness`), ``iris_radius_px`` (the iris model's) and
    ``refined``: the photometric refinement's ``[yaw, pitch]`` of this frame before the filter
    (``refined [2, 2]``, for the eyes in ``refined_mask [2]``), else ``null``."""
    out = gaze.as_dict()
    for e, name in enumerate(out):
        seen = refined is not None and (refined_mask is None or bool(refined_mask[e]))
        out[name].update(open=bool(openness[e] >= blink_openness), openness=round(float(openness[e]), 4),
                         iris_radius_px=round(float(gaze.iris_radius[e]), 3),
                         refined=[round(float(v), 3) for v in refined[e]] if seen else None)
    return out
