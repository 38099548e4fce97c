"""The fitted eyes in a fit's outputs (docs/eyes.md): with a bundle's eyes (contract 1.4) the two
eyeballs, placed on the fitted identity and turned by the fitted gaze, go into ``mesh.obj`` as
two more objects after the face (``o eye_left``, ``o eye_right``, material ``eyes`` with
``eyes.png``; the face's vertices and their order are unchanged, so the face is the file's first
object), into ``mesh.glb`` as two more nodes, and into the preview's textured panel.
``params.json`` gets ``gaze`` (per eye yaw and pitch in degrees, the iris points)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .eyes import EYE_NAMES, eye_model_of
from .render import render_texture, vertex_normals

EYES_PNG, EYES_MATERIAL = "eyes.png", "eyes"
GAZE_CONVENTION = ("per eye (the subject's left and right): yaw and pitch in degrees, the eyeball turned about its "
                   "centre by Ry(yaw) Rx(-pitch) from its rest orientation (looking straight ahead) in the model frame; "
                   "yaw > 0 towards +x (the face's left), pitch > 0 up; iris_px: the iris model's centre (continuous "
                   "image pixels), error_px: the fitted eyeball's iris centre from it")


@dataclass(frozen=True)
class EyeMeshes:
    """The two fitted eyeballs: ``vertices [2, n, 3] float32`` (model frame), ``triangles [2, T,
    3]``, ``uv [m, 2]``, ``tri_uv [T, 3]``, ``texture [S, S, 3] uint8``."""

    vertices: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray
    tri_uv: np.ndarray
    texture: np.ndarray


def eye_meshes(bundle, result) -> EyeMeshes | None:
    """The fit's eyeballs, or ``None`` (a bundle without eyes, or a fit without a gaze)."""
    model = eye_model_of(bundle)
    gaze = getattr(result, "gaze", None)
    if model is None or gaze is None:
        return None
    return EyeMeshes(gaze.placed.vertices(gaze.angles), model.triangles, model.uv, model.tri_uv, model.texture)


def eyes_obj_text(eyes: EyeMeshes, first_vertex: int, first_uv: int) -> str:
    """OBJ lines of both eyeballs to append to a mesh of ``first_vertex`` vertices and
    ``first_uv`` texture coordinates (indices continue after them; one ``vt`` set shared)."""
    lines = []
    n = eyes.vertices.shape[1]
    for e, name in enumerate(EYE_NAMES):
        lines.append(f"o eye_{name}")
        if e == 0:  # one vt set for both, after the face's object
            lines += [f"vt {u:.6f} {v:.6f}" for u, v in np.asarray(eyes.uv, np.float64)]
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in np.asarray(eyes.vertices[e], np.float64)]
        lines.append(f"usemtl {EYES_MATERIAL}")
        base = first_vertex + e * n + 1
        for t, tu in zip(eyes.triangles[e], eyes.tri_uv if e == 0 else eyes.tri_uv[:, ::-1]):
            lines.append("f " + " ".join(f"{base + i}/{first_uv + j + 1}" for i, j in zip(t, tu)))
    return "\n".join(lines) + "\n"


def eyes_mtl_text() -> str:
    """The ``eyes`` material (``map_Kd eyes.png``) for ``mesh.mtl``."""
    return f"newmtl {EYES_MATERIAL}\nKa 0 0 0\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd {EYES_PNG}\n"


def eye_glb_parts(eyes: EyeMeshes, png: bytes) -> list[dict]:
    """The eyeballs as extra meshes of :func:`fv_runtime.gltf_io.glb_bytes` (``parts``)."""
    out = []
    for e, name in enumerate(EYE_NAMES):
        tri_uv = eyes.tri_uv if e == 0 else eyes.tri_uv[:, ::-1]
        out.append({"name": f"eye_{name}", "vertices": eyes.vertices[e], "triangles": eyes.triangles[e],
                    "uv": eyes.uv, "tri_uv": tri_uv, "normals": vertex_normals(eyes.vertices[e], eyes.triangles[e]),
                    "texture_png": png})
    return out


def render_eyes(eyes: EyeMeshes, to_screen, width: int, height: int, impl: str) -> tuple[np.ndarray, np.ndarray]:
    """Both eyeballs textured: ``([height, width, 4] uint8, [height, width] float32 depth)``
    (``to_screen``: model-frame points ``[n, 3]`` -> the renderer's screen points; depth ``+inf``
    where no eye is), to composite with the face by depth."""
    from .raster import rasterize

    out = np.zeros((height, width, 4), np.uint8)
    depth = np.full((height, width), np.inf, np.float32)
    for e in range(len(EYE_NAMES)):
        tri_uv = eyes.tri_uv if e == 0 else eyes.tri_uv[:, ::-1]
        screen = to_screen(eyes.vertices[e])
        rgba = render_texture(screen, eyes.triangles[e], width, height, eyes.texture, eyes.uv, tri_uv, impl=impl)
        d = rasterize(screen, eyes.triangles[e], width, height, impl=impl).depth
        on = (rgba[..., 3] > 0) & (d < depth)
        out[on], depth[on] = rgba[on], d[on]
    return out, depth
