"""Surface queries of the scan fit: points sampled on a triangle mesh, closest points on a
model's surface (k-d tree over vertices or a triangle grid), the trimming of their pairs, and one
point-to-plane rigid step."""

from __future__ import annotations

import numpy as np
import torch

from .face_metric import TriangleGrid, _Border, closest_on_triangles, rotvec_to_matrix

CLOSEST_IMPLS = ("knn", "grid")


class ScanFitError(ValueError):
    """A scan-fit option is out of range, or a scan or model cannot be fitted."""


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points drawn uniformly by area on a triangle mesh: ``[n, 3] float64``."""
    v = np.asarray(vertices, np.float64)
    tri = np.asarray(triangles, np.int64)
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if not area.sum() > 0:
        raise ScanFitError("the surface has no area")
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    return ((1 - r1)[:, None] * a[pick] + (r1 * (1 - r2))[:, None] * b[pick] + (r1 * r2)[:, None] * c[pick])


def rodrigues(omega: torch.Tensor) -> torch.Tensor:
    """Rotation vector ``[3]`` -> ``[3, 3]`` (differentiable, also at zero)."""
    theta2 = (omega * omega).sum()
    theta = torch.sqrt(theta2 + 1e-30)
    small = theta2 < 1e-12
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / (theta2 + 1e-30))
    z = torch.zeros((), dtype=omega.dtype)
    kx = torch.stack([torch.stack([z, -omega[2], omega[1]]), torch.stack([omega[2], z, -omega[0]]),
                      torch.stack([-omega[1], omega[0], z])])
    return torch.eye(3, dtype=omega.dtype) + a * kx + b * kx @ kx


class SurfaceQuery:
    """Closest points on meshes of one fixed topology whose vertices change.

    Args:
        triangles: ``[t, 3] int``.
        n_vertices: vertex count of the topology.
        impl: ``"knn"`` or ``"grid"`` (module docstring).
        knn: nearest vertices whose incident triangles are searched.
    """

    def __init__(self, triangles: np.ndarray, n_vertices: int, impl: str = "knn", knn: int = 1):
        if impl not in CLOSEST_IMPLS:
            raise ScanFitError(f"impl must be one of {', '.join(CLOSEST_IMPLS)}, got {impl!r}")
        self.triangles = np.asarray(triangles, np.int64)
        self.impl, self.knn = impl, int(knn)
        vert = self.triangles.reshape(-1)
        order = np.argsort(vert, kind="stable")
        counts = np.bincount(vert, minlength=n_vertices)
        self._used_idx = np.flatnonzero(counts > 0)
        self._border = None
        # triangles around each vertex (CSR): _fan[_fan_start[v]:_fan_start[v] + _fan_count[v]]
        self._fan = (order // 3).astype(np.int64)
        self._fan_count = counts
        self._fan_start = np.cumsum(counts) - counts

    def query(self, points: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest surface point of each of ``points [k, 3]`` on the mesh with ``vertices [n, 3]``.

        Returns ``(distance [k] float64, triangle [k] int64, barycentrics [k, 3] float64)``.
        """
        points = np.asarray(points, np.float64)
        v = np.asarray(vertices, np.float64)
        if self.impl == "grid":
            return TriangleGrid(v, self.triangles).query(points)
        from scipy.spatial import cKDTree

        m = len(points)
        _, nn = cKDTree(v[self._used_idx]).query(points, min(self.knn, len(self._used_idx)))
        near = self._used_idx[nn.reshape(-1)]  # [m * knn] nearest vertices, point-major
        cnt = self._fan_count[near]
        owner = np.repeat(np.arange(m), cnt.reshape(m, -1).sum(1))  # point of each candidate pair
        offset = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        tri = self._fan[np.repeat(self._fan_start[near], cnt) + offset]
        corners = v[self.triangles[tri]]
        p = points[owner]
        closest, bary = closest_on_triangles(p, corners[:, 0], corners[:, 1], corners[:, 2])
        d2 = ((p - closest) ** 2).sum(1)
        starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
        best_d2 = np.minimum.reduceat(d2, starts)
        hit = np.flatnonzero(d2 == np.repeat(best_d2, np.diff(np.r_[starts, len(d2)])))
        first = hit[np.r_[True, owner[hit][1:] != owner[hit][:-1]]]  # the first minimum of each point
        return np.sqrt(best_d2), tri[first], bary[first]

    def on_border(self, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """``[k] bool``: is the surface point (``tri [k]``, ``bary [k, 3]``) on the mesh border
        (:func:`fv_training.evaluation.face_metric.border_mask`)?"""
        if self._border is None:
            self._border = _Border(self.triangles)
        return self._border(np.asarray(tri, np.int64), np.asarray(bary))


def keep_pairs(query: SurfaceQuery, dist: np.ndarray, tri: np.ndarray, bary: np.ndarray, trim: float
                ) -> np.ndarray:
    """Indices of the pairs not on the model border and not beyond ``trim`` x the median distance."""
    ok = ~query.on_border(tri, bary)
    if ok.sum() >= 3:
        ok &= dist <= trim * max(float(np.median(dist[ok])), 1e-9)
    return np.flatnonzero(ok)


def rigid_plane_step(x: np.ndarray, p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One Gauss-Newton step of point-to-plane alignment of points ``x`` onto ``p`` along normals
    ``n`` (all ``[k, 3]``): ``(dR [3, 3], dt [3])`` with ``x -> dR x + dt``."""
    c = x.mean(0)
    jac = np.concatenate([np.cross(x - c, n), n], 1)
    res = np.einsum("ij,ij->i", x - p, n)
    h = jac.T @ jac
    h += 1e-9 * np.trace(h) * np.eye(6)
    delta = -np.linalg.solve(h, jac.T @ res)
    r = rotvec_to_matrix(delta[:3])
    return r, c + delta[3:] - r @ c


def triangle_normals(v: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    corners = v[triangles]
    nrm = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(nrm, axis=1, keepdims=True)
    return np.divide(nrm, length, out=np.zeros_like(nrm), where=length > 0)
