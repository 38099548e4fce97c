"""An online per-video calibration of the iris step's gaze against the photometric refinement
(``fv-runtime track``; docs/tracking.md, "the gaze calibrated on a schedule").

The iris step (:func:`fv_runtime.gaze.fit_eye` on the iris model's centre) is cheap and runs on
every frame, but on a given face and camera it is off by a gain and an offset: on the tracking
renders the tracked yaw is about 0.4 times the true one and the pitch a few degrees low
(docs/tracking.md). The photometric refinement (:func:`fv_runtime.gaze_photometric.refine_gaze`,
the rendered eyeball against the frame's pixels) is far closer but costs ~50 ms. So it runs on
some frames only (:class:`RefineSchedule`), and each refined frame gives, per eye and axis, a pair
(iris-step angle ``a``, refined angle ``r``); :class:`GazeCalibration` fits

    r = g a + o        (a gain ``g`` and an offset ``o`` per eye and axis: yaw, pitch)

by regularised recursive least squares over the pairs seen so far, and the other frames' iris
step is corrected by it. The energy per eye and axis over ``(g, o)``, ``w_k`` the pairs' robust
weights and ``rho`` the forgetting factor (``1 - 1 / memory``):

    sum_k rho^(n - k) w_k (g a_k + o - r_k)^2 / sigma_refined^2
        + (g - 1)^2 / sigma_gain^2 + o^2 / sigma_offset^2

The prior holds the correction at the identity until the refined frames say otherwise; the
calibration is against the video's own pixels, not a gain tuned on renders. A pair whose refined
angle is more than ``huber_deg`` from the current prediction counts with weight ``huber_deg /
|residual|`` (Huber), so a refinement that lost the iris moves the fit little. Everything here is
numpy on a few numbers per frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import ConfigError

N_AXES = 2  # yaw, pitch


@dataclass(frozen=True)
class CalibrationConfig:
    """Settings of :class:`GazeCalibration` (the energy of the module docstring).

    Attributes:
        sigma_gain: prior scale of the gain about 1.
        sigma_offset_deg: prior scale of the offset about 0, degrees.
        sigma_refined_deg: the refined angle's noise about the line, degrees (scales the pairs
            against the prior).
        memory: pairs after which an old pair counts ``1/e`` as much (0: never forgotten).
        huber_deg: pairs further than this from the prediction are down-weighted (Huber), degrees
            (``inf``: none is).
        min_gain, max_gain: the gain is clipped to this range when applied.

    The defaults were chosen by ``benchmarks/gaze_schedule_tuning.py`` on its tuning videos
    (docs/tracking.md): the prior's scales changed the error little; forgetting after 30 pairs
    (the iris model's bias changes with the head's turn) helped; the Huber weights (4, 8
    degrees) did not.
    """

    sigma_gain: float = 1.0
    sigma_offset_deg: float = 10.0
    sigma_refined_deg: float = 5.0
    memory: float = 30.0
    huber_deg: float = math.inf
    min_gain: float = 0.5
    max_gain: float = 4.0

    def __post_init__(self) -> None:
        for name in ("sigma_gain", "sigma_offset_deg", "sigma_refined_deg", "huber_deg", "min_gain", "max_gain"):
            v = getattr(self, name)
            if (not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v) or v <= 0
                    or (math.isinf(v) and name != "huber_deg")):
                raise ConfigError(f"gaze calibration {name} must be a positive number, got {v!r}")
        m = self.memory
        if not isinstance(m, (int, float)) or isinstance(m, bool) or not math.isfinite(m) or not (m == 0 or m >= 1):
            raise ConfigError(f"gaze calibration memory must be 0 or a number of pairs >= 1, got {m!r}")
        if not self.min_gain <= 1 <= self.max_gain:
            raise ConfigError(f"gaze calibration gains must bracket 1, got [{self.min_gain}, {self.max_gain}]")


class GazeCalibration:
    """The gain and offset per eye and axis mapping the iris step's angles to the refined ones.

    Args:
        config: :class:`CalibrationConfig` (``None``: the defaults).
        n_eyes: eyes (2).

    Attributes:
        pairs: ``[n_eyes] int`` refined frames each eye has learnt from.
    """

    def __init__(self, config: CalibrationConfig | None = None, n_eyes: int = 2):
        self.config = config or CalibrationConfig()
        c = self.config
        self.n_eyes = int(n_eyes)
        self._rho = 1.0 if c.memory == 0 else math.exp(-1.0 / c.memory)
        self._prior_h = np.diag([1.0 / c.sigma_gain ** 2, 1.0 / c.sigma_offset_deg ** 2])
        self._prior_b = self._prior_h @ np.array([1.0, 0.0])
        self._h = np.zeros((self.n_eyes, N_AXES, 2, 2))  # the pairs' normal equations (decayed)
        self._b = np.zeros((self.n_eyes, N_AXES, 2))
        self._theta = np.tile([1.0, 0.0], (self.n_eyes, N_AXES, 1))  # (gain, offset)
        self.pairs = np.zeros(self.n_eyes, np.int64)

    @property
    def gains(self) -> np.ndarray:
        """``[n_eyes, 2]`` the gains (yaw, pitch) as applied (clipped)."""
        return np.clip(self._theta[..., 0], self.config.min_gain, self.config.max_gain)

    @property
    def offsets(self) -> np.ndarray:
        """``[n_eyes, 2]`` the offsets, degrees."""
        return self._theta[..., 1].copy()

    def apply(self, angles: np.ndarray) -> np.ndarray:
        """``[n_eyes, 2]`` the corrected angles of the iris step's ``angles [n_eyes, 2]`` (degrees)."""
        return self.gains * np.asarray(angles, np.float64) + self.offsets

    def add(self, iris_step: np.ndarray, refined: np.ndarray, mask=None) -> None:
        """Learn from one refined frame: ``iris_step [n_eyes, 2]`` the iris step's angles,
        ``refined [n_eyes, 2]`` the refinement's (degrees); ``mask [n_eyes] bool``: the eyes the
        refinement saw (``None``: all)."""
        a = np.asarray(iris_step, np.float64).reshape(self.n_eyes, N_AXES)
        r = np.asarray(refined, np.float64).reshape(self.n_eyes, N_AXES)
        mask = np.ones(self.n_eyes, bool) if mask is None else np.asarray(mask, bool).reshape(self.n_eyes)
        c = self.config
        for e in np.flatnonzero(mask & np.isfinite(a).all(1) & np.isfinite(r).all(1)):
            for k in range(N_AXES):
                x = np.array([a[e, k], 1.0])
                residual = abs(float(self._theta[e, k] @ x) - r[e, k])
                w = 1.0 if residual <= c.huber_deg else c.huber_deg / residual
                w /= c.sigma_refined_deg ** 2
                self._h[e, k] = self._rho * self._h[e, k] + w * np.outer(x, x)
                self._b[e, k] = self._rho * self._b[e, k] + w * x * r[e, k]
                self._theta[e, k] = np.linalg.solve(self._h[e, k] + self._prior_h, self._b[e, k] + self._prior_b)
            self.pairs[e] += 1


class RefineSchedule:
    """Which frames the photometric refinement runs on: the first frame with an open eye, then
    every ``every``-th such frame (``every`` 1: each one). Call :meth:`due` once per frame with an
    open eye.

    Raises:
        ConfigError: ``every`` not a positive integer."""

    def __init__(self, every: int):
        if not isinstance(every, int) or isinstance(every, bool) or every < 1:
            raise ConfigError(f"the gaze refinement's schedule must be a positive integer of frames, got {every!r}")
        self.every = every
        self._since = None  # frames with an open eye since the last refinement

    def due(self) -> bool:
        """Whether this frame (one with an open eye) is refined."""
        if self._since is None or self._since + 1 >= self.every:
            self._since = 0
            return True
        self._since += 1
        return False


__all__ = ["CalibrationConfig", "GazeCalibration", "RefineSchedule"]
