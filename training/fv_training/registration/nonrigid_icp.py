"""Non-rigid registration of a template mesh to a scan: optimal-step non-rigid ICP.

Amberg, Romdhani and Vetter, "Optimal Step Nonrigid ICP Algorithms for Surface Registration"
(CVPR 2007). Every template vertex ``i`` carries an affine transform ``X_i [4, 3]`` (stacked:
``X [4n, 3]``) and moves to ``[v_i, 1] @ X_i``, with ``v_i`` the *original* template vertex. For a
decreasing stiffness ``alpha`` (and a landmark weight ``beta``) the cost

    E(X) = ||W (D X - U)||^2 + alpha^2 ||(M kron G) X||^2 + beta^2 ||C (D_L X - U_L)||^2

is minimised exactly (a sparse linear least-squares problem, solved through its normal
equations) for fixed correspondences ``U``; correspondences are then recomputed from the
deformed template, a few times per stiffness. ``D [n, 4n]`` holds the homogeneous template
vertices, ``M [e, n]`` is the node-arc incidence matrix of the template's edges,
``G = diag(1, 1, 1, gamma)`` weighs the rotation/skew part against the translation, ``W`` is
diagonal with a 0/1 weight per correspondence, ``D_L``/``U_L`` are the landmark rows (a landmark
is a vertex or a point on a triangle, an affine combination of vertices) and ``C`` the optional
per-landmark weights.

Two implementations (``NICPConfig.impl``):

- ``"exact"``: the per-vertex solve above. Its ``4n x 4n`` factor is dense in 4x4 blocks: about
  0.8 s per round for the ICT face (n = 9,409) in the nested-dissection order used here (the
  MMD ordering of the first version took 100 s), some 13 s of CPU a registration.
- ``"graph"`` (default): the transforms are restricted to ``X_i = sum_k B_ik X_k`` over a
  deformation graph of a few hundred nodes (:mod:`.deformation_graph`) and the same cost is
  minimised exactly in that subspace (stiffness ``(B^T M^T M B) kron G^2``), a ``4s x 4s``
  system; the last ``vertex_stages`` stages then add a per-vertex displacement ``d`` (total
  since the graph stages) minimising ``||W (p + d - U)||^2 + alpha^2 ||M d||^2`` plus the
  landmark term, an ``n x n`` system shared by x, y, z, so that detail finer than the nodes is
  fitted too. With at least as many nodes as vertices the graph stages are the exact solve.
  About 0.7 s of CPU a registration of the ICT face with 500 nodes, as accurate as the exact
  solve there (``benchmarks/nicp_speed.py``). A displacement stage is stiffer at the scale of
  single vertices than Amberg's affine term at the same ``alpha`` (whose position changes get
  cheaper with the distance from the centroid); append a stage of lower ``alpha`` for a
  tighter fit.

Correspondences are the closest target point of every deformed template vertex; one is rejected
(weight 0) when it is farther than ``max_distance``, when the normals disagree by more than
``max_normal_angle`` (only with target normals), when the template vertex lies on the template's
boundary, or when the target point lies on the target's boundary (only for a target mesh). The
reason is returned per vertex as bit flags (``REJECT_*``).

Scale: the problem is solved in normalised coordinates (template centroid at the origin, the
template's mean edge length 1), so the stiffness schedule means the same for a face in metres
or millimetres and Amberg's schedule (50 ... 0.8) applies to templates of any resolution;
``max_distance`` and ``tolerance`` are fractions of the template's bounding-box diagonal.

Many registrations of one topology: build the template's graph, orderings and patterns once with
:func:`prepare_template` and pass it as ``prepared`` (it depends on the topology and on the
geometry it was built from, not on the vertices of each call). The input is assumed rigidly
pre-aligned (e.g. by :func:`rigid_align` on landmarks).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .deformation_graph import BlockPattern, GraphSystem, build_graph_system, factor_spd, nested_dissection, values_on
from .mesh_tools import barycentric_matrix, boundary_vertices, mesh_edges

log = logging.getLogger(__name__)

REJECT_DISTANCE = 1
"""Bit flag: the closest target point is farther than ``max_distance``."""
REJECT_NORMAL = 2
"""Bit flag: the template and target normals differ by more than ``max_normal_angle``."""
REJECT_TEMPLATE_BOUNDARY = 4
"""Bit flag: the template vertex lies on the template's boundary."""
REJECT_TARGET_BOUNDARY = 8
"""Bit flag: the closest target point lies on the target mesh's boundary."""

