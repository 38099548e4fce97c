"""Non-rigid registration of a template mesh to a scan: optimal-step non-rigid ICP.

Amberg, Romdhani and Vetter, "Optimal Step Nonrigid ICP Algorithms for Surface Registration"
(CVPR 2007). Every template vertex ``i`` carries an affine transform ``X_i [4, 3]`` (stacked:
``X [4n, 3]``) and moves to ``[v_i, 1] @ X_i``, with ``v_i`` the *original* template vertex. For a
decreasing stiffness ``alpha`` (and a landmark weight ``beta``) the cost

    E(X) = ||W (D X - U)||^2 + alpha^2 ||(M kron G) X||^2 + beta^2 ||D_L X - U_L||^2

is minimised exactly (a sparse linear least-squares problem, solved through its normal
equations) for fixed correspondences ``U``; correspondences are then recomputed from the
deformed template, a few times per stiffness. ``D [n, 4n]`` holds the homogeneous template
vertices, ``M [e, n]`` is the node-arc incidence matrix of the template's edges,
``G = diag(1, 1, 1, gamma)`` weighs the rotation/skew part against the translation, ``W`` is
diagonal with a 0/1 weight per correspondence and ``D_L``/``U_L`` are the landmark rows.

Correspondences are the closest target point of every deformed template vertex; one is rejected
(weight 0) when it is farther than ``max_distance``, when the normals disagree by more than
``max_normal_angle`` (only with target normals), when the template vertex lies on the template's
boundary, or when the target point lies on the target's boundary (only for a target mesh). The
reason is returned per vertex as bit flags (``REJECT_*``).

Scale: the problem is solved in normalised coordinates (template centroid at the origin, the
template's mean edge length 1), so the stiffness schedule means the same for a face in metres
or millimetres and Amberg's schedule (50 ... 0.8) applies to templates of any resolution;
``max_distance`` and ``tolerance`` are fractions of the template's bounding-box diagonal.

The input is assumed rigidly pre-aligned (e.g. by :func:`rigid_align` on landmarks).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .face_metric import umeyama

log = logging.getLogger(__name__)

REJECT_DISTANCE = 1
"""Bit flag: the closest target point is farther than ``max_distance``."""
REJECT_NORMAL = 2
"""Bit flag: the template and target normals differ by more than ``max_normal_angle``."""
REJECT_TEMPLATE_BOUNDARY = 4
"""Bit flag: the template vertex lies on the template's boundary."""
REJECT_TARGET_BOUNDARY = 8
"""Bit flag: the closest target point lies on the target mesh's boundary."""


class NICPConfigError(ValueError):
    """A :class:`NICPConfig` field has an invalid value (the message names the field)."""


@dataclass(frozen=True)
class NICPConfig:
    """Settings of :func:`nonrigid_icp`.

    Attributes:
        stiffness: ``alpha`` per stage, decreasing (normalised units: see the module docstring).
        landmark_weights: ``beta`` per stage, same length as ``stiffness`` (ignored without
            landmarks); usually decreasing to 0 so that the surface decides in the end.
        iterations: correspondence/solve rounds per stage (at most; see ``tolerance``).
        max_distance: correspondences farther than this fraction of the template's bounding-box
            diagonal are rejected.
        max_normal_angle: correspondences whose normals differ by more than this (degrees) are
            rejected (only when target normals are given); 180 disables the test.
        gamma: weight of the translation against the linear part in the stiffness term.
        tolerance: a stage ends early once the mean vertex displacement of one round is below this
            fraction of the template's bounding-box diagonal.
        reject_boundary: reject correspondences of template boundary vertices and to target
            boundary vertices.
        regularization: tiny weight pulling every transform towards its previous value, which
            keeps the system regular where a vertex has neither neighbours nor a correspondence.
        project_to_tangent_plane: with target normals, the correspondence is the vertex's
            projection onto the tangent plane of its closest target point (so vertices do not
            snap to the discrete target samples); without normals, the closest point itself.
    """

    stiffness: tuple[float, ...] = (50.0, 20.0, 5.0, 2.0, 0.8)
    landmark_weights: tuple[float, ...] = (5.0, 2.0, 0.5, 0.0, 0.0)
    iterations: int = 3
    max_distance: float = 0.1
    max_normal_angle: float = 60.0
    gamma: float = 1.0
    tolerance: float = 1e-5
    reject_boundary: bool = True
    regularization: float = 1e-6
    project_to_tangent_plane: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "stiffness", _float_tuple("stiffness", self.stiffness))
        object.__setattr__(self, "landmark_weights", _float_tuple("landmark_weights", self.landmark_weights))
        if not self.stiffness:
            raise NICPConfigError("stiffness: need at least one stage")
        if any(not np.isfinite(a) or a <= 0 for a in self.stiffness):
            raise NICPConfigError(f"stiffness: every value must be finite and > 0, got {self.stiffness}")
        if len(self.landmark_weights) != len(self.stiffness):
            raise NICPConfigError(
                f"landmark_weights: need one per stiffness stage ({len(self.stiffness)}), "
                f"got {len(self.landmark_weights)}"
            )
        if any(not np.isfinite(b) or b < 0 for b in self.landmark_weights):
            raise NICPConfigError(f"landmark_weights: every value must be finite and >= 0, got {self.landmark_weights}")
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, (int, np.integer)) or self.iterations < 1:
            raise NICPConfigError(f"iterations: must be an integer >= 1, got {self.iterations!r}")
        _positive("max_distance", self.max_distance)
        _positive("gamma", self.gamma)
        _positive("tolerance", self.tolerance, allow_zero=True)
        _positive("regularization", self.regularization, allow_zero=True)
        if not (np.isfinite(self.max_normal_angle) and 0 < self.max_normal_angle <= 180):
            raise NICPConfigError(f"max_normal_angle: must be in (0, 180] degrees, got {self.max_normal_angle}")


