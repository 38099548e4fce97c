"""The reconstruction error of docs/design.md §7 (as in the FaceVerse paper), in numpy.

Scale the ground-truth face region so that its largest bounding-box extent is 200 mm (the same
factor goes to the prediction), align the prediction to it (a similarity from corresponding
vertices, or the centroids, then ICP: rigid plus, for single-image results, one global scale),
and report over the ground-truth vertices the distance to the nearest point of the predicted
*surface* (exact point-to-triangle distance), in mm.

ICP minimises what is reported: each iteration pairs the ground-truth region's vertices
(subsampled to at most :data:`MAX_ICP_POINTS`) with their closest points on the predicted
surface, leaves out pairs whose closest point lies on the prediction's border (a border vertex or
edge: ground truth that the prediction does not cover; never left out of the reported distances),
and solves either one Gauss-Newton step on the squared distances (``icp="plane"``, the default:
point-to-plane ICP, Chen & Medioni 1992, with each pair's plane normal to its residual, i.e. the
predicted face's normal where the closest point lies inside a face, and the scale as a 7th
unknown; converges in about 15 iterations) or the point-to-point Umeyama similarity
(``icp="point"``: Besl & McKay 1992 with Umeyama 1991; the same optimum, reached far more slowly
because the surfaces slide along each other). ICP stops once an iteration moves the pairs by less
than :data:`CONVERGED_MM` (RMS). Pairs from the prediction to the ground-truth surface are not
used: where the tessellations differ they pull towards another optimum than that of the reported
distances.

Nearest points: levels of uniform grids over the triangles' bounding boxes (see
:class:`TriangleGrid`), exact point-to-triangle distances, a brute-force pass for points far from
the surface. No scipy.
"""

from __future__ import annotations

import numpy as np

TARGET_EXTENT_MM = 200.0
_PAIR_CHUNK = 1_000_000  # point-triangle pairs evaluated at once
MAX_ICP_POINTS = 4000  # ground-truth vertices used during ICP (all of them are reported)
ICP_METHODS = ("plane", "point")
CONVERGED_MM = 1e-3  # ICP stops once the RMS motion of an iteration is below this


