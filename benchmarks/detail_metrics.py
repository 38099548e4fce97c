"""The detail alone: how well a fit's detail (its surface's offset from its own base surface)
matches the truth's detail (the true surface's offset from the base model's fit of it, what the
detail training pairs' condition is), apart from the base fit's identity error.

Heights are per texel of the UV grid (the same texel is the same point of the face in the fit
and in the truth, so no alignment is needed: a height along its surface's own normal does not
change under a rigid motion):

- truth: ``h_true = (S_true - B_true) . n(B_true)``, ``S_true`` the true detailed surface,
  ``B_true`` the base model's fit of the truth (``base_geometry + exp_offset`` of the detail data),
  ``n`` the UV normal map (:func:`fv_runtime.uv_maps.normal_map`);
- fit: ``h_fit = (S_fit - B_fit) . n(B_fit)``, ``B_fit`` the fit's base mesh on the UV grid
  (phase 1's ``shape`` + ``exp``), ``S_fit`` phase 2's or phase 3's UV-grid mesh (the base fit's
  own row: ``h_fit = 0``).

Measures over the region's texels (all in mm but the angles and correlations):

- ``rms_mm``: ``sqrt(mean((h_fit - h_true)^2))`` (the base fit's row: the RMS of the true detail);
- ``corr``: Pearson correlation of ``h_fit`` and ``h_true`` (0 for ``h_fit = 0``);
- ``hp_rms_mm``, ``hp_corr``: the same of the high-passed heights (``h`` minus its
  mask-normalised Gaussian blur of sigma :data:`HIGH_PASS_SIGMA` texels, which keeps periods
  under about 8 texels, 19 mm at R = 128: wrinkles, not the identity's residual);
- ``normal_deg``: the mean angle between the normal maps of ``B_fit + h_fit n(B_fit)`` and of
  ``B_fit + h_true n(B_fit)``: the fit's base surface carrying its own detail against carrying
  the truth's (the base row: the angle that the true detail makes).
"""

from __future__ import annotations

import cv2
import numpy as np

from fv_runtime.uv_maps import normal_map

HIGH_PASS_SIGMA = 1.5  # texels


def detail_height(surface: np.ndarray, base: np.ndarray, layout) -> np.ndarray:
    """``[m] float64`` mm: the offset of ``surface [m, 3]`` (texel positions, cm) from ``base
    [m, 3]`` along the base's UV normals."""
    n = layout.from_map(normal_map(layout.to_map(np.asarray(base, np.float32)), layout.mask)).astype(np.float64)
    return ((np.asarray(surface, np.float64) - base) * n).sum(1) * 10.0


def high_pass(h: np.ndarray, layout, region: np.ndarray, sigma: float = HIGH_PASS_SIGMA) -> np.ndarray:
    """``[m]``: ``h`` minus its Gaussian blur over the ``region`` texels (normalised by the blurred
    region, so that the mask's edge does not pull it towards 0)."""
    w = layout.to_map(region.astype(np.float64))
    num = cv2.GaussianBlur(layout.to_map(np.where(region, h, 0.0)), (0, 0), sigma)
    den = cv2.GaussianBlur(w, (0, 0), sigma)
    low = layout.from_map(num / np.maximum(den, 1e-9))
    return h - low


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    d = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / d) if d > 0 else 0.0


def detail_scores(h_fit: np.ndarray, h_true: np.ndarray, base_fit: np.ndarray, layout, region: np.ndarray) -> dict:
    """The measures of the module docstring of one fit's heights ``h_fit [m]`` against
    ``h_true [m]`` (mm), ``base_fit [m, 3]`` the fit's base surface (cm)."""
    r = region
    hp_fit, hp_true = high_pass(h_fit, layout, r), high_pass(h_true, layout, r)
    n = layout.from_map(normal_map(layout.to_map(np.asarray(base_fit, np.float32)), layout.mask)).astype(np.float64)

    def normals(h):
        s = np.asarray(base_fit, np.float64) + n * (h / 10.0)[:, None]
        return layout.from_map(normal_map(layout.to_map(s.astype(np.float32)), layout.mask)).astype(np.float64)

    n_fit, n_true = normals(h_fit), normals(h_true)
    ok = r & (np.linalg.norm(n_fit, axis=1) > 0.5) & (np.linalg.norm(n_true, axis=1) > 0.5)
    ang = np.degrees(np.arccos(np.clip((n_fit[ok] * n_true[ok]).sum(1), -1.0, 1.0)))
    return {"rms_mm": float(np.sqrt(((h_fit[r] - h_true[r]) ** 2).mean())), "corr": _corr(h_fit[r], h_true[r]),
            "hp_rms_mm": float(np.sqrt(((hp_fit[r] - hp_true[r]) ** 2).mean())), "hp_corr": _corr(hp_fit[r], hp_true[r]),
            "normal_deg": float(ang.mean()), "fit_rms_mm": float(np.sqrt((h_fit[r] ** 2).mean()))}