def _float_tuple(name: str, value) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise NICPConfigError(f"{name}: must be a sequence of numbers, got {value!r}") from None


def _positive(name: str, value, allow_zero: bool = False) -> None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise NICPConfigError(f"{name}: must be a number, got {value!r}") from None
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise NICPConfigError(f"{name}: must be finite and {'>=' if allow_zero else '>'} 0, got {value!r}")


@dataclass(frozen=True)
class NICPResult:
    """Output of :func:`nonrigid_icp`.

    Attributes:
        vertices: ``[n, 3] float64`` registered template vertices (input units).
        transforms: ``[n, 4, 3] float64`` per-vertex affine transforms in normalised
            coordinates (``[v_norm, 1] @ X_i``, ``v_norm = (v - centroid) / mean_edge_length``).
        stage_residuals: mean distance (input units) of the accepted correspondences after each
            stage, ``len(config.stiffness)`` values.
        stage_valid: number of accepted correspondences in each stage's last round.
        stage_iterations: rounds run in each stage.
        correspondences: ``[n] int64`` index of each vertex's closest target point in the last
            round (also for rejected ones).
        rejection: ``[n] uint8`` ``REJECT_*`` bit flags of the last round (0 = accepted).
    """

    vertices: np.ndarray
    transforms: np.ndarray
    stage_residuals: tuple[float, ...]
    stage_valid: tuple[int, ...]
    stage_iterations: tuple[int, ...]
    correspondences: np.ndarray
    rejection: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """``[n] bool`` accepted correspondences of the last round."""
        return self.rejection == 0


@dataclass(frozen=True)
class SimilarityTransform:
    """``dst ≈ scale * src @ rotation.T + translation``; ``rotation [3, 3]``, ``translation [3]``."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform ``points [..., 3]``."""
        return self.scale * np.asarray(points, np.float64) @ self.rotation.T + self.translation


def rigid_align(src: np.ndarray, dst: np.ndarray, scale: bool = True) -> SimilarityTransform:
    """Least-squares similarity (or rigid, ``scale=False``) transform taking ``src [k, 3]`` onto
    ``dst [k, 3]`` (Umeyama 1991), ``k >= 3`` non-collinear points; a proper rotation."""
    s = np.asarray(src, np.float64)
    d = np.asarray(dst, np.float64)
    if s.ndim != 2 or s.shape[1] != 3 or s.shape != d.shape or len(s) < 3:
        raise ValueError(f"rigid_align needs src and dst [k >= 3, 3] of one shape, got {s.shape} and {d.shape}")
    if ((s - s.mean(0)) ** 2).sum() <= 0:
        raise ValueError("rigid_align: the source points coincide")
    c, rot, t = umeyama(s, d, with_scale=scale)
    return SimilarityTransform(c, rot, t)


