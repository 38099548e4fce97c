"""Identities beyond the ICT span: smooth, localized, non-linear shape variation.

The ICT identity model is linear (100 modes). Real people vary in ways such a model does not
span, and the detailed data of the hybrid dataset must have something to add over the coarse
data (paper §3). A synthesized identity is therefore

    x = ict(c) + sum_b a_b g_b(x_ict) n(x_ict) + nose(x_ict)

with ``ict(c) = neutral + sum_i c_i id_deltas[i]``, ``c ~ N(0, 1)``; ``g_b`` Gaussian bumps of
random centre (on the face), radius and amplitude, displacing along the identity's own vertex
normals ``n`` (so the displacement depends non-linearly on ``c``); and ``nose`` a local
re-scaling of the nose around its tip (length and width), smooth by a Gaussian falloff.
Units are those of the prior (centimetres).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..models.ict_prior import FacePrior
from fv_runtime.render import vertex_normals

NARROW_FACE_VERTICES = 6706
"""ICT vertices ``0..6705`` are the narrow face (no ears, neck, back of the head)."""
NOSE_TIP_LANDMARK = 30
"""Multi-PIE landmark index of the nose tip."""


@dataclass(frozen=True)
class VariationConfig:
    """How strong the beyond-ICT variation is (centimetres).

    Attributes:
        bumps: (min, max) number of Gaussian bumps per identity.
        radius: (min, max) bump radius (standard deviation of the Gaussian), cm.
        amplitude: largest absolute bump height, cm (drawn uniformly in [-a, a]).
        nose_scale: largest relative change of the nose's length and width.
        nose_radius: radius of the nose re-scaling's falloff, cm.
    """

    bumps: tuple[int, int] = (3, 8)
    radius: tuple[float, float] = (0.8, 2.5)
    amplitude: float = 0.3
    nose_scale: float = 0.12
    nose_radius: float = 2.0


def sample_variation_params(rng: np.random.Generator, config: VariationConfig = VariationConfig()) -> dict:
    """Draw one identity's variation parameters (JSON-friendly)."""
    n_bumps = int(rng.integers(config.bumps[0], config.bumps[1] + 1))
    return {
        "bump_centres": rng.integers(0, NARROW_FACE_VERTICES, n_bumps).tolist(),
        "bump_radii": rng.uniform(*config.radius, n_bumps).tolist(),
        "bump_amplitudes": rng.uniform(-config.amplitude, config.amplitude, n_bumps).tolist(),
        "nose_length": float(rng.uniform(-config.nose_scale, config.nose_scale)),
        "nose_width": float(rng.uniform(-config.nose_scale, config.nose_scale)),
        "nose_radius": config.nose_radius,
    }


def apply_variation(prior: FacePrior, identity: np.ndarray, params: dict) -> np.ndarray:
    """Add the variation ``params`` to an ICT identity ``[n, 3]``: ``[n, 3] float32``.

    Bump distances are measured on the ICT neutral face, so a bump covers the same part of
    every face; heights follow the identity's own normals.
    """
    x = np.asarray(identity, np.float64)
    ref = prior.neutral.astype(np.float64)
    normals = vertex_normals(x, prior.triangles, dtype=np.float64)
    out = x.copy()
    for c, r, a in zip(params["bump_centres"], params["bump_radii"], params["bump_amplitudes"]):
        g = np.exp(-np.sum((ref - ref[c]) ** 2, axis=1) / (2.0 * r * r))
        out += (a * g)[:, None] * normals
    tip_index = prior.landmarks[NOSE_TIP_LANDMARK]
    tip = x[tip_index]
    fall = np.exp(-np.sum((ref - ref[tip_index]) ** 2, axis=1) / (2.0 * params["nose_radius"] ** 2))
    rel = x - tip
    # length: along the tip's normal (the nose's projection); width: along x.
    n_tip = normals[tip_index]
    along = rel @ n_tip
    out += (params["nose_length"] * fall * along)[:, None] * n_tip
    out[:, 0] += params["nose_width"] * fall * rel[:, 0]
    return out.astype(np.float32)


def sample_extended_identity(
    prior: FacePrior, rng: np.random.Generator, config: VariationConfig = VariationConfig()
) -> tuple[np.ndarray, dict]:
    """One identity beyond the ICT span: ``(vertices [n, 3] float32 cm, record)``, where the
    record holds the ICT coefficients and the variation parameters (JSON-friendly)."""
    coeffs = rng.standard_normal(prior.id_deltas.shape[0]).astype(np.float32)
    ict = prior.neutral + np.einsum("k,kvc->vc", coeffs, prior.id_deltas)
    params = sample_variation_params(rng, config)
    return apply_variation(prior, ict, params), {"id_coeffs": coeffs.tolist(), "variation": params,
                                                  "variation_config": asdict(config)}
