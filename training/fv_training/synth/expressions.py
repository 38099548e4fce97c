"""The 21 scan expressions of the detailed dataset, as ICT (ARKit) blendshape weights.

FaceVerse (paper §3.2) follows the capture protocol of FaceWarehouse: every person performs 21
specific expressions, neutral included. FaceWarehouse (Cao, Weng, Zhou, Tong, Zhou, "FaceWarehouse:
a 3D facial expression database for visual computing", IEEE TVCG 20(3), 2014, §3) lists the
neutral face and 19 others: mouth stretch, smile, brow lower, brow raiser, anger, jaw left, jaw
right, jaw forward, mouth left, mouth right, dimpler, chin raiser, lip puckerer, lip funnel,
sadness, lip roll, grin, cheek blowing, eyes closed (FaceScape, Yang et al. CVPR 2020, uses the same
list). Neither paper names a 21st; we add the nose wrinkler (FACS action unit 9, the disgust
"sneer"), which exercises the ``noseSneer`` blendshapes and the glabella lines that no other
expression of the list produces.

Each expression is a dict of ICT blendshape weights in [0, 1] (:data:`EXPRESSION_WEIGHTS`),
turned into identity-aware vertex offsets by the first-order deformation transfer of
:mod:`fv_training.models.sampling`, regularised (:func:`transfer_jacobians`), with the blinks rescaled to
close each person's own eyes (:func:`blink_scale`). Left/right (``_L``/``_R``) are the subject's
own sides (``_L`` moves the +x half of the ICT face). Names missing from a prior (e.g. a small
test prior) are ignored.
"""

from __future__ import annotations

import numpy as np

from ..models.ict_prior import FacePrior
from ..models.sampling import deformation_jacobians

EXPRESSION_NAMES: tuple[str, ...] = (
    "neutral", "mouth_stretch", "smile", "brow_lower", "brow_raiser", "anger", "jaw_left",
    "jaw_right", "jaw_forward", "mouth_left", "mouth_right", "dimpler", "chin_raiser",
    "lip_puckerer", "lip_funnel", "sadness", "lip_roll", "grin", "cheek_blowing", "eyes_closed",
    "nose_wrinkler",
)
"""The 21 expressions, in FaceWarehouse order (index 0 = neutral); see the module docstring."""


def _both(name: str, w: float) -> dict[str, float]:
    return {f"{name}_L": w, f"{name}_R": w}


EXPRESSION_WEIGHTS: tuple[dict[str, float], ...] = (
    {},  # neutral
    {"jawOpen": 0.9, **_both("mouthStretch", 0.25), **_both("mouthLowerDown", 0.2)},
    {**_both("mouthSmile", 0.85), **_both("cheekSquint", 0.4), **_both("cheekRaiser", 0.45),
     **_both("eyeSquint", 0.2)},
    {**_both("browDown", 0.9), **_both("eyeSquint", 0.2), **_both("noseSneer", 0.1)},
    {**_both("browInnerUp", 0.9), **_both("browOuterUp", 0.85), **_both("eyeWide", 0.3)},
    {**_both("browDown", 0.8), **_both("eyeSquint", 0.4), **_both("noseSneer", 0.3),
     **_both("mouthPress", 0.5), **_both("mouthFrown", 0.4)},
    {"jawLeft": 0.9},
    {"jawRight": 0.9},
    {"jawForward": 0.9, "jawOpen": 0.1},
    {"mouthLeft": 0.9},
    {"mouthRight": 0.9},
    {**_both("mouthDimple", 0.9), **_both("mouthPress", 0.2)},
    {"mouthShrugLower": 0.9, "mouthShrugUpper": 0.4, **_both("mouthPress", 0.3)},
    {"mouthPucker": 0.95},
    {"mouthFunnel": 0.9, "jawOpen": 0.15},
    {**_both("browInnerUp", 0.7), **_both("browDown", 0.25), **_both("mouthFrown", 0.8),
     "mouthShrugLower": 0.3},
    {"mouthRollLower": 0.9, "mouthRollUpper": 0.9},
    {**_both("mouthSmile", 0.7), **_both("mouthStretch", 0.45), **_both("mouthUpperUp", 0.5),
     **_both("mouthLowerDown", 0.4), "jawOpen": 0.15, **_both("cheekSquint", 0.5)},
    {**_both("cheekPuff", 1.0), "mouthPucker": 0.2, **_both("mouthPress", 0.3)},
    {**_both("eyeBlink", 1.0)},
    {**_both("noseSneer", 0.9), **_both("browDown", 0.3), **_both("mouthUpperUp", 0.3),
     **_both("cheekSquint", 0.3)},
)
"""ICT blendshape weights of each expression of :data:`EXPRESSION_NAMES` (same order)."""