def mesh_edges(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges ``[e, 2] int64`` (sorted pairs) of ``triangles [t, 3]`` and the number
    of triangles using each, ``[e] int64``."""
    tri = np.asarray(triangles, np.int64)
    e = np.sort(tri[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    edges, counts = np.unique(e, axis=0, return_counts=True)
    return edges, counts


def boundary_vertices(triangles: np.ndarray, n_vertices: int) -> np.ndarray:
    """``[n_vertices] bool``: vertices on an edge used by exactly one triangle."""
    edges, counts = mesh_edges(triangles)
    mask = np.zeros(n_vertices, bool)
    mask[edges[counts == 1].ravel()] = True
    return mask


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``[n, 3] float64`` (zero for unused vertices)."""
    v = np.asarray(vertices, np.float64)
    tri = np.asarray(triangles, np.int64)
    fn = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, tri[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def _check_points(name: str, a, n: int | None = None) -> np.ndarray:
    x = np.asarray(a, np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or (n is not None and len(x) != n):
        want = f"[{n}, 3]" if n is not None else "[m, 3]"
        raise ValueError(f"{name} must be {want}, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} has non-finite values")
    return x


def _check_triangles(name: str, a, n_vertices: int) -> np.ndarray:
    t = np.asarray(a)
    if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0 or not np.issubdtype(t.dtype, np.integer):
        raise ValueError(f"{name} must be [t >= 1, 3] integer, got shape {t.shape} dtype {t.dtype}")
    if t.min() < 0 or t.max() >= n_vertices:
        raise ValueError(f"{name} index a vertex outside [0, {n_vertices})")
    return t.astype(np.int64)


def _block_diagonal(blocks: np.ndarray):
    """Sparse block-diagonal matrix from ``blocks [n, 4, 4]``."""
    import scipy.sparse as sp

    n = len(blocks)
    return sp.bsr_matrix((blocks, np.arange(n), np.arange(n + 1)), shape=(4 * n, 4 * n))


def nonrigid_icp(
    template_vertices: np.ndarray,
    template_triangles: np.ndarray,
    target_points: np.ndarray,
    target_normals: np.ndarray | None = None,
    config: NICPConfig | None = None,
    template_landmarks: np.ndarray | None = None,
    target_landmarks: np.ndarray | None = None,
    target_triangles: np.ndarray | None = None,
) -> NICPResult:
    """Register a template mesh to a target point cloud or mesh (see the module docstring).

    Args:
        template_vertices: ``[n, 3]`` template, rigidly pre-aligned with the target.
        template_triangles: ``[t, 3] int`` template triangles (define edges, normals, boundary).
        target_points: ``[m, 3]`` target points (the vertices when the target is a mesh).
        target_normals: ``[m, 3]`` target normals (need not be unit) or None: no angle test.
        config: :class:`NICPConfig` (default settings when None).
        template_landmarks: ``[k] int`` template vertex indices, with ``target_landmarks``.
        target_landmarks: ``[k, 3]`` positions those vertices are pulled to.
        target_triangles: ``[f, 3] int`` when the target is a mesh: correspondences to its
            boundary vertices are rejected. None for a point cloud.

    Returns:
        :class:`NICPResult`.
    """
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla
    from scipy.spatial import cKDTree

    cfg = config if config is not None else NICPConfig()
    if not isinstance(cfg, NICPConfig):
        raise TypeError(f"config must be an NICPConfig, got {type(cfg).__name__}")
    v0 = _check_points("template_vertices", template_vertices)
    n = len(v0)
    if n < 4:
        raise ValueError(f"template_vertices needs at least 4 vertices, got {n}")
    tri = _check_triangles("template_triangles", template_triangles, n)
    tgt = _check_points("target_points", target_points)
    if len(tgt) == 0:
        raise ValueError("target_points is empty")
    m = len(tgt)
    tgt_n = None
    if target_normals is not None:
        tgt_n = _check_points("target_normals", target_normals, m)
        norm = np.linalg.norm(tgt_n, axis=1, keepdims=True)
        tgt_n = np.divide(tgt_n, norm, out=np.zeros_like(tgt_n), where=norm > 0)
    if (template_landmarks is None) != (target_landmarks is None):
        raise ValueError("give both template_landmarks and target_landmarks, or neither")
    lm_idx = None
    if template_landmarks is not None:
        lm_idx = np.asarray(template_landmarks)
        if lm_idx.ndim != 1 or not np.issubdtype(lm_idx.dtype, np.integer):
            raise ValueError(f"template_landmarks must be [k] integer indices, got shape {lm_idx.shape} dtype {lm_idx.dtype}")
        if len(lm_idx) and (lm_idx.min() < 0 or lm_idx.max() >= n):
            raise ValueError(f"template_landmarks index a vertex outside [0, {n})")
        lm_tgt = _check_points("target_landmarks", target_landmarks, len(lm_idx))
        lm_idx = lm_idx.astype(np.int64)
    tgt_boundary = None
    if target_triangles is not None:
        tgt_boundary = boundary_vertices(_check_triangles("target_triangles", target_triangles, m), m)

    # Normalise: template centroid at the origin, mean edge length 1.
    edges, _ = mesh_edges(tri)
    e = len(edges)
    center = v0.mean(0)
    diag = float(np.linalg.norm(v0.max(0) - v0.min(0)))
    unit = float(np.linalg.norm(v0[edges[:, 0]] - v0[edges[:, 1]], axis=1).mean())
    if diag <= 0 or unit <= 0:
        raise ValueError("template_vertices are all the same point")
    max_dist = cfg.max_distance * diag / unit
    tol = cfg.tolerance * diag / unit
    vn = (v0 - center) / unit
    tgt = (tgt - center) / unit
    if lm_idx is not None:
        lm_tgt = (lm_tgt - center) / unit
    tree = cKDTree(tgt)

    vh = np.concatenate([vn, np.ones((n, 1))], axis=1)  # [n, 4] rows of D
    outer = vh[:, :, None] * vh[:, None, :]  # [n, 4, 4]
    inc = sp.csr_matrix(
        (np.r_[-np.ones(e), np.ones(e)], (np.r_[np.arange(e), np.arange(e)], np.r_[edges[:, 0], edges[:, 1]])),
        shape=(e, n),
    )
    g2 = np.diag([1.0, 1.0, 1.0, cfg.gamma**2])
    stiff = sp.kron((inc.T @ inc).tocsr(), sp.csr_matrix(g2), format="csr")  # (M kron G)^T (M kron G)
    tmpl_boundary = boundary_vertices(tri, n) if cfg.reject_boundary else np.zeros(n, bool)
    cos_max = np.cos(np.deg2rad(cfg.max_normal_angle))

    lm_outer = np.zeros((n, 4, 4))
    lm_rhs = np.zeros((n, 4, 3))
    if lm_idx is not None and len(lm_idx):
        np.add.at(lm_outer, lm_idx, outer[lm_idx])
        np.add.at(lm_rhs, lm_idx, vh[lm_idx, :, None] * lm_tgt[:, None, :])

    x = np.tile(np.eye(4, 3), (n, 1, 1))  # [n, 4, 3] identity transforms
    cur = vn.copy()
    residuals, valids, iters = [], [], []
    idx = np.zeros(n, np.int64)
    rejection = np.zeros(n, np.uint8)
    for stage, (alpha, beta) in enumerate(zip(cfg.stiffness, cfg.landmark_weights)):
        use_lm = lm_idx is not None and len(lm_idx) > 0 and beta > 0
        k = 0
        for k in range(1, cfg.iterations + 1):
            dist, idx = tree.query(cur)
            idx = np.asarray(idx, np.int64)
            rejection = np.zeros(n, np.uint8)
            rejection[dist > max_dist] |= REJECT_DISTANCE
            if tgt_n is not None:
                cos = np.einsum("ij,ij->i", vertex_normals(cur, tri), tgt_n[idx])
                rejection[cos < cos_max] |= REJECT_NORMAL
            rejection[tmpl_boundary] |= REJECT_TEMPLATE_BOUNDARY
            if tgt_boundary is not None and cfg.reject_boundary:
                rejection[tgt_boundary[idx]] |= REJECT_TARGET_BOUNDARY
            w = (rejection == 0).astype(np.float64)
            u = tgt[idx]
            if tgt_n is not None and cfg.project_to_tangent_plane:
                nq = tgt_n[idx]
                u = cur - np.einsum("ij,ij->i", cur - u, nq)[:, None] * nq

            blocks = w[:, None, None] * outer + cfg.regularization * np.eye(4)
            rhs = w[:, None, None] * vh[:, :, None] * u[:, None, :] + cfg.regularization * x
            if use_lm:
                blocks = blocks + beta**2 * lm_outer
                rhs = rhs + beta**2 * lm_rhs
            a = (alpha**2 * stiff + _block_diagonal(blocks)).tocsc()
            solve = spla.splu(a, permc_spec="MMD_AT_PLUS_A")
            x_new = solve.solve(rhs.reshape(4 * n, 3)).reshape(n, 4, 3)
            new = np.einsum("ij,ijk->ik", vh, x_new)
            step = float(np.linalg.norm(new - cur, axis=1).mean())
            x, cur = x_new, new
            if step < tol:
                break
        ok = rejection == 0
        res = float(np.linalg.norm(cur[ok] - u[ok], axis=1).mean()) * unit if ok.any() else float("nan")
        residuals.append(res)
        valids.append(int(ok.sum()))
        iters.append(k)
        log.debug("nicp stage %d alpha=%g beta=%g: %d rounds, %d/%d valid, residual %.4g",
                  stage, alpha, beta, k, ok.sum(), n, res)
    if valids[-1] == 0:
        log.warning("nicp: no correspondence accepted in the last round; check the alignment and max_distance")
    return NICPResult(
        vertices=cur * unit + center,
        transforms=x,
        stage_residuals=tuple(residuals),
        stage_valid=tuple(valids),
        stage_iterations=tuple(iters),
        correspondences=idx,
        rejection=rejection,
    )
