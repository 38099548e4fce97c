"""Mesh tools of the registration: similarity transforms and their least-squares fit, edges and
boundary of a triangle mesh, and surface points as sparse vertex weights."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..evaluation.face_metric import umeyama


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


def barycentric_matrix(corners: np.ndarray, bary: np.ndarray, n_vertices: int):
    """``[k, n_vertices]`` csr matrix whose row ``j`` is the point ``sum_c bary[j, c] *
    vertex[corners[j, c]]``: points on the surface (``corners [k, 3] int``, ``bary [k, 3]``) as
    weights of the vertices, for ``template_landmarks`` of :func:`nonrigid_icp`."""
    import scipy.sparse as sp

    c = np.asarray(corners)
    b = np.array(bary, np.float64)  # a copy: the matrix is sorted in place below
    if c.ndim != 2 or c.shape[1] != 3 or not np.issubdtype(c.dtype, np.integer) or b.shape != c.shape:
        raise ValueError(f"barycentric landmarks need corners [k, 3] int and bary [k, 3], got {c.shape} and {b.shape}")
    if len(c) and (c.min() < 0 or c.max() >= n_vertices):
        raise ValueError(f"barycentric landmark corners index a vertex outside [0, {n_vertices})")
    k = len(c)
    m = sp.csr_matrix((b.ravel(), c.astype(np.int64).ravel(), np.arange(0, 3 * k + 1, 3)), shape=(k, n_vertices))
    m.sum_duplicates()
    return m
