"""Drawing training meshes from the ICT prior: identities and identity-aware expressions.

Identities: ``neutral + sum_i c_i id_deltas[i]`` with ``c ~ N(0, 1)``.
Expressions: sparse combinations of the ICT blendshapes (1 to 6 active, left/right pairs
often moving together), transferred to each identity by first-order deformation transfer:
the local linear map between the neutral template and the identity (per triangle
``J = [e1', e2', n'] [e1, e2, n]^-1``, averaged over the triangles around a vertex) is applied
to the blendshape offsets, so that the same expression moves a wider face more widely.
"""

from __future__ import annotations

import numpy as np

from fv_runtime.deformation_transfer import deformation_jacobians  # noqa: F401 (its home; used here and re-exported)

from .ict_prior import FacePrior

# Blendshapes that do not move the face area (the pupils belong to the eyeballs).
_SKIPPED_EXPRESSIONS = ("PupilDilate_L", "PupilDilate_R")


def sample_identities(prior: FacePrior, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` neutral identities: ``[n, n_vertices, 3] float32``."""
    coeffs = rng.standard_normal((n, prior.id_deltas.shape[0])).astype(np.float32)
    flat = prior.id_deltas.reshape(prior.id_deltas.shape[0], -1)
    return (prior.neutral.reshape(1, -1) + coeffs @ flat).reshape(n, -1, 3)


def _mirror_name(name: str) -> str | None:
    """``browDown_L`` -> ``browDown_R`` and back; ``None`` for a one-sided blendshape."""
    if name.endswith("_L"):
        return name[:-2] + "_R"
    if name.endswith("_R"):
        return name[:-2] + "_L"
    return None


def expression_weights(prior: FacePrior, n: int, rng: np.random.Generator, max_active: int = 6) -> np.ndarray:
    """Sparse blendshape weights in [0, 1]: ``[n, n_exp_shapes] float32``."""
    names = prior.exp_names
    usable = [i for i, name in enumerate(names) if name not in _SKIPPED_EXPRESSIONS]
    mirror = {i: names.index(m) for i in usable if (m := _mirror_name(names[i])) in names}
    w = np.zeros((n, len(names)), np.float32)
    for row in w:
        for j in rng.choice(usable, size=min(int(rng.integers(1, max_active + 1)), len(usable)), replace=False):
            value = rng.uniform(0.2, 1.0)
            row[j] = max(row[j], value)
            if j in mirror and rng.random() < 0.6:
                row[mirror[j]] = max(row[mirror[j]], float(np.clip(value + rng.normal(0, 0.1), 0, 1)))
    return w


def sample_expression_offsets(
    prior: FacePrior, identities: np.ndarray, n: int, rng: np.random.Generator
) -> np.ndarray:
    """``n`` expression offsets, each on a random identity of ``identities [N, n_vertices, 3]``.

    Returns ``[n, n_vertices, 3] float32`` offsets from that identity's neutral face.
    """
    weights = expression_weights(prior, n, rng)
    owner = rng.integers(0, identities.shape[0], size=n)
    out = np.empty((n, prior.n_vertices, 3), np.float32)
    for ident in np.unique(owner):
        jac = deformation_jacobians(prior.neutral, identities[ident], prior.triangles).astype(np.float32)
        rows = np.flatnonzero(owner == ident)
        base = np.einsum("ek,kvc->evc", weights[rows], prior.exp_deltas)  # [r, n_vertices, 3]
        out[rows] = np.einsum("vab,evb->eva", jac, base)
    return out
