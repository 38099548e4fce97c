"""Loading the ICT FaceKit Light prior, restricted to its face area.

The prior (MIT licence, USC ICT) lives in a directory with ``neutral.obj``,
``ict_face_model.npz``, ``vertex_indices.json`` and ``LICENSE``. Units are centimetres.
The face area is vertices ``0..9408`` and polygons ``0..9229`` of the full head; the
quads there are split into triangles, and the topology (vertex order, UVs, the 68
Multi-PIE landmark vertices) is kept as it is.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FACE_VERTEX_COUNT = 9409
FACE_POLYGON_COUNT = 9230
PRIOR_FILES = ("neutral.obj", "ict_face_model.npz", "vertex_indices.json", "LICENSE")


class PriorError(ValueError):
    """The prior directory is missing a file or holds data of an unexpected layout."""


@dataclass(frozen=True)
class FacePrior:
    """The face-area part of the ICT prior.

    Attributes:
        neutral: ``[n, 3] float32`` neutral face, centimetres.
        triangles: ``[t, 3] int32`` vertex indices, counter-clockwise seen from the front.
        uv: ``[n_uv, 2] float32`` texture coordinates (OBJ convention: v points up).
        tri_uv: ``[t, 3] int32`` indices into ``uv`` per triangle corner.
        landmarks: ``[68] int32`` vertex index of each Multi-PIE landmark.
        id_deltas: ``[n_id, n, 3] float32`` identity modes scaled by their standard deviation.
        exp_deltas: ``[n_exp, n, 3] float32`` expression blendshape offsets.
        exp_names: ``n_exp`` blendshape names.
        licence: the text of the prior's LICENSE file.
    """

    neutral: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray
    tri_uv: np.ndarray
    landmarks: np.ndarray
    id_deltas: np.ndarray
    exp_deltas: np.ndarray
    exp_names: tuple[str, ...]
    licence: str

    @property
    def n_vertices(self) -> int:
        return int(self.neutral.shape[0])

    def vertex_uv(self) -> np.ndarray:
        """One UV per vertex (the first corner that uses it): ``[n, 2] float32``."""
        out = np.zeros((self.n_vertices, 2), np.float32)
        seen = np.zeros(self.n_vertices, bool)
        v = self.triangles.reshape(-1)[::-1]
        t = self.tri_uv.reshape(-1)[::-1]
        out[v] = self.uv[t]  # the last write wins, so reversed order keeps the first corner
        seen[v] = True
        if not seen.all():
            raise PriorError(f"{int((~seen).sum())} face vertices are used by no triangle")
        return out


def read_obj_polygons(path: Path) -> tuple[np.ndarray, np.ndarray, list[list[int]], list[list[int]]]:
    """Parse an OBJ file into vertices ``[n,3]``, UVs ``[n_uv,2]`` and 0-based polygons.

    Returns ``(vertices, uvs, polygons, polygon_uvs)``; every polygon must carry UV indices.
    """
    verts, uvs, polys, poly_uvs = [], [], [], []
    with open(path, encoding="utf-8") as fh:
        for line_no, line in enumerate(fh, 1):
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
            elif parts[0] == "vt":
                uvs.append([float(x) for x in parts[1:3]])
            elif parts[0] == "f":
                corners = [p.split("/") for p in parts[1:]]
                if any(len(c) < 2 or not c[1] for c in corners):
                    raise PriorError(f"{path}:{line_no}: polygon without texture coordinates")
                polys.append([int(c[0]) - 1 for c in corners])
                poly_uvs.append([int(c[1]) - 1 for c in corners])
    return np.asarray(verts, np.float32), np.asarray(uvs, np.float32), polys, poly_uvs


def polygons_to_triangles(polys: list[list[int]]) -> np.ndarray:
    """Fan-split polygons into triangles: ``[t, 3] int32`` (a quad abcd gives abc, acd)."""
    tris = [[p[0], p[i], p[i + 1]] for p in polys for i in range(1, len(p) - 1)]
    return np.asarray(tris, np.int32).reshape(-1, 3)


def load_face_prior(
    prior_dir: Path | str, n_vertices: int = FACE_VERTEX_COUNT, n_polygons: int = FACE_POLYGON_COUNT
) -> FacePrior:
    """Load the face area of the ICT prior from ``prior_dir`` (see the module docstring).

    ``n_vertices`` and ``n_polygons`` delimit the face area (the first vertices and polygons of
    the file); their defaults are those of ICT FaceKit.
    """
    prior_dir = Path(prior_dir)
    missing = [f for f in PRIOR_FILES if not (prior_dir / f).is_file()]
    if missing:
        raise PriorError(f"prior directory {prior_dir} lacks {', '.join(missing)}")
    verts, uvs, polys, poly_uvs = read_obj_polygons(prior_dir / "neutral.obj")
    if len(polys) < n_polygons or len(verts) < n_vertices:
        raise PriorError(f"{prior_dir / 'neutral.obj'} has too few polygons or vertices for the ICT layout")
    face_polys = polys[:n_polygons]
    if max(max(p) for p in face_polys) >= n_vertices:
        raise PriorError("face polygons refer to vertices outside the face area")
    triangles = polygons_to_triangles(face_polys)
    tri_uv_full = polygons_to_triangles(poly_uvs[:n_polygons])
    used_uv, tri_uv = np.unique(tri_uv_full, return_inverse=True)
    with np.load(prior_dir / "ict_face_model.npz") as npz:
        neutral = npz["neutral"][:n_vertices].astype(np.float32)
        id_deltas = npz["id_deltas"][:, :n_vertices].astype(np.float32)
        exp_deltas = npz["exp_deltas"][:, :n_vertices].astype(np.float32)
        exp_names = tuple(str(n) for n in npz["exp_names"])
    if np.abs(neutral - verts[:n_vertices]).max() > 1e-3:
        raise PriorError("neutral.obj and ict_face_model.npz disagree on the neutral face")
    indices = json.loads((prior_dir / "vertex_indices.json").read_text(encoding="utf-8"))
    landmarks = np.asarray(indices["idx_to_landmark_verts"], np.int32)
    if landmarks.shape != (68,) or landmarks.max() >= n_vertices:
        raise PriorError("vertex_indices.json: expected 68 landmark vertices inside the face area")
    return FacePrior(
        neutral=neutral,
        triangles=triangles,
        uv=uvs[used_uv].astype(np.float32),
        tri_uv=tri_uv.reshape(-1, 3).astype(np.int32),
        landmarks=landmarks,
        id_deltas=id_deltas,
        exp_deltas=exp_deltas,
        exp_names=exp_names,
        licence=(prior_dir / "LICENSE").read_text(encoding="utf-8"),
    )
