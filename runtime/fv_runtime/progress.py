"""Progress of long work on stderr: a one-line bar on a terminal, log lines otherwise."""

from __future__ import annotations

import logging
import sys
import time

log = logging.getLogger(__name__)


class _ProgressLine:
    """What the progress displays share: one line redrawn on a terminal ``stream`` (default
    ``sys.stderr``), nothing when not ``enabled`` (``--quiet``)."""

    def __init__(self, stream=None, enabled: bool = True):
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self._drawn = False

    def _draw(self, text: str) -> None:
        self.stream.write(f"\r{text}   ")
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        """End the line (call once the work is done)."""
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False


class FitProgress(_ProgressLine):
    """A callback ``(stage, iteration, total, loss)`` for :class:`fv_runtime.fitting.Fitter`.

    On a terminal it redraws one line per image (``face.jpg  fit_photo  [#####.....] 12/20
    loss 0.0123``); elsewhere (CI, pipes) it logs one INFO line when a stage ends.

    Args:
        label: what is being fitted (the image name).
        stream: where the bar goes (default ``sys.stderr``).
        enabled: ``False`` draws nothing (``--quiet``).
    """

    WIDTH = 24

    def __init__(self, label: str, stream=None, enabled: bool = True):
        super().__init__(stream, enabled)
        self.label = label
        self._last = 0.0

    def __call__(self, stage: str, iteration: int, total: int, loss: float) -> None:
        if not self.enabled:
            return
        done = iteration >= total
        if self.tty:
            now = time.monotonic()
            if done or now - self._last > 0.05:
                filled = int(self.WIDTH * iteration / max(total, 1))
                bar = "#" * filled + "." * (self.WIDTH - filled)
                self._draw(f"{self.label}  {stage:<13} [{bar}] {iteration:>4}/{total:<4} loss {loss:.4g}")
                self._last = now
        elif done:
            log.info("%s: %s %d/%d, loss %.4g", self.label, stage, iteration, total, loss)


class BatchProgress(_ProgressLine):
    """Progress of a batch fit over many photos (``fit --ray``): photos done of the total, faces
    per second across every worker since the start, failures and the time left.

    On a terminal it redraws one line (``fit  [#####.....] 120/480  3.1 faces/s  2 failed  1m56s
    left``); elsewhere it logs an INFO line at most every ``every_s`` seconds and at the end.

    Args:
        total: photos to fit (those already complete excluded).
        stream, enabled: as for :class:`FitProgress`.
        every_s: seconds between log lines off a terminal.
    """

    WIDTH = 24

    def __init__(self, total: int, stream=None, enabled: bool = True, every_s: float = 10.0):
        super().__init__(stream, enabled)
        self.total, self.done, self.failed, self.faces = total, 0, 0, 0
        self.every_s = every_s
        self._t0 = self._last = time.monotonic()

    def rate(self) -> float:
        """Faces written per second since the start."""
        return self.faces / max(time.monotonic() - self._t0, 1e-9)

    def update(self, faces: int = 0, failed: bool = False) -> None:
        """One photo finished: ``faces`` written from it (0 when it ``failed``)."""
        self.done += 1
        self.faces += faces
        self.failed += bool(failed)
        if not self.enabled:
            return
        now = time.monotonic()
        rate = self.rate()
        left = (self.total - self.done) * (now - self._t0) / max(self.done, 1)
        m, s = divmod(int(round(left)), 60)
        text = (f"{self.done}/{self.total}  {rate:.2f} faces/s" + (f"  {self.failed} failed" if self.failed else "")
                + f"  {m}m{s:02d}s left")
        end = self.done >= self.total
        if self.tty:
            filled = int(self.WIDTH * self.done / max(self.total, 1))
            self._draw(f"fit  [{'#' * filled}{'.' * (self.WIDTH - filled)}] {text}")
        elif end or now - self._last >= self.every_s:
            log.info("fit: %s", text)
            self._last = now


class TrackProgress(_ProgressLine):
    """Progress of ``fv-runtime track``: a callback ``(pass_name, frames_done, fps)``. On a
    terminal it redraws one line (``clip.mp4  track  120 frames  14.2 frames/s``); elsewhere it
    logs an INFO line at most every ``every_s`` seconds.

    Args:
        label: the video's name; stream, enabled: as for :class:`FitProgress`.
    """

    def __init__(self, label: str, stream=None, enabled: bool = True, every_s: float = 10.0):
        super().__init__(stream, enabled)
        self.label = label
        self.every_s = every_s
        self._last = time.monotonic()

    def __call__(self, name: str, frames: int, fps: float) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        text = f"{self.label}  {name:<9} {frames:>6} frames  {fps:6.1f} frames/s"
        if self.tty:
            if now - self._last > 0.1:
                self._draw(text)
                self._last = now
        elif now - self._last >= self.every_s:
            log.info("%s", text)
            self._last = now
