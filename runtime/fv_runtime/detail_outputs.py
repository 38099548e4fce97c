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
                      header: str = "", formats: tuple[str, ...] = ("obj",), metres_per_unit: float = 0.01) -> Path:
    """Write ``{stem}_texture.png`` (``texture [R, R, 3] uint8``) and, per ``formats``,
    ``{stem}.obj`` + ``{stem}.mtl`` (the UV-grid mesh: ``vertices [m, 3]`` in the bundle's units,
    one per texel of ``layout``, with their UVs) and ``{stem}.glb`` (the same in metres, with
    normals and the texture embedded) into ``directory``; returns the first mesh's path."""
    from .gltf_io import write_glb
    from .render import vertex_normals

    directory = Path(directory)
    uv, png = layout.uv(), png_bytes(texture)
    write_bytes_atomic(directory / f"{stem}_texture.png", png)
    if "obj" in formats:
        write_text_atomic(directory / f"{stem}.obj", obj_text(vertices, layout.triangles, uv=uv, tri_uv=layout.triangles,
                                                             header=header, mtl=(f"{stem}.mtl", "face")))
        write_text_atomic(directory / f"{stem}.mtl", f"# fv detailed face\nnewmtl face\nKa 0 0 0\nKd 1 1 1\nKs 0 0 0\n"
                                                     f"d 1\nillum 1\nmap_Kd {stem}_texture.png\n")
    if "glb" in formats:
        write_glb(directory / f"{stem}.glb", vertices, layout.triangles, uv, layout.triangles,
                  vertex_normals(np.asarray(vertices, np.float64), layout.triangles), png, metres_per_unit, name=stem)
    return directory / f"{stem}.{'obj' if 'obj' in formats else 'glb'}"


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


MESH_DETAIL = "mesh_detail"
GEOMETRY_DETAIL_PNG, NORMAL_DETAIL_PNG = "geometry_detail.png", "normal_detail.png"


def write_detail_fit(directory: Path, fit, details, header: str = "", formats: tuple[str, ...] = ("obj",),
                     metres_per_unit: float = 0.01) -> dict:
    """Write what phases 2 and 3 found into ``directory``: ``mesh_detail.obj`` (+ ``.mtl``) and/or
    ``mesh_detail.glb`` (``formats``) with ``mesh_detail_texture.png`` (the final UV-grid mesh
    with ``G_detail``'s texture), ``geometry_detail.png`` and ``normal_detail.png`` (16-bit maps of
    the final geometry). Returns the ``detail`` section of ``params.json`` (latents, resolution,
    the geometry PNG's range, the files)."""
    layout = details.layout
    mesh = write_detail_mesh(directory, MESH_DETAIL, fit.positions, layout, details.texture_image(fit.detail_maps),
                             header, formats, metres_per_unit)
    geometry = layout.to_map(fit.positions)
    png, span = geometry_png(geometry, layout.mask)
    write_bytes_atomic(Path(directory) / GEOMETRY_DETAIL_PNG, png)
    write_bytes_atomic(Path(directory) / NORMAL_DETAIL_PNG, normal_png(geometry, layout.mask))
    return {"resolution": details.resolution, "phases": [s.name for s in fit.stages],
            "latents": {k: lat.to_dict() for k, lat in fit.latents.items()},
            "geometry_png": {"file": GEOMETRY_DETAIL_PNG, "units": "cm, model frame", **span},
            "mesh": mesh.name, "meshes": [f"{MESH_DETAIL}.{f}" for f in formats],
            "texture": f"{MESH_DETAIL}_texture.png", "normal_map": NORMAL_DETAIL_PNG}


