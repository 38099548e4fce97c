"""UV maps of the base model's topology (paper §4.2): a mesh unwrapped onto an ``R x R`` texel
grid through the bundle's UVs, the way back (a mesh whose vertices are the texels inside the UV
mask), and the normal map of a geometry map.

Texel (row r, column c) of an ``R x R`` map has its centre at ``u = (c + 0.5) / R``,
``v = 1 - (r + 0.5) / R`` (row 0 at the top, v up as in OBJ: docs/design.md §6). A texel belongs
to the UV mask when its centre lies in a UV triangle (the first one where UVs overlap); its value
is the barycentric mix of that triangle's corner values. The texels of the mask are the vertices
of the *UV-grid mesh* (:class:`UVLayout`): neighbouring texels are joined by the grid's quads, each
split along its shorter 3-D diagonal, except across UV seams and holes (an edge much longer in 3-D
than the grid spacing), and wound like the source mesh. The registration's up-sampling in UV
(``fv_training.registration.uv_upsampling``) builds on the same layout.

Normal maps (:func:`normal_map`) are the cross product of the geometry map's central differences
along the rows and columns, oriented like the mesh's normals (outwards for counter-clockwise
triangles), unit length, zero outside the mask. The torch version the detail model's training
and graphs use is ``fv_export.uv_ops.normal_map``; a test ties the two.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .contract import Names

#: a UV-grid edge longer than this many grid spacings (in 3-D) crosses a seam or a hole.
MAX_EDGE_FACTOR = 3.0
MIN_SIZE, MAX_SIZE = 8, 4096
#: added to the squared length of a normal-map cross product before normalising (model units^4:
#: negligible against a centimetre face's texels, and it keeps the torch version's gradient finite
#: where a texel has neighbours along one axis only)
NORMAL_EPS = 1e-12


class UVMapError(ValueError):
    """A UV layout cannot be built (bad size, or no triangle covers a texel centre)."""


@dataclass(frozen=True, eq=False)
class UVLayout:
    """The texels of an ``R x R`` grid inside a mesh's UV layout, and the mesh they make.

    Attributes:
        size: the grid side ``R``.
        texel: ``[m, 2] int32`` ``(row, column)`` of each texel in the mask (a UV-grid vertex).
        triangle: ``[m] int64`` the source triangle each texel lies in.
        bary: ``[m, 3] float64`` its barycentric coordinates there (sum 1, non-negative).
        corners: ``[m, 3] int64`` that triangle's vertex indices.
        triangles: ``[f, 3] int64`` the UV-grid mesh's triangles (indices into ``texel``), wound
            like the source mesh.
    """

    size: int
    texel: np.ndarray
    triangle: np.ndarray
    bary: np.ndarray
    corners: np.ndarray
    triangles: np.ndarray

    @property
    def n_texels(self) -> int:
        return len(self.texel)

    @property
    def mask(self) -> np.ndarray:
        """``[R, R] bool``: the texels of the layout."""
        out = np.zeros((self.size, self.size), bool)
        out[self.texel[:, 0], self.texel[:, 1]] = True
        return out

    def uv(self) -> np.ndarray:
        """``[m, 2] float64`` the texels' texture coordinates (their centres, v up)."""
        return np.stack([(self.texel[:, 1] + 0.5) / self.size, 1.0 - (self.texel[:, 0] + 0.5) / self.size], 1)

    def sample(self, values: np.ndarray) -> np.ndarray:
        """Per-vertex ``values [n, c]`` of a mesh of the source topology at the texels:
        ``[m, c] float64``."""
        v = np.asarray(values, np.float64)
        return np.einsum("mk,mkc->mc", self.bary, v[self.corners])

    def to_map(self, texel_values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Per-texel ``texel_values [m]`` or ``[m, c]`` -> an ``[R, R]`` or ``[R, R, c]`` map,
        ``fill`` outside the mask."""
        values = np.asarray(texel_values)
        out = np.full((self.size, self.size) + values.shape[1:], fill, np.result_type(values.dtype, np.float32))
        out[self.texel[:, 0], self.texel[:, 1]] = values
        return out

    def from_map(self, image: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`to_map`: an ``[R, R, ...]`` map's values at the texels, ``[m, ...]``."""
        return np.asarray(image)[self.texel[:, 0], self.texel[:, 1]]

    def unwrap(self, values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Per-vertex ``values [n, c]`` unwrapped into an ``[R, R, c] float32`` map (positions:
        the geometry map; colours: the texture map)."""
        return self.to_map(self.sample(values), fill).astype(np.float32)


def texel_coverage(uv_tri: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Texel centres inside UV triangles ``uv_tri [t, 3, 2]`` (in texel units: x = u R,
    y = (1 - v) R).

    Returns (``[k] int64`` triangle, ``[k, 2] int64`` (row, column), ``[k, 3] float64``
    barycentrics); a texel covered by several triangles (UV overlaps) keeps the lowest-numbered
    one. Vectorised over triangles and the texels of their bounding boxes, in groups of similar
    box size."""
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


def triangulate_quads(quads: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Triangles ``[f, 3] int64`` of grid quads ``[q, 4]`` (corners ``a b / c d``, -1 missing, at
    least three present) over ``points [m, 3]``: full quads split along the shorter diagonal,
    three-corner quads one triangle; consistently wound in the grid."""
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


def build_uv_layout(vertices: np.ndarray, triangles: np.ndarray, uv: np.ndarray, tri_uv: np.ndarray,
                    size: int = 256, region: np.ndarray | None = None) -> UVLayout:
    """The :class:`UVLayout` of a mesh (see the module docstring).

    Args:
        vertices: ``[n, 3]`` a mesh of the topology (sets the seam test's 3-D lengths, the
            diagonals and the winding; the mean face).
        triangles: ``[t, 3] int``; uv: ``[n_uv, 2]`` in [0, 1] (v up); tri_uv: ``[t, 3] int``.
        size: grid side ``R`` in texels, in [8, 4096].
        region: ``[n] bool`` vertices of the area to sample (a triangle is sampled when all its
            corners are in it); ``None`` samples every triangle.

    Raises:
        UVMapError: a bad size, or no triangle covers a texel centre.
    """
    from .render import vertex_normals

    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not MIN_SIZE <= size <= MAX_SIZE:
        raise UVMapError(f"UV map size must be an integer in [{MIN_SIZE}, {MAX_SIZE}], got {size!r}")
    size = int(size)
    v = np.asarray(vertices, np.float64)
    tri = np.asarray(triangles, np.int64)
    keep = np.ones(len(tri), bool) if region is None else np.asarray(region, bool)[tri].all(1)
    tex = np.asarray(uv, np.float64)[np.asarray(tri_uv, np.int64)]  # [t, 3, 2]
    tex = np.stack([tex[..., 0] * size, (1.0 - tex[..., 1]) * size], -1)
    idx = np.nonzero(keep)[0]
    t_local, cell, bary = texel_coverage(tex[idx], size)
    if len(cell) < 3:
        raise UVMapError(f"no triangle covers a texel centre of a {size}x{size} UV grid")
    t_of = idx[t_local]
    m = len(cell)
    dense = np.einsum("mk,mkc->mc", bary, v[tri[t_of]])
    grid = np.full((size, size), -1, np.int64)
    grid[cell[:, 0], cell[:, 1]] = np.arange(m)
    a, b, c, d = grid[:-1, :-1], grid[:-1, 1:], grid[1:, :-1], grid[1:, 1:]  # quad: a b / c d
    quads = np.stack([a.ravel(), b.ravel(), c.ravel(), d.ravel()], 1)
    faces = triangulate_quads(quads[(quads >= 0).sum(1) >= 3], dense)
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 3, 2), axis=2)  # [f, 3, 2]
    lengths = np.linalg.norm(dense[edges[..., 0]] - dense[edges[..., 1]], axis=2)  # [f, 3]
    faces = faces[(lengths <= MAX_EDGE_FACTOR * np.median(lengths)).all(1)]  # seams and holes
    used = np.unique(faces)  # texels left without a triangle are dropped
    remap = np.full(m, -1, np.int64)
    remap[used] = np.arange(len(used))
    faces, t_of, cell, bary = remap[faces], t_of[used], cell[used], bary[used]
    dense = dense[used]
    # wind like the source: the dense face normal against the source normals at its corners
    tn = vertex_normals(v, tri, dtype=np.float64)
    ref = np.einsum("mk,mkc->mc", bary, tn[tri[t_of]])[faces].sum(1)
    fn = np.cross(dense[faces[:, 1]] - dense[faces[:, 0]], dense[faces[:, 2]] - dense[faces[:, 0]])
    flip = np.einsum("ij,ij->i", fn, ref) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return UVLayout(size=size, texel=cell.astype(np.int32), triangle=t_of.astype(np.int64), bary=bary,
                    corners=tri[t_of], triangles=faces)


def bundle_layout(bundle, resolution: int) -> UVLayout:
    """The :class:`UVLayout` of a bundle's topology (``bundle.array``: mean shape, triangles, UVs)
    at ``resolution``, on its mean face: the layout of its detail model's maps."""
    a = bundle.array
    return build_uv_layout(a(Names.MEAN_SHAPE), a(Names.TRIANGLES), a(Names.UV), a(Names.TRI_UV), resolution)


def dilate_into(colour: np.ndarray, covered: np.ndarray, pixels: int) -> np.ndarray:
    """Fill uncovered texels of ``colour [S, S, 3] float32`` from covered neighbours, one ring
    per step for ``pixels`` steps; what is still empty gets the mean covered colour."""
    filled = covered.copy()
    out = np.where(covered[..., None], colour, 0.0).astype(np.float32)
    for _ in range(pixels):
        num = cv2.boxFilter(out, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        den = cv2.boxFilter(filled.astype(np.float32), -1, (3, 3), normalize=False,
                            borderType=cv2.BORDER_CONSTANT)
        new = ~filled & (den > 0.5)
        if not new.any():
            break
        out[new] = num[new] / den[new][:, None]
        filled |= new
    if covered.any():
        out[~filled] = colour[covered].mean(axis=0)
    return out


def normal_map(geometry: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Unit normals ``[R, R, 3] float32`` of a geometry map ``[R, R, 3]`` (positions per texel,
    model frame), from central differences inside ``mask [R, R] bool`` (one-sided at its border,
    zero where a texel has no neighbour in the mask along an axis):
    ``n = c / sqrt(|c|^2 + NORMAL_EPS)`` with ``c = d/dcolumn x -d/drow``, outwards for a layout
    with v up and counter-clockwise triangles. Zero outside the mask."""
    g = np.asarray(geometry, np.float64)
    m = np.asarray(mask, bool)
    du = _central_difference(g, m, axis=1)  # along columns: +u
    dv = -_central_difference(g, m, axis=0)  # along rows: -v (row 0 is v = 1)
    n = np.cross(du, dv)
    out = n / np.sqrt((n * n).sum(-1, keepdims=True) + NORMAL_EPS)
    return np.where(m[..., None], out, 0.0).astype(np.float32)


def _central_difference(g: np.ndarray, m: np.ndarray, axis: int) -> np.ndarray:
    """``(g[+1] - g[-1]) / 2`` along ``axis`` where both neighbours are in the mask, one-sided
    where only one is, zero where neither is."""
    fwd, bwd = _shifted(g, axis, +1), _shifted(g, axis, -1)
    has_f, has_b = _shifted_mask(m, axis, +1), _shifted_mask(m, axis, -1)
    both = (has_f & has_b)[..., None]
    only_f, only_b = (has_f & ~has_b)[..., None], (has_b & ~has_f)[..., None]
    return np.where(both, (fwd - bwd) / 2, 0.0) + np.where(only_f, fwd - g, 0.0) + np.where(only_b, g - bwd, 0.0)


def _shifted(a: np.ndarray, axis: int, step: int) -> np.ndarray:
    """``a`` moved so that entry ``i`` holds ``a[i + step]`` along ``axis`` (zeros past the edge)."""
    out = np.zeros_like(a)
    src = [slice(None)] * a.ndim
    dst = [slice(None)] * a.ndim
    src[axis] = slice(step, None) if step > 0 else slice(None, step)
    dst[axis] = slice(None, -step) if step > 0 else slice(-step, None)
    out[tuple(dst)] = a[tuple(src)]
    return out


def _shifted_mask(m: np.ndarray, axis: int, step: int) -> np.ndarray:
    """Whether entry ``i + step`` along ``axis`` is in the mask (and so is ``i``)."""
    return _shifted(m, axis, step) & m