def expression_index(name: str) -> int:
    """Index of an expression name in :data:`EXPRESSION_NAMES` (ValueError if unknown)."""
    try:
        return EXPRESSION_NAMES.index(name)
    except ValueError:
        raise ValueError(f"unknown expression {name!r}; known: {', '.join(EXPRESSION_NAMES)}") from None


def _check_index(index: int) -> int:
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < len(EXPRESSION_NAMES):
        raise ValueError(f"expression index must be an integer in 0..{len(EXPRESSION_NAMES) - 1}, got {index!r}")
    return int(index)


def expression_weight_dict(index: int, rng: np.random.Generator | None = None,
                           jitter: float = 0.1) -> dict[str, float]:
    """The blendshape weights of expression ``index`` as ``{name: weight}``.

    With ``rng``, each weight is varied per person: multiplied by ``exp(N(0, jitter))``, with an
    extra left/right asymmetry of ``N(0, jitter / 2)`` on ``_L``/``_R`` pairs, clipped to [0, 1].
    Neutral stays empty whatever ``rng``.
    """
    base = EXPRESSION_WEIGHTS[_check_index(index)]
    if rng is None or not base:
        return dict(base)
    scale = float(np.exp(rng.normal(0.0, jitter)))
    asym = float(rng.normal(0.0, jitter / 2))
    out = {}
    for name in sorted(base):  # sorted: the draws do not depend on the dict's order
        side = 1.0 + asym if name.endswith("_L") else 1.0 - asym if name.endswith("_R") else 1.0
        out[name] = float(np.clip(base[name] * scale * side * np.exp(rng.normal(0.0, jitter / 2)), 0.0, 1.0))
    return out


def weights_to_vector(prior: FacePrior, weights: dict[str, float]) -> np.ndarray:
    """``{name: weight}`` -> ``[n_exp_shapes] float32`` in the prior's order (unknown names dropped)."""
    vec = np.zeros(len(prior.exp_names), np.float32)
    for name, w in weights.items():
        if name in prior.exp_names:
            vec[prior.exp_names.index(name)] = w
    return vec


def expression_offsets(prior: FacePrior, identity: np.ndarray, index: int,
                       rng: np.random.Generator | None = None, jitter: float = 0.1,
                       jacobians: np.ndarray | None = None) -> np.ndarray:
    """Identity-aware offsets of expression ``index`` for one person.

    Args:
        prior: the face prior (its ``exp_deltas`` are defined on its neutral face).
        identity: ``[n, 3] float32`` the person's neutral face (template topology, cm).
        index: expression index into :data:`EXPRESSION_NAMES` (0 = neutral: zero offsets).
        rng: per-person variation of the weights (see :func:`expression_weight_dict`); ``None``
            for the nominal weights.
        jitter: strength of that variation.
        jacobians: ``[n, 3, 3]`` the precomputed :func:`transfer_jacobians` of ``identity``
            (saves their cost when one person gets many expressions).

    Returns:
        ``[n, 3] float32`` offsets to add to ``identity``.
    """
    return offsets_from_weights(prior, identity, expression_weight_dict(index, rng, jitter), jacobians)