def detail_preview_row(result, details, crop_rgb: np.ndarray, camera: np.ndarray, base_screen: np.ndarray,
                       base_triangles: np.ndarray, base_normals: np.ndarray,
                       impl: str = "egl", eyes=None) -> tuple[np.ndarray, list[str]]:
    """``([P, 4 P, 3] uint8, labels)``: the base mesh (``base_screen``, ``base_triangles``, camera-space
    ``base_normals``), phase 2's detailed mesh and (after phase 3) the refined one, shaded grey
    over the preview crop ``crop_rgb [P, P, 3]`` (whose pinhole is ``camera``), and a close-up
    of the final mesh under a grazing light; the fitted eyeballs ``eyes``
    (:func:`~fv_runtime.eye_outputs.eye_meshes`, or ``None``) drawn, textured, in every panel
    where they are nearer than that panel's mesh (through its eye openings)."""
    from .camera import euler_to_matrix, model_to_screen
    from .render import render_colours, vertex_normals

    panel = crop_rgb.shape[0]
    pose = result.params["pose"]
    r = euler_to_matrix(pose[:3])
    tris = details.layout.triangles
    eye_layer = None if eyes is None else _eye_layer(eyes, pose, camera, panel, impl)

    def shaded(screen, triangles, normals):
        grey = render_colours(screen, triangles, panel, panel, normals=normals, light_dir=(0.3, 0.4, 1.0), impl=impl)
        out = crop_rgb.copy()
        on = grey[..., 3] > 0
        out[on] = grey[on, :3]
        _draw_eyes(out, eye_layer, screen, triangles, impl)
        return out

    def grid_panel(positions):
        normals = (vertex_normals(positions, tris) @ r.T).astype(np.float32)
        return shaded(model_to_screen(positions, pose, camera), tris, normals)

    fit = result.detail
    panels = [shaded(base_screen, base_triangles, base_normals), grid_panel(fit.detailed_positions)]
    labels = ["base (phase 1)", "detailed (phase 2)"]
    if "fit_exp" in [s.name for s in fit.stages]:
        panels.append(grid_panel(fit.positions))
        labels.append("refined (phase 3)")
    else:
        panels.append(np.full_like(crop_rgb, 128))
        labels.append("no phase 3")
    panels.append(_close_up(fit.positions, tris, pose, camera, panel, impl, eyes))
    labels.append("close-up, grazing light")
    return np.concatenate(panels, axis=1), labels


def _eye_layer(eyes, pose: np.ndarray, camera: np.ndarray, panel: int, impl: str):
    """The eyeballs rendered into a ``panel``-pixel view: ``(rgba, depth)`` of
    :func:`~fv_runtime.eye_outputs.render_eyes`."""
    from .camera import model_to_screen
    from .eye_outputs import render_eyes

    return render_eyes(eyes, lambda v: model_to_screen(v, pose, camera), panel, panel, impl)


def _draw_eyes(out: np.ndarray, eye_layer, screen: np.ndarray, triangles: np.ndarray, impl: str) -> None:
    """Paint ``eye_layer`` (:func:`_eye_layer`, or ``None``) into ``out [P, P, 3]`` where the eyes
    are nearer than the mesh ``screen``/``triangles``."""
    if eye_layer is None:
        return
    from .raster import rasterize

    rgba, depth = eye_layer
    on = (rgba[..., 3] > 0) & (depth < rasterize(screen, triangles, out.shape[1], out.shape[0], impl=impl).depth)
    out[on] = rgba[on, :3]


def _close_up(positions: np.ndarray, triangles: np.ndarray, pose: np.ndarray, camera: np.ndarray, panel: int,
              impl: str, eyes=None) -> np.ndarray:
    """The central third of the face, twice as large, shaded with a grazing light (shows pores
    and wrinkles), with the eyeballs ``eyes`` (or ``None``) where nearer than the face."""
    from .camera import euler_to_matrix, model_to_screen
    from .render import render_colours, vertex_normals

    f, cx, cy = (float(c) for c in camera)
    screen = model_to_screen(positions, pose, camera)
    centre = np.median(screen[:, :2], axis=0)
    zoom = np.array([2.0 * f, 2.0 * (cx - centre[0]) + panel / 2, 2.0 * (cy - centre[1]) + panel / 2])
    normals = (vertex_normals(positions, triangles) @ euler_to_matrix(pose[:3]).T).astype(np.float32)
    zoomed = model_to_screen(positions, pose, zoom)
    img = render_colours(zoomed, triangles, panel, panel, normals=normals,
                         light_dir=(0.8, 0.5, 0.6), impl=impl)
    out = np.full((panel, panel, 3), 128, np.uint8)
    on = img[..., 3] > 0
    out[on] = img[on, :3]
    _draw_eyes(out, None if eyes is None else _eye_layer(eyes, pose, zoom, panel, impl), zoomed, triangles, impl)
    return out
