"""Deformation graph and sparse-system helpers of the fast non-rigid ICP (:mod:`.nonrigid_icp`).

The per-vertex affine model of Amberg et al. (4 unknowns per vertex and output coordinate)
gives a ``4n x 4n`` system whose Cholesky/LU factor is dense in 4x4 blocks: for the ICT face
(n = 9,409) a factorization costs 0.7-0.9 s however it is ordered, 16x an ``n x n`` system of the
same mesh. The fast path therefore restricts the per-vertex transforms to a subspace spanned by a
few hundred graph nodes (Sumner et al. 2007, Li et al. 2008, but linear):

    X_i = sum_k B_ik X_k      (B [n, s]: each vertex blends its K geodesically nearest nodes)

and minimises Amberg's cost exactly within it (a Galerkin projection: the stiffness becomes
``(B^T L B) kron G^2``), so the same stiffness schedule means the same thing, and with one node
per vertex (``B = I``) it *is* Amberg's solve.

Here: geodesic farthest-point sampling of the nodes, the blend weights, a geometric nested
dissection ordering (computed once per topology; scipy's own orderings are either slow
(MMD, 98 s on the 4n system) or fill-heavy (COLAMD on a symmetric matrix)), and a fixed
block-sparse pattern (:class:`BlockPattern`) into which a round's values are written without
any sparse-matrix arithmetic.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


def edge_graph(vertices: np.ndarray, edges: np.ndarray):
    """Symmetric ``[n, n]`` csr matrix of edge lengths (the mesh as a weighted graph)."""
    import scipy.sparse as sp

    n = len(vertices)
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    length = np.maximum(length, 1e-12 * max(float(length.max(initial=0.0)), 1e-300))  # 0 would drop the edge
    g = sp.coo_matrix((np.r_[length, length], (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])),
                      shape=(n, n))
    return g.tocsr()


def geodesic_farthest_points(graph, k: int, start: int = 0) -> tuple[np.ndarray, float]:
    """``k`` vertices spread evenly over the surface by farthest-point sampling in graph-geodesic
    distance (Dijkstra on the edge lengths), and the covering radius: every vertex lies within
    that distance of a sample (``inf`` when a component got none). Returns ``([k] int64, radius)``.
    Vertices of components without a sample are taken first (their distance is infinite)."""
    from scipy.sparse.csgraph import dijkstra

    n = graph.shape[0]
    dist = np.full(n, np.inf)
    picked = np.empty(k, np.int64)
    i = int(start)
    for j in range(k):
        picked[j] = i
        # only distances below the current maximum can improve, so the search stops there
        limit = float(dist[i]) if j else np.inf
        np.minimum(dist, dijkstra(graph, directed=False, indices=i, limit=limit), out=dist)
        i = int(np.argmax(dist))
    return picked, float(dist.max())


def node_blend_weights(graph, nodes: np.ndarray, k: int, radius: float, points: np.ndarray,
                       chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Each vertex's ``k`` geodesically nearest nodes and Sumner's blend weights
    ``w_j = (1 - d_j / d_{k+1})^2``, normalised (a partition of unity that is continuous over the
    surface). ``radius`` bounds the Dijkstra searches (grown until every vertex sees ``k + 1``
    nodes); vertices that no node reaches (other components) fall back to Euclidean distance
    over ``points [n, 3]``. Returns ``(index [n, k] int64 into nodes, weight [n, k] float64)``."""
    from scipy.sparse.csgraph import dijkstra
    from scipy.spatial import cKDTree

    n = graph.shape[0]
    s = len(nodes)
    m = min(k + 1, s)
    r = radius
    while True:
        best_d = np.full((m, n), np.inf)
        best_i = np.zeros((m, n), np.int64)
        for c0 in range(0, s, chunk):
            ids = np.arange(c0, min(c0 + chunk, s))
            d = dijkstra(graph, directed=False, indices=nodes[ids], limit=r)
            all_d = np.concatenate([best_d, d])
            all_i = np.concatenate([best_i, np.broadcast_to(ids[:, None], d.shape)])
            sel = np.argpartition(all_d, m - 1, axis=0)[:m]
            best_d = np.take_along_axis(all_d, sel, 0)
            best_i = np.take_along_axis(all_i, sel, 0)
        missing = ~np.isfinite(best_d).all(0)
        if not missing.any() or not np.isfinite(r):
            break
        r = 2 * r if 2 * r < 64 * radius else np.inf
    if missing.any():
        log.info("deformation graph: %d vertices reached by fewer than %d nodes; Euclidean blend for them",
                 int(missing.sum()), m)
        dd, ii = cKDTree(points[nodes]).query(points[missing], m)
        best_d[:, missing] = np.asarray(dd).reshape(-1, m).T
        best_i[:, missing] = np.asarray(ii).reshape(-1, m).T
    order = np.argsort(best_d, axis=0)
    best_d = np.take_along_axis(best_d, order, 0).T  # [n, m], ascending
    best_i = np.take_along_axis(best_i, order, 0).T
    if m == k + 1:
        far = best_d[:, k:k + 1]
        w = np.where(far > 0, (1.0 - best_d[:, :k] / np.where(far > 0, far, 1.0)) ** 2, 1.0)
    else:  # fewer nodes than k + 1: blend all of them by inverse distance
        w = 1.0 / (best_d + 1e-12 * max(radius, 1e-300))
    w = np.maximum(w[:, :k], 1e-12)
    return best_i[:, :k], w / w.sum(1, keepdims=True)


