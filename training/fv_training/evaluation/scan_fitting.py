"""Fitting a linear face model to a 3-D scan by back-propagating through ICP correspondences.

The paper (§5.2) fits each parametric model to the test scans "by an optimization algorithm,
which is based on the back-propagation through ICP". Here:

    V(a, e) = mean + a @ shape_modes + e @ exp_modes          (modes scaled: a, e ~ N(0, 1))
    y       = s R (V - c) + t                                  (model -> scan frame; c fixed)

1. Start (no landmarks, nothing from the ground truth): the scan's surface and the model
   mean's face region are sampled uniformly by area; their centroids and principal axes give
   four proper rotations (the axes' sign ambiguity); each is refined by a few iterations of
   rigid point-to-plane ICP against the mean face, and the one with the smallest median
   distance is kept.
2. Joint fit of ``a``, ``e`` and the pose: every ``refresh_every`` iterations each scan point
   ``p`` (``n_points`` of them, area-uniform on the scan) gets its closest point on the current
   model surface (a triangle and barycentrics ``b``; pairs on the model's border and pairs
   farther than ``trim`` times the median are left out). Between refreshes ``b`` is fixed and
   the model point ``q = sum_j b_j y[tri_j]`` moves with the parameters, so the loss
   differentiates through the correspondences:

       L = mean_i (n_i . (p_i - q_i))^2  (mm^2)  +  w_shape |a|^2 + w_exp |e|^2

   with ``n_i`` the unit normal of the pair's posed triangle, held constant in the derivative
   (point-to-plane ICP). ``solver="gn"`` (fast path): Gauss-Newton / Levenberg-Marquardt steps
   on the residuals ``n_i . (p_i - q_i)`` with their Jacobian written out (it is checked against
   torch autograd of :func:`correspondence_loss` in the tests); the residuals are linear in
   ``a, e``, so a step solves the coefficients exactly for the current pairs.
   ``solver="lbfgs"`` (reference path): torch autograd of :func:`correspondence_loss` and
   ``torch.optim.LBFGS`` (strong-Wolfe line search, history reset at each refresh); slower to
   converge (the pose and the small components make the problem ill-conditioned).
   Both run a fixed number of iterations.

Closest points (:class:`SurfaceQuery`): ``impl="knn"`` (fast path) searches the triangles
around the ``knn`` nearest model vertices of each point (scipy k-d tree, exact point-triangle
distances; with ``knn=1`` about 99% of the pairs are the exact nearest on ICT's face mesh, the
others a fraction of a millimetre farther); ``impl="grid"`` (reference path) the exact
:class:`~fv_training.evaluation.face_metric.TriangleGrid`. Units: the model's and the scan's
(centimetres); the loss is in mm^2 for centimetre data.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import torch
from fv_export.base_model_file import BaseModelArrays

from ..models.ict_prior import FacePrior
from ..synth.identity_variation import NARROW_FACE_VERTICES
from .face_metric import rotvec_to_matrix
from .surface_query import (
    CLOSEST_IMPLS,
    ScanFitError,
    SurfaceQuery,
    keep_pairs,
    rigid_plane_step,
    rodrigues,
    sample_surface,
    triangle_normals,
)

log = logging.getLogger(__name__)

SOLVERS = ("gn", "lbfgs")
_MM_PER_UNIT = 10.0  # the loss is in mm^2 for centimetre data


@dataclass(frozen=True)
class ScanFitConfig:
    """Options of :func:`fit_scan` (defaults: those of ``benchmarks/scan_fit.py``).

    Attributes:
        n_points: scan points sampled (area-uniform) for the fit.
        iterations: solver iterations in all (Gauss-Newton steps or L-BFGS iterations).
        refresh_every: iterations between correspondence updates.
        w_shape, w_exp: L2 prior weights on the unit-variance coefficients (mm^2 per unit^2).
        trim: pairs farther than ``trim`` x the median distance are left out (per refresh).
        fit_scale: fit a global scale too (a similarity instead of a rigid pose).
        init_points: scan points used by the rigid initialization.
        init_iterations: rigid ICP iterations per initial rotation.
        solver: ``"gn"`` (fast) or ``"lbfgs"`` (torch autograd reference).
        impl: closest points ``"knn"`` (fast) or ``"grid"`` (exact reference).
        knn: nearest vertices whose triangles are searched (``impl="knn"``).
        seed: seed of the scan point sampling.
    """

    n_points: int = 4000
    iterations: int = 20
    refresh_every: int = 1
    w_shape: float = 1e-5
    w_exp: float = 1e-5
    trim: float = 3.0
    fit_scale: bool = False
    init_points: int = 1000
    init_iterations: int = 4
    solver: str = "gn"
    impl: str = "knn"
    knn: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("n_points", "iterations", "refresh_every", "init_points", "knn"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ScanFitError(f"{name} must be a positive integer, got {value!r}")
        for name in ("init_iterations", "seed"):
            value = getattr(self, name)
            if int(value) != value or value < 0:
                raise ScanFitError(f"{name} must be a non-negative integer, got {value!r}")
        for name in ("w_shape", "w_exp"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ScanFitError(f"{name} must be finite and non-negative, got {getattr(self, name)!r}")
        if not self.trim > 1:
            raise ScanFitError(f"trim must exceed 1, got {self.trim!r}")
        if self.impl not in CLOSEST_IMPLS:
            raise ScanFitError(f"impl must be one of {', '.join(CLOSEST_IMPLS)}, got {self.impl!r}")
        if self.solver not in SOLVERS:
            raise ScanFitError(f"solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")

    @staticmethod
    def from_options(**options) -> ScanFitConfig:
        """Build from CLI options, where ``None`` means "not given" (keeps the default)."""
        unknown = sorted(set(options) - set(ScanFitConfig.__dataclass_fields__))
        if unknown:
            raise ScanFitError(f"unknown option(s): {', '.join(unknown)}")
        return ScanFitConfig(**{k: v for k, v in options.items() if v is not None})


@dataclass(frozen=True)
class LinearFaceModel:
    """A linear face model ``mean + a @ shape_modes + e @ exp_modes`` (coefficients ~ N(0, 1)).

    Attributes:
        name: for tables and logs.
        mean: ``[n, 3] float32``.
        shape_modes: ``[m, 3n] float32`` (basis rows scaled by their std; ``m`` may be 0).
        exp_modes: ``[l, 3n] float32`` (``l`` may be 0).
        triangles: ``[t, 3] int32``.
        region: ``[n] bool`` the face region whose principal axes start the fit.
    """

    name: str
    mean: np.ndarray
    shape_modes: np.ndarray
    exp_modes: np.ndarray
    triangles: np.ndarray
    region: np.ndarray

    def __post_init__(self) -> None:
        n = self.mean.shape[0]
        ok = (self.mean.shape == (n, 3) and self.shape_modes.ndim == 2 and self.shape_modes.shape[1] == 3 * n
              and self.exp_modes.ndim == 2 and self.exp_modes.shape[1] == 3 * n and self.region.shape == (n,)
              and self.triangles.ndim == 2 and self.triangles.shape[1] == 3 and len(self.triangles)
              and self.triangles.min() >= 0 and self.triangles.max() < n)
        if not ok:
            raise ScanFitError(f"model {self.name!r}: arrays of inconsistent shape")
        if not self.region[self.triangles].all(1).any():
            raise ScanFitError(f"model {self.name!r}: the region holds no whole triangle")

    @property
    def n_vertices(self) -> int:
        return int(self.mean.shape[0])

    @property
    def n_coefficients(self) -> int:
        return int(self.shape_modes.shape[0] + self.exp_modes.shape[0])

    @cached_property
    def flat_modes(self) -> np.ndarray:
        """``[K, 3n] float32`` shape then expression modes."""
        return np.ascontiguousarray(np.vstack([self.shape_modes, self.exp_modes]), np.float32)

    @cached_property
    def vertex_modes(self) -> np.ndarray:
        """``[n, 3, K] float32``: the modes by vertex (one contiguous block per vertex)."""
        k = self.n_coefficients
        return np.ascontiguousarray(self.flat_modes.reshape(k, self.n_vertices, 3).transpose(1, 2, 0))

    def mean_only(self, name: str) -> LinearFaceModel:
        """The mean face alone (no modes: only the pose is fitted)."""
        empty = np.zeros((0, 3 * self.n_vertices), np.float32)
        return LinearFaceModel(name, self.mean, empty, empty, self.triangles, self.region)

    def vertices_of(self, coef: np.ndarray) -> np.ndarray:
        """``[n, 3] float64`` for all coefficients ``coef [K]`` (shape then expression)."""
        v = self.mean.astype(np.float64)
        if not len(coef):
            return v
        return v + (np.asarray(coef, np.float32) @ self.flat_modes).reshape(-1, 3)

    def vertices(self, shape: np.ndarray | None = None, exp: np.ndarray | None = None) -> np.ndarray:
        """``[n, 3] float64`` for coefficients ``shape [m]``, ``exp [l]`` (zeros when ``None``)."""
        m, l = self.shape_modes.shape[0], self.exp_modes.shape[0]
        return self.vertices_of(np.concatenate([np.zeros(m) if shape is None else np.asarray(shape, np.float64),
                                                np.zeros(l) if exp is None else np.asarray(exp, np.float64)]))

    @staticmethod
    def from_base_model(model: BaseModelArrays, name: str, region_vertices: int = NARROW_FACE_VERTICES
                        ) -> LinearFaceModel:
        """A base model file's shape and expression parts. ``region_vertices``: the first that
        many vertices are the face region (0 = all)."""
        return LinearFaceModel(
            name=name, mean=model.mean_shape.astype(np.float32),
            shape_modes=(model.shape_std[:, None] * model.shape_basis).astype(np.float32),
            exp_modes=(model.exp_std[:, None] * model.exp_basis).astype(np.float32),
            triangles=model.triangles.astype(np.int32), region=_first(model.n_vertices, region_vertices))

    @staticmethod
    def from_prior(prior: FacePrior, name: str = "ICT PCA", region_vertices: int = NARROW_FACE_VERTICES
                   ) -> LinearFaceModel:
        """The raw ICT prior as a linear model: neutral + id_deltas (already std-scaled) +
        the expression blendshapes (weights as coefficients, unit prior)."""
        n = prior.n_vertices
        return LinearFaceModel(name=name, mean=prior.neutral.astype(np.float32),
                               shape_modes=prior.id_deltas.reshape(len(prior.id_deltas), 3 * n).astype(np.float32),
                               exp_modes=prior.exp_deltas.reshape(len(prior.exp_deltas), 3 * n).astype(np.float32),
                               triangles=prior.triangles.astype(np.int32), region=_first(n, region_vertices))


def _first(n: int, k: int) -> np.ndarray:
    mask = np.zeros(n, bool)
    mask[: (min(k, n) if k else n)] = True
    return mask


@dataclass
class ScanFitResult:
    """Attributes:
    vertices: ``[n, 3] float64`` the fitted model in the scan's frame.
    shape, exp: ``[m]``, ``[l] float64`` fitted coefficients.
    rotation: ``[3, 3]``; translation ``[3]``; scale: the pose ``y = s R (V - centre) + t``.
    centre: ``[3]`` the fixed rotation centre (model frame).
    rms_mm: RMS scan-to-model distance of the kept pairs at the last refresh, mm.
    init_mm: median scan-to-mean-face distance after the rigid start, mm.
    seconds: wall time of the fit; cpu_seconds: its process CPU time (all threads).
    history: loss at each refresh.
    """

    vertices: np.ndarray
    shape: np.ndarray
    exp: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    centre: np.ndarray
    rms_mm: float
    init_mm: float
    seconds: float
    cpu_seconds: float
    history: list = field(default_factory=list)


def rigid_start(model: LinearFaceModel, scan_points: np.ndarray, query: SurfaceQuery, config: ScanFitConfig,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """The landmark-free rigid start (module docstring, step 1): ``(R [3, 3], t [3], median
    distance in model units)`` with ``scan ~ R mean + t``."""
    mean = model.mean.astype(np.float64)
    region_tris = model.triangles[model.region[model.triangles].all(1)]
    src = sample_surface(mean, region_tris, max(config.init_points, 500), rng)
    dst = scan_points[rng.choice(len(scan_points), min(config.init_points, len(scan_points)), replace=False)]
    mu_s, mu_d = src.mean(0), dst.mean(0)
    _, u_s = np.linalg.eigh(np.cov((src - mu_s).T))
    _, u_d = np.linalg.eigh(np.cov((dst - mu_d).T))
    normals = triangle_normals(mean, model.triangles)
    best = None
    for s1 in (1.0, -1.0):
        for s2 in (1.0, -1.0):
            s3 = s1 * s2 * np.linalg.det(u_s) * np.linalg.det(u_d)
            rot = u_d @ np.diag([s1, s2, s3]) @ u_s.T
            t = mu_d - rot @ mu_s
            for it in range(config.init_iterations + 1):
                d, tri, bary = query.query((dst - t) @ rot, mean)  # scan points in the model frame
                keep = keep_pairs(query, d, tri, bary, config.trim)
                score = float(np.median(d))  # over all points: a wrong pose leaves many far away
                if it == config.init_iterations or len(keep) < 6:
                    break
                m = np.einsum("kc,kcd->kd", bary[keep], mean[model.triangles[tri[keep]]])
                dr, dt = rigid_plane_step(m @ rot.T + t, dst[keep], normals[tri[keep]] @ rot.T)
                rot, t = dr @ rot, dr @ t + dt
            if best is None or score < best[2]:
                best = (rot, t, score)
    return best


# --- the joint fit -----------------------------------------------------------------------------------------

def correspondence_loss(vertices: torch.Tensor, corners: torch.Tensor, bary: torch.Tensor, points: torch.Tensor,
                        scale: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor,
                        centre: torch.Tensor) -> torch.Tensor:
    """Mean squared point-to-plane distance of ``points [k, 3]`` to their correspondences on
    the posed model.

    Args:
        vertices: ``[n, 3]`` model vertices (model frame).
        corners: ``[k, 3] int64`` vertex indices of each pair's triangle.
        bary: ``[k, 3]`` fixed barycentrics of each pair's model point.
        points: ``[k, 3]`` scan points.
        scale, rotation ``[3, 3]``, translation ``[3]``, centre ``[3]``: the pose
            ``y = scale R (x - centre) + translation``.

    Returns:
        A scalar (model units squared); the normals are those of the posed triangles, held
        constant in the derivative.
    """
    posed = scale * (vertices - centre) @ rotation.T + translation
    tri = posed[corners]  # [k, 3, 3]
    q = (bary[:, :, None] * tri).sum(1)
    nrm = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).detach()
    nrm = nrm / nrm.norm(dim=1, keepdim=True).clamp_min(1e-30)
    return (((points - q) * nrm).sum(1) ** 2).mean()


@dataclass
class _Pose:
    """``y = scale R (x - centre) + translation`` (model -> scan)."""

    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    centre: np.ndarray

    def to_model(self, points: np.ndarray) -> np.ndarray:
        return (points - self.translation) @ self.rotation / self.scale + self.centre

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.scale * (x - self.centre) @ self.rotation.T + self.translation


@dataclass
class Pairs:
    """The correspondences of one refresh, linear in the coefficients.

    Attributes:
        points: ``[k, 3] float64`` scan points.
        corners: ``[k, 3] int64`` model triangle corners; bary ``[k, 3] float64``.
        q_mean: ``[k, 3] float64`` the model points on the mean face.
        modes: ``[k, 3, K] float32`` how each coefficient moves each model point.
        normals: ``[k, 3] float64`` unit triangle normals in the model frame (at the refresh).
    """

    points: np.ndarray
    corners: np.ndarray
    bary: np.ndarray
    q_mean: np.ndarray
    modes: np.ndarray
    normals: np.ndarray

    def model_points(self, coef: np.ndarray) -> np.ndarray:
        """``[k, 3] float64`` model-frame points for coefficients ``coef [K]``."""
        if not len(coef):
            return self.q_mean
        return self.q_mean + self.modes @ coef.astype(np.float32)


def make_pairs(model: LinearFaceModel, vertices: np.ndarray, points: np.ndarray, tri: np.ndarray,
               bary: np.ndarray) -> Pairs:
    """:class:`Pairs` from closest-point results (``vertices [n, 3]``: the current model,
    ``points [k, 3]``, ``tri [k]``, ``bary [k, 3]``)."""
    corners = np.asarray(model.triangles, np.int64)[tri]
    q_mean = np.einsum("kc,kcd->kd", bary, model.mean.astype(np.float64)[corners])
    rows = model.vertex_modes
    b = bary.astype(np.float32)
    g = np.take(rows, corners[:, 0], axis=0) * b[:, 0, None, None]
    for j in (1, 2):
        g += np.take(rows, corners[:, j], axis=0) * b[:, j, None, None]
    c = vertices[corners]
    nrm = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
    return Pairs(points, corners, bary, q_mean, g, nrm)


def plane_residuals(pairs: Pairs, coef: np.ndarray, pose: _Pose) -> np.ndarray:
    """``[k] float64`` signed point-to-plane residuals ``n_i . (p_i - q_i)`` (model units)."""
    y = pose.apply(pairs.model_points(coef))
    return np.einsum("ij,ij->i", pairs.points - y, pairs.normals @ pose.rotation.T)


def plane_jacobian(pairs: Pairs, coef: np.ndarray, pose: _Pose, with_scale: bool) -> np.ndarray:
    """Jacobian of :func:`plane_residuals` ``[k, K + 6 (+1)]`` with respect to the coefficients,
    then the pose increments: rotation ``w`` (``R <- rodrigues(w) R``), translation ``dt``
    (``t <- t + dt``) and, with ``with_scale``, ``ds`` (``s <- s exp(ds)``); normals constant."""
    n_scan = pairs.normals @ pose.rotation.T
    u = pose.scale * (pairs.model_points(coef) - pose.centre) @ pose.rotation.T
    cols = [-pose.scale * np.einsum("id,idk->ik", pairs.normals.astype(np.float32), pairs.modes).astype(np.float64),
            -np.cross(u, n_scan), -n_scan]
    if with_scale:
        cols.append(-np.einsum("ij,ij->i", n_scan, u)[:, None])
    return np.concatenate(cols, 1)


def _update(coef: np.ndarray, pose: _Pose, delta: np.ndarray, n_coef: int, with_scale: bool
            ) -> tuple[np.ndarray, _Pose]:
    rot = rotvec_to_matrix(delta[n_coef:n_coef + 3]) @ pose.rotation
    scale = pose.scale * float(np.exp(delta[n_coef + 6])) if with_scale else pose.scale
    return coef + delta[:n_coef], _Pose(rot, pose.translation + delta[n_coef + 3:n_coef + 6], scale, pose.centre)


def _gn_steps(pairs: Pairs, coef: np.ndarray, pose: _Pose, prior: np.ndarray, steps: int, with_scale: bool
              ) -> tuple[np.ndarray, _Pose, float]:
    """``steps`` Levenberg-Marquardt iterations on the fixed ``pairs``; returns the new state
    and its loss (mm^2 + prior)."""
    k, n_coef = len(pairs.points), len(coef)
    w = _MM_PER_UNIT ** 2 / k
    full_prior = np.concatenate([prior, np.zeros(7 if with_scale else 6)])

    def cost(c, p):
        r = plane_residuals(pairs, c, p)
        return w * float(r @ r) + float(prior @ (c * c))

    current = cost(coef, pose)
    lam = 1e-6
    for _ in range(steps):
        jac = plane_jacobian(pairs, coef, pose, with_scale)
        r = plane_residuals(pairs, coef, pose)
        h = w * (jac.T @ jac) + np.diag(full_prior)
        g = w * (jac.T @ r) + full_prior * np.concatenate([coef, np.zeros(len(full_prior) - n_coef)])
        diag = np.diag(h).copy()
        for _try in range(6):
            delta = -np.linalg.solve(h + np.diag(lam * diag + 1e-12 * diag.max()), g)
            c_new, p_new = _update(coef, pose, delta, n_coef, with_scale)
            new = cost(c_new, p_new)
            if new <= current:
                coef, pose, current = c_new, p_new, new
                lam = max(lam / 10, 1e-9)
                break
            lam *= 10
        else:
            break
    return coef, pose, current


def _lbfgs_steps(pairs: Pairs, coef: np.ndarray, pose: _Pose, prior: np.ndarray, steps: int, with_scale: bool,
                 model: LinearFaceModel) -> tuple[np.ndarray, _Pose, float]:
    """``steps`` L-BFGS iterations on the fixed ``pairs`` with torch autograd of
    :func:`correspondence_loss` (the reference path)."""
    f64 = torch.float64
    modes = torch.from_numpy(model.flat_modes.astype(np.float64))
    mean = torch.from_numpy(model.mean.astype(np.float64).reshape(-1))
    n = model.n_vertices
    c = torch.tensor(coef, dtype=f64, requires_grad=True)
    # the rotation as arc length at the face's radius, so that all parameters move the surface alike
    radius = float(np.sqrt(((model.mean[model.region] - pose.centre) ** 2).sum(1).mean()))
    arc = torch.zeros(3, dtype=f64, requires_grad=True)
    trans = torch.tensor(pose.translation, dtype=f64, requires_grad=True)
    log_s = torch.zeros((), dtype=f64, requires_grad=with_scale)
    r0, centre = torch.from_numpy(pose.rotation), torch.from_numpy(pose.centre)
    corners, bary = torch.from_numpy(pairs.corners), torch.from_numpy(pairs.bary)
    points, w_prior = torch.from_numpy(pairs.points), torch.from_numpy(prior)
    params = [c, arc, trans] + ([log_s] if with_scale else [])
    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=steps, max_eval=4 * steps + 4, history_size=20,
                            line_search_fn="strong_wolfe", tolerance_grad=1e-12, tolerance_change=1e-15)

    def objective():
        v = (mean + c @ modes if len(coef) else mean).view(n, 3)
        data = correspondence_loss(v, corners, bary, points, pose.scale * torch.exp(log_s),
                                   rodrigues(arc / radius) @ r0, trans, centre)
        return data * _MM_PER_UNIT ** 2 + (w_prior * c * c).sum()

    def closure():
        opt.zero_grad()
        loss = objective()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        new_pose = _Pose((rodrigues(arc / radius) @ r0).numpy(), trans.numpy().copy(),
                         pose.scale * float(torch.exp(log_s)), pose.centre)
        loss = float(objective())
    return c.detach().numpy().copy(), new_pose, loss


def fit_scan(model: LinearFaceModel, scan_vertices: np.ndarray, scan_triangles: np.ndarray,
             config: ScanFitConfig = ScanFitConfig(), query: SurfaceQuery | None = None) -> ScanFitResult:
    """Fit ``model`` to a scan surface (module docstring).

    Args:
        model: the linear model.
        scan_vertices: ``[k, 3] float`` the scan, in the model's unit (cm), any rigid pose.
        scan_triangles: ``[f, 3] int`` the triangles of the part to fit (e.g. the face region).
        config: see :class:`ScanFitConfig`.
        query: a :class:`SurfaceQuery` of the model's topology to reuse across scans.

    Returns:
        :class:`ScanFitResult` (the fitted mesh in the scan's frame).
    """
    t_start, cpu_start = time.perf_counter(), time.process_time()
    rng = np.random.default_rng(config.seed)
    query = query or SurfaceQuery(model.triangles, model.n_vertices, config.impl, config.knn)
    points = sample_surface(scan_vertices, scan_triangles, config.n_points, rng)
    rot0, t0, init = rigid_start(model, points, query, config, rng)
    centre = model.mean[model.region].astype(np.float64).mean(0)
    pose = _Pose(rot0, rot0 @ centre + t0, 1.0, centre)  # the same map as (rot0, t0)
    m_shape, n_coef = model.shape_modes.shape[0], model.n_coefficients
    coef = np.zeros(n_coef)
    prior = np.concatenate([np.full(m_shape, config.w_shape), np.full(n_coef - m_shape, config.w_exp)])
    history, rms, done = [], float("nan"), 0
    while done < config.iterations:
        v = model.vertices_of(coef)
        d, tri, bary = query.query(pose.to_model(points), v)
        keep = keep_pairs(query, d, tri, bary, config.trim)
        if len(keep) < 6:
            raise ScanFitError(f"model {model.name!r}: fewer than 6 usable correspondences")
        rms = float(np.sqrt((d[keep] ** 2).mean()) * pose.scale * _MM_PER_UNIT)
        pairs = make_pairs(model, v, points[keep], tri[keep], bary[keep])
        steps = min(config.refresh_every, config.iterations - done)
        if config.solver == "gn":
            coef, pose, loss = _gn_steps(pairs, coef, pose, prior, steps, config.fit_scale)
        else:
            coef, pose, loss = _lbfgs_steps(pairs, coef, pose, prior, steps, config.fit_scale, model)
        history.append(loss)
        done += steps
    v = model.vertices_of(coef)
    return ScanFitResult(vertices=pose.apply(v), shape=coef[:m_shape], exp=coef[m_shape:], rotation=pose.rotation,
                         translation=pose.translation, scale=pose.scale, centre=centre, rms_mm=rms,
                         init_mm=init * _MM_PER_UNIT, seconds=time.perf_counter() - t_start,
                         cpu_seconds=time.process_time() - cpu_start, history=history)
