"""The paper's base model (§4.1) from registered hybrid data: ``fv-train base --from-registered``.

Inputs are :class:`~fv_training.synth.hybrid_dataset.Registration` samples in the template topology,
each in its own sample's frame (not canonicalized), from a coarse set (neutral RGB-D-like
captures, many identities) and a detailed set (identities x 21 expressions, split train/test).

1. Canonicalization. Every neutral registration is moved into the template's frame by a rigid
   (rotation + translation, no scale: face size is identity) Procrustes alignment on the first
   ``align_vertices`` template vertices (ICT's narrow face by default), generalized: the set is
   aligned to the template neutral, then ``procrustes_iterations - 1`` times to its own mean,
   the mean itself re-anchored to the template neutral each round (so the frame stays the
   template's and does not drift).
2. Shape. Coarse neutral registrations -> mean + ``n_coarse_shape`` components. A capture sees
   the face from the front only: where a registration's vertices were not observed
   (``Registration.observed``: no capture point within ``RegisterConfig.observed_mm``; about a
   third of the narrow face, the cheeks' sides and under the chin), NICP extrapolated them (on
   the synthetic coarse set 1.5 mm from the true surface, against 0.4 mm where the cloud is).
   Those vertices are treated as missing: the canonicalization follows the observed vertices
   only, and before the PCA they are replaced by the prediction of a PCA of the detailed neutral
   train identities (complete scans) from the observed ones (``missing_components``;
   :meth:`PCABasis.complete`). The detailed
   set's neutral train identities, aligned to that mean, minus the mean, with their coordinates
   along the coarse components projected out -> an uncentred PCA (``center=False``: directions
   from the coarse mean that the coarse data miss, the systematic coarse-vs-detailed difference
   included) -> the first ``n_detailed_shape`` components, orthogonalized against the coarse
   ones. Basis = coarse rows then detailed rows (``shape_std`` is therefore not sorted). The std of
   a detailed component is the RMS of the detailed train identities' coordinates along it,
   measured from the coarse mean (the uncentred PCA's second moment), so that its coefficient is
   unit-variance over the detailed identities like the coarse ones over the coarse identities.
3. Texture: ``n_tex`` components of the coarse registrations' colours (unobserved vertices keep
   the colours of their nearest capture points).
4. Expression: offsets ``expression k - neutral`` of the same detailed train identity; both are
   measured in the template's frame: the neutral aligned rigidly to the template neutral, the
   expression registration aligned to that canonical neutral (``expression_alignment="robust"``:
   iteratively reweighted Procrustes that follows the parts the expression does not move, for
   scans of one person taken in different poses; ``"neutral"``: the neutral's own transform, for
   sets whose scans of one person share a frame) -> uncentred PCA -> ``n_exp`` components. The
   alignment does not depend on the shape mean, so the full model and the ablation share the
   expression basis exactly.
5. Ablation "w/o coarse" (``ablation=True``): ``n_ablation_shape`` components from the detailed
   neutral train identities only (generalized Procrustes among themselves), the same expression
   basis, and the texture from the detailed neutral train registrations' colours (no coarse data
   at all; the coarse set is not read).

Fewer components than asked for are kept when the data span fewer dimensions (``fit_pca``
warns); ``meta["bases"]`` records what was kept. Units: centimetres; colours sRGB in [0, 1].
"""

from __future__ import annotations

import logging
import platform
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fv_export.base_model_file import BaseModelArrays

from .base_model import ICT_LICENCE_FILE, ICT_SOURCE, BuildConfigError
from ..evaluation.face_metric import umeyama
from ..synth.hybrid_dataset import DatasetInfo, Registration, open_dataset
from .ict_prior import FacePrior
from ..synth.identity_variation import NARROW_FACE_VERTICES
from .pca import PCABasis, fit_pca

log = logging.getLogger(__name__)

EXPRESSION_ALIGNMENTS = ("robust", "neutral")
_ROBUST_ROUNDS = 8
_RESIDUAL_FLOOR = 1e-9  # detailed residual energy below this fraction of the total: nothing to add


class PaperBaseError(BuildConfigError):
    """A paper base-model option is out of range, or the registered data cannot make the model."""


