"""Up-sampling in UV (paper §4.1): the template resampled on a regular UV grid, and the
registration's last stage on that dense mesh, which brings a detailed scan's fine geometry into
UV as a displacement map.

1. :func:`build_uv_grid`: every texel centre of an ``R x R`` grid over the template's UV layout
   that falls in a face-area triangle becomes a dense vertex, a fixed barycentric combination of
   the template's vertices (so the dense mesh follows any template-topology mesh through one
   sparse matrix, :meth:`UVGrid.upsample`). Neighbouring texels are triangulated (the grid's
   quads, split along the shorter diagonal), except across UV seams and holes (an edge much
   longer in 3-D than the grid spacing is dropped), and oriented like the template.
2. :func:`refine_detail`: the up-sampled registration moves along its normals to the scan: each
   dense vertex's signed distance to the scan surface along its normal (point-to-plane at the
   nearest scan vertex, rejected by tangential distance, height and normal angle) is fitted by a
   displacement field with a membrane term (``min sum_valid (d_i - h_i)^2 + smoothness *
   sum_edges (d_i - d_j)^2``, one sparse SPD solve by conjugate gradients), twice, re-matching in between. This is
   non-rigid ICP with one degree of freedom per dense vertex: the template-resolution NICP has
   already put the surface within a millimetre; what is left is detail along the normal.

The displacement map (:meth:`UVGrid.to_map`) is in millimetres, NaN where the grid has no vertex.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fv_runtime.render import vertex_normals

from .mesh_tools import mesh_edges

#: a dense edge longer than this many grid spacings (in 3-D) crosses a seam or a hole.
MAX_EDGE_FACTOR = 3.0
#: the displacement solve: Jacobi-preconditioned conjugate gradients, warm-started each round.
CG_TOLERANCE, CG_ITERATIONS = 1e-6, 2000


class UVGridError(ValueError):
    """The UV grid cannot be built (bad size, no face triangle covers a texel)."""


@dataclass(frozen=True, eq=False)
class UVGrid:
    """A dense mesh on the texel grid of the template's UV layout.

    Attributes:
        size: grid side ``R`` (texels).
        texel: ``[m, 2] int32`` ``(row, column)`` of each dense vertex (row 0 = top, v = 1).
        triangle: ``[m] int64`` template triangle each dense vertex lies in.
        bary: ``[m, 3] float64`` its barycentric coordinates there.
        triangles: ``[f, 3] int64`` dense triangles, oriented like the template's.
        matrix: ``[m, n]`` csr: ``dense vertices = matrix @ template-topology vertices``.
        edges: ``[e, 2] int64`` the dense mesh's unique edges.
        laplacian: ``[m, m]`` csr graph Laplacian of those edges.
    """

    size: int
    texel: np.ndarray
    triangle: np.ndarray
    bary: np.ndarray
    triangles: np.ndarray
    matrix: object
    edges: np.ndarray
    laplacian: object

    @property
    def n_vertices(self) -> int:
        return len(self.texel)

    def upsample(self, vertices: np.ndarray) -> np.ndarray:
        """``[n, 3]`` template-topology vertices -> ``[m, 3] float64`` dense vertices."""
        return np.asarray(self.matrix @ np.asarray(vertices, np.float64))

    def to_map(self, values: np.ndarray, fill: float = np.nan) -> np.ndarray:
        """Per-dense-vertex ``values [m]`` or ``[m, c]`` -> ``[R, R]`` or ``[R, R, c]`` image
        (``fill`` where the grid has no vertex)."""
        values = np.asarray(values)
        out = np.full((self.size, self.size) + values.shape[1:], fill, np.float64)
        out[self.texel[:, 0], self.texel[:, 1]] = values
        return out

    def from_map(self, image: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_map`: the values at the dense vertices."""
        return np.asarray(image)[self.texel[:, 0], self.texel[:, 1]]

    def spacing(self, dense: np.ndarray) -> float:
        """Median edge length of the dense mesh with vertices ``dense [m, 3]``."""
        return float(np.median(np.linalg.norm(dense[self.edges[:, 0]] - dense[self.edges[:, 1]], axis=1)))

    def uv(self) -> np.ndarray:
        """``[m, 2] float64`` the dense vertices' texture coordinates (texel centres, v up)."""
        return np.stack([(self.texel[:, 1] + 0.5) / self.size, 1.0 - (self.texel[:, 0] + 0.5) / self.size], 1)

    def displace(self, vertices: np.ndarray, displacement_mm: np.ndarray) -> np.ndarray:
        """``[m, 3]`` the up-sampled ``vertices [n, 3]`` (cm) moved along their normals by
        ``displacement_mm`` (``[m]``, or an ``[R, R]`` map; NaN counts as 0)."""
        d = np.asarray(displacement_mm, np.float64)
        d = self.from_map(d) if d.ndim == 2 else d
        base = self.upsample(vertices)
        return base + np.nan_to_num(d / 10.0)[:, None] * vertex_normals(base, self.triangles, dtype=np.float64)


