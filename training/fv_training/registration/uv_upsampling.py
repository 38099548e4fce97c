"""Up-sampling in UV (paper §4.1): the template resampled on a regular UV grid, and the
registration's last stage on that dense mesh, which brings a detailed scan's fine geometry into
UV as a displacement map.

1. :func:`build_uv_grid`: every texel centre of an ``R x R`` grid over the template's UV layout
   that falls in a face-area triangle becomes a dense vertex, a fixed barycentric combination of
   the template's vertices (so the dense mesh follows any template-topology mesh through one
   sparse matrix, :meth:`UVGrid.upsample`). The texels and their triangulation are the runtime's
   UV layout (:mod:`fv_runtime.uv_maps`, the one implementation the detail model's UV maps use too).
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
from fv_runtime.uv_maps import UVMapError, build_uv_layout

from .mesh_tools import mesh_edges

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


def build_uv_grid(vertices: np.ndarray, triangles: np.ndarray, uv: np.ndarray, tri_uv: np.ndarray,
                  size: int = 256, region: np.ndarray | None = None) -> UVGrid:
    """The dense UV-grid mesh of a template (step 1 of the module docstring): the runtime's
    :func:`~fv_runtime.uv_maps.build_uv_layout` with the sparse matrices of the registration.

    Args:
        vertices: ``[n, 3]`` the template (sets the seam test's 3-D lengths and the orientation).
        triangles: ``[t, 3] int``; uv: ``[n_uv, 2]`` in [0, 1] (v up); tri_uv: ``[t, 3] int``.
        size: grid side in texels.
        region: ``[n] bool`` vertices of the area to sample (a triangle is sampled when all its
            corners are in it); ``None`` samples every triangle.
    """
    import scipy.sparse as sp

    try:
        layout = build_uv_layout(vertices, triangles, uv, tri_uv, size, region)
    except UVMapError as exc:
        raise UVGridError(str(exc)) from None
    m = layout.n_texels
    matrix = sp.csr_matrix((layout.bary.ravel(), layout.corners.ravel(), np.arange(0, 3 * m + 1, 3)),
                           shape=(m, len(vertices)))
    edges, _ = mesh_edges(layout.triangles)
    rows = np.arange(len(edges))
    incidence = sp.csr_matrix((np.r_[np.ones(len(edges)), -np.ones(len(edges))], (np.r_[rows, rows], edges.T.ravel())),
                              shape=(len(edges), m))  # [e, m]: d_i - d_j per edge
    laplacian = (incidence.T @ incidence).tocsr()
    return UVGrid(size=layout.size, texel=layout.texel, triangle=layout.triangle, bary=layout.bary,
                  triangles=layout.triangles, matrix=matrix, edges=edges, laplacian=laplacian)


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
