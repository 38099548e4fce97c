"""Writing detailed faces: the UV-grid mesh of a geometry map as an OBJ with its material and
texture, and the detail model's maps as images (16-bit PNG for geometry and normals).

A detailed mesh's vertices are the texels of the UV mask (:class:`~fv_runtime.uv_maps.UVLayout`),
its texture coordinates their centres, so that the texture map *is* its texture (row 0 at v = 1).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .atomic import write_bytes_atomic, write_text_atomic
from .meshio import obj_text
from .uv_maps import UVLayout, normal_map


def png_bytes(image: np.ndarray) -> bytes:
    """PNG of ``[H, W, 3]`` RGB (uint8 or uint16) or ``[H, W]`` grey."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def write_detail_mesh(directory: Path, stem: str, vertices: np.ndarray, layout: UVLayout, texture: np.ndarray,
                      header: str = "") -> Path:
    """Write ``{stem}.obj`` (the UV-grid mesh: ``vertices [m, 3]``, one per texel of ``layout``,
    with their UVs), ``{stem}.mtl`` and ``{stem}_texture.png`` (``texture [R, R, 3] uint8``) into
    ``directory``; returns the OBJ's path."""
    directory = Path(directory)
    uv = layout.uv()
    write_text_atomic(directory / f"{stem}.obj", obj_text(vertices, layout.triangles, uv=uv, tri_uv=layout.triangles,
                                                         header=header, mtl=(f"{stem}.mtl", "face")))
    write_text_atomic(directory / f"{stem}.mtl", f"# fv detailed face\nnewmtl face\nKa 0 0 0\nKd 1 1 1\nKs 0 0 0\n"
                                                 f"d 1\nillum 1\nmap_Kd {stem}_texture.png\n")
    write_bytes_atomic(directory / f"{stem}_texture.png", png_bytes(texture))
    return directory / f"{stem}.obj"


def geometry_png(geometry: np.ndarray, mask: np.ndarray) -> tuple[bytes, dict]:
    """A geometry map ``[R, R, 3]`` (cm) as 16-bit PNG, each channel scaled to its range inside
    the mask; returns the bytes and ``{"min": [3], "max": [3]}`` (cm) that undo the scaling
    (``value = min + png / 65535 (max - min)``)."""
    g = np.asarray(geometry, np.float64)
    inside = g[np.asarray(mask, bool)]
    lo, hi = inside.min(0), inside.max(0)
    q = np.where(mask[..., None], (g - lo) / np.maximum(hi - lo, 1e-12), 0.0)
    return png_bytes(np.round(np.clip(q, 0, 1) * 65535).astype(np.uint16)), {"min": lo.tolist(), "max": hi.tolist()}


def normal_png(geometry: np.ndarray, mask: np.ndarray) -> bytes:
    """The normal map of a geometry map (model frame; ``(n + 1) / 2``) as 16-bit PNG."""
    n = normal_map(geometry, mask)
    return png_bytes(np.round(np.clip((n + 1.0) * 0.5, 0, 1) * 65535).astype(np.uint16))
