"""Tests of fv_training.registration.deformation_graph: node sampling, blend weights, ordering, block patterns."""

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import dijkstra

from fv_training.registration.deformation_graph import (
    BlockPattern,
    edge_graph,
    factor_spd,
    geodesic_farthest_points,
    nested_dissection,
    node_blend_weights,
)
from fv_training.registration.mesh_tools import mesh_edges


def _grid(n):
    u, v = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    tri = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    return np.stack([u.ravel(), v.ravel(), np.zeros(n * n)], 1), tri


def _folded_strip():
    """A 30 x 6 strip folded in two: its halves lie 0.5 apart (in Euclidean distance), 6 apart
    along the surface (like closed lips)."""
    v, tri = _grid(31)
    keep = v[:, 1] <= 5
    idx = np.flatnonzero(keep)
    remap = -np.ones(len(v), np.int64)
    remap[idx] = np.arange(len(idx))
    tri = remap[tri[keep[tri].all(1)]]
    v = v[keep]
    x = v[:, 0]
    folded = np.where(x[:, None] <= 15, np.c_[x, v[:, 1], np.zeros(len(v))], np.c_[30 - x, v[:, 1], np.full(len(v), 0.5)])
    return folded, tri, x


def test_farthest_points_cover_the_surface():
    v, tri = _grid(20)
    g = edge_graph(v, mesh_edges(tri)[0])
    nodes, radius = geodesic_farthest_points(g, 25)
    assert len(np.unique(nodes)) == 25
    d = dijkstra(g, directed=False, indices=nodes).min(0)
    assert np.isclose(d.max(), radius) and radius < 4.5  # 25 nodes on a 19 x 19 square: about 19 / 5 apart


def test_blend_weights_follow_the_surface_not_space():
    v, tri, x = _folded_strip()
    g = edge_graph(v, mesh_edges(tri)[0])
    nodes, radius = geodesic_farthest_points(g, 20)
    idx, w = node_blend_weights(g, nodes, 4, 3 * radius, v)
    assert idx.shape == w.shape == (len(v), 4)
    assert np.allclose(w.sum(1), 1.0) and (w > 0).all()
    at_node = np.flatnonzero(np.isin(np.arange(len(v)), nodes))
    assert (nodes[idx[at_node, 0]] == at_node).all()  # a node's own vertex blends it most
    # vertices near the fold's open end only blend nodes of their own half
    x_node = x[nodes]
    for half, sel in ((x <= 15, (x <= 3)), (x > 15, (x >= 27))):
        own = np.isin(nodes[idx[sel]], np.flatnonzero(half))
        assert own.all(), (x_node, idx[sel])


def test_nested_dissection_is_a_permutation_that_reduces_fill():
    v, tri = _grid(40)
    e, _ = mesh_edges(tri)
    n = len(v)
    lap = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    lap = (lap + lap.T).tocsr()
    a = (sp.diags(np.asarray(lap.sum(1)).ravel() + 0.1) - lap).tocsr()
    perm = nested_dissection(lap, v, leaf=16)
    assert np.array_equal(np.sort(perm), np.arange(n))
    nd = factor_spd(a[perm][:, perm].tocsc())
    natural = factor_spd(a.tocsc())
    assert nd.L.nnz < 0.7 * natural.L.nnz
    b = np.random.default_rng(0).normal(size=n)
    x = np.empty(n)
    x[perm] = nd.solve(b[perm])
    assert np.allclose(a @ x, b)


def test_block_pattern_assembles_the_matrix():
    rng = np.random.default_rng(1)
    s, bs = 30, 4
    pat = sp.random(s, s, density=0.15, random_state=2, format="csr")
    pat = (pat + pat.T).tocsr()
    perm = rng.permutation(s)
    bp = BlockPattern.build(pat, perm, bs)
    full = (abs(pat) + sp.identity(s)).tocoo()
    # a random SPD matrix on the pattern (old order), blocks located through the pattern
    vals = rng.normal(size=(full.nnz, bs, bs))
    dense = np.zeros((s * bs, s * bs))
    for (r, c), block in zip(zip(full.row, full.col), vals):
        dense[r * bs:(r + 1) * bs, c * bs:(c + 1) * bs] += block
    dense = dense @ dense.T  # fills outside the pattern: keep only the pattern's blocks
    mask = np.kron((abs(pat) + sp.identity(s)).toarray() > 0, np.ones((bs, bs))) > 0
    dense = np.where(mask, dense, 0.0) + s * bs * 10 * np.eye(s * bs)
    blocks = np.zeros((bp.n_blocks, bs, bs))
    where = bp.locate(full.row, full.col)
    assert (where >= 0).all() and bp.locate(np.array([0]), np.array([0]))[0] >= 0
    for k, (r, c) in zip(where, zip(full.row, full.col)):
        blocks[k] = dense[r * bs:(r + 1) * bs, c * bs:(c + 1) * bs]
    p = bp.to_new(np.arange(s * bs))
    assert np.allclose(bp.matrix(blocks).toarray(), dense[p][:, p])
    rhs = rng.normal(size=(s * bs, 3))
    x = bp.to_old(spla.spsolve(bp.matrix(blocks), bp.to_new(rhs)))
    assert np.allclose(dense @ x, rhs)
    outside = np.argwhere(~((abs(pat) + sp.identity(s)).toarray() > 0))[0]
    assert bp.locate(outside[:1], outside[1:])[0] == -1