def _uv_triangle_coverage(uv_tri: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Texel centres inside UV triangles ``uv_tri [t, 3, 2]`` (in texel units, y down).

    Returns (``[k] int64`` triangle, ``[k, 2] int64`` (row, col), ``[k, 3]`` barycentrics); a
    texel covered by several triangles (UV overlaps) keeps the first. Vectorised over triangles
    and the texels of their bounding boxes, in groups of similar box size."""
    lo = np.clip(np.floor(uv_tri.min(1) - 0.5).astype(np.int64), 0, size - 1)  # [t, 2] (x, y)
    hi = np.clip(np.ceil(uv_tri.max(1) - 0.5).astype(np.int64), 0, size - 1)
    a, b, c = uv_tri[:, 0], uv_tri[:, 1], uv_tri[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    extent = (hi - lo + 1).max(1)
    tris, cells, barys = [], [], []
    usable = np.abs(area) > 1e-12
    for k in np.unique(extent[usable]):
        t = np.nonzero(usable & (extent == k))[0]
        oy, ox = np.divmod(np.arange(k * k), k)
        px = lo[t, :1] + ox[None] + 0.5  # [g, k*k]
        py = lo[t, 1:] + oy[None] + 0.5
        at, bt, ct, ar = a[t][:, None], b[t][:, None], c[t][:, None], area[t][:, None]
        l1 = ((px - at[..., 0]) * (ct[..., 1] - at[..., 1]) - (py - at[..., 1]) * (ct[..., 0] - at[..., 0])) / ar
        l2 = ((bt[..., 0] - at[..., 0]) * (py - at[..., 1]) - (bt[..., 1] - at[..., 1]) * (px - at[..., 0])) / ar
        l0 = 1.0 - l1 - l2
        inside = (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9) & (px < size) & (py < size)
        g, q = np.nonzero(inside)
        tris.append(t[g])
        cells.append(np.stack([py[g, q] - 0.5, px[g, q] - 0.5], 1).astype(np.int64))
        barys.append(np.stack([l0[g, q], l1[g, q], l2[g, q]], 1))
    if not tris:
        return np.zeros(0, np.int64), np.zeros((0, 2), np.int64), np.zeros((0, 3))
    tri, cell, bary = np.concatenate(tris), np.concatenate(cells), np.concatenate(barys)
    order = np.argsort(tri, kind="stable")  # "the first" triangle, whatever the grouping
    tri, cell, bary = tri[order], cell[order], bary[order]
    _, first = np.unique(cell[:, 0] * size + cell[:, 1], return_index=True)
    bary = np.clip(bary[first], 0.0, 1.0)
    return tri[first], cell[first], bary / bary.sum(1, keepdims=True)


def _triangulate_quads(quads: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Triangles ``[f, 3] int64`` of grid quads ``[q, 4]`` (corners ``a b / c d``, -1 missing, at
    least three present): full quads split along the shorter diagonal, three-corner quads one
    triangle; consistently wound in the grid."""
    qa, qb, qc, qd = quads.T
    full = (quads >= 0).all(1)
    short_ad = np.linalg.norm(points[qa] - points[qd], axis=1) <= np.linalg.norm(points[qb] - points[qc], axis=1)
    ad, bc = full & short_ad, full & ~short_ad
    out = [np.stack([qa, qc, qd], 1)[ad], np.stack([qa, qd, qb], 1)[ad],
           np.stack([qa, qc, qb], 1)[bc], np.stack([qb, qc, qd], 1)[bc]]
    ring = np.stack([qa, qc, qd, qb], 1)[~full]  # the grid cycle a -> c -> d -> b, one corner missing
    keep = ring >= 0
    out.append(ring[keep].reshape(-1, 3))
    return np.concatenate(out).astype(np.int64)


def build_uv_grid(vertices: np.ndarray, triangles: np.ndarray, uv: np.ndarray, tri_uv: np.ndarray,
                  size: int = 256, region: np.ndarray | None = None) -> UVGrid:
    """The dense UV-grid mesh of a template (step 1 of the module docstring).

    Args:
        vertices: ``[n, 3]`` the template (sets the seam test's 3-D lengths and the orientation).
        triangles: ``[t, 3] int``; uv: ``[n_uv, 2]`` in [0, 1] (v up); tri_uv: ``[t, 3] int``.
        size: grid side in texels.
        region: ``[n] bool`` vertices of the area to sample (a triangle is sampled when all its
            corners are in it); ``None`` samples every triangle.
    """
    import scipy.sparse as sp

    if not isinstance(size, (int, np.integer)) or not 8 <= size <= 4096:
        raise UVGridError(f"UV grid size must be an integer in [8, 4096], got {size!r}")
    v = np.asarray(vertices, np.float64)
    tri = np.asarray(triangles, np.int64)
    keep = np.ones(len(tri), bool) if region is None else np.asarray(region, bool)[tri].all(1)
    tex = np.asarray(uv, np.float64)[np.asarray(tri_uv, np.int64)]  # [t, 3, 2]
    tex = np.stack([tex[..., 0] * size, (1.0 - tex[..., 1]) * size], -1)
    idx = np.nonzero(keep)[0]
    t_local, cell, bary = _uv_triangle_coverage(tex[idx], int(size))
    if len(cell) < 3:
        raise UVGridError(f"no face triangle covers a texel centre of a {size}x{size} UV grid")
    t_of = idx[t_local]
    m = len(cell)
    matrix = sp.csr_matrix((bary.ravel(), tri[t_of].ravel(), np.arange(0, 3 * m + 1, 3)), shape=(m, len(v)))
    dense = np.asarray(matrix @ v)
    grid = np.full((size, size), -1, np.int64)
    grid[cell[:, 0], cell[:, 1]] = np.arange(m)
    a, b, c, d = grid[:-1, :-1], grid[:-1, 1:], grid[1:, :-1], grid[1:, 1:]  # quad: a b / c d
    quads = np.stack([a.ravel(), b.ravel(), c.ravel(), d.ravel()], 1)
    faces = _triangulate_quads(quads[(quads >= 0).sum(1) >= 3], dense)
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 3, 2), axis=2)  # [f, 3, 2]
    lengths = np.linalg.norm(dense[edges[..., 0]] - dense[edges[..., 1]], axis=2)  # [f, 3]
    faces = faces[(lengths <= MAX_EDGE_FACTOR * np.median(lengths)).all(1)]  # seams and holes
    used = np.unique(faces)  # texels left without a triangle are dropped
    remap = np.full(m, -1, np.int64)
    remap[used] = np.arange(len(used))
    faces, t_of, cell, bary, m = remap[faces], t_of[used], cell[used], bary[used], len(used)
    matrix, dense = matrix[used], dense[used]
    # orient like the template: the dense face normal against the template normal at its corners
    tn = vertex_normals(v, tri, dtype=np.float64)
    ref = np.asarray(matrix @ tn)[faces].sum(1)
    fn = np.cross(dense[faces[:, 1]] - dense[faces[:, 0]], dense[faces[:, 2]] - dense[faces[:, 0]])
    flip = np.einsum("ij,ij->i", fn, ref) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    edges, _ = mesh_edges(faces)
    rows = np.arange(len(edges))
    incidence = sp.csr_matrix((np.r_[np.ones(len(edges)), -np.ones(len(edges))], (np.r_[rows, rows], edges.T.ravel())),
                              shape=(len(edges), m))  # [e, m]: d_i - d_j per edge
    laplacian = (incidence.T @ incidence).tocsr()
    return UVGrid(size=int(size), texel=cell.astype(np.int32), triangle=t_of.astype(np.int64), bary=bary,
                  triangles=faces, matrix=matrix, edges=edges, laplacian=laplacian)


