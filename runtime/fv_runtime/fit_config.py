"""The validated configuration of a fit (docs/design.md §8): ``fv-runtime fit`` options -> :class:`FitConfig`.

Units: the fit works in a square crop around the face resampled to ``render_size`` pixels, so
loss weights do not depend on the photo's resolution (landmark errors are in crop pixels,
colours in [0, 1]). Learning rates are Adam step sizes in the parameter's own units
(unit-variance coefficients, radians, model units for the translation).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from .config import ConfigError

IMPLS = ("egl", "numpy")
STAGES = ("base", "detail", "exp")  # how far a fit goes: phase 1, + phase 2, + phase 3


@dataclass(frozen=True)
class FitConfig:
    """Options of a fit.

    Attributes:
        seed: seed of the pixel sampling of the photometric stages and of the starting detail
            latents of phases 2 and 3 (the fit is deterministic).
        focal_factor: pinhole focal length as a multiple of the photo's larger side; ``None``
            takes the bundle's (``manifest.model["camera"]["focal_factor"]``).
        landmark_iterations: Adam steps of the landmark stage (shape, exp, pose).
        rigid_iterations: of those, the first steps that move the pose only (all of them when
            there are fewer landmark iterations).
        photo_iterations: Adam steps of the photometric stage (adds tex and light); 0 skips it.
        render_size: side in pixels of the face crop the photometric stage renders.
        max_pixels: face pixels sampled per photometric step (all of them when fewer).
        lr_shape, lr_exp, lr_tex, lr_light: Adam step sizes of the coefficient vectors.
        lr_angle, lr_translation: Adam step sizes of the pose (radians, model units).
        w_lms, w_photo, w_shape, w_exp, w_tex: loss weights (L = w_lms L_lms + w_photo L_photo
            + w_shape |shape|^2 + w_exp |exp|^2 + w_tex |tex|^2).
        w_lms_photo: landmark weight during the photometric stage.
        w_depth: weight of the landmarks' relative depth (MediaPipe's z) as a multiple of the
            stage's landmark weight (0 ignores the depth).
        divergence_factor: a stage stops (keeping its best parameters) when the loss stays above
            this multiple of its first value.
        texture_size: side of the written UV texture.
        refine_landmarks: run the bundle's landmark refiner (:mod:`fv_runtime.refine`) on
            MediaPipe's points before fitting, when the bundle has one.
        stages: how far to fit: ``"base"`` (phase 1), ``"detail"`` (+ phase 2, ``G_detail``) or
            ``"exp"`` (+ phase 3, ``G_exp``); the phases a bundle has no generators for are skipped.
        detail_iterations, exp_iterations: Adam steps of phases 2 and 3.
        fused_detail_steps: run phases 2-3 through the bundle's fused step graphs (contract 1.5,
            when it has them), each step rendering over the pixel-triangle pairs rasterized from
            the mesh of the step before (:mod:`fv_runtime.detail_fit`); false: the chained graphs,
            rasterizing each step's own mesh.
        detail_raster_every: with the fused steps, rasterize the detailed mesh every this many
            steps (the pixels are reused in between).
        detail_raster_thread: with the fused steps, rasterize in a thread of its own while the
            next step's graph runs, that step rendering over the pixels of the step before the
            last (a two-step lag; :class:`~fv_runtime.detail_fit.LaggedPixels`); false: inline,
            each step over the pixels of the step before.
        lr_z, lr_noise: Adam step sizes of the latent codes and of the noise maps.
        w_noise: weight of the noise maps' L2 regulariser (``sum of mean(noise^2)``).
        detail_start_scale: phases 2 and 3 start from this multiple of their N(0, 1) draws of
            ``z`` and the noise maps (1: a random detail, as the authors' fitting code starts; 0:
            ``z = 0`` and zero noise; docs/detail_model.md measures both), in [0, 1].
        detail_photo_high_pass: phases 2 and 3 fit the photo minus the Gaussian blur (sigma of
            this many crop pixels) of its residual against phase 1's render, so that only the
            residual's finer part is left for the details to explain (0: the photo itself).
        impl: rasterizer and renderer: ``"egl"`` (moderngl, falls back to numpy) or ``"numpy"``.
        gaze_photometric: refine the gaze after the iris step by comparing the rendered eyeballs
            with the photo inside the eye openings (:mod:`fv_runtime.gaze_photometric`,
            docs/eyes.md; on: 14.9 -> 5.6 degrees median on benchmarks/gaze_eval.py); only with a
            bundle's eyes and iris model.
    """

    seed: int = 0
    focal_factor: float | None = None
    landmark_iterations: int = 100
    rigid_iterations: int = 20
    photo_iterations: int = 20
    render_size: int = 160
    max_pixels: int = 6000
    lr_shape: float = 0.1
    lr_exp: float = 0.1
    lr_tex: float = 0.1
    lr_light: float = 0.05
    lr_angle: float = 0.01
    lr_translation: float = 0.1
    w_lms: float = 1.0
    w_photo: float = 100.0
    w_shape: float = 0.01
    w_exp: float = 0.05
    w_tex: float = 0.5
    w_lms_photo: float = 0.2
    w_depth: float = 0.3
    divergence_factor: float = 100.0
    texture_size: int = 512
    refine_landmarks: bool = True
    stages: str = "exp"
    detail_iterations: int = 30
    exp_iterations: int = 20
    fused_detail_steps: bool = True
    detail_raster_every: int = 1
    detail_raster_thread: bool = True
    lr_z: float = 0.05
    lr_noise: float = 0.05
    w_noise: float = 1e-4
    detail_start_scale: float = 1.0
    detail_photo_high_pass: float = 0.0
    impl: str = "egl"
    gaze_photometric: bool = True

    def __post_init__(self) -> None:
        ints = {"seed": (0, 2**32 - 1), "landmark_iterations": (1, 100000), "rigid_iterations": (0, 100000),
                "photo_iterations": (0, 100000), "render_size": (32, 2048), "max_pixels": (100, 10**7),
                "texture_size": (16, 8192), "detail_iterations": (0, 100000), "exp_iterations": (0, 100000),
                "detail_raster_every": (1, 100000)}
        for name, (lo, hi) in ints.items():
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
                raise ConfigError(f"{name.replace('_', '-')} must be an integer in [{lo}, {hi}], got {v!r}")
        for f in fields(self):
            if f.name.startswith(("lr_", "w_")) or f.name in ("focal_factor", "divergence_factor"):
                v = getattr(self, f.name)
                if v is None and f.name == "focal_factor":
                    continue
                positive = f.name.startswith("lr_") or f.name in ("focal_factor", "divergence_factor")
                if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0 or (
                        positive and v == 0):
                    need = "a positive number" if positive else "a non-negative number"
                    raise ConfigError(f"{f.name.replace('_', '-')} must be {need}, got {v!r}")
        if self.focal_factor is not None and not 0.1 <= self.focal_factor <= 50:
            raise ConfigError(f"focal-factor must be between 0.1 and 50, got {self.focal_factor!r}")
        v = self.detail_start_scale
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0.0 <= v <= 1.0:
            raise ConfigError(f"detail-start-scale must be a number in [0, 1], got {v!r}")
        v = self.detail_photo_high_pass
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0.0 <= v <= 100.0:
            raise ConfigError(f"detail-photo-high-pass must be a number of pixels in [0, 100], got {v!r}")
        if self.divergence_factor <= 1:
            raise ConfigError(f"divergence-factor must be greater than 1, got {self.divergence_factor!r}")
        if not isinstance(self.refine_landmarks, bool):
            raise ConfigError(f"refine-landmarks must be true or false, got {self.refine_landmarks!r}")
        for name in ("fused_detail_steps", "detail_raster_thread"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name.replace('_', '-')} must be true or false, got {getattr(self, name)!r}")
        if not isinstance(self.gaze_photometric, bool):
            raise ConfigError(f"gaze-photometric must be true or false, got {self.gaze_photometric!r}")
        if self.stages not in STAGES:
            raise ConfigError(f"stages must be one of {', '.join(STAGES)}, got {self.stages!r}")
        if self.impl not in IMPLS:
            raise ConfigError(f"impl must be one of {', '.join(IMPLS)}, got {self.impl!r}")

    @staticmethod
    def from_options(**options: Any) -> FitConfig:
        """Build from CLI options (``None`` = not given = the default); unknown names raise
        :class:`ConfigError`."""
        known = {f.name for f in fields(FitConfig)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ConfigError(f"unknown fit option(s): {', '.join(unknown)}")
        return FitConfig(**{k: v for k, v in options.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
