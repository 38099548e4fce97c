"""Landmarks that follow a face from frame to frame, and the keyframes the video's identity is
fitted on (``fv-runtime track``; docs/tracking.md).

:class:`LandmarkTracker` does what MediaPipe's face-mesh graph does in video mode: the landmark
model's crop for the next frame comes from the previous frame's landmarks
(:func:`~fv_runtime.detect.landmarks_to_crop`, the same rule as the detector's second pass), and
the detector runs again only when the track is lost (face presence under the threshold, or most
landmarks outside the frame) or, with ``detect_every = N``, on every N-th frame since it last
ran. The bundle's landmark refiner corrects every frame's points as in ``fit``.

:class:`KeyframePicker` keeps ``k`` frames spread over head yaw and pitch among the first frames
with a face (the most frontal one first, then farthest-point: see :meth:`KeyframePicker.offer`).
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from .contract import Names
from .detect import LANDMARK_SIZE, FaceLandmarks, NoFaceError, detect_landmarks, landmarks_to_crop
from .refine import refine_landmarks

log = logging.getLogger(__name__)
T = TypeVar("T")

#: a track is lost when fewer than this fraction of its landmarks lie inside the frame
MIN_INSIDE = 0.5
DETECTOR, TRACKED, NONE = "detector", "tracked", "none"


class LandmarkTracker:
    """Per-frame landmarks of one face, tracked (see the module's docstring).

    Args:
        fitter: a :class:`~fv_runtime.fitting.Fitter` (its sessions, detector and refiner).
        detect_every: run the detector on every N-th frame since it last ran even when the track
            holds (0: only when it is lost).
        presence_threshold: face presence under which a tracked frame counts as lost.

    Attributes:
        detector_runs: how many frames the detector has run on.
    """

    def __init__(self, fitter, detect_every: int = 0, presence_threshold: float = 0.5):
        self.fitter = fitter
        self.detect_every = int(detect_every)
        self.presence_threshold = float(presence_threshold)
        self.detector_runs = 0
        self.reset()

    def reset(self) -> None:
        """Forget the track: the next frame runs the detector."""
        self._previous: FaceLandmarks | None = None
        self._since_detection = 0

    def __call__(self, rgb: np.ndarray, name: str = "frame") -> tuple[FaceLandmarks | None, str]:
        """The face of the frame ``rgb [H, W, 3] uint8``: ``(landmarks or None, how)``, ``how``
        one of ``"tracked"`` (from the previous frame's landmarks), ``"detector"`` or ``"none"``
        (no face: the track is reset)."""
        face = None
        scheduled = self.detect_every > 0 and self._since_detection >= self.detect_every
        if self._previous is not None and not scheduled:
            face = self._track(rgb, self._previous)
        how = TRACKED
        if face is None:
            how = DETECTOR
            self.detector_runs += 1
            self._since_detection = 0
            try:
                face = self.fitter.find_faces(rgb)[0]
            except NoFaceError:
                log.debug("%s: no face", name)
                self.reset()
                return None, NONE
        self._since_detection += 1
        self._previous = face
        return face, how

    def _track(self, rgb: np.ndarray, previous: FaceLandmarks) -> FaceLandmarks | None:
        """The landmarks in the crop of the previous ones, refined; ``None`` when lost."""
        crop = landmarks_to_crop(previous.landmarks, LANDMARK_SIZE)
        landmarks, presence = detect_landmarks(rgb, crop, self.fitter.bundle.session(Names.FACE_LANDMARKS))
        h, w = rgb.shape[:2]
        xy = landmarks[:, :2]
        inside = float(((xy[:, 0] >= -0.5) & (xy[:, 0] <= w - 0.5) & (xy[:, 1] >= -0.5) & (xy[:, 1] <= h - 0.5)).mean())
        if presence < self.presence_threshold or inside < MIN_INSIDE:
            log.debug("track lost: presence %.3f, %.0f %% of the landmarks inside the frame", presence, 100 * inside)
            return None
        face = dataclasses.replace(previous, landmarks=landmarks, presence=presence, crop=crop, refined=None)
        if self.fitter.refines_landmarks:
            face = refine_landmarks(rgb, face, self.fitter.bundle.session(Names.LANDMARK_REFINER))
        return face


def in_thread(items: Iterable[T], ahead: int = 2, name: str = "fv-ahead") -> Iterator[T]:
    """The items of ``items``, produced in a thread of their own up to ``ahead`` items before
    the caller takes them (one stage of the per-frame pipeline: onnxruntime and OpenCV release
    the GIL, so the stages run side by side on the cores). An exception of ``items`` is raised
    here, in order; closing the generator early (or an exception in the caller) stops the thread
    and closes ``items``."""
    done, queued = object(), queue.Queue(maxsize=max(1, int(ahead)))
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                queued.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        source = iter(items)
        try:
            for item in source:
                if not put(item):
                    return
            put(done)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
            put(exc)
        finally:
            if hasattr(source, "close"):  # an upstream stage's generator stops its own thread
                source.close()

    thread = threading.Thread(target=work, name=name, daemon=True)
    thread.start()
    try:
        while True:
            item = queued.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join()


def tracked_frames(frames: Iterable[tuple[int, np.ndarray]], tracker: LandmarkTracker, ahead: int = 2
                   ) -> Iterator[tuple[int, np.ndarray, FaceLandmarks | None, str]]:
    """``(index, rgb, face, how)`` of each frame of ``frames``, the landmarks (``tracker``) found
    in a second thread (:func:`in_thread`) up to ``ahead`` frames before the caller takes them.

    A frame's landmarks depend on the previous frame's landmarks only, not on its fit, so reading
    and landmarking the next frames overlaps with the caller's fit of the current one: on 2 cores
    the two halves of the per-frame pass run side by side (docs/tracking.md). An exception of the
    reader or the tracker is raised here, in order; closing the generator early (or an exception
    in the caller) stops the thread.
    """
    return in_thread(((index, rgb, *tracker(rgb, f"frame {index}")) for index, rgb in frames), ahead,
                     "fv-landmarks")


@dataclass(frozen=True)
class Keyframe:
    """A frame kept for the identity fit: its index, ``rgb [H, W, 3] uint8``, its face and the
    rough head angles (degrees) it was picked by."""

    index: int
    rgb: np.ndarray
    face: FaceLandmarks
    yaw: float
    pitch: float


class KeyframePicker:
    """Keeps ``k`` frames spread over head yaw and pitch.

    The first frame offered is kept; while fewer than ``k`` are kept every frame is; then a new
    frame replaces a kept one when that makes the smallest yaw-pitch distance (degrees) between
    two kept frames larger (the greedy step of max-min diversity), and a frame more frontal than
    the most frontal kept one replaces it when that keeps the smallest distance. So the set
    holds a near-frontal view and views as far apart in pose as the frames offered allow,
    whatever their order, with ``k`` images in memory.
    """

    def __init__(self, k: int):
        if k < 1:
            raise ValueError(f"keep at least one keyframe, got {k}")
        self.k = int(k)
        self.kept: list[Keyframe] = []

    @staticmethod
    def _spread(frames: list[Keyframe]) -> float:
        if len(frames) < 2:
            return np.inf
        p = np.array([(f.yaw, f.pitch) for f in frames])
        d = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))
        return float(d[np.triu_indices(len(p), 1)].min())

    def offer(self, frame: Keyframe) -> None:
        """Consider ``frame`` for the set."""
        if len(self.kept) < self.k:
            self.kept.append(frame)
            return
        frontal = min(range(len(self.kept)), key=lambda i: np.hypot(self.kept[i].yaw, self.kept[i].pitch))
        best, best_spread = None, self._spread(self.kept)
        for i in range(len(self.kept)):
            if i == frontal and np.hypot(frame.yaw, frame.pitch) > np.hypot(self.kept[i].yaw, self.kept[i].pitch):
                continue  # the most frontal view is replaced only by a more frontal one
            trial = self.kept[:i] + [frame] + self.kept[i + 1:]
            spread = self._spread(trial)
            if spread > best_spread or (i == frontal and spread >= best_spread and best is None):
                best, best_spread = i, spread
        if best is not None:
            self.kept[best] = frame

    def frames(self) -> list[Keyframe]:
        """The kept frames, most frontal first."""
        return sorted(self.kept, key=lambda f: (np.hypot(f.yaw, f.pitch), f.index))
