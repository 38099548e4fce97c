"""One identity from many photos of one person (issue 18; method and numbers: docs/multi_view.md).

:func:`fit_same_person` fits one ``shape`` and one ``tex`` to every photo, with an expression,
pose and light per photo:

1. phase 1 on each photo alone (:meth:`Fitter.fit_base`, as ``fit`` does);
2. a joint stage: Adam over ``[shape, tex, exp_k, pose_k, light_k]`` on the summed loss of all
   views. Each step calls the bundle's single-view graph per photo (``fit_photo``, or
   ``fit_landmarks`` with ``photometric=False``) and sums the gradients of the shared parameters.
   The graphs add ``w_shape |shape|^2`` (and ``w_tex |tex|^2``) to every view's loss, so each view
   is fed ``w_shape / N`` (``w_tex / N``): the summed loss counts each regulariser once;
3. phases 2 and 3 per photo where the config and the bundle have them (:meth:`Fitter.finish_fit`).

The joint stage starts from the mean of the per-photo coefficients. Averaging alone does not
help much (the detector's error is largely the same in every photo of one person); the joint
stage adds the photometric term of every view, whose covered pixels and shading change with each
view's pose, with the landmark terms down-weighted (``lms_scale``), their depths left out
(``depth_scale``) and the pixels taken a little past the detected face outline (``mask_grow``);
an occluding-contour term (:mod:`fv_runtime.contour`) is an option. A photo that cannot be read
or has no face is reported and left out.
The per-view terms of the joint stage (the summed loss and its gradients, the grown outline, the
oval weights, the least-squares light) are in :mod:`fv_runtime.joint_terms`.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from .config import ConfigError
from .detect import FACE_OVAL, FaceLandmarks, NoFaceError
from .fit_result import FitResult, StageReport
from .fitting import Fitter, PhotoView, Progress, run_stage
from .image_io import ImageError, LoadedImage, load_image
from .joint_terms import debiased_targets, grown_face_mask, joint_gradient, oval_weights, solve_light

log = logging.getLogger(__name__)

JOINT_STAGE = "fit_same_person"
CONTOUR_EVERY = 10  # steps between the contour term's matches of silhouette vertices to edges


class SamePersonError(NoFaceError):
    """No photo of the person could be used (none given, none readable, no face in any)."""


@dataclass(frozen=True)
class JointConfig:
    """Options of the joint stage (the per-photo stages take the :class:`FitConfig`'s).

    Attributes:
        iterations: Adam steps of the joint stage (0: the identity is the mean of the per-photo
            coefficients).
        photometric: the photometric term of every view (``fit_photo``); ``False`` fits the
            landmarks alone (``fit_landmarks``; ``tex`` and the lights stay at their phase-1 values).
        w_shape, w_tex: weights of the regularisers, counted once for all the views; ``None``
            takes the fit config's. The defaults ``w_shape`` 0.001 (the single-photo fit's is
            0.01) with 200 steps (since session 25; 0.003 with 60 before) and ``w_tex`` 0.1 (the
            fit's is 0.5) were chosen on tuning seeds 9100-9108 and 9200-9205, ``lms_scale`` 0.3
            and ``mask_grow`` 0.15 on seeds 9100-9102; the
            benchmarks (benchmarks/multi_view.py, identity_views.py) score none of them
            (docs/multi_view.md).
        w_exp: weight of every view's expression regulariser (``None``: the fit config's).
        w_light2: with ``photometric``, weight of every view's ``|band-2 SH light coefficients|^2``
            (0: none). Measured without a gain (docs/multi_view.md).
        lr_scale: the fit config's Adam step sizes are multiplied by this in the joint stage.
        light_warmup: the first this many steps move only each view's light, expression and pose
            (``shape`` and ``tex`` held): the phase-1 lights were fitted to each photo's own shape,
            and a shape that moves while they are wrong absorbs their error; measured without a
            gain (docs/multi_view.md).
        lms_scale: with ``photometric``, the landmark terms' weights (2-D and depth) of every
            view are multiplied by this (their error is largely shared by the views of one
            person, the photometric term's is not); landmarks alone keep their weights.
        lms_final: with ``photometric``, the landmark scale falls linearly from ``lms_scale`` at
            the first step to this at the last (``None``: constant). Measured without a gain
            (docs/multi_view.md).
        oval_falloff: the face-oval landmarks of a turned view are weighted by ``(c / c0) **
            oval_falloff`` (clipped to [0, 1]; 1 where ``c >= c0``), ``c`` the cosine between the surface normal at the
            landmark and the ray to the camera under the view's phase-1 pose, ``c0`` the same for
            the unrotated face (MediaPipe puts them on the visible outline, which at large yaw is
            not the surface point they stand for); 0 keeps the embedding's weights.
        oval_scale: with ``photometric``, the face-oval landmarks' weights of every view are
            multiplied by this (1: as the embedding weighs them; 0: the outline left to the
            photometric term and the inner landmarks). Measured without a gain (docs/multi_view.md).
        robust_views: weight each view's data terms by ``min(1, median / loss)`` of the views'
            phase-1 losses (a badly fitted photo counts less).
        w_contour: weight of the occluding-contour term of every view (:mod:`fv_runtime.contour`:
            the model's silhouette vertices matched to the photo's edges, re-matched every
            :data:`CONTOUR_EVERY` steps; crop pixels squared, as the landmarks); 0 leaves it out.
        mask_grow: the photometric joint stage's pixels lie inside the detected face outline
            scaled by ``1 + mask_grow`` about its centre (0: the outline, as the single-photo
            fit; more takes in the jaw line and cheeks, where the mesh's outline meets the photo's).
        refit_rounds: after the joint stage, fit each photo's expression, pose and light again
            by phase 1 with the joint ``shape`` and ``tex`` held (the phase-1 starts were fitted to
            each photo's own shape), then run the joint stage again from them; this many times
            (0: none). Needs ``photometric``. Measured without a gain (docs/multi_view.md).
        light_solve_every: with ``photometric``, every this many steps (from the first) each
            photo's light is set to its least-squares optimum for the current shape, expression,
            pose and albedo over the covered pixels (:func:`solve_light`: the rendered colour is
            linear in the light), before the step's gradients (0: Adam alone moves the lights).
            Measured without a gain (docs/multi_view.md).
        lm_lean, depth_lean: the detector's lean toward the mean face, of the 2-D landmarks
            and of their depths (the share of the true face's offset from the mean face that
            the detector loses; 0: none): every view's targets are corrected for it at its
            phase-1 expression and pose (:func:`~fv_runtime.joint_terms.debiased_targets`).
            The detector's measured lean (benchmarks/landmark_lean.py) is 0.27 and 0.63; taking
            it out was measured without a gain (docs/multi_view.md).
        depth_scale: multiplies the landmarks' depth term in every view (on top of
            ``lms_scale``). 0 by default: MediaPipe's depths lean toward the mean face's by 0.63
            of a face's offset (benchmarks/landmark_lean.py), and the views' 2-D landmarks under
            different poses constrain the depth themselves; chosen on 15 tuning people (seeds
            9100-9108, 9200-9205; docs/multi_view.md).
        render_size, max_pixels: the photometric joint stage's crop side and pixel budget
            (``None``: the fit config's); the landmark weights are scaled by the square of the
            fit's crop side over this one (landmark errors are in crop pixels).
    """

    iterations: int = 200
    photometric: bool = True
    w_shape: float | None = 0.001
    w_tex: float | None = 0.1
    w_exp: float | None = None
    w_light2: float = 0.0
    lr_scale: float = 1.0
    light_warmup: int = 0
    lms_scale: float = 0.3
    lms_final: float | None = None
    oval_falloff: float = 0.0
    oval_scale: float = 1.0
    robust_views: bool = False
    w_contour: float = 0.0
    mask_grow: float = 0.15
    refit_rounds: int = 0
    light_solve_every: int = 0
    lm_lean: float = 0.0
    depth_lean: float = 0.0
    depth_scale: float = 0.0
    render_size: int | None = None
    max_pixels: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.iterations, int) or isinstance(self.iterations, bool) or not 0 <= self.iterations <= 100000:
            raise ConfigError(f"joint iterations must be an integer in [0, 100000], got {self.iterations!r}")
        if not isinstance(self.light_warmup, int) or isinstance(self.light_warmup, bool) or not 0 <= self.light_warmup <= 100000:
            raise ConfigError(f"joint light-warmup must be an integer in [0, 100000], got {self.light_warmup!r}")
        if not isinstance(self.light_solve_every, int) or isinstance(self.light_solve_every, bool) or not (
                0 <= self.light_solve_every <= 100000):
            raise ConfigError(f"joint light-solve-every must be an integer in [0, 100000], got {self.light_solve_every!r}")
        if not isinstance(self.refit_rounds, int) or isinstance(self.refit_rounds, bool) or not 0 <= self.refit_rounds <= 10:
            raise ConfigError(f"joint refit-rounds must be an integer in [0, 10], got {self.refit_rounds!r}")
        for name in ("photometric", "robust_views"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"joint {name.replace('_', '-')} must be true or false, got {getattr(self, name)!r}")
        for name, low, high in (("render_size", 32, 2048), ("max_pixels", 100, 10**7)):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or not low <= v <= high):
                raise ConfigError(f"joint {name.replace('_', '-')} must be an integer in [{low}, {high}], got {v!r}")
        for name in ("w_shape", "w_tex", "w_exp", "lr_scale", "lms_scale", "lms_final", "oval_falloff", "oval_scale", "mask_grow",
                     "w_contour", "w_light2", "lm_lean", "depth_lean", "depth_scale"):
            v = getattr(self, name)
            if v is None and name in ("w_shape", "w_tex", "w_exp", "lms_final"):
                continue
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v) or v < 0 or (
                    name == "lr_scale" and v == 0):
                raise ConfigError(f"joint {name.replace('_', '-')} must be a {'positive' if name == 'lr_scale' else 'non-negative'}"
                                  f" number, got {v!r}")
        for name in ("lm_lean", "depth_lean"):
            if getattr(self, name) >= 1:
                raise ConfigError(f"joint {name.replace('_', '-')} must be below 1, got {getattr(self, name)!r}")

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class PhotoFailure:
    """A photo left out of the joint fit: its name and why (the error's message)."""

    image_name: str
    message: str


@dataclass(frozen=True)
class SamePersonReport:
    """What the joint fit did.

    Attributes:
        used, left_out: names of the photos fitted and of those left out.
        base_stages: per used photo, its phase-1 :class:`StageReport` s.
        base_params: per used photo, its phase-1 parameters (name -> float32 array), the fit
            of that photo alone.
        joint: the joint stage's :class:`StageReport` (its losses are summed over the views).
        view_losses: ``[n_used]`` each view's loss at the joint stage's start and end (its
            share of the regularisers included).
        config: the :class:`JointConfig` as a dict; timings: seconds by step (``phase1``,
            ``joint``, ``finish``, ``total``).
    """

    used: tuple[str, ...]
    left_out: tuple[str, ...]
    base_stages: tuple[tuple[StageReport, ...], ...]
    base_params: tuple[dict, ...]
    joint: StageReport
    view_losses: dict[str, list[float]]
    config: dict
    timings: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-ready (``identity/params.json``)."""
        return {"used": list(self.used), "left_out": list(self.left_out), "joint": self.joint.to_dict(),
                "joint_history": [float(v) for v in self.joint.history], "view_losses": self.view_losses,
                "base_stages": [[s.to_dict() for s in stages] for stages in self.base_stages],
                "config": self.config, "timings": {k: round(v, 4) for k, v in self.timings.items()}}


@dataclass(frozen=True)
class SamePersonResult:
    """One identity fitted to several photos of one person.

    Attributes:
        shape: ``[n_shape] float32`` the joint identity; tex: ``[n_tex] float32`` the joint albedo.
        per_photo: one entry per input photo, in order: a :class:`FitResult` (with the joint
            ``shape`` and ``tex``, its own ``exp``, ``pose``, ``light``; its stages end with the
            joint stage) or a :class:`PhotoFailure`.
        images: the loaded photos, aligned with ``per_photo`` (``None`` where it failed).
        identity_vertices: ``[n, 3] float32`` the neutral identity (``exp = 0``), model frame.
        identity_colours: ``[n, 3] float32`` its albedo.
        report: :class:`SamePersonReport`.
    """

    shape: np.ndarray
    tex: np.ndarray
    per_photo: list
    images: list
    identity_vertices: np.ndarray
    identity_colours: np.ndarray
    report: SamePersonReport

    @property
    def fitted(self) -> list[FitResult]:
        """The photos' fits (the failures left out), in input order."""
        return [r for r in self.per_photo if isinstance(r, FitResult)]

    @property
    def failures(self) -> list[PhotoFailure]:
        return [r for r in self.per_photo if isinstance(r, PhotoFailure)]


def _default_name(image, k: int) -> str:
    """A photo's name: its file name, a LoadedImage's own name, ``image<k+1>`` for an array."""
    if isinstance(image, LoadedImage):
        return image.name
    if isinstance(image, (str, os.PathLike)):
        return Path(image).name
    return f"image{k + 1}"


def _gather(fitter: Fitter, images, names, faces) -> tuple[list, list, list[tuple[int, LoadedImage, FaceLandmarks]]]:
    """Load each photo and find its face: ``(per_photo failures or None, loaded images, usable)``."""
    per_photo, loaded, usable = [], [], []
    for k, image in enumerate(images):
        name = names[k] if names is not None else _default_name(image, k)
        try:
            img = load_image(image, name)
            face = faces[k] if faces is not None and faces[k] is not None else fitter.find_faces(img)[0]
        except (ImageError, NoFaceError) as exc:
            log.warning("%s: left out of the same-person fit: %s", name, exc)
            per_photo.append(PhotoFailure(name, str(exc)))
            loaded.append(None)
            continue
        for note in img.notes:
            log.warning("%s: %s", img.name, note)
        per_photo.append(None)
        loaded.append(img)
        usable.append((k, img, face))
    return per_photo, loaded, usable


def phase_one(fitter: Fitter, photos: Sequence[tuple[LoadedImage, FaceLandmarks]], progress: Progress | None = None
              ) -> tuple[list[PhotoView], list[dict[str, np.ndarray]], list[tuple[StageReport, ...]]]:
    """Phase 1 on every photo alone: ``(views, parameters, stage reports)``, one of each per
    ``(image, face)`` of ``photos`` (the parameters as :meth:`Fitter.fit_base` gives them)."""
    views, bases, base_stages = [], [], []
    for img, face in photos:
        view = fitter.prepare_view(img, face)
        params, stages = fitter.fit_base(view, progress)
        views.append(view)
        bases.append({name: v.copy() for name, v in params.items()})
        base_stages.append(tuple(stages))
    return views, bases, base_stages


def _joint_fitter(fitter: Fitter, config: JointConfig) -> Fitter:
    """``fitter``, or one on the same bundle and backend with the joint stage's crop side and
    pixel budget."""
    changes = {k: getattr(config, k) for k in ("render_size", "max_pixels")
               if getattr(config, k) is not None and getattr(config, k) != getattr(fitter.config, k)}
    if not changes:
        return fitter
    return Fitter(fitter.bundle, replace(fitter.config, **changes), backend=fitter.backend)


def joint_stage(fitter: Fitter, views: Sequence[PhotoView], bases: Sequence[dict[str, np.ndarray]],
                config: JointConfig, progress: Progress | None = None, hold: Sequence[str] = ()
                ) -> tuple[dict[str, np.ndarray], StageReport, dict[str, list[float]]]:
    """The joint stage from the phase-1 results ``bases`` of ``views`` (:func:`phase_one`).

    ``hold``: parameter groups (``shape``, ``tex``, ``exp``, ``pose``, ``light``) kept at their
    start, not optimised (a diagnostic: benchmarks/joint_from_truth.py holds factors at the truth).

    Returns ``(params, report, view_losses)``: ``params`` holds ``shape``, ``tex`` and per view
    ``k`` ``exp/k``, ``pose/k``, ``light/k`` (float32); ``view_losses`` each view's loss at the
    stage's start and end."""
    unknown = set(hold) - {"shape", "tex", "exp", "pose", "light"}
    if unknown:
        raise ConfigError(f"joint stage: cannot hold {sorted(unknown)} (shape, tex, exp, pose, light)")
    if hold and config.refit_rounds:
        raise ConfigError("joint stage: refit rounds fit the held factors again; hold nothing with them")
    photometric = config.photometric
    shared_names = ("shape", "tex") if photometric else ("shape",)
    own_names = ("exp", "pose", "light") if photometric else ("exp", "pose")
    params = {name: np.mean([b[name] for b in bases], 0).astype(np.float32) for name in ("shape", "tex")}
    for k, b in enumerate(bases):
        for name in ("exp", "pose", "light"):
            params[f"{name}/{k}"] = b[name].copy()
    runner = _joint_fitter(fitter, config)
    if runner is not fitter:
        views = [runner.prepare_view(view.image, view.face) for view in views]
    if config.mask_grow:
        views = [replace(view, face_mask=grown_face_mask(view, config.mask_grow)) for view in views]
    if config.lm_lean or config.depth_lean:
        views = [replace(view, **dict(zip(("target", "depth"), debiased_targets(
            runner, view, b["exp"], b["pose"], config.lm_lean, config.depth_lean)))) for view, b in zip(views, bases)]
    lm_weights = None
    if config.oval_falloff:
        lm_weights = [oval_weights(fitter, params["shape"], b["pose"], config.oval_falloff) for b in bases]
    if photometric and config.oval_scale != 1.0:
        lm_weights = [np.asarray(w, np.float32).copy() for w in (lm_weights or [fitter.lm_weight] * len(bases))]
        for w in lm_weights:
            w[list(FACE_OVAL)] *= np.float32(config.oval_scale)
    # landmark errors are in crop pixels: keep their balance with the photometric term at another crop size
    px_scale = (fitter.config.render_size / runner.config.render_size) ** 2
    lms_scale = (config.lms_scale if photometric else 1.0) * px_scale  # against the photometric term
    rngs = [np.random.default_rng(fitter.config.seed + k) for k in range(len(views))]
    data_weights = None
    if config.robust_views:  # each view's loss at the start (the mean identity, its own phase-1 rest)
        start = joint_gradient(runner, views, {name: params[name] for name in shared_names},
                               [{name: params[f"{name}/{k}"] for name in own_names} for k in range(len(views))],
                               [np.random.default_rng(fitter.config.seed + k) for k in range(len(views))],
                               photometric, config.w_shape, config.w_tex, lm_weights, lms_scale,
                               w_exp=config.w_exp, w_light2=config.w_light2, depth_scale=config.depth_scale)[3]
        losses = np.asarray(start, np.float64)
        data_weights = np.minimum(1.0, np.median(losses) / np.maximum(losses, 1e-12)).tolist()
    lr_table = fitter._lr(("shape", "exp", "tex", "pose", "light"))
    keys = list(shared_names) + [f"{name}/{k}" for k in range(len(views)) for name in own_names]
    lr = {key: np.asarray(lr_table[key.split("/")[0]], np.float64) * config.lr_scale for key in keys}
    view_losses: dict[str, list[float]] = {}
    contour, matches = None, []
    if config.w_contour:
        from .contour import ContourTerm

        contour = ContourTerm(runner)

    def scale_at(it):  # the landmark scale of step ``it``
        if not photometric or config.lms_final is None or config.iterations < 2:
            return lms_scale
        t = it / (config.iterations - 1)
        return ((1 - t) * config.lms_scale + t * config.lms_final) * px_scale

    def step(p, it):
        if photometric and config.light_solve_every and it % config.light_solve_every == 0 and "light" not in hold:
            for k, view in enumerate(views):
                light = solve_light(runner, view, p["shape"], p[f"exp/{k}"], p["tex"], p[f"pose/{k}"])
                if light is not None:
                    p[f"light/{k}"][...] = light
        shared = {name: p[name] for name in shared_names}
        own = [{name: p[f"{name}/{k}"] for name in own_names} for k in range(len(views))]
        loss, g_shared, g_views, losses = joint_gradient(runner, views, shared, own, rngs, photometric,
                                                         config.w_shape, config.w_tex, lm_weights, scale_at(it),
                                                         data_weights, config.w_exp, config.w_light2,
                                                         depth_scale=config.depth_scale)
        grads = dict(g_shared)
        for k, g in enumerate(g_views):
            grads.update({f"{name}/{k}": v for name, v in g.items()})
        if contour is not None:
            if it % CONTOUR_EVERY == 0:
                matches[:] = [contour.match(view, p["shape"], p[f"exp/{k}"], p[f"pose/{k}"])
                              for k, view in enumerate(views)]
            for k, (view, match) in enumerate(zip(views, matches)):
                c_loss, c_grads = contour.value_and_grad(match, p["shape"], p[f"exp/{k}"], p[f"pose/{k}"],
                                                         view.camera, config.w_contour * px_scale)
                loss += c_loss
                losses[k] += c_loss
                grads["shape"] = grads["shape"] + c_grads["shape"]
                for name in ("exp", "pose"):
                    grads[f"{name}/{k}"] = grads[f"{name}/{k}"] + c_grads[name]
        view_losses.setdefault("start", losses)
        return loss, grads, (losses,)

    sub = {key: params[key] for key in keys}
    held = tuple(key for key in keys if key.split("/")[0] in hold)
    warm = tuple(dict.fromkeys(held + shared_names)) if photometric else held
    if config.iterations:
        joint, aux = run_stage(JOINT_STAGE, step, sub, lr, config.iterations, fitter.config.divergence_factor,
                               frozen=lambda it: warm if it < config.light_warmup else held, progress=progress)
        for _ in range(config.refit_rounds if photometric else 0):
            identity = {"shape": sub["shape"], "tex": sub["tex"]}
            for k, view in enumerate(views):
                refit, _ = runner.fit_base(view, identity=identity)
                for name in own_names:
                    sub[f"{name}/{k}"][...] = refit[name]
            again, aux = run_stage(JOINT_STAGE, step, sub, lr, config.iterations, fitter.config.divergence_factor,
                                   frozen=lambda it: held, progress=progress)
            joint = replace(again, iterations=joint.iterations + again.iterations, loss_start=joint.loss_start,
                            seconds=joint.seconds + again.seconds, history=joint.history + again.history,
                            stopped=joint.stopped or again.stopped,
                            best_step=again.best_step + joint.iterations if again.best_step >= 0 else -1)
        view_losses["end"] = list(aux[0]) if aux else []
    else:
        joint = StageReport(name=JOINT_STAGE, iterations=0, loss_start=float("nan"), loss_end=float("nan"), seconds=0.0)
    return params, joint, view_losses


def fit_same_person(fitter: Fitter, images: Sequence, names: Sequence[str] | None = None,
                    config: JointConfig | None = None, faces: Sequence[FaceLandmarks | None] | None = None,
                    progress: Progress | None = None) -> SamePersonResult:
    """Fit one identity (``shape``, ``tex``) to photos of one person (see the module docstring).

    Args:
        fitter: the :class:`Fitter` (its bundle and :class:`FitConfig` run every stage).
        images: the photos: file paths, ``[H, W, C]`` arrays or :class:`LoadedImage` s.
        names: their names (default: the file names; ``image1``, ``image2``, ... for arrays).
        config: :class:`JointConfig` (defaults when ``None``).
        faces: per photo, the face to fit (:class:`FaceLandmarks`, for example tracked ones) or
            ``None`` to detect it (the best face); default: detect every one.
        progress: ``progress(stage, step, steps, loss)`` after each step of every stage.

    Returns:
        :class:`SamePersonResult`.

    Raises:
        SamePersonError: no usable photo (the message names each photo's failure).
        ConfigError: ``names`` or ``faces`` do not match ``images``.
    """
    config = config or JointConfig()
    images = list(images)
    for what, given in (("names", names), ("faces", faces)):
        if given is not None and len(given) != len(images):
            raise ConfigError(f"{what}: {len(given)} given for {len(images)} photos")
    t_start = time.perf_counter()
    per_photo, loaded, usable = _gather(fitter, images, names, faces)
    if not usable:
        why = "; ".join(f"{f.image_name}: {f.message}" for f in per_photo) or "no photos given"
        raise SamePersonError(f"no usable photo of the person ({why})")

    t0 = time.perf_counter()
    views, bases, base_stages = phase_one(fitter, [(img, face) for _, img, face in usable], progress)
    t_phase1 = time.perf_counter() - t0
    t0 = time.perf_counter()
    params, joint, view_losses = joint_stage(fitter, views, bases, config, progress)
    t_joint = time.perf_counter() - t0

    # phases 2-3 per photo, and the results
    t0 = time.perf_counter()
    for k, ((index, img, face), view) in enumerate(zip(usable, views)):
        own = {"shape": params["shape"].copy(), "exp": params[f"exp/{k}"], "tex": params["tex"].copy(),
               "pose": params[f"pose/{k}"], "light": params[f"light/{k}"]}
        view.timings[JOINT_STAGE] = joint.seconds
        per_photo[index] = fitter.finish_fit(view, own, list(base_stages[k]) + [joint], progress)
    t_finish = time.perf_counter() - t0
    identity = fitter.model.evaluate(params["shape"], None, params["tex"])
    used = tuple(img.name for _, img, _ in usable)
    report = SamePersonReport(
        used=used, left_out=tuple(f.image_name for f in per_photo if isinstance(f, PhotoFailure)),
        base_stages=tuple(base_stages), base_params=tuple(bases), joint=joint, view_losses=view_losses, config=config.to_dict(),
        timings={"phase1": t_phase1, "joint": t_joint, "finish": t_finish, "total": time.perf_counter() - t_start})
    log.info("same person: %d photo(s) used, %d left out; joint %s %.4g -> %.4g in %d steps (%.1f s)",
             len(used), len(report.left_out), "landmarks + photometric" if config.photometric else "landmarks",
             joint.loss_start, joint.loss_end, joint.iterations, t_joint)
    return SamePersonResult(shape=params["shape"].copy(), tex=params["tex"].copy(), per_photo=per_photo,
                            images=loaded, identity_vertices=identity.vertices, identity_colours=identity.colours,
                            report=report)


__all__ = ["JOINT_STAGE", "JointConfig", "PhotoFailure", "SamePersonError", "SamePersonReport", "SamePersonResult",
           "fit_same_person", "joint_gradient", "joint_stage", "grown_face_mask", "oval_weights",
           "phase_one"]
