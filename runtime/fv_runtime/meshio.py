"""Mesh output: Wavefront OBJ with texture coordinates and per-vertex colours.

Per-vertex colours use the common ``v x y z r g b`` extension that Blender (4.x), MeshLab and
trimesh read. Faces are written as ``f v/vt v/vt v/vt`` with 1-based indices.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .atomic import write_text_atomic


def _write_rows(buf: io.StringIO, rows: np.ndarray, fmt: str) -> None:
    """Write one ``fmt % row`` line per row of ``rows [k, c]``: what ``np.savetxt`` writes, in one
    formatting call (several times faster for large meshes)."""
    if len(rows):
        buf.write(((fmt + "\n") * len(rows)) % tuple(np.asarray(rows).ravel().tolist()))


def obj_text(
    vertices: np.ndarray,
    triangles: np.ndarray,
    uv: np.ndarray | None = None,
    tri_uv: np.ndarray | None = None,
    colours: np.ndarray | None = None,
    header: str = "",
    mtl: tuple[str, str] | None = None,
) -> str:
    """The OBJ text of a triangle mesh.

    Args:
        vertices: ``[n, 3] float`` positions.
        triangles: ``[t, 3] int`` 0-based vertex indices.
        uv: ``[n_uv, 2] float`` texture coordinates (v up), or ``None``.
        tri_uv: ``[t, 3] int`` 0-based indices into ``uv`` (required with ``uv``).
        colours: ``[n, 3] float`` per-vertex RGB, clipped to [0, 1], or ``None``.
        header: comment lines put at the top (each prefixed with ``#``).
        mtl: ``(mtl file name, material name)`` to reference, or ``None``.
    """
    vertices = np.asarray(vertices, np.float64)
    triangles = np.asarray(triangles, np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be [n, 3], got {vertices.shape}")
    if triangles.ndim != 2 or triangles.shape[1] != 3:
        raise ValueError(f"triangles must be [t, 3], got {triangles.shape}")
    if (uv is None) != (tri_uv is None):
        raise ValueError("uv and tri_uv go together")
    buf = io.StringIO()
    for line in header.splitlines():
        buf.write(f"# {line}\n")
    if mtl is not None:
        buf.write(f"mtllib {mtl[0]}\n")
    if colours is not None:
        colours = np.clip(np.asarray(colours, np.float64), 0.0, 1.0)
        if colours.shape != vertices.shape:
            raise ValueError(f"colours must be {vertices.shape}, got {colours.shape}")
        _write_rows(buf, np.hstack([vertices, colours]), "v %.6f %.6f %.6f %.5f %.5f %.5f")
    else:
        _write_rows(buf, vertices, "v %.6f %.6f %.6f")
    if uv is not None:
        _write_rows(buf, np.asarray(uv, np.float64), "vt %.6f %.6f")
        if mtl is not None:
            buf.write(f"usemtl {mtl[1]}\n")
        faces = np.stack([triangles + 1, np.asarray(tri_uv, np.int64) + 1], axis=2).reshape(-1, 6)
        _write_rows(buf, faces, "f %d/%d %d/%d %d/%d")
    else:
        _write_rows(buf, triangles + 1, "f %d %d %d")
    return buf.getvalue()


def write_obj(path: Path, vertices: np.ndarray, triangles: np.ndarray, **kwargs) -> None:
    """Write :func:`obj_text` (same arguments) to ``path`` atomically."""
    write_text_atomic(Path(path), obj_text(vertices, triangles, **kwargs))


def read_obj(path: Path) -> dict[str, np.ndarray]:
    """Read what :func:`write_obj` writes: ``vertices [n,3]``, ``colours [n,3]`` (if any),
    ``uv [n_uv,2]``, ``triangles [t,3]`` and ``tri_uv [t,3]`` (0-based), of the file's first
    object: an ``o`` line after its vertices ends it (a fit's ``mesh.obj`` has the face first,
    then the eyes, :mod:`fv_runtime.eye_outputs`)."""
    v, vt, f = [], [], []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            p = line.split()
            if not p:
                continue
            if p[0] == "o" and v:
                break
            if p[0] == "v":
                v.append([float(x) for x in p[1:]])
            elif p[0] == "vt":
                vt.append([float(x) for x in p[1:3]])
            elif p[0] == "f":
                f.append([int(x) - 1 for c in p[1:] for x in c.split("/")])
    v_arr = np.asarray(v, np.float64)
    f_arr = np.asarray(f, np.int64)
    out = {"vertices": v_arr[:, :3]}
    if v_arr.shape[1] == 6:
        out["colours"] = v_arr[:, 3:]
    if vt:
        out["uv"] = np.asarray(vt, np.float64)
        out["triangles"], out["tri_uv"] = f_arr[:, 0::2], f_arr[:, 1::2]
    else:
        out["triangles"] = f_arr
    return out