IMPLS = ("graph", "exact")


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
        regularization: tiny weight pulling every unknown towards its previous value, which
            keeps the system regular where a vertex has neither neighbours nor a correspondence.
        project_to_tangent_plane: with target normals, the correspondence is the vertex's
            projection onto the tangent plane of its closest target point (so vertices do not
            snap to the discrete target samples); without normals, the closest point itself.
        impl: ``"graph"`` (deformation graph, then per-vertex stages; fast) or ``"exact"``
            (Amberg's per-vertex solve in every stage; the reference).
        graph_nodes: nodes of the deformation graph (``"graph"``); a template with at most this
            many vertices gets one node per vertex.
        graph_neighbours: nodes each vertex blends (``"graph"``).
        vertex_stages: how many of the last stages are per-vertex displacement stages
            (``"graph"``; 0 = all stages on the graph, ``len(stiffness)`` = none on it); their
            ``alpha`` weighs the membrane term of the displacement.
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
    impl: str = "graph"
    graph_nodes: int = 500
    graph_neighbours: int = 4
    vertex_stages: int = 1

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
        _integer("iterations", self.iterations, 1)
        _positive("max_distance", self.max_distance)
        _positive("gamma", self.gamma)
        _positive("tolerance", self.tolerance, allow_zero=True)
        _positive("regularization", self.regularization, allow_zero=True)
        if not (np.isfinite(self.max_normal_angle) and 0 < self.max_normal_angle <= 180):
            raise NICPConfigError(f"max_normal_angle: must be in (0, 180] degrees, got {self.max_normal_angle}")
        if self.impl not in IMPLS:
            raise NICPConfigError(f"impl: must be one of {IMPLS}, got {self.impl!r}")
        _integer("graph_neighbours", self.graph_neighbours, 1)
        _integer("graph_nodes", self.graph_nodes, self.graph_neighbours + 1)
        _integer("vertex_stages", self.vertex_stages, 0)
        if self.vertex_stages > len(self.stiffness):
            raise NICPConfigError(f"vertex_stages: at most len(stiffness) = {len(self.stiffness)}, "
                                  f"got {self.vertex_stages}")


def _float_tuple(name: str, value) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise NICPConfigError(f"{name}: must be a sequence of numbers, got {value!r}") from None


def _integer(name: str, value, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise NICPConfigError(f"{name}: must be an integer >= {low}, got {value!r}")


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
            coordinates (``[v_norm, 1] @ X_i``, ``v_norm = (v - centroid) / mean_edge_length``;
            for ``"graph"`` the blend of the node transforms, the displacement of the vertex
            stages added to the translation row).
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


@dataclass(frozen=True, eq=False)
class NICPTemplate:
    """Everything of :func:`nonrigid_icp` that depends only on the template's topology (and on the
    geometry the graph was built from): build it with :func:`prepare_template`.

    Attributes:
        n_vertices, triangles: the topology (``triangles [t, 3] int64``).
        impl, graph_nodes, graph_neighbours: the config fields it was built for.
        laplacian: ``[n, n]`` csr graph Laplacian ``M^T M`` of the template's edges.
        boundary: ``[n] bool`` template boundary vertices.
        face_incidence: ``[n, t]`` csr 0/1, vertex-in-triangle (vertex normals as one product).
        graph: the :class:`~fv_training.registration.deformation_graph.GraphSystem` (nodes, blend weights, the
            ``4s x 4s`` system's pattern; one node per vertex for ``"exact"``).
        vertex_pattern: the ``n x n`` pattern of the per-vertex stages (``None`` when unused).
        vertex_laplacian: ``[nb_v]`` values of ``L`` on it.
    """

    n_vertices: int
    triangles: np.ndarray
    impl: str
    graph_nodes: int
    graph_neighbours: int
    laplacian: object
    boundary: np.ndarray
    face_incidence: object
    graph: GraphSystem
    vertex_pattern: BlockPattern | None
    vertex_laplacian: np.ndarray | None

    @property
    def n_nodes(self) -> int:
        return len(self.graph.nodes)


def prepare_template(template_vertices: np.ndarray, template_triangles: np.ndarray,
                     config: NICPConfig | None = None) -> NICPTemplate:
    """Build the deformation graph (geodesic farthest-point nodes and blend weights on
    ``template_vertices [n, 3]``), the fill-reducing orderings and the fixed sparsity patterns for
    ``config``'s ``impl``/``graph_*`` fields; about 0.5 s for the ICT face. Reuse it for every
    registration of the same topology (``nonrigid_icp(..., prepared=...)``)."""
    import scipy.sparse as sp

    cfg = config if config is not None else NICPConfig()
    v0 = _check_points("template_vertices", template_vertices)
    n = len(v0)
    if n < 4:
        raise ValueError(f"template_vertices needs at least 4 vertices, got {n}")
    tri = _check_triangles("template_triangles", template_triangles, n)
    edges, _ = mesh_edges(tri)
    e = len(edges)
    inc = sp.csr_matrix((np.r_[-np.ones(e), np.ones(e)], (np.r_[np.arange(e), np.arange(e)], np.r_[edges[:, 0], edges[:, 1]])),
                        shape=(e, n))
    lap = (inc.T @ inc).tocsr()
    lap.sort_indices()
    face_inc = sp.csr_matrix((np.ones(3 * len(tri)), (tri.ravel(), np.repeat(np.arange(len(tri)), 3))), shape=(n, len(tri)))
    one_per_vertex = cfg.impl == "exact" or cfg.graph_nodes >= n
    graph = build_graph_system(v0, edges, lap, None if one_per_vertex else cfg.graph_nodes, cfg.graph_neighbours)
    vertex_pattern = vertex_lap = None
    if cfg.impl == "graph" and cfg.vertex_stages > 0:
        lap_pattern = abs(lap) + sp.identity(n, format="csr")
        vertex_pattern = BlockPattern.build(lap_pattern, nested_dissection(lap_pattern, v0, leaf=64), 1)
        vertex_lap = values_on(vertex_pattern, lap).reshape(-1)
    log.debug("nicp template: %d vertices, %d nodes, %d blocks", n, len(graph.nodes), graph.pattern.n_blocks)
    return NICPTemplate(n_vertices=n, triangles=tri, impl=cfg.impl, graph_nodes=cfg.graph_nodes,
                        graph_neighbours=cfg.graph_neighbours, laplacian=lap, boundary=boundary_vertices(tri, n),
                        face_incidence=face_inc, graph=graph, vertex_pattern=vertex_pattern, vertex_laplacian=vertex_lap)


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


def _check_prepared(prepared: NICPTemplate, cfg: NICPConfig, n: int, tri: np.ndarray) -> None:
    if not isinstance(prepared, NICPTemplate):
        raise TypeError(f"prepared must be an NICPTemplate (prepare_template), got {type(prepared).__name__}")
    if prepared.n_vertices != n or prepared.triangles.shape != tri.shape or not np.array_equal(prepared.triangles, tri):
        raise ValueError("prepared was built for another topology than template_vertices/template_triangles")
    for field in ("impl", "graph_nodes", "graph_neighbours"):
        if getattr(prepared, field) != getattr(cfg, field):
            raise ValueError(f"prepared was built for {field}={getattr(prepared, field)!r}, "
                             f"config has {getattr(cfg, field)!r}")
    if (prepared.vertex_pattern is None) != (cfg.impl == "exact" or cfg.vertex_stages == 0):
        raise ValueError("prepared was built for another vertex_stages setting (0 or not)")


def _landmark_rows(n: int, tri: np.ndarray, template_landmarks, template_landmark_bary):
    """The landmarks as a ``[k, n]`` csr matrix of vertex weights (rows summing to 1), or None."""
    import scipy.sparse as sp

    if template_landmarks is not None and template_landmark_bary is not None:
        raise ValueError("give template_landmarks or template_landmark_bary, not both")
    if template_landmark_bary is not None:
        try:
            where, bary = template_landmark_bary
        except (TypeError, ValueError):
            raise ValueError("template_landmark_bary must be a pair (triangles [k] or corners [k, 3], bary [k, 3])") from None
        where = np.asarray(where)
        if where.ndim == 1 and np.issubdtype(where.dtype, np.integer):
            if len(where) and (where.min() < 0 or where.max() >= len(tri)):
                raise ValueError(f"template_landmark_bary triangles index outside [0, {len(tri)})")
            where = tri[where]
        m = barycentric_matrix(where, bary, n)
    elif template_landmarks is None:
        return None
    elif sp.issparse(template_landmarks):
        m = sp.csr_matrix(template_landmarks, dtype=np.float64, copy=True)
        if m.ndim != 2 or m.shape[1] != n:
            raise ValueError(f"template_landmarks as a sparse matrix must be [k, {n}], got {m.shape}")
    else:
        idx = np.asarray(template_landmarks)
        if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"template_landmarks must be [k] integer indices, got shape {idx.shape} dtype {idx.dtype}")
        if len(idx) and (idx.min() < 0 or idx.max() >= n):
            raise ValueError(f"template_landmarks index a vertex outside [0, {n})")
        k = len(idx)
        m = sp.csr_matrix((np.ones(k), idx.astype(np.int64), np.arange(k + 1)), shape=(k, n))
    if not np.isfinite(m.data).all() or np.abs(np.asarray(m.sum(1)).ravel() - 1.0).max(initial=0.0) > 1e-3:
        raise ValueError("template landmarks must be affine combinations of vertices (weights summing to 1)")
    return m


def nonrigid_icp(
    template_vertices: np.ndarray,
    template_triangles: np.ndarray,
    target_points: np.ndarray,
    target_normals: np.ndarray | None = None,
    config: NICPConfig | None = None,
    template_landmarks=None,
    target_landmarks: np.ndarray | None = None,
    target_triangles: np.ndarray | None = None,
    *,
    template_landmark_bary: tuple[np.ndarray, np.ndarray] | None = None,
    landmark_point_weights: np.ndarray | None = None,
    prepared: NICPTemplate | None = None,
) -> NICPResult:
    """Register a template mesh to a target point cloud or mesh (see the module docstring).

    Args:
        template_vertices: ``[n, 3]`` template, rigidly pre-aligned with the target.
        template_triangles: ``[t, 3] int`` template triangles (define edges, normals, boundary).
        target_points: ``[m, 3]`` target points (the vertices when the target is a mesh).
        target_normals: ``[m, 3]`` target normals (need not be unit) or None: no angle test.
        config: :class:`NICPConfig` (default settings when None).
        template_landmarks: ``[k] int`` template vertex indices, or a ``[k, n]`` scipy sparse
            matrix whose rows are vertex weights summing to 1 (points on the surface; see
            :func:`barycentric_matrix`), with ``target_landmarks``.
        target_landmarks: ``[k, 3]`` positions those template points are pulled to.
        target_triangles: ``[f, 3] int`` when the target is a mesh: correspondences to its
            boundary vertices are rejected. None for a point cloud.
        template_landmark_bary: instead of ``template_landmarks``: ``(triangles [k] int,
            bary [k, 3])`` (triangle indices into ``template_triangles``) or ``(corners [k, 3]
            int, bary [k, 3])`` (vertex indices, as :class:`~fv_training.models.landmark_embedding.
            LandmarkEmbedding` stores them).
        landmark_point_weights: ``[k] >= 0`` weight of each landmark's squared distance (times
            the stage's ``beta^2``); all 1 when None.
        prepared: :func:`prepare_template` of this topology for this config (built here when None).

    Returns:
        :class:`NICPResult`.
    """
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
    has_lm = template_landmarks is not None or template_landmark_bary is not None
    if has_lm != (target_landmarks is not None):
        raise ValueError("give both template_landmarks (or template_landmark_bary) and target_landmarks, or neither")
    lm_rows = _landmark_rows(n, tri, template_landmarks, template_landmark_bary)
    if lm_rows is not None:
        lm_tgt = _check_points("target_landmarks", target_landmarks, lm_rows.shape[0])
        lm_w = np.ones(len(lm_tgt))
        if landmark_point_weights is not None:
            lm_w = np.asarray(landmark_point_weights, np.float64)
            if lm_w.shape != (len(lm_tgt),) or not np.isfinite(lm_w).all() or (lm_w < 0).any():
                raise ValueError(f"landmark_point_weights must be [{len(lm_tgt)}] finite and >= 0, got shape {lm_w.shape}")
    elif landmark_point_weights is not None:
        raise ValueError("landmark_point_weights without landmarks")
    tgt_boundary = None
    if target_triangles is not None:
        tgt_boundary = boundary_vertices(_check_triangles("target_triangles", target_triangles, m), m)
    if prepared is None:
        prepared = prepare_template(v0, tri, cfg)
    else:
        _check_prepared(prepared, cfg, n, tri)
    if lm_rows is None:
        lm_tgt = lm_w = None
    return _register(prepared, cfg, v0, tgt, tgt_n, tgt_boundary, lm_rows, lm_tgt, lm_w)


def _register(pt: NICPTemplate, cfg: NICPConfig, v0, tgt, tgt_n, tgt_boundary, lm_rows, lm_tgt, lm_w) -> NICPResult:
    import scipy.sparse as sp
    from scipy.spatial import cKDTree

    n, tri = pt.n_vertices, pt.triangles
    # Normalise: template centroid at the origin, mean edge length 1.
    ei, ej = pt.laplacian.nonzero()
    off = ei < ej
    center = v0.mean(0)
    diag = float(np.linalg.norm(v0.max(0) - v0.min(0)))
    unit = float(np.linalg.norm(v0[ei[off]] - v0[ej[off]], axis=1).mean()) if off.any() else 0.0
    if diag <= 0 or unit <= 0:
        raise ValueError("template_vertices are all the same point")
    max_dist = cfg.max_distance * diag / unit
    tol = cfg.tolerance * diag / unit
    vn = (v0 - center) / unit
    tgt = (tgt - center) / unit
    tree = cKDTree(tgt)
    vh = np.concatenate([vn, np.ones((n, 1))], axis=1)  # [n, 4] rows of D
    outer = (vh[:, :, None] * vh[:, None, :]).reshape(n, 16)
    basis, pat, s = pt.graph.basis, pt.graph.pattern, pt.n_nodes
    g2 = np.diag([1.0, 1.0, 1.0, cfg.gamma**2])
    stiff_blocks = pt.graph.stiffness[:, None, None] * g2
    tmpl_boundary = pt.boundary if cfg.reject_boundary else np.zeros(n, bool)
    cos_max = np.cos(np.deg2rad(cfg.max_normal_angle))
    n_vertex = cfg.vertex_stages if cfg.impl == "graph" else 0

    # Landmarks: rows of D_L (graph: of D_L (B kron I)) and the per-landmark weights.
    lm_blocks = lm_extra = lm_rhs = v_lm = v_lm_extra = None
    if lm_rows is not None and lm_rows.shape[0]:
        lm_tgt = (lm_tgt - center) / unit
        bc = basis.tocoo()
        jac = sp.csr_matrix(((bc.data[:, None] * vh[bc.row]).ravel(), (np.repeat(bc.row, 4), (4 * bc.col[:, None] + np.arange(4)).ravel())),
                            shape=(n, 4 * s))
        jl = (lm_rows @ jac).tocsr()
        cw = sp.diags(lm_w)
        lm_m = (jl.T @ cw @ jl).tocsr()
        lm_rhs = np.asarray(jl.T @ (lm_w[:, None] * lm_tgt)).reshape(s, 4, 3)
        try:
            lm_blocks = values_on(pat, lm_m)
        except LookupError:  # a landmark couples vertices far apart: add it as a matrix
            p4 = pat.to_new(np.arange(4 * s))
            lm_extra = lm_m[p4][:, p4].tocsc()
        if n_vertex:
            vm = (lm_rows.T @ cw @ lm_rows).tocsr()
            try:
                v_lm = values_on(pt.vertex_pattern, vm).reshape(-1)
            except LookupError:
                pv = pt.vertex_pattern.perm
                v_lm_extra = vm[pv][:, pv].tocsc()

    def correspond(cur):
        dist, idx = tree.query(cur)
        idx = np.asarray(idx, np.int64)
        rejection = np.zeros(n, np.uint8)
        rejection[dist > max_dist] |= REJECT_DISTANCE
        if tgt_n is not None:
            fn = np.cross(cur[tri[:, 1]] - cur[tri[:, 0]], cur[tri[:, 2]] - cur[tri[:, 0]])
            vnorm = pt.face_incidence @ fn
            cos = np.einsum("ij,ij->i", vnorm, tgt_n[idx]) / np.maximum(np.linalg.norm(vnorm, axis=1), 1e-300)
            rejection[cos < cos_max] |= REJECT_NORMAL
        rejection[tmpl_boundary] |= REJECT_TEMPLATE_BOUNDARY
        if tgt_boundary is not None and cfg.reject_boundary:
            rejection[tgt_boundary[idx]] |= REJECT_TARGET_BOUNDARY
        u = tgt[idx]
        if tgt_n is not None and cfg.project_to_tangent_plane:
            nq = tgt_n[idx]
            u = cur - np.einsum("ij,ij->i", cur - u, nq)[:, None] * nq
        return idx, rejection, (rejection == 0).astype(np.float64), u

    x = np.tile(np.eye(4, 3), (s, 1, 1))  # [s, 4, 3] identity node transforms
    cur = vn.copy()
    disp = np.zeros((n, 3))  # displacement of the vertex stages
    graph_pos = cur
    residuals, valids, iters = [], [], []
    idx, rejection, u = np.zeros(n, np.int64), np.zeros(n, np.uint8), cur
    n_stages = len(cfg.stiffness)
    for stage, (alpha, beta) in enumerate(zip(cfg.stiffness, cfg.landmark_weights)):
        per_vertex = stage >= n_stages - n_vertex
        use_lm = lm_rows is not None and lm_rows.shape[0] > 0 and beta > 0
        k = 0
        for k in range(1, cfg.iterations + 1):
            idx, rejection, w, u = correspond(cur)
            if per_vertex:
                vp = pt.vertex_pattern
                vals = alpha**2 * pt.vertex_laplacian
                vals[vp.diagonal] += (w + cfg.regularization)[vp.perm]  # diagonal: new order
                rhs = w[:, None] * (u - graph_pos) + cfg.regularization * disp
                if use_lm:
                    rhs = rhs + beta**2 * (lm_rows.T @ (lm_w[:, None] * (lm_tgt - lm_rows @ graph_pos)))
                    if v_lm is not None:
                        vals = vals + beta**2 * v_lm
                a = vp.matrix(vals)
                if use_lm and v_lm_extra is not None:
                    a = (a + beta**2 * v_lm_extra).tocsc()
                disp = vp.to_old(factor_spd(a).solve(vp.to_new(rhs)))
                new = graph_pos + disp
            else:
                blocks = (pt.graph.pair_map @ (w[:, None] * outer)).reshape(-1, 4, 4) + alpha**2 * stiff_blocks
                blocks[pat.diagonal] += cfg.regularization * np.eye(4)
                rhs = np.asarray(basis.T @ (w[:, None, None] * vh[:, :, None] * u[:, None, :]).reshape(n, 12)).reshape(s, 4, 3)
                rhs = rhs + cfg.regularization * x
                if use_lm:
                    rhs = rhs + beta**2 * lm_rhs
                    if lm_blocks is not None:
                        blocks = blocks + beta**2 * lm_blocks
                a = pat.matrix(blocks)
                if use_lm and lm_extra is not None:
                    a = (a + beta**2 * lm_extra).tocsc()
                x = pat.to_old(factor_spd(a).solve(pat.to_new(rhs.reshape(4 * s, 3)))).reshape(s, 4, 3)
                new = np.einsum("ij,ijk->ik", vh, np.asarray(basis @ x.reshape(s, 12)).reshape(n, 4, 3))
                graph_pos = new
            step = float(np.linalg.norm(new - cur, axis=1).mean())
            cur = new
            if step < tol:
                break
        ok = rejection == 0
        res = float(np.linalg.norm(cur[ok] - u[ok], axis=1).mean()) * unit if ok.any() else float("nan")
        residuals.append(res)
        valids.append(int(ok.sum()))
        iters.append(k)
        log.debug("nicp stage %d alpha=%g beta=%g%s: %d rounds, %d/%d valid, residual %.4g", stage, alpha, beta,
                  " (per vertex)" if per_vertex else "", k, ok.sum(), n, res)
    if valids[-1] == 0:
        log.warning("nicp: no correspondence accepted in the last round; check the alignment and max_distance")
    transforms = np.asarray(basis @ x.reshape(s, 12)).reshape(n, 4, 3)
    transforms[:, 3, :] += disp
    return NICPResult(
        vertices=cur * unit + center,
        transforms=transforms,
        stage_residuals=tuple(residuals),
        stage_valid=tuple(valids),
        stage_iterations=tuple(iters),
        correspondences=idx,
        rejection=rejection,
    )
