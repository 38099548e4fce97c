"""The occluding-contour term of the joint identity fit (issue 18; docs/multi_view.md), in numpy.

The landmarks pin fixed surface points; the outline of a face (jaw line, cheeks, nose profile)
is made by whichever vertices are edge-on to the camera, and those change with the pose. Per view:

1. :meth:`ContourTerm.match` (every few steps): the face-region vertices on the model's outer
   silhouette under the current parameters (visible, normal within ``max_cos`` of perpendicular
   to the ray, no mesh :data:`OUTER_PIXELS` outwards: the far cheek and jaw of a turned face
   against the background, not the inner folds), each matched to the nearest image edge (Canny on the crop) along its projected normal
   within ``search`` pixels; the matched vertices, their targets and 2-D normals are held until
   the next match (the term is then a smooth function of the parameters);
2. :meth:`ContourTerm.value_and_grad`: ``L = w * mean_i ((uv_i - t_i) . n_i)^2`` (crop pixels,
   point to the edge's line, so a vertex may slide along the outline) and its gradients with
   respect to ``shape``, ``exp`` and ``pose``, from the bundle's basis columns of the matched
   vertices (no graph; checked against finite differences in tests/runtime/test_contour.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera import euler_derivatives, euler_to_matrix, model_to_screen
from .detect import FACE_OVAL
from .fitting import Fitter, PhotoView
from .raster import rasterize
from .render import vertex_normals


@dataclass(frozen=True)
class ContourMatch:
    """The silhouette vertices of one view matched to image edges.

    Attributes:
        vertices: ``[m] int64`` vertex indices; targets: ``[m, 2] float32`` their edge points
            (crop pixels, continuous); normals: ``[m, 2] float32`` unit 2-D outward normals.
    """

    vertices: np.ndarray
    targets: np.ndarray
    normals: np.ndarray


OUTER_PIXELS = 3  # a silhouette vertex is on the outer outline when the mesh is absent this far outwards
HOLE_RINGS = 3  # vertex rings around the mesh's holes (eyes, mouth) left out of the face region


def near_holes(triangles: np.ndarray, n_vertices: int, rings: int) -> np.ndarray:
    """``[n] bool``: the vertices within ``rings`` edges of a mesh boundary (an edge of one
    triangle only: the rims of the eye and mouth holes, the neck), whose edge-on normals are the
    holes' rims and not the face's outline."""
    tri = np.asarray(triangles, np.int64)
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    near = np.zeros(n_vertices, bool)
    near[unique[counts == 1].ravel()] = True
    for _ in range(rings):
        near[edges[near[edges].any(1)].ravel()] = True
    return near


def outside_mesh(tri_id: np.ndarray) -> np.ndarray:
    """``[H, W] bool``: the pixels of a raster (``tri_id`` -1 where empty) that the mesh leaves
    empty and that connect to the image border (the background, not the eye and mouth holes)."""
    count, labels = cv2.connectedComponents((tri_id < 0).astype(np.uint8), connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    return np.isin(labels, border[border > 0])


class ContourTerm:
    """The contour term over a bundle's face region (see the module docstring).

    Args:
        fitter: its model, bundle arrays and landmark embedding.
        max_cos: a vertex is on the silhouette when ``|cos(normal, ray)| <= max_cos``.
        search: pixels searched for an edge on each side of a silhouette vertex, along its normal.
        grow: the face region is the mean face's vertices whose frontal (x, y) lie inside the
            face-oval landmarks' outline scaled by ``1 + grow`` (no ears, neck or scalp), in
            front, and not within :data:`HOLE_RINGS` edges of a hole (:func:`near_holes`).
    """

    def __init__(self, fitter: Fitter, max_cos: float = 0.12, search: int = 6, grow: float = 0.05):
        self.fitter, self.max_cos, self.search = fitter, float(max_cos), int(search)
        a = fitter.bundle.array
        self.mean = np.asarray(a("mean_shape"), np.float64).reshape(-1, 3)
        self.shape_std, self.exp_std = np.asarray(a("shape_std"), np.float64), np.asarray(a("exp_std"), np.float64)
        self.shape_basis, self.exp_basis = a("shape_basis"), a("exp_basis")
        oval = (self.mean[fitter.lm_vertices[list(FACE_OVAL)]] * fitter.lm_bary[list(FACE_OVAL), :, None]).sum(1)
        centre = oval[:, :2].mean(0)
        hull = ((oval[:, :2] - centre) * (1 + grow) + centre).astype(np.float32)
        inside = [cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0 for x, y in self.mean[:, :2]]
        front = self.mean[:, 2] > np.percentile(oval[:, 2], 5) - 1.0
        self.region = np.flatnonzero(np.asarray(inside) & front & ~near_holes(fitter.model.triangles, len(self.mean),
                                                                               rings=HOLE_RINGS))

    def _columns(self, basis, vertices: np.ndarray) -> np.ndarray:
        """``[k, m, 3] float64`` the basis columns of ``vertices``."""
        cols = (3 * vertices[:, None] + np.arange(3)).reshape(-1)
        return np.asarray(basis[:, cols], np.float64).reshape(basis.shape[0], len(vertices), 3)

    def points(self, vertices: np.ndarray, shape: np.ndarray, exp: np.ndarray) -> np.ndarray:
        """``[m, 3] float64`` the model-frame positions of ``vertices`` (the base model)."""
        return (self.mean[vertices] + np.einsum("k,kmc->mc", shape * self.shape_std, self._columns(self.shape_basis, vertices))
                + np.einsum("k,kmc->mc", exp * self.exp_std, self._columns(self.exp_basis, vertices)))

    def match(self, view: PhotoView, shape: np.ndarray, exp: np.ndarray, pose: np.ndarray) -> ContourMatch:
        """The :class:`ContourMatch` of ``view`` under the parameters (every silhouette vertex of the
        face region with an edge within ``search`` pixels; none may be found)."""
        model = self.fitter.model
        verts = model.evaluate(shape, exp).vertices
        size = view.crop.rgb.shape[0]
        screen = model_to_screen(verts, pose, view.camera)
        raster = rasterize(screen, model.triangles, size, size, impl=self.fitter.config.impl)
        r = euler_to_matrix(pose[:3])
        cam = verts.astype(np.float64) @ r.T + np.asarray(pose[3:], np.float64)
        normals = vertex_normals(cam, model.triangles).astype(np.float64)[self.region]
        cam = cam[self.region]
        ray = -cam / np.linalg.norm(cam, axis=1, keepdims=True)
        cos = (normals * ray).sum(1)
        uv = screen[self.region, :2].astype(np.float64)
        col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inside = (col >= 0) & (col < size) & (row >= 0) & (row < size)
        seen = np.zeros(len(uv), bool)
        depth = screen[self.region, 2]
        seen[inside] = depth[inside] <= raster.depth[row[inside], col[inside]] * 1.01 + 0.05
        sil = np.flatnonzero((np.abs(cos) <= self.max_cos) & seen)
        n2 = np.stack([normals[sil, 0], -normals[sil, 1]], 1)  # screen v points down
        n2 /= np.linalg.norm(n2, axis=1, keepdims=True) + 1e-12
        # the outer outline only: the mesh leaves nothing behind it, a few pixels outwards
        out = np.floor(uv[sil] + OUTER_PIXELS * n2).astype(int)
        ok = (out >= 0).all(1) & (out < size).all(1)
        outer = np.zeros(len(sil), bool)
        outer[ok] = outside_mesh(raster.tri_id)[out[ok, 1], out[ok, 0]]
        sil, n2 = sil[outer], n2[outer]
        grey = cv2.GaussianBlur((view.crop.rgb.mean(2) * 255).astype(np.uint8), (3, 3), 0)
        edges = cv2.Canny(grey, 30, 90) > 0
        steps = np.concatenate([[0], np.ravel([[s, -s] for s in range(1, self.search + 1)])])  # nearest first
        keep, targets = [], []
        for i, (p, n) in enumerate(zip(uv[sil], n2)):
            for s in steps:
                q = p + s * n
                c, rr = int(np.floor(q[0])), int(np.floor(q[1]))
                if 0 <= c < size and 0 <= rr < size and edges[rr, c] and view.crop.valid[rr, c]:
                    keep.append(i)
                    targets.append((c + 0.5, rr + 0.5))
                    break
        keep = np.asarray(keep, int)
        return ContourMatch(vertices=self.region[sil[keep]].astype(np.int64),
                            targets=np.asarray(targets, np.float32).reshape(-1, 2),
                            normals=n2[keep].astype(np.float32).reshape(-1, 2))

    def value_and_grad(self, match: ContourMatch, shape: np.ndarray, exp: np.ndarray, pose: np.ndarray,
                       camera: np.ndarray, weight: float) -> tuple[float, dict[str, np.ndarray]]:
        """``weight * mean_i ((uv_i - t_i) . n_i)^2`` of ``match`` and its gradients (``shape``,
        ``exp``, ``pose``; float32, shaped like them); 0 and zero gradients when nothing matched."""
        zero = {"shape": np.zeros_like(shape, np.float32), "exp": np.zeros_like(exp, np.float32),
                "pose": np.zeros(6, np.float32)}
        m = len(match.vertices)
        if m == 0 or weight == 0:
            return 0.0, zero
        v = self.points(match.vertices, np.asarray(shape, np.float64), np.asarray(exp, np.float64))
        angles, t = np.asarray(pose[:3], np.float64), np.asarray(pose[3:], np.float64)
        r = euler_to_matrix(angles)
        x = v @ r.T + t
        f, cx, cy = (float(c) for c in camera)
        d = -x[:, 2]
        uv = np.stack([cx + f * x[:, 0] / d, cy - f * x[:, 1] / d], 1)
        n = match.normals.astype(np.float64)
        e = ((uv - match.targets) * n).sum(1)
        loss = weight * float((e * e).mean())
        g_uv = (2 * weight / m) * e[:, None] * n  # [m, 2]
        g_x = np.stack([g_uv[:, 0] * f / d, -g_uv[:, 1] * f / d,
                        (g_uv[:, 0] * f * x[:, 0] - g_uv[:, 1] * f * x[:, 1]) / d ** 2], 1)
        g_v = g_x @ r  # d/dv of x = R v + t
        g_shape = np.einsum("mc,kmc->k", g_v, self._columns(self.shape_basis, match.vertices)) * self.shape_std
        g_exp = np.einsum("mc,kmc->k", g_v, self._columns(self.exp_basis, match.vertices)) * self.exp_std
        g_angles = [float((g_x * (v @ dr.T)).sum()) for dr in euler_derivatives(angles)]
        g_pose = np.concatenate([g_angles, g_x.sum(0)])
        return loss, {"shape": g_shape.astype(np.float32), "exp": g_exp.astype(np.float32),
                      "pose": g_pose.astype(np.float32)}


__all__ = ["HOLE_RINGS", "OUTER_PIXELS", "ContourMatch", "ContourTerm", "near_holes", "outside_mesh"]
