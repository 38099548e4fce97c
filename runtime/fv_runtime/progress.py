"""Progress of long work on stderr: a one-line bar on a terminal, log lines otherwise."""

from __future__ import annotations

import logging
import sys
import time

log = logging.getLogger(__name__)


class FitProgress:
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
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last = 0.0
        self._drawn = False

    def __call__(self, stage: str, iteration: int, total: int, loss: float) -> None:
        if not self.enabled:
            return
        done = iteration >= total
        if self.tty:
            now = time.monotonic()
            if done or now - self._last > 0.05:
                filled = int(self.WIDTH * iteration / max(total, 1))
                bar = "#" * filled + "." * (self.WIDTH - filled)
                self.stream.write(f"\r{self.label}  {stage:<13} [{bar}] {iteration:>4}/{total:<4} loss {loss:.4g}   ")
                self.stream.flush()
                self._last, self._drawn = now, True
        elif done:
            log.info("%s: %s %d/%d, loss %.4g", self.label, stage, iteration, total, loss)

    def close(self) -> None:
        """End the bar's line (call once the image is done)."""
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False