@dataclass(frozen=True)
class DetailConfig:
    """Options of :func:`refine_detail`.

    Attributes:
        rounds: match-and-solve rounds.
        smoothness: membrane weight per edge against one matched vertex (larger: smoother).
        max_height_mm: a match farther than this along the normal is rejected.
        max_tangential: a match farther than this many grid spacings across the normal is
            rejected (the scan has no surface there: a hole, or past its border).
        max_normal_deg: a match whose scan normal differs more than this is rejected.
    """

    rounds: int = 2
    smoothness: float = 0.5
    max_height_mm: float = 3.0
    max_tangential: float = 1.5
    max_normal_deg: float = 60.0

    def __post_init__(self) -> None:
        if self.rounds < 1:
            raise ValueError(f"detail rounds must be at least 1, got {self.rounds}")
        for name in ("smoothness", "max_height_mm", "max_tangential", "max_normal_deg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"detail {name.replace('_', '-')} must be positive, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class DetailResult:
    """What :func:`refine_detail` found.

    Attributes:
        vertices: ``[m, 3] float64`` the dense registration (cm).
        displacement_mm: ``[m] float64`` its offset along the up-sampled surface's normals.
        matched: ``[m] bool`` dense vertices matched to the scan in the last round.
    """

    vertices: np.ndarray
    displacement_mm: np.ndarray
    matched: np.ndarray


def refine_detail(grid: UVGrid, registered: np.ndarray, points: np.ndarray, normals: np.ndarray,
                  config: DetailConfig = DetailConfig()) -> DetailResult:
    """Step 2 of the module docstring: the up-sampled ``registered [n, 3]`` (template topology,
    cm) moved along its normals onto the scan ``points [k, 3]`` with unit ``normals [k, 3]``."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla
    from scipy.spatial import cKDTree

    base = grid.upsample(registered)
    normal = vertex_normals(base, grid.triangles, dtype=np.float64)
    m = len(base)
    spacing = grid.spacing(base)
    tree = cKDTree(np.asarray(points, np.float64))
    pts, nrm = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    d = np.zeros(m)
    cos_max = np.cos(np.radians(config.max_normal_deg))
    matched = np.zeros(m, bool)
    for _ in range(config.rounds):
        cur = base + d[:, None] * normal
        _, j = tree.query(cur)
        diff = pts[j] - cur
        ns = nrm[j]
        along = np.einsum("ij,ij->i", normal, ns)
        with np.errstate(divide="ignore", invalid="ignore"):
            h = np.einsum("ij,ij->i", diff, ns) / along  # along our normal to the scan's tangent plane
        tangential = np.linalg.norm(diff - np.einsum("ij,ij->i", diff, normal)[:, None] * normal, axis=1)
        matched = ((along >= cos_max) & np.isfinite(h) & (np.abs(d + h) * 10.0 <= config.max_height_mm)
                   & (tangential <= config.max_tangential * spacing))
        target = np.where(matched, d + h, 0.0)
        system = (sp.diags(matched + 1e-6) + config.smoothness * grid.laplacian).tocsr()
        d, _ = spla.cg(system, matched * target, x0=d, rtol=CG_TOLERANCE, maxiter=CG_ITERATIONS,
                       M=sp.diags(1.0 / system.diagonal()))
    return DetailResult(vertices=grid.displace(registered, 10.0 * d), displacement_mm=10.0 * d, matched=matched)
