"""The validated options of ``fv-runtime track`` (docs/tracking.md): :class:`TrackConfig`.

The identity fit on the keyframes uses the command's :class:`~fv_runtime.fit_config.FitConfig`
(its landmark and photometric steps); the per-frame fits minimise the landmark stage's objective
over expression and pose with the identity held (``frame_solver``: Levenberg-Marquardt,
:mod:`fv_runtime.frame_solver`, or Adam). Smoothing: a One-Euro filter
(:mod:`fv_runtime.one_euro`) per group of parameters, ``beta`` in Hz per (unit / s) of that
group (radians, model units, unit-variance coefficients).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from .config import ConfigError
from .frame_solver import FRAME_SOLVERS


@dataclass(frozen=True)
class TrackConfig:
    """Options of a track.

    Attributes:
        detect_every: run the face detector on every N-th frame since it last ran even while
            the landmarks are tracked (0: only when the track is lost).
        presence_threshold: landmark-model face presence under which the track is lost.
        keyframes: frames the identity is fitted on (spread over yaw and pitch).
        keyframe_window: the keyframes are picked among the first this many frames with a face.
        frame_solver: what fits each frame's expression and pose: ``"gauss-newton"``
            (Levenberg-Marquardt on the landmark objective in numpy, a few iterations:
            :mod:`fv_runtime.frame_solver`) or ``"adam"`` (Adam steps of the ``fit_landmarks``
            graph, the first version's).
        frame_iterations: that solver's iterations per frame (``None``: its default,
            :data:`fv_runtime.frame_solver.DEFAULT_ITERATIONS`: 2 Gauss-Newton iterations, 10
            Adam steps).
        smooth: smooth pose and expression with the One-Euro filter.
        min_cutoff: Hz, the filter's cutoff on a still face (of the pose; of the expression too
            unless ``exp_min_cutoff`` is given).
        beta_angle, beta_translation, beta_depth, beta_exp: the filter's speed coefficients of
            the head angles, the head translation across the image (x, y), its depth (z: noisier,
            its lag less visible) and the expression coefficients.
        d_cutoff: Hz, the cutoff of the filter's speed estimate.
        exp_min_cutoff: Hz, the expression's cutoff when still (``None``: ``min_cutoff``).
        fps: frames per second (``None``: the video's; a folder of frames: 30).
        overlay: write ``overlay.mp4``.
        gaze: fit two gaze angles per eye on every frame where the bundle has eyes and the iris
            model (:mod:`fv_runtime.track_gaze`); ``False``: no gaze, as for a bundle without eyes.
        gaze_min_cutoff, gaze_beta: the gaze's One-Euro filter (Hz; Hz per degree/s).
        blink: what a closed eye's gaze does: ``"hold"`` its previous angles, or ``"rest"``.
        blink_openness: an eye whose lid opening over its width is under this is closed.
        gaze_photometric: refine each frame's gaze photometrically as ``fit`` does (from its iris step,
            fewer iterations: about 50 ms a frame; :mod:`fv_runtime.track_gaze`).
        gaze_refine_every: refine the gaze photometrically on every N-th frame with an open eye
            only, and correct the other frames' iris step by a gain and offset per eye and axis
            learnt from those (:mod:`fv_runtime.gaze_calibration`); 0: never (the iris step as it
            is). ``gaze_photometric`` refines every frame instead.
    """

    detect_every: int = 0
    presence_threshold: float = 0.5
    keyframes: int = 5
    keyframe_window: int = 60
    frame_solver: str = FRAME_SOLVERS[0]
    frame_iterations: int | None = None
    smooth: bool = True
    # tuned by benchmarks/track_tuning.py on its own videos (docs/tracking.md)
    min_cutoff: float = 0.05
    beta_angle: float = 10.0
    beta_translation: float = 0.5
    beta_depth: float = 0.02
    beta_exp: float = 3.0
    d_cutoff: float = 1.0
    exp_min_cutoff: float | None = 4.0
    fps: float | None = None
    overlay: bool = True
    gaze: bool = True
    # chosen by benchmarks/gaze_tuning.py on its tuning seeds (docs/tracking.md)
    gaze_min_cutoff: float = 0.5
    gaze_beta: float = 0.0
    blink: str = "hold"
    blink_openness: float = 0.12
    gaze_photometric: bool = False
    gaze_refine_every: int = 30  # benchmarks/gaze_schedule_tuning.py, track_gaze_speed.py (docs/tracking.md)

    def __post_init__(self) -> None:
        ints = {"detect_every": (0, 10**6), "keyframes": (1, 64), "keyframe_window": (1, 10**6),
                "frame_iterations": (1, 10000), "gaze_refine_every": (0, 10**6)}
        if self.frame_solver not in FRAME_SOLVERS:
            raise ConfigError(f"frame-solver must be one of {', '.join(FRAME_SOLVERS)}, got {self.frame_solver!r}")
        for name, (lo, hi) in ints.items():
            v = getattr(self, name)
            if name == "frame_iterations" and v is None:
                continue
            if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
                raise ConfigError(f"{name.replace('_', '-')} must be an integer in [{lo}, {hi}], got {v!r}")
        positive = ("min_cutoff", "d_cutoff")
        for name in ("presence_threshold", "min_cutoff", "beta_angle", "beta_translation", "beta_depth", "beta_exp",
                     "d_cutoff"):
            v = getattr(self, name)
            if (not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0
                    or (name in positive and v == 0)):
                need = "a positive number" if name in positive else "a non-negative number"
                raise ConfigError(f"{name.replace('_', '-')} must be {need}, got {v!r}")
        e = self.exp_min_cutoff
        if e is not None and (not isinstance(e, (int, float)) or isinstance(e, bool) or not math.isfinite(e) or e <= 0):
            raise ConfigError(f"exp-min-cutoff must be a positive number, got {e!r}")
        if not self.presence_threshold <= 1:
            raise ConfigError(f"presence-threshold must be in [0, 1], got {self.presence_threshold!r}")
        if self.fps is not None and (not isinstance(self.fps, (int, float)) or isinstance(self.fps, bool)
                                     or not math.isfinite(self.fps) or not 0 < self.fps <= 1000):
            raise ConfigError(f"fps must be a number in (0, 1000], got {self.fps!r}")
        for name in ("gaze_min_cutoff", "gaze_beta", "blink_openness"):
            v = getattr(self, name)
            if (not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0
                    or (name == "gaze_min_cutoff" and v == 0)):
                raise ConfigError(f"{name.replace('_', '-')} must be a {'positive' if name == 'gaze_min_cutoff' else 'non-negative'} "
                                  f"number, got {v!r}")
        if self.blink not in ("hold", "rest"):
            raise ConfigError(f"blink must be 'hold' or 'rest', got {self.blink!r}")
        for name in ("smooth", "overlay", "gaze", "gaze_photometric"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")

    @staticmethod
    def from_options(**options: Any) -> TrackConfig:
        """Build from CLI options (``None`` = not given = the default); unknown names raise
        :class:`ConfigError`."""
        known = {f.name for f in fields(TrackConfig)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ConfigError(f"unknown track option(s): {', '.join(unknown)}")
        if options.get("gaze_photometric"):  # options that would be silently ignored
            if options.get("gaze") is False:
                raise ConfigError("--gaze-photometric refines the gaze, which --no-gaze turns off: give one of them")
            if options.get("gaze_refine_every") is not None:
                raise ConfigError("--gaze-photometric refines every frame: --gaze-refine-every does not apply with it")
        return TrackConfig(**{k: v for k, v in options.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