@dataclass(frozen=True)
class PaperBaseConfig:
    """Options of ``fv-train base --from-registered`` (paper §4.1 defaults).

    Attributes:
        n_coarse_shape: shape components from the coarse set (paper 100).
        n_detailed_shape: shape components added from the detailed set (paper 20).
        n_tex: texture components from the coarse set's colours (paper 200).
        n_exp: expression components from the detailed set's offsets (paper 64).
        n_ablation_shape: shape components of the "w/o coarse" model (paper 50).
        align_vertices: the rigid alignments use the first this many template vertices
            (default ICT's narrow face, 6,706); 0 = all of them.
        procrustes_iterations: rounds of generalized Procrustes (1 = align to the template
            neutral only).
        expression_alignment: ``"robust"`` or ``"neutral"`` (see the module docstring).
        missing_components: the coarse vertices the captures did not observe
            (``Registration.observed``; NICP extrapolated them) are replaced by the prediction
            of a PCA of the detailed neutral train identities with this many components from
            the observed ones before the coarse shape PCA (step 2); 0 = keep NICP's values.
        missing_noise_cm: expected residual of an observed vertex coordinate in that prediction.
    """

    n_coarse_shape: int = 100
    n_detailed_shape: int = 20
    n_tex: int = 200
    n_exp: int = 64
    n_ablation_shape: int = 50
    align_vertices: int = NARROW_FACE_VERTICES
    procrustes_iterations: int = 3
    expression_alignment: str = "robust"
    missing_components: int = 50
    missing_noise_cm: float = 0.05

    def __post_init__(self) -> None:
        for name in ("n_coarse_shape", "n_tex", "n_exp", "n_ablation_shape", "procrustes_iterations"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise PaperBaseError(f"{name} must be a positive integer, got {value!r}")
        if not np.isfinite(self.missing_noise_cm) or self.missing_noise_cm <= 0:
            raise PaperBaseError(f"missing_noise_cm must be positive, got {self.missing_noise_cm!r}")
        for name in ("n_detailed_shape", "align_vertices", "missing_components"):
            value = getattr(self, name)
            if int(value) != value or value < 0:
                raise PaperBaseError(f"{name} must be a non-negative integer, got {value!r}")
        if self.expression_alignment not in EXPRESSION_ALIGNMENTS:
            raise PaperBaseError(f"expression_alignment must be one of {', '.join(EXPRESSION_ALIGNMENTS)}, "
                                 f"got {self.expression_alignment!r}")

    @staticmethod
    def from_options(**options) -> PaperBaseConfig:
        """Build from CLI options, where ``None`` means "not given" (keeps the default)."""
        known = PaperBaseConfig.__dataclass_fields__
        unknown = sorted(set(options) - set(known))
        if unknown:
            raise PaperBaseError(f"unknown option(s): {', '.join(unknown)}")
        return PaperBaseConfig(**{k: v for k, v in options.items() if v is not None})


@dataclass(frozen=True)
class Template:
    """The topology the registrations share and the reference frame of the model.

    Attributes:
        neutral: ``[n, 3] float32`` template neutral face, cm (the canonical frame).
        triangles: ``[t, 3] int32``; uv ``[n_uv, 2] float32``; tri_uv ``[t, 3] int32``.
        landmarks_68: ``[68] int32`` Multi-PIE landmark vertices.
        licence: licence text of the template's source (stored as ``LICENSE.ict-facekit.txt``),
            or ``None``.
        source: what the template is, for the model's provenance.
    """

    neutral: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray
    tri_uv: np.ndarray
    landmarks_68: np.ndarray
    licence: str | None = None
    source: str = ICT_SOURCE

    @staticmethod
    def from_prior(prior: FacePrior) -> Template:
        return Template(prior.neutral, prior.triangles, prior.uv, prior.tri_uv, prior.landmarks, prior.licence)


# --- rigid alignment ---------------------------------------------------------------------------------------

def _rigid(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(Weighted) rigid fit ``dst ~ R src + t`` of ``[k, 3]`` point sets: ``(R [3, 3], t [3])``."""
    _, rot, t = umeyama(src, dst, with_scale=False, weights=weights)
    return rot, t


def _rigid_batch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Rigid fits of each ``src [N, k, 3]`` onto one ``dst [k, 3]`` (optionally weighted per
    sample and point, ``weights [N, k]``): ``(R [N, 3, 3], t [N, 3])``."""
    per_sample = [None] * len(src) if weights is None else weights
    fits = [_rigid(x, dst, w) for x, w in zip(src, per_sample)]
    return np.stack([f[0] for f in fits]), np.stack([f[1] for f in fits])


def _apply(rot: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``[N, n, 3]`` points moved by per-sample ``R [N, 3, 3]``, ``t [N, 3]``: float32."""
    return (np.einsum("nij,nvj->nvi", rot, np.asarray(x, np.float64)) + t[:, None]).astype(np.float32)


def robust_rigid_align(src: np.ndarray, dst: np.ndarray, rounds: int = _ROBUST_ROUNDS
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Rigid fit ``dst ~ R src + t`` that follows the points that moved least (``[k, 3]`` each).

    Iteratively reweighted Procrustes with Cauchy weights ``1 / (1 + (r / c)^2)``, ``c`` the
    median residual of the previous round: an expression's moving parts (jaw, lips, brows) get
    low weights, the rigid parts (forehead, nose bridge) lead. Returns ``(R [3, 3], t [3])``.
    """
    rot, t = _rigid(src, dst)
    for _ in range(rounds):
        r = np.linalg.norm(src @ rot.T + t - dst, axis=1)
        c = max(float(np.median(r)), 1e-6)
        rot, t = _rigid(src, dst, 1.0 / (1.0 + (r / c) ** 2))
    return rot, t


def _observed_mean(shapes: np.ndarray, weights: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Per vertex the mean of ``shapes [N, k, 3]`` over the shapes that observed it (``weights
    [N, k]``, 0 or 1); ``fallback [k, 3]`` where none did. ``[k, 3] float64``."""
    seen = weights.sum(0)
    mean = np.einsum("nk,nkc->kc", weights, shapes) / np.maximum(seen, 1)[:, None]
    return np.where(seen[:, None] > 0, mean, fallback)


def canonicalize(shapes: np.ndarray, reference: np.ndarray, align_idx: np.ndarray, iterations: int,
                 observed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Generalized rigid Procrustes of ``shapes [N, n, 3]`` in the frame of ``reference [n, 3]``.

    Round 1 aligns every shape to ``reference``; each further round aligns them to their mean,
    that mean first re-anchored to ``reference`` by one rigid fit. Only the vertices
    ``align_idx`` enter the fits, and of those only the ones each shape observed where
    ``observed [N, n] bool`` is given (the mean then averages observed vertices only).

    Returns ``(aligned [N, n, 3] float32, R [N, 3, 3], t [N, 3], rms [N])``: ``aligned[i] =
    shapes[i] @ R[i].T + t[i]`` and the RMS distance (cm) of the aligned (observed) vertices
    ``align_idx`` to the last target.
    """
    target = np.asarray(reference, np.float64)[align_idx]
    sub = np.asarray(shapes)[:, align_idx]
    w = None if observed is None else np.asarray(observed, bool)[:, align_idx].astype(np.float64)
    if w is not None:
        w[w.sum(1) == 0] = 1.0  # a shape that observed none of them: all of them
    for round_ in range(iterations):
        rot, t = _rigid_batch(sub, target, w)
        moved = _apply(rot, t, sub)
        if round_ + 1 < iterations:
            # vertices no shape observed keep the current target
            mean = moved.mean(0, dtype=np.float64) if w is None else _observed_mean(moved, w, target)
            r_m, t_m = _rigid(mean, np.asarray(reference, np.float64)[align_idx])
            target = mean @ r_m.T + t_m
    sq = ((moved - target) ** 2).sum(2)
    rms = np.sqrt(sq.mean(1) if w is None else (sq * w).sum(1) / np.maximum(w.sum(1), 1))
    return _apply(rot, t, shapes), rot, t, rms


# --- input -------------------------------------------------------------------------------------------------

def _registrations(source, kind: str, n_vertices: int) -> tuple[list[Registration], str, int]:
    """The ``kind`` registrations of ``source`` (a dataset folder, an open dataset or an iterable
    of :class:`Registration`), sorted by name; returns ``(samples, description, skipped)``."""
    if isinstance(source, (str, Path)):
        source = open_dataset(source, "registered")
    described = str(source.root) if isinstance(source, DatasetInfo) else "in-memory registrations"
    keep, skipped = [], 0
    for r in source:
        if not isinstance(r, Registration):
            raise PaperBaseError(f"{described}: expected Registration samples, got {type(r).__name__}")
        if r.source_kind != kind:
            skipped += 1
            continue
        if np.shape(r.vertices) != (n_vertices, 3) or np.shape(r.colours) != (n_vertices, 3):
            raise PaperBaseError(f"{described}: registration {r.name} has {np.shape(r.vertices)} vertices, "
                                 f"the template {n_vertices}")
        if not np.isfinite(r.vertices).all():
            raise PaperBaseError(f"{described}: registration {r.name} has non-finite vertices")
        keep.append(r)
    if skipped:
        log.info("%s: %d registrations of another source kind than %r left out", described, skipped, kind)
    return sorted(keep, key=lambda r: r.name), described, skipped


def _observed(registrations: list[Registration], n_vertices: int) -> np.ndarray:
    """``[N, n] bool`` the vertices each registration observed (all of them where it does not say)."""
    out = np.ones((len(registrations), n_vertices), bool)
    for i, r in enumerate(registrations):
        if np.size(r.observed):
            if np.shape(r.observed) != (n_vertices,):
                raise PaperBaseError(f"registration {r.name}: observed mask {np.shape(r.observed)}, "
                                     f"the template has {n_vertices} vertices")
            out[i] = r.observed
    return out


def _complete_coarse(aligned: np.ndarray, observed: np.ndarray, det_stack: np.ndarray, align_idx: np.ndarray,
                     config: PaperBaseConfig, record: dict) -> np.ndarray:
    """The canonical coarse shapes ``aligned [N, n, 3]`` with the vertices they did not observe
    (``observed [N, n] bool`` False) predicted by a PCA of the detailed neutral identities
    ``det_stack [M, n, 3]`` (aligned first to the coarse mean of the observed vertices, on the
    vertices most coarse shapes observed) from the observed ones: ``[N, n, 3] float32``. Adds
    the observed fraction and the mean change (mm) of the predicted vertices to ``record``."""
    mean = _observed_mean(aligned, observed.astype(np.float64), aligned.mean(0))
    # the alignment follows the vertices most coarse shapes observed
    majority = np.broadcast_to(observed.mean(0) > 0.5, (len(det_stack), observed.shape[1]))
    det_aligned, _, _, _ = canonicalize(det_stack, mean, align_idx, 1, majority)
    det_pca = _pca(det_aligned, min(config.missing_components, len(det_stack) - 1),
                   "detailed neutral identities (the coarse captures' unobserved vertices)")
    flat = aligned.reshape(len(aligned), -1)
    done = det_pca.complete(flat, np.repeat(observed, 3, axis=1), config.missing_noise_cm)
    moved = np.linalg.norm((done - flat).reshape(aligned.shape), axis=2)[~observed]
    record["coarse_shape"] = {"observed_fraction": round(float(observed.mean()), 4),
                              "components": len(det_pca.std),
                              "predicted_change_mean_mm": round(float(moved.mean()) * 10, 4) if moved.size else 0.0}
    return done.reshape(aligned.shape).astype(np.float32)


def _pca(data: np.ndarray, k: int, what: str, center: bool = True) -> PCABasis:
    if len(data) < 2:
        raise PaperBaseError(f"{what}: {len(data)} sample(s), a PCA needs at least 2")
    try:
        return fit_pca(data.reshape(len(data), -1), k, center=center)
    except ValueError as exc:
        raise PaperBaseError(f"{what}: {exc}") from None


def _basis_record(pca: PCABasis) -> dict:
    return {"kept": len(pca.std), "requested": pca.requested, "samples": pca.n_samples}


def _rms_record(rms: np.ndarray) -> dict:
    return {"median_mm": round(float(np.median(rms)) * 10, 4), "max_mm": round(float(rms.max()) * 10, 4)}


def _detailed_split(detailed: list[Registration]) -> tuple[dict[str, Registration], list[Registration], dict]:
    """Neutral train registrations by identity, the expression train registrations that have one,
    and counts of what was left out."""
    train = [r for r in detailed if r.split == "train"]
    neutrals: dict[str, Registration] = {}
    for r in train:
        if int(r.expression) == 0:
            if r.identity in neutrals:
                raise PaperBaseError(f"identity {r.identity} has two neutral registrations "
                                     f"({neutrals[r.identity].name}, {r.name})")
            neutrals[r.identity] = r
    expressions = [r for r in train if int(r.expression) != 0 and r.identity in neutrals]
    orphans = sum(1 for r in train if int(r.expression) != 0 and r.identity not in neutrals)
    if orphans:
        log.warning("%d detailed expression registrations have no neutral of their identity: left out", orphans)
    counts = {"detailed_train": len(train), "detailed_not_train": len(detailed) - len(train),
              "detailed_train_identities": len(neutrals), "expressions_without_neutral": orphans}
    return dict(sorted(neutrals.items())), expressions, counts


def expression_offsets(neutrals: dict[str, Registration], expressions: list[Registration], template: Template,
                       align_idx: np.ndarray, mode: str = "robust") -> tuple[np.ndarray, dict]:
    """Expression offsets in the template's frame (module docstring, step 4).

    Args:
        neutrals: identity -> its neutral registration.
        expressions: expression registrations whose identity is in ``neutrals``.
        template: gives the reference frame.
        align_idx: vertices that enter the rigid fits.
        mode: ``"robust"`` or ``"neutral"``.

    Returns:
        ``(offsets [E, n, 3] float32, record)`` with the alignments' residuals.
    """
    names = list(neutrals)
    stack = np.stack([neutrals[k].vertices for k in names])
    rot, t = _rigid_batch(stack[:, align_idx], np.asarray(template.neutral, np.float64)[align_idx])
    canon = _apply(rot, t, stack)
    row = {k: i for i, k in enumerate(names)}
    out = np.empty((len(expressions), template.neutral.shape[0], 3), np.float32)
    rms = np.empty(len(expressions))
    for e, r in enumerate(expressions):
        i = row[r.identity]
        x = np.asarray(r.vertices, np.float64)
        if mode == "robust":
            r_e, t_e = robust_rigid_align(x[align_idx], canon[i][align_idx].astype(np.float64))
        else:
            r_e, t_e = rot[i], t[i]
        out[e] = x @ r_e.T + t_e - canon[i]
        rms[e] = np.sqrt((out[e][align_idx] ** 2).sum(1).mean())
    return out, {"mode": mode, "offset_rms_mm": _rms_record(rms) if len(rms) else None}


# --- the model ---------------------------------------------------------------------------------------------

def _orthogonal_complement(rows: np.ndarray, against: np.ndarray) -> np.ndarray:
    """``rows [k, D]`` with their components along the orthonormal ``against [m, D]`` removed,
    re-orthonormalized (QR; signs kept: each row keeps a positive dot with its input)."""
    x = rows - (rows @ against.T) @ against
    q, r = np.linalg.qr(x.T)
    q = q * np.sign(np.diag(r) + (np.diag(r) == 0))
    return q.T


def build_paper_base_model(coarse_registered, detailed_registered, template: FacePrior | Template,
                           config: PaperBaseConfig = PaperBaseConfig(), ablation: bool = False) -> BaseModelArrays:
    """The paper's base model (or its "w/o coarse" ablation) from registered data.

    Args:
        coarse_registered: the coarse registrations: a "registered" dataset folder (path), an
            open :class:`~fv_training.synth.hybrid_dataset.DatasetInfo`, or an iterable of
            :class:`Registration`; only ``source_kind == "coarse"`` samples are used (all of
            them are neutral). Not read (may be ``None``) with ``ablation``.
        detailed_registered: the detailed registrations, likewise (``source_kind ==
            "detailed"``; the train split only).
        template: the ICT face prior or a :class:`Template` (topology and reference frame).
        config: see :class:`PaperBaseConfig`.
        ablation: build "w/o coarse" instead (module docstring, step 5).

    Returns:
        :class:`BaseModelArrays` (float32, cm) with ``meta`` (name ``fv-base-paper`` or
        ``fv-base-paper-wo-coarse``, sources, sample counts, kept components, explained
        variance, alignment residuals, licence notices).

    Raises:
        PaperBaseError: too few samples for a PCA, inconsistent registrations, no colours.
        DatasetError: a folder is not a registered dataset.
    """
    if isinstance(template, FacePrior):
        template = Template.from_prior(template)
    n = int(template.neutral.shape[0])
    align_idx = np.arange(min(config.align_vertices, n) if config.align_vertices else n)
    reference = np.asarray(template.neutral, np.float64)
    detailed, detailed_src, detailed_skipped = _registrations(detailed_registered, "detailed", n)
    neutrals, expressions, counts = _detailed_split(detailed)
    counts["detailed_other_kind"] = detailed_skipped
    det_names = list(neutrals)
    det_stack = np.stack([neutrals[k].vertices for k in det_names]) if det_names else np.zeros((0, n, 3), np.float32)
    sources = {"detailed": detailed_src}
    alignment: dict = {}
    imputation: dict = {}
    explained: dict = {}
    bases: dict = {}

    if ablation:
        if len(det_stack) < 2:
            raise PaperBaseError(f"{len(det_stack)} detailed neutral train identities, the ablation needs at least 2")
        aligned, _, _, rms = canonicalize(det_stack, reference, align_idx, config.procrustes_iterations)
        alignment["detailed_neutral"] = _rms_record(rms)
        shape_pca = _pca(aligned, config.n_ablation_shape, "ablation shape (detailed neutral train identities)")
        mean, shape_basis, shape_std = shape_pca.mean, shape_pca.components, shape_pca.std
        bases["shape"] = _basis_record(shape_pca)
        explained["shape"] = shape_pca.explained_table()
        colours = np.stack([neutrals[k].colours for k in det_names])
        tex_what = "texture (detailed neutral train registrations' colours)"
        tex_source = "detailed neutral train registrations"
    else:
        if coarse_registered is None:
            raise PaperBaseError("the full model needs the coarse registrations")
        coarse, coarse_src, coarse_skipped = _registrations(coarse_registered, "coarse", n)
        sources["coarse"] = coarse_src
        non_neutral = [r.name for r in coarse if int(r.expression) != 0]
        if non_neutral:
            log.warning("%d coarse registrations are not neutral: left out", len(non_neutral))
        coarse = [r for r in coarse if int(r.expression) == 0]
        counts.update({"coarse_neutral": len(coarse), "coarse_not_neutral": len(non_neutral),
                       "coarse_other_kind": coarse_skipped})
        if len(coarse) < 2:
            raise PaperBaseError(f"{len(coarse)} coarse neutral registrations, the shape PCA needs at least 2")
        stack = np.stack([r.vertices for r in coarse])
        observed = _observed(coarse, n)
        aligned, _, _, rms = canonicalize(stack, reference, align_idx, config.procrustes_iterations, observed)
        del stack
        alignment["coarse"] = _rms_record(rms)
        if config.missing_components and not observed.all():
            if len(det_stack) >= 2:
                aligned = _complete_coarse(aligned, observed, det_stack, align_idx, config, imputation)
            else:
                log.warning("fewer than 2 detailed neutral train identities: the coarse vertices the captures "
                            "did not observe keep the registration's extrapolation")
        coarse_pca = _pca(aligned, config.n_coarse_shape, "coarse shape")
        del aligned
        mean = coarse_pca.mean
        shape_basis, shape_std = coarse_pca.components, coarse_pca.std
        bases["shape_coarse"] = _basis_record(coarse_pca)
        explained["shape_coarse"] = coarse_pca.explained_table()
        if config.n_detailed_shape and len(det_stack) >= 2:
            det_aligned, _, _, rms = canonicalize(det_stack, mean.reshape(n, 3), align_idx, 1)
            alignment["detailed_neutral"] = _rms_record(rms)
            x = det_aligned.reshape(len(det_stack), -1).astype(np.float64) - mean
            resid = x - (x @ shape_basis.T) @ shape_basis
            energy, total = float((resid ** 2).sum()), float((x ** 2).sum())
            record = {"kept": 0, "requested": config.n_detailed_shape, "samples": len(x),
                      "residual_fraction": round(energy / total, 6) if total > 0 else 0.0}
            if total > 0 and energy > _RESIDUAL_FLOOR * total:
                det_pca = fit_pca(resid, config.n_detailed_shape, center=False)
                det_basis = _orthogonal_complement(det_pca.components, shape_basis)
                det_std = np.sqrt(((x @ det_basis.T) ** 2).mean(0))
                shape_basis = np.vstack([shape_basis, det_basis])
                shape_std = np.concatenate([shape_std, det_std])
                record["kept"] = len(det_std)
                explained["shape_detailed_residual"] = det_pca.explained_table()
            else:
                log.warning("the coarse basis spans the detailed identities: no detailed shape components added")
            bases["shape_detailed"] = record
        elif config.n_detailed_shape:
            log.warning("%d detailed neutral train identities (a PCA needs 2): no detailed shape components added",
                        len(det_stack))
            bases["shape_detailed"] = {"kept": 0, "requested": config.n_detailed_shape, "samples": len(det_stack)}
        bases["shape"] = {"kept": len(shape_std), "requested": config.n_coarse_shape + config.n_detailed_shape,
                          "samples": len(coarse) + len(det_stack)}
        colours = np.stack([r.colours for r in coarse])
        tex_what = "texture (coarse registrations' colours)"
        tex_source = "coarse registrations"

    if not np.any(colours):
        raise PaperBaseError(f"{tex_what}: the registrations carry no colours (all zero)")
    tex_pca = _pca(colours, config.n_tex, tex_what)
    del colours
    bases["tex"] = _basis_record(tex_pca)
    explained["tex"] = tex_pca.explained_table()

    if not expressions:
        raise PaperBaseError("no detailed train expression registrations with a neutral of their identity: "
                             "the expression PCA has no data")
    offsets, exp_record = expression_offsets(neutrals, expressions, template, align_idx, config.expression_alignment)
    alignment["expression"] = exp_record
    exp_pca = _pca(offsets, config.n_exp, "expression offsets", center=False)
    del offsets
    counts["expression_offsets"] = len(expressions)
    bases["exp"] = _basis_record(exp_pca)
    explained["exp"] = exp_pca.explained_table()

    meta = {
        "name": "fv-base-paper-wo-coarse" if ablation else "fv-base-paper",
        "units": "cm",
        "build_config": {**asdict(config), "ablation": bool(ablation)},
        "data_source": f"registrations of the fv hybrid dataset; template: {template.source}",
        "sources": sources,
        "texture_source": tex_source,
        "sample_counts": counts,
        "shape_layout": ("ablation: detailed neutral train identities only" if ablation else
                         f"rows 0..{bases['shape_coarse']['kept'] - 1} coarse, then "
                         f"{bases.get('shape_detailed', {}).get('kept', 0)} detailed (orthogonal to the coarse rows)"),
        "bases": bases,
        "explained_variance": explained,
        "alignment_rms": alignment,
        "missing_data": imputation,
        "built_with": {"python": platform.python_version(), "numpy": np.__version__},
        "licence_files": {ICT_LICENCE_FILE: template.licence} if template.licence is not None else {},
    }
    f32 = np.float32
    return BaseModelArrays(
        mean_shape=np.asarray(mean).reshape(n, 3).astype(f32),
        shape_basis=shape_basis.astype(f32),
        shape_std=shape_std.astype(f32),
        exp_basis=exp_pca.components.astype(f32),
        exp_std=exp_pca.std.astype(f32),
        mean_tex=tex_pca.mean.reshape(n, 3).astype(f32),
        tex_basis=tex_pca.components.astype(f32),
        tex_std=tex_pca.std.astype(f32),
        triangles=np.asarray(template.triangles, np.int32),
        uv=np.asarray(template.uv, np.float32),
        tri_uv=np.asarray(template.tri_uv, np.int32),
        landmarks_68=np.asarray(template.landmarks_68, np.int32),
        meta=meta,
    )
