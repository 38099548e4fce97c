"""The One-Euro filter (Casiez, Roussel and Vogel, "1 Euro Filter: A Simple Speed-based Low-pass
Filter for Noisy Input in Interactive Systems", CHI 2012) on vectors: what ``fv-runtime track``
smooths the per-frame pose and expression with (docs/tracking.md).

A first-order low-pass filter whose cutoff rises with the signal's speed: ``fc = min_cutoff +
beta * |dx/dt|`` (the speed itself low-passed at ``d_cutoff``), so a still signal is smoothed
hard (little jitter) and a fast one lightly (little lag). Each element of the vector has its own
cutoff; ``min_cutoff``, ``beta`` and ``d_cutoff`` may be per element.
"""

from __future__ import annotations

import math

import numpy as np

from .config import ConfigError


def _alpha(cutoff: np.ndarray, dt: float) -> np.ndarray:
    """The exponential smoothing factor of a first-order low-pass at ``cutoff`` Hz over ``dt`` s."""
    tau = 1.0 / (2.0 * math.pi * cutoff)
    return 1.0 / (1.0 + tau / dt)


class OneEuroFilter:
    """One-Euro filter over ``[n]`` vectors sampled at increasing times.

    Args:
        min_cutoff: Hz, the cutoff of a still signal (lower: less jitter, more lag when slow).
        beta: Hz per (unit / s), how fast the cutoff rises with speed (higher: less lag).
        d_cutoff: Hz, the cutoff of the speed estimate.

    Each may be a number or an ``[n]`` array (one per element). :meth:`reset` forgets the past
    (after the signal is lost).

    Raises:
        ConfigError: a non-positive cutoff or a negative beta.
    """

    def __init__(self, min_cutoff=1.0, beta=0.0, d_cutoff=1.0):
        self.min_cutoff = np.asarray(min_cutoff, np.float64)
        self.beta = np.asarray(beta, np.float64)
        self.d_cutoff = np.asarray(d_cutoff, np.float64)
        for name, v, positive in (("min_cutoff", self.min_cutoff, True), ("beta", self.beta, False),
                                  ("d_cutoff", self.d_cutoff, True)):
            if not np.isfinite(v).all() or ((v <= 0).any() if positive else (v < 0).any()):
                raise ConfigError(f"One-Euro {name} must be {'positive' if positive else 'non-negative'}, got {v}")
        self.reset()

    def reset(self) -> None:
        """Forget the past: the next sample passes through unchanged."""
        self._x: np.ndarray | None = None
        self._dx: np.ndarray | None = None
        self._t: float | None = None

    def __call__(self, x: np.ndarray, t: float) -> np.ndarray:
        """Filter the sample ``x [n]`` taken at time ``t`` (seconds, after the previous one's);
        returns ``[n] float64``."""
        x = np.asarray(x, np.float64)
        if self._x is None:
            self._x, self._dx, self._t = x.copy(), np.zeros_like(x), float(t)
            return x.copy()
        if x.shape != self._x.shape:
            raise ValueError(f"sample of shape {x.shape} after samples of shape {self._x.shape}")
        dt = float(t) - self._t
        if not dt > 0:
            raise ValueError(f"sample times must increase: {t} after {self._t}")
        dx = (x - self._x) / dt
        a_d = _alpha(self.d_cutoff, dt)
        self._dx = self._dx + a_d * (dx - self._dx)
        a = _alpha(self.min_cutoff + self.beta * np.abs(self._dx), dt)
        self._x = self._x + a * (x - self._x)
        self._t = float(t)
        return self._x.copy()