def nested_dissection(adjacency, positions: np.ndarray, leaf: int = 32) -> np.ndarray:
    """Fill-reducing symmetric ordering of a mesh-like graph: recursive bisection at the median
    along the principal axis of ``positions [n, d]``, each separator (the smaller side's vertices
    adjacent to the other side) numbered after both halves. ``adjacency``: ``[n, n]`` sparse,
    symmetric pattern. Returns ``[n] int64``, new position -> old index."""
    import scipy.sparse as sp

    adj = sp.csr_matrix(adjacency)
    n = adj.shape[0]
    side = np.zeros(n, np.int8)  # scratch: 1 = left, 2 = right of the current split
    out: list[np.ndarray] = []
    stack: list[tuple[np.ndarray, bool]] = [(np.arange(n), False)]
    while stack:  # explicit stack: (vertices, emit-as-is)
        idx, emit = stack.pop()
        if emit or len(idx) <= leaf:
            out.append(idx)
            continue
        p = positions[idx] - positions[idx].mean(0)
        axis = np.linalg.svd(p, full_matrices=False)[2][0]
        order = np.argsort(p @ axis, kind="stable")
        left, right = idx[order[: len(idx) // 2]], idx[order[len(idx) // 2:]]
        side[left], side[right] = 1, 2
        seps = []
        for part, other in ((left, 2), (right, 1)):
            sub = adj[part]
            rows = np.repeat(np.arange(len(part)), np.diff(sub.indptr))
            touch = np.zeros(len(part), bool)
            touch[rows[side[sub.indices] == other]] = True
            seps.append(touch)
        side[idx] = 0
        use_left = seps[0].sum() <= seps[1].sum()
        touch = seps[0] if use_left else seps[1]
        part = left if use_left else right
        sep, rest = part[touch], part[~touch]
        a, b = (rest, right) if use_left else (left, rest)
        # popped in reverse: a, then b, then the separator
        stack.extend([(sep, True), (b, False), (a, False)])
    perm = np.concatenate(out) if out else np.zeros(0, np.int64)
    return perm.astype(np.int64)


@dataclass(frozen=True)
class BlockPattern:
    """A fixed symmetric block-sparse pattern, in a fill-reducing order, for matrices assembled
    from ``[nb, bs, bs]`` block values (one per structural block, in the order of the pattern's
    csr blocks) and factored by SuperLU without further ordering.

    Attributes:
        perm: ``[s] int64`` new block position -> old block index (the ordering).
        inverse: ``[s] int64`` old block index -> new position.
        indptr, indices: csr structure of the blocks in the new order (sorted indices).
        bs: block size.
        csc_indptr, csc_indices: csc structure of the scalar matrix.
        gather: ``[nnz] int64`` position in the flattened block values of each csc entry.
        diagonal: ``[s] int64`` index of each diagonal block (new order) in the block values.
    """

    perm: np.ndarray
    inverse: np.ndarray
    indptr: np.ndarray
    indices: np.ndarray
    bs: int
    csc_indptr: np.ndarray
    csc_indices: np.ndarray
    gather: np.ndarray
    diagonal: np.ndarray

    @property
    def n_blocks(self) -> int:
        return len(self.indices)

    @classmethod
    def build(cls, pattern, perm: np.ndarray, bs: int) -> BlockPattern:
        """From a symmetric ``[s, s]`` sparse pattern (old order; the diagonal is added) and an
        ordering ``perm`` (new -> old)."""
        import scipy.sparse as sp

        s = pattern.shape[0]
        inverse = np.empty(s, np.int64)
        inverse[perm] = np.arange(s)
        p = sp.csr_matrix(pattern, dtype=np.float64, copy=True)
        p.data[:] = 1.0
        p = (p + sp.identity(s, format="csr")).tocsr()
        p = p[perm][:, perm].tocsr()
        p.sort_indices()
        nb = p.nnz
        blocks = np.arange(nb * bs * bs, dtype=np.float64).reshape(nb, bs, bs)
        csc = sp.bsr_matrix((blocks, p.indices, p.indptr), shape=(s * bs, s * bs)).tocsc()
        csc.sort_indices()
        rows = np.repeat(np.arange(s), np.diff(p.indptr))
        diag = np.flatnonzero(rows == p.indices)
        return cls(perm=np.asarray(perm, np.int64), inverse=inverse, indptr=p.indptr.astype(np.int64),
                   indices=p.indices.astype(np.int64), bs=bs, csc_indptr=csc.indptr.copy(),
                   csc_indices=csc.indices.copy(), gather=np.rint(csc.data).astype(np.int64),
                   diagonal=diag[np.argsort(rows[diag])])

    def locate(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Block index of each ``(rows, cols)`` pair (old block indices), ``-1`` outside the pattern."""
        r = self.inverse[np.asarray(rows, np.int64)]
        c = self.inverse[np.asarray(cols, np.int64)]
        s = len(self.perm)
        keys = np.repeat(np.arange(s, dtype=np.int64), np.diff(self.indptr)) * s + self.indices
        q = r * s + c
        pos = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
        return np.where(keys[pos] == q, pos, -1)

    def matrix(self, values: np.ndarray):
        """The ``[s bs, s bs]`` csc matrix of block values ``[nb, bs, bs]`` (new order)."""
        import scipy.sparse as sp

        n = len(self.perm) * self.bs
        return sp.csc_matrix((values.reshape(-1)[self.gather], self.csc_indices, self.csc_indptr), shape=(n, n))

    def to_new(self, x: np.ndarray) -> np.ndarray:
        """Rows of ``x [s * bs, ...]`` (old block order) in the new order."""
        return x.reshape(len(self.perm), self.bs, *x.shape[1:])[self.perm].reshape(x.shape)

    def to_old(self, x: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_new`."""
        return x.reshape(len(self.perm), self.bs, *x.shape[1:])[self.inverse].reshape(x.shape)


def factor_spd(a):
    """SuperLU factorization of a symmetric positive definite csc matrix already in a
    fill-reducing order: no column permutation, diagonal pivots (no pivoting is needed for SPD)."""
    import scipy.sparse.linalg as spla

    return spla.splu(a, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})



def values_on(pattern: BlockPattern, m) -> np.ndarray:
    """Scalar matrix ``m`` (old order, ``bs = pattern.bs``) as block values ``[nb, bs, bs]``;
    raises ``LookupError`` when ``m`` has an entry outside the pattern."""
    c = m.tocoo()
    bs = pattern.bs
    blk = pattern.locate(c.row // bs, c.col // bs)
    if (blk < 0).any():
        raise LookupError("entries outside the pattern")
    out = np.zeros((pattern.n_blocks, bs, bs))
    np.add.at(out, (blk, c.row % bs, c.col % bs), c.data)
    return out


@dataclass(frozen=True, eq=False)
class GraphSystem:
    """The deformation graph of a template and the fixed structure of its ``4s x 4s`` system.

    Attributes:
        nodes: ``[s] int64`` node vertices (``arange(n)`` with one node per vertex).
        basis: ``[n, s]`` csr blend weights ``B`` (rows sum to 1, the same count per row).
        pattern: :class:`BlockPattern` (4x4 blocks) of ``B^T (L + I) B``, nested-dissection order.
        pair_map: ``[nb, n]`` csr: block ``b`` of the data term is ``sum_i pair_map[b, i] w_i
            [v_i, 1]^T [v_i, 1]``.
        stiffness: ``[nb]`` value of ``B^T L B`` per block (the stiffness block is it times G^2).
    """

    nodes: np.ndarray
    basis: object
    pattern: BlockPattern
    pair_map: object
    stiffness: np.ndarray


def build_graph_system(vertices: np.ndarray, edges: np.ndarray, laplacian, n_nodes: int | None,
                       neighbours: int) -> GraphSystem:
    """The graph of ``n_nodes`` geodesic farthest-point nodes on ``vertices [n, 3]`` (mesh
    ``edges [e, 2]``, graph Laplacian ``laplacian [n, n]``), each vertex blending its
    ``neighbours`` nearest; ``n_nodes=None``: one node per vertex (``B = I``, the exact solve)."""
    import scipy.sparse as sp

    n = len(vertices)
    if n_nodes is None:
        nodes = np.arange(n, dtype=np.int64)
        basis = sp.identity(n, format="csr")
    else:
        graph = edge_graph(vertices, edges)
        start = int(np.argmin(np.linalg.norm(vertices - vertices.mean(0), axis=1)))  # deterministic
        nodes, radius = geodesic_farthest_points(graph, n_nodes, start)
        idx, w = node_blend_weights(graph, nodes, neighbours, 3.0 * radius, vertices)
        k = idx.shape[1]
        basis = sp.csr_matrix((w.ravel(), idx.ravel(), np.arange(0, k * n + 1, k)), shape=(n, len(nodes)))
    basis.sort_indices()
    ones = basis.copy()
    ones.data[:] = 1.0
    node_pattern = (ones.T @ (abs(laplacian) + sp.identity(n, format="csr")) @ ones).tocsr()
    perm = nested_dissection(node_pattern, vertices[nodes], leaf=64 if n_nodes is None else 16)
    pattern = BlockPattern.build(node_pattern, perm, 4)
    # data term: for every vertex, every pair of its k nodes
    k = basis.indptr[1] - basis.indptr[0]
    ci, cw = basis.indices.reshape(n, k), basis.data.reshape(n, k)
    pairs = pattern.locate(np.repeat(ci, k, axis=1).ravel(), np.tile(ci, (1, k)).ravel())
    pair_map = sp.csr_matrix(((cw[:, :, None] * cw[:, None, :]).ravel(), (pairs, np.repeat(np.arange(n), k * k))),
                             shape=(pattern.n_blocks, n))
    ls = (basis.T @ laplacian @ basis).tocoo()
    stiffness = np.zeros(pattern.n_blocks)
    np.add.at(stiffness, pattern.locate(ls.row, ls.col), ls.data)
    return GraphSystem(nodes=nodes, basis=basis, pattern=pattern, pair_map=pair_map, stiffness=stiffness)