def transfer_jacobians(prior: FacePrior, identity: np.ndarray, stretch: tuple[float, float] = (0.67, 1.5),
                       smooth: int = 2) -> np.ndarray:
    """Regularised deformation-transfer maps from the prior's neutral to ``identity``:
    ``[n, 3, 3] float32``.

    :func:`fv_training.models.sampling.deformation_jacobians` is unstable at thin triangles (eye
    corners, eyelid rims, nostrils: singular values from 0.01 to 20 on ICT identities), which
    makes eyelids overshoot or stop short. Here each map's singular values are clipped to
    ``stretch`` (its rotation kept, reflections removed), the maps are averaged over the one-ring
    ``smooth`` times, and clipped again.
    """
    jac = deformation_jacobians(prior.neutral, identity, prior.triangles)
    tri = prior.triangles
    n = prior.n_vertices
    edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    degree = np.bincount(edges.ravel(), minlength=n).astype(np.float64)

    def clip(j: np.ndarray) -> np.ndarray:  # the stretch V S V^T of J = U S V^T, S clipped
        _, s, vt = np.linalg.svd(j)
        return np.swapaxes(vt, 1, 2) @ (np.clip(s, *stretch)[..., None] * vt)

    jac = clip(jac)
    for _ in range(int(smooth)):
        acc = jac.copy()
        np.add.at(acc, edges[:, 0], jac[edges[:, 1]])
        np.add.at(acc, edges[:, 1], jac[edges[:, 0]])
        jac = acc / (1.0 + degree)[:, None, None]
    return clip(jac).astype(np.float32)


def offsets_from_weights(prior: FacePrior, identity: np.ndarray, weights: dict[str, float],
                         jacobians: np.ndarray | None = None) -> np.ndarray:
    """Identity-aware offsets ``[n, 3] float32`` of the blendshape ``weights`` ``{name: w}``
    (deformation transfer by ``jacobians``, :func:`transfer_jacobians` of ``identity`` when not
    given). The blinks are rescaled per eye so that a full blink closes *this* person's eye
    (:func:`blink_scale`)."""
    w = weights_to_vector(prior, weights)
    if not w.any():
        return np.zeros((prior.n_vertices, 3), np.float32)
    if jacobians is None:
        jacobians = transfer_jacobians(prior, identity)
    jacobians = np.asarray(jacobians, np.float32)
    for name in _BLINK_LIDS:
        if name in prior.exp_names and w[prior.exp_names.index(name)] > 0:
            w[prior.exp_names.index(name)] *= blink_scale(prior, identity, jacobians, name)
    active = np.flatnonzero(w)
    base = np.einsum("k,kvc->vc", w[active], prior.exp_deltas[active])
    return np.einsum("vab,vb->va", jacobians, base).astype(np.float32)


# landmark pairs (upper lid, lower lid) of each eye: 42-47 is the subject's left (+x) eye
_BLINK_LIDS = {"eyeBlink_L": ((43, 47), (44, 46)), "eyeBlink_R": ((37, 41), (38, 40))}
BLINK_CLOSURE = 0.95
"""A full blink closes this fraction of the eye's opening (as ICT's does on its mean face)."""


def blink_scale(prior: FacePrior, identity: np.ndarray, jacobians: np.ndarray, name: str) -> float:
    """Factor on blendshape ``name`` (``eyeBlink_L``/``_R``) that makes its transferred offset
    close :data:`BLINK_CLOSURE` of ``identity``'s eye opening (measured between the lid
    landmarks), within [0.3, 2]; 1 when the prior's blink does not close the lids."""
    lm = prior.landmarks
    up = np.array([lm[a] for a, _ in _BLINK_LIDS[name]])
    lo = np.array([lm[b] for _, b in _BLINK_LIDS[name]])
    d = prior.exp_deltas[prior.exp_names.index(name)]
    moved = np.einsum("vab,vb->va", jacobians[np.r_[up, lo]], d[np.r_[up, lo]])
    closing = float(np.mean(moved[len(up):, 1] - moved[:len(up), 1]))  # > 0: lids approach
    opening = float(np.mean(identity[up, 1] - identity[lo, 1]))
    if closing <= 1e-6 or opening <= 0:
        return 1.0
    return float(np.clip(BLINK_CLOSURE * opening / closing, 0.3, 2.0))
