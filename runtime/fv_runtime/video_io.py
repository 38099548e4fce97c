"""The frames ``fv-runtime track`` reads (a video file through OpenCV, or a folder of images in
name order) and the overlay video it writes (docs/tracking.md).

Frames are ``[H, W, 3] uint8`` RGB. A folder's images are ordered by name with digit runs
compared as numbers (``frame2.png`` before ``frame10.png``); they must all have one size.
"""

from __future__ import annotations

import logging
import queue
import re
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .image_io import IMAGE_SUFFIXES, ImageError, read_image

log = logging.getLogger(__name__)

#: frames per second of a folder of frames when none is given
DEFAULT_FPS = 30.0


class VideoError(ValueError):
    """A video or a folder of frames that cannot be read (missing, not a video, empty, frames of
    different sizes)."""


def _natural_key(path: Path) -> list:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", path.name)]


@dataclass(frozen=True)
class FrameSource:
    """Where frames come from; iterate it (more than once) for ``(index, rgb)`` pairs.

    Attributes:
        path: the video file or folder.
        fps: frames per second (the video's; a folder's as given, default :data:`DEFAULT_FPS`).
        size: ``(width, height)`` of every frame.
        files: the folder's frames in order (empty for a video).
    """

    path: Path
    fps: float
    size: tuple[int, int]
    files: tuple[Path, ...] = ()

    @property
    def name(self) -> str:
        return self.path.name

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        if self.files:
            for k, f in enumerate(self.files):
                try:
                    rgb = read_image(f).rgb
                except ImageError as exc:
                    raise VideoError(f"{self.path}: frame {f.name} cannot be read: {exc}") from None
                yield k, self._frame(rgb, f.name)
            return
        cap = cv2.VideoCapture(str(self.path))
        try:
            k = 0
            while True:
                ok, bgr = cap.read()
                if not ok or bgr is None:
                    return
                yield k, self._frame(np.ascontiguousarray(bgr[..., ::-1]), f"frame {k}")
                k += 1
        finally:
            cap.release()

    def _frame(self, rgb: np.ndarray, what: str) -> np.ndarray:
        if rgb.shape[1::-1] != self.size:
            raise VideoError(f"{self.path}: {what} is {rgb.shape[1]} x {rgb.shape[0]}, the first frame "
                             f"{self.size[0]} x {self.size[1]}")
        return rgb


def open_frames(path: Path | str, fps: float | None = None) -> FrameSource:
    """A :class:`FrameSource` for a video file OpenCV can read or a folder of images
    (:data:`~fv_runtime.image_io.IMAGE_SUFFIXES`); ``fps`` overrides the frame rate.

    Raises:
        VideoError: a missing path, a file that is not a readable video, a folder without
            images, an unreadable first frame, or a frame rate that is not positive.
    """
    path = Path(path)
    if fps is not None and not (np.isfinite(fps) and fps > 0):
        raise VideoError(f"the frame rate must be positive, got {fps}")
    if path.is_dir():
        files = tuple(sorted((f for f in path.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES
                              and not f.name.startswith(".") and f.is_file()),
                             key=_natural_key))
        if not files:
            raise VideoError(f"{path} holds no frames (looked for {', '.join(IMAGE_SUFFIXES)})")
        try:
            first = read_image(files[0]).rgb
        except ImageError as exc:
            raise VideoError(f"{path}: the first frame cannot be read: {exc}") from None
        return FrameSource(path, float(fps or DEFAULT_FPS), (first.shape[1], first.shape[0]), files)
    if not path.is_file():
        raise VideoError(f"{path} does not exist" if not path.exists() else f"{path} is neither a video nor a folder")
    cap = cv2.VideoCapture(str(path))
    try:
        ok, bgr = cap.read() if cap.isOpened() else (False, None)
        rate = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    finally:
        cap.release()
    if not ok or bgr is None or bgr.ndim != 3:
        raise VideoError(f"{path} is not a video OpenCV can read")
    if fps is None:
        fps = rate if np.isfinite(rate) and 0 < rate < 1000 else DEFAULT_FPS
    return FrameSource(path, float(fps), (bgr.shape[1], bgr.shape[0]))


class OverlayWriter:
    """An MPEG-4 (``mp4v``) video of RGB frames, written with ``cv2.VideoWriter``; use it as a
    context manager and :meth:`write` each frame of ``size``: an ``[H, W, 3] uint8`` image, or a
    function of no arguments that returns one (``track`` hands it the overlay's rendering).

    The frames are made and encoded in a thread of their own, up to :data:`QUEUED` frames
    behind :meth:`write` (OpenCV and the renderer release the GIL; the thread renders with its
    own EGL context, :func:`~fv_runtime.raster.gl_context`), so that the caller goes on with
    its next frame; an error there is raised by the next :meth:`write` or by :meth:`close`,
    which waits for every queued frame."""

    QUEUED = 4

    def __init__(self, path: Path, fps: float, size: tuple[int, int]):
        self.path, self.size = Path(path), tuple(size)
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), self.size)
        if not self._writer.isOpened():
            raise OSError(f"OpenCV cannot write the mp4v video {self.path}")
        self.frames = 0
        self._queue: queue.Queue = queue.Queue(maxsize=self.QUEUED)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._encode, name="fv-overlay", daemon=True)
        self._thread.start()

    def _encode(self) -> None:
        from . import raster

        try:
            while (frame := self._queue.get()) is not None:
                if self._error is None:  # after an error the frames are only drained
                    try:
                        rgb = np.asarray(frame() if callable(frame) else frame, np.uint8)
                        self._writer.write(np.ascontiguousarray(rgb[..., ::-1]))
                    except BaseException as exc:  # noqa: BLE001 - raised in the caller's thread
                        self._error = exc
        finally:
            raster.release_gl_context()

    def write(self, frame) -> None:
        if self._error is not None:
            raise self._error
        self._queue.put(frame if callable(frame) else np.array(frame, np.uint8))  # an image is copied: the caller may reuse it
        self.frames += 1

    def close(self, raise_error: bool = True) -> None:
        """Wait for the queued frames and close the file; raise the thread's error unless
        ``raise_error`` is false (another exception is on its way)."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        self._writer.release()
        if self._error is not None and raise_error:
            raise self._error

    def __enter__(self) -> OverlayWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close(raise_error=exc[0] is None)