def _triangle_data(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Per-triangle constants of :func:`_closest`, one row each: ``[t, 13] float64`` holding the
    corner ``a``, the edges ``ab`` and ``ac``, the Gram entries ``ab.ab``, ``ab.ac``, ``ac.ac``
    and ``1 / det`` (0 for a degenerate triangle)."""
    a, b, c = (np.asarray(x, np.float64) for x in (a, b, c))
    ab, ac = b - a, c - a
    d00, d01, d11 = (np.einsum("ij,ij->i", x, y) for x, y in ((ab, ab), (ab, ac), (ac, ac)))
    det = d00 * d11 - d01 * d01
    ok = det > 1e-14 * np.maximum(d00 * d11, 1e-300)
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
    return np.concatenate([a, ab, ac, np.stack([d00, d01, d11, inv], 1)], 1)


def _closest(p: np.ndarray, tri: np.ndarray, with_bary: bool = False):
    """Squared distance from each ``p [k, 3]`` to the triangle of row ``tri [k, 13]`` (see
    :func:`_triangle_data`), and with ``with_bary`` the barycentrics ``[k, 3]`` of the nearest
    point: the minimum of the in-plane projection (when it falls inside) and the three edges."""
    ab, ac = tri[:, 3:6], tri[:, 6:9]
    d00, d01, d11, inv = tri[:, 9], tri[:, 10], tri[:, 11], tri[:, 12]
    ap = p - tri[:, :3]
    app = np.einsum("ij,ij->i", ap, ap)
    d20, d21 = np.einsum("ij,ij->i", ap, ab), np.einsum("ij,ij->i", ap, ac)
    v = (d11 * d20 - d01 * d21) * inv
    w = (d00 * d21 - d01 * d20) * inv
    inside = (v >= 0) & (w >= 0) & (v + w <= 1) & (inv > 0)
    plane = np.where(inside, app - 2 * (v * d20 + w * d21) + v * v * d00 + 2 * v * w * d01 + w * w * d11, np.inf)
    bc2 = d00 - 2 * d01 + d11
    bpbc = d21 - d20 - d01 + d00
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab = np.clip(np.where(d00 > 0, d20 / d00, 0.0), 0.0, 1.0)
        t_ac = np.clip(np.where(d11 > 0, d21 / d11, 0.0), 0.0, 1.0)
        t_bc = np.clip(np.where(bc2 > 0, bpbc / bc2, 0.0), 0.0, 1.0)
    opts = np.stack([plane, app - 2 * t_ab * d20 + t_ab * t_ab * d00, app - 2 * t_ac * d21 + t_ac * t_ac * d11,
                     app - 2 * d20 + d00 - 2 * t_bc * bpbc + t_bc * t_bc * bc2], 1)
    which = opts.argmin(1)
    d2 = np.maximum(np.take_along_axis(opts, which[:, None], 1)[:, 0], 0.0)
    if not with_bary:
        return d2, None
    bary = np.stack([1 - v - w, v, w], 1)
    for k, (t, (i, j)) in enumerate(((t_ab, (0, 1)), (t_ac, (0, 2)), (t_bc, (1, 2))), start=1):
        sel = which == k
        bary[sel] = 0.0
        bary[sel, i], bary[sel, j] = 1 - t[sel], t[sel]
    return d2, bary


def closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Closest point to each ``p[k]`` on triangle ``(a[k], b[k], c[k])``.

    All inputs ``[k, 3] float``. Returns ``(points [k, 3] float64, barycentrics [k, 3] float64)``;
    a corner or edge solution has exact zeros in the barycentrics; a degenerate (zero-area)
    triangle is treated as its three edges.
    """
    tri = _triangle_data(a, b, c)
    _, bary = _closest(np.asarray(p, np.float64), tri, with_bary=True)
    return tri[:, :3] + bary[:, 1:2] * tri[:, 3:6] + bary[:, 2:] * tri[:, 6:9], bary


class TriangleGrid:
    """Exact nearest surface points on a fixed triangle mesh.

    Levels of uniform grids (cell sizes ``c, 2c, 4c, ...``); at a level of cell ``e`` each
    triangle is listed in every cell that its bounding box grown by ``e`` overlaps, so a query
    point's own cell lists every triangle within ``e`` of it: a nearest distance ``<= e`` found
    there is exact, and the other points go on to the next level (then to a brute-force pass).

    Args:
        vertices: ``[n, 3] float`` positions.
        triangles: ``[t, 3] int`` vertex indices (``t >= 1``).
        cell: the finest cell size; default the median largest bounding-box side of a triangle.
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, cell: float | None = None):
        self.vertices = np.asarray(vertices, np.float64)
        self.triangles = np.asarray(triangles, np.int64).reshape(-1, 3)
        if len(self.triangles) == 0:
            raise ValueError("the mesh has no triangles")
        corners = self.vertices[self.triangles]  # [t, 3, 3]
        self._tri = _triangle_data(corners[:, 0], corners[:, 1], corners[:, 2])
        self._lo, self._hi = corners.min(1), corners.max(1)
        self._box = np.concatenate([self._lo, self._hi], 1)
        nrm = np.cross(self._tri[:, 3:6], self._tri[:, 6:9])
        length = np.linalg.norm(nrm, axis=1, keepdims=True)
        self.normals = np.divide(nrm, length, out=np.zeros_like(nrm), where=length > 0)
        self.span = max(float((self._hi.max(0) - self._lo.min(0)).max()), 1e-12)
        if cell is None:
            cell = float(np.median((self._hi - self._lo).max(1)))
        self.cell = max(float(cell), self.span / 256.0)
        self._levels: list[tuple] = []

    def _level(self, k: int):
        """``(cell, origin [3], dims [3], sorted keys, triangle of each key)`` of level ``k``."""
        while len(self._levels) <= k:
            e = self.cell * 2.0 ** len(self._levels)
            origin = self._lo.min(0) - e
            ilo = np.floor((self._lo - e - origin) / e).astype(np.int64)
            ihi = np.floor((self._hi + e - origin) / e).astype(np.int64)
            dims = ihi.max(0) + 1
            n_per = ihi - ilo + 1
            count = n_per.prod(1)
            tri = np.repeat(np.arange(len(count)), count)
            j = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
            nx, ny = n_per[:, 0][tri], n_per[:, 1][tri]
            jx, jr = j % nx, j // nx
            keys = (((ilo[:, 0][tri] + jx) * dims[1] + ilo[:, 1][tri] + jr % ny) * dims[2]
                    + ilo[:, 2][tri] + jr // ny)
            order = np.argsort(keys)
            self._levels.append((e, origin, dims, keys[order], tri[order]))
        return self._levels[k]

    def _update(self, points, q, t, best_d2, best_t):
        """Evaluate pairs ``(q[k], t[k])`` (``q`` non-decreasing) and keep each query's nearest;
        a pair whose bounding-box distance exceeds the query's best so far is skipped."""
        for s in range(0, len(q), _PAIR_CHUNK):
            qq, tt = q[s:s + _PAIR_CHUNK], t[s:s + _PAIR_CHUNK]
            bound = best_d2[qq]
            if np.isfinite(bound).any():
                p, box = points[qq], self._box[tt]
                gap = np.maximum(box[:, :3] - p, 0.0) + np.maximum(p - box[:, 3:], 0.0)
                keep = np.flatnonzero(np.einsum("ij,ij->i", gap, gap) <= bound)
                qq, tt = qq[keep], tt[keep]
            if not len(qq):
                continue
            d2, _ = _closest(points[qq], self._tri[tt])
            starts = np.flatnonzero(np.r_[True, qq[1:] != qq[:-1]])
            dmin = np.minimum.reduceat(d2, starts)
            hit = np.flatnonzero(d2 == np.repeat(dmin, np.diff(np.r_[starts, len(qq)])))
            first = hit[np.r_[True, qq[hit][1:] != qq[hit][:-1]]]
            qf = qq[first]
            better = d2[first] < best_d2[qf]
            best_d2[qf[better]], best_t[qf[better]] = d2[first[better]], tt[first[better]]

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest surface point of each of ``points [m, 3]``.

        A point is looked up at the finest level, then (while its best distance so far exceeds
        that level's cell) directly at the first level whose cell is at least that distance.

        Returns ``(distance [m] float64, triangle [m] int64, barycentrics [m, 3] float64)``.
        """
        points = np.asarray(points, np.float64).reshape(-1, 3)
        m = len(points)
        best_d2, best_t = np.full(m, np.inf), np.zeros(m, np.int64)
        pending = np.arange(m)
        n_levels = max(1, int(np.ceil(np.log2(self.span / self.cell))))
        level = 0
        while pending.size and level < n_levels:
            e, origin, dims, keys, tris = self._level(level)
            c = np.floor((points[pending] - origin) / e).astype(np.int64)
            inside = ((c >= 0) & (c < dims)).all(1)
            key = np.where(inside, (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2], -1)
            start = np.searchsorted(keys, key, "left")
            cnt = np.where(inside, np.searchsorted(keys, key, "right") - start, 0)
            idx = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt) + np.repeat(start, cnt)
            self._update(points, np.repeat(pending, cnt), tris[idx], best_d2, best_t)
            pending = pending[best_d2[pending] > e * e]
            if pending.size:  # the next level that can settle the nearest of the pending points
                with np.errstate(divide="ignore"):
                    need = np.ceil(0.5 * np.log2(best_d2[pending] / self.cell ** 2))
                level = max(level + 1, int(np.nanmin(np.where(np.isfinite(need), need, level + 1))))
        n_tri = len(self.triangles)
        rows = max(1, _PAIR_CHUNK // n_tri)
        for s in range(0, len(pending), rows):  # far from the surface: every triangle
            qs = pending[s:s + rows]
            self._update(points, np.repeat(qs, n_tri), np.tile(np.arange(n_tri), len(qs)), best_d2, best_t)
        _, bary = _closest(points, self._tri[best_t], with_bary=True)
        d = np.linalg.norm(points - self.points(best_t, bary), axis=1)
        return d, best_t, bary

    def points(self, tri: np.ndarray, bary: np.ndarray, vertices: np.ndarray | None = None) -> np.ndarray:
        """Surface points ``[k, 3]`` from triangles ``[k]`` and barycentrics ``[k, 3]`` (optionally
        on other ``vertices [n, 3]`` of the same topology)."""
        v = self.vertices if vertices is None else np.asarray(vertices, np.float64)
        return np.einsum("kc,kcd->kd", bary, v[self.triangles[tri]])


def border_mask(triangles: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """``[k] bool``: does the surface point (triangle ``tri [k]``, barycentrics ``bary [k, 3]``)
    lie on a border vertex or border edge (an edge used by one triangle) of ``triangles [t, 3]``?"""
    return _Border(np.asarray(triangles, np.int64))(np.asarray(tri, np.int64), np.asarray(bary))


class _Border:
    """The border edges and vertices of a triangle mesh, for :func:`border_mask`."""

    def __init__(self, triangles: np.ndarray):
        self.triangles = triangles
        self.n = n = int(triangles.max()) + 1
        edges = np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), 1)
        keys, counts = np.unique(edges[:, 0] * n + edges[:, 1], return_counts=True)
        self.edge_keys = keys[counts == 1]
        self.vertex = np.zeros(n, bool)
        self.vertex[self.edge_keys // n] = True
        self.vertex[self.edge_keys % n] = True

    def __call__(self, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        corners = self.triangles[tri]  # [k, 3]
        nz = bary > 0
        n_nz = nz.sum(1)
        out = np.zeros(len(tri), bool)
        one = n_nz == 1
        out[one] = self.vertex[corners[one][nz[one]]]
        two = np.flatnonzero(n_nz == 2)
        if two.size:
            ends = np.sort(corners[two][nz[two]].reshape(-1, 2), 1)
            out[two] = np.isin(ends[:, 0] * self.n + ends[:, 1], self.edge_keys)
        return out


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True,
            weights: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s R src + t`` between ``[k, 3]`` point sets, optionally
    weighted per point (``weights [k] >= 0``, not all zero).

    Returns ``(s, R [3, 3], t [3])`` (``s = 1`` when ``with_scale`` is false), float64.
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    p = np.full(len(src), 1.0 / len(src)) if weights is None else np.asarray(weights, np.float64) / np.sum(weights)
    mu_s, mu_d = p @ src, p @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * p[:, None]).T @ xs
    u, sig, vt = np.linalg.svd(cov)
    fix = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        fix[2, 2] = -1.0
    rot = u @ fix @ vt
    var_s = float(p @ (xs ** 2).sum(1))
    s = float((sig * np.diag(fix)).sum() / var_s) if with_scale and var_s > 0 else 1.0
    return s, rot, mu_d - s * rot @ mu_s


def rotvec_to_matrix(omega: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector ``[3]`` -> ``[3, 3]`` (float64)."""
    angle = float(np.linalg.norm(omega))
    if angle < 1e-15:
        return np.eye(3)
    k = omega / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def _plane_step(x, y, n, with_scale):
    """One Gauss-Newton step of point-to-plane alignment of ``x`` to ``y`` (normals ``n``),
    all ``[k, 3]``: returns the increment as ``(s, R, t)`` acting on ``x``."""
    c = x.mean(0)
    xc = x - c
    cols = [np.cross(xc, n), n] + ([np.einsum("ij,ij->i", xc, n)[:, None]] if with_scale else [])
    jac = np.concatenate(cols, 1)
    res = np.einsum("ij,ij->i", x - y, n)
    h = jac.T @ jac
    h += 1e-9 * np.trace(h) * np.eye(len(h))
    delta = -np.linalg.solve(h, jac.T @ res)
    ds = 1.0 + (delta[6] if with_scale else 0.0)
    r = rotvec_to_matrix(delta[:3])
    return ds, r, c + delta[3:6] - ds * r @ c


def _icp(pred_grid: TriangleGrid, target: np.ndarray, init: tuple, scale_align: bool, iterations: int,
         method: str) -> tuple[float, np.ndarray, np.ndarray]:
    """ICP of the prediction onto the ground-truth points ``target [k, 3]`` (see the module
    docstring), from ``init = (s, R, t)``; returns the ``(s, R, t)`` that maps prediction points
    onto the ground truth."""
    s, rot, t = init
    pick = np.unique(np.linspace(0, len(target) - 1, min(len(target), MAX_ICP_POINTS)).astype(np.int64))
    tg = target[pick]
    border = _Border(pred_grid.triangles)
    for _ in range(iterations):
        # ground truth -> predicted surface (queried in the prediction's own frame)
        _, tri, bary = pred_grid.query((tg - t) @ rot / s)
        keep = ~border(tri, bary)
        if keep.sum() < 7:
            break
        src, dst = pred_grid.points(tri[keep], bary[keep]), tg[keep]
        before = s * src @ rot.T + t
        if method == "point":
            s, rot, t = umeyama(src, dst, scale_align)
        else:
            # Gauss-Newton on the squared point-to-surface distances: each pair's residual
            # direction (the predicted face normal where the closest point is inside a face)
            diff = dst - before
            length = np.linalg.norm(diff, axis=1, keepdims=True)
            normals = np.where(length > 1e-9, diff / np.maximum(length, 1e-300), pred_grid.normals[tri[keep]] @ rot.T)
            ds, dr, dt = _plane_step(before, dst, normals, scale_align)
            s, rot, t = ds * s, dr @ rot, ds * dr @ t + dt
        if np.sqrt(((s * src @ rot.T + t - before) ** 2).sum(1).mean()) < CONVERGED_MM:
            break
    return s, rot, t


def face_error_mm(gt_vertices: np.ndarray, gt_triangles: np.ndarray, pred_vertices: np.ndarray,
                  pred_triangles: np.ndarray, region: np.ndarray | None = None, scale_align: bool = True,
                  iterations: int = 30, correspondence: bool = False, icp: str = "plane") -> dict:
    """The docs/design.md §7 error of a predicted face mesh against a ground-truth one.

    Args:
        gt_vertices: ``[n, 3] float`` ground truth (any unit: it is rescaled).
        gt_triangles: ``[t, 3] int`` (checked, and the region must hold whole triangles; the
            distances are measured from the ground-truth vertices).
        pred_vertices: ``[m, 3] float`` prediction, in the same unit as the ground truth.
        pred_triangles: ``[u, 3] int``.
        region: ``[n] bool`` the ground-truth vertices of the face region (default all); its
            triangles are those whose three corners are in it.
        scale_align: fit one global scale as well as the rigid motion (single-image results).
        iterations: at most this many ICP iterations (it stops earlier once converged).
        correspondence: the meshes share a topology (``m == n``): initialise with the
            similarity between corresponding region vertices instead of the centroids.
        icp: ``"plane"`` (point-to-plane steps) or ``"point"`` (Umeyama steps), see the module
            docstring.

    Returns:
        ``{"mean_mm", "var_mm2", "median_mm", "p95_mm", "scale"}``: statistics over the region's
        ground-truth vertices of the distance to the aligned predicted surface, in mm at the
        200 mm scale, and the global scale the alignment applied to the prediction (1 when
        ``scale_align`` is false).
    """
    if icp not in ICP_METHODS:
        raise ValueError(f"icp must be one of {', '.join(ICP_METHODS)}, got {icp!r}")
    if int(iterations) != iterations or iterations < 0:
        raise ValueError(f"iterations must be a non-negative integer, got {iterations!r}")
    gt = np.asarray(gt_vertices, np.float64)
    pred = np.asarray(pred_vertices, np.float64)
    gt_tris, pred_tris = np.asarray(gt_triangles, np.int64), np.asarray(pred_triangles, np.int64)
    for name, v, t in (("gt", gt, gt_tris), ("pred", pred, pred_tris)):
        if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
            raise ValueError(f"{name}_vertices must be a finite [n, 3] array, got shape {v.shape}")
        if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0 or t.min() < 0 or t.max() >= len(v):
            raise ValueError(f"{name}_triangles must be a non-empty [t, 3] array of vertex indices")
    mask = np.ones(len(gt), bool) if region is None else np.asarray(region, bool)
    if mask.shape != (len(gt),) or not mask.any():
        raise ValueError(f"region must be a [{len(gt)}] bool mask with at least one vertex")
    region_tris = gt_tris[mask[gt_tris].all(1)]
    if len(region_tris) == 0:
        raise ValueError("the region holds no whole ground-truth triangle")
    if correspondence and len(pred) != len(gt):
        raise ValueError(f"correspondence=True needs the same vertex count ({len(pred)} vs {len(gt)})")
    extent = float((gt[mask].max(0) - gt[mask].min(0)).max())
    if extent <= 0:
        raise ValueError("the ground-truth region has zero extent")
    unit = TARGET_EXTENT_MM / extent
    gt, pred = gt * unit, pred * unit
    target = gt[mask]

    if correspondence:
        s, rot, t = umeyama(pred[mask], target, scale_align)
    else:
        s, rot, t = 1.0, np.eye(3), target.mean(0) - pred.mean(0)
    pred_grid = TriangleGrid(pred, pred_tris)
    s, rot, t = _icp(pred_grid, target, (s, rot, t), scale_align, int(iterations), icp)
    dist = pred_grid.query((target - t) @ rot / s)[0] * s
    return {
        "mean_mm": float(dist.mean()),
        "var_mm2": float(dist.var()),
        "median_mm": float(np.median(dist)),
        "p95_mm": float(np.percentile(dist, 95)),
        "scale": float(s),
    }
