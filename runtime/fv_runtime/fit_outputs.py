"""What ``fv-runtime fit`` writes for one fitted face: ``OUT/<stem>/`` with

- ``mesh.obj``, ``mesh.mtl``, ``texture.png``: the fitted mesh (model frame and units) with a UV
  texture: the photo unwrapped where the surface is seen, the fitted albedo elsewhere;
- ``mesh.glb``: the same mesh as binary glTF 2.0 (metres, normals, the texture embedded;
  :mod:`fv_runtime.gltf_io`); with a bundle's ARKit readout it is the fitted identity's neutral
  face with the 52 ARKit blendshapes as morph targets at the fitted weights (docs/arkit.md);
  ``formats`` chooses OBJ, glTF or both;
- ``params.json``: every parameter, the camera, the conventions, stages, timings, versions;
- ``landmarks.json``: MediaPipe's, refined (where the bundle refines them) and fitted 468 landmarks in
  image pixels, and their weights;
- ``preview.png``: four panels of the face crop: photo, landmarks, shaded overlay, textured render.

Everything is built in a staging folder beside the final one (:func:`~fv_runtime.atomic.staged_directory`):
a failure leaves no partial folder and an existing one is replaced only by a complete one.
"""

from __future__ import annotations

import json
import platform
import re
from importlib import metadata
from pathlib import Path

import cv2
import numpy as np

from . import raster
from .arkit import read_fit
from .atomic import staged_directory, write_bytes_atomic, write_text_atomic
from .camera import camera_to_screen, euler_to_matrix, model_to_camera
from .crop import crop_box
from .eye_outputs import EYES_PNG, GAZE_CONVENTION, eye_glb_parts, eye_meshes, eyes_mtl_text, eyes_obj_text, render_eyes
from .fit_result import FitResult
from .meshio import obj_text
from .model import FaceModel
from .quality import assess_quality
from .raster import rasterize
from .render import render_colours, render_texture, vertex_normals
from .uv_maps import dilate_into
from .sh import shade

MESH_OBJ, MESH_MTL, MESH_GLB, TEXTURE_PNG, MATERIAL = "mesh.obj", "mesh.mtl", "mesh.glb", "texture.png", "face"
MESH_FORMATS = ("obj", "glb")  # what fit writes by default: both
PARAMS_JSON, LANDMARKS_JSON, PREVIEW_PNG = "params.json", "landmarks.json", "preview.png"
#: the photo's weight in the texture ramps from 0 to 1 as the facing cosine goes over this range
FACING_RAMP = (0.1, 0.4)
#: a texel is visible when the photo raster's depth there is within this fraction of the mesh's
#: bounding-box diagonal of the texel's own depth (or shows the texel's own triangle)
DEPTH_TOLERANCE = 0.02
VIS_MAX_SIDE = 1024  # the visibility raster is downscaled to at most this many pixels a side
DILATE_PIXELS = 8  # texels outside every UV triangle take their neighbours' colour this far
PREVIEW_BACKGROUND = 128
LANDMARK_CONVENTION = ("continuous image pixels: x right, y down, the image's top-left corner at (0, 0), "
                       "the centre of pixel (row i, column j) at (j + 0.5, i + 0.5); subtract 0.5 for "
                       "OpenCV pixel indices")


def _smoothstep(lo: float, hi: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _camera_normals(result: FitResult, triangles: np.ndarray) -> np.ndarray:
    """``[n, 3] float32`` unit vertex normals of the fitted mesh in camera space."""
    r = euler_to_matrix(result.params["pose"][:3])
    return (vertex_normals(result.vertices, triangles) @ r.T).astype(np.float32)


def _affine_barycentrics(corners: np.ndarray, t: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``[m, 3] float32`` barycentrics of points ``(x, y) [m]`` in the flat triangles ``corners
    [T, 3, 2] float64`` numbered ``t [m]`` (degenerate triangles give zeros)."""
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=det != 0)[:, None]
    # b1 = k1 . (x, y, 1), b2 = k2 . (x, y, 1), the corner-0 offset folded into the constant
    k1 = np.stack([e2[:, 1], -e2[:, 0], e2[:, 0] * corners[:, 0, 1] - e2[:, 1] * corners[:, 0, 0]], 1) * inv
    k2 = np.stack([-e1[:, 1], e1[:, 0], e1[:, 1] * corners[:, 0, 0] - e1[:, 0] * corners[:, 0, 1]], 1) * inv
    k = np.stack([k1, k2], 1).astype(np.float32)[t]  # [m, 2, 3]
    x, y = x.astype(np.float32), y.astype(np.float32)
    b12 = k[:, :, 0] * x[:, None] + k[:, :, 1] * y[:, None] + k[:, :, 2]
    return np.column_stack([1.0 - b12.sum(1), b12])


_UV_VS = """#version 330
uniform vec2 size;
in vec2 in_xy;
in vec4 in_a;
in vec3 in_b;
out vec4 v_a;
out vec3 v_b;
void main() {
    gl_Position = vec4(2.0 * in_xy.x / size.x - 1.0, 2.0 * in_xy.y / size.y - 1.0, 0.0, 1.0);
    v_a = in_a;
    v_b = in_b;
}
"""
_UV_FS = """#version 330
in vec4 v_a;
in vec3 v_b;
layout(location = 0) out vec4 out_a;
layout(location = 1) out vec4 out_b;
void main() {
    out_a = v_a;
    out_b = vec4(v_b, float(gl_PrimitiveID + 1));
}
"""


def _uv_interpolate(corner_xy: np.ndarray, corner_attrs: np.ndarray, size: int, impl: str) -> np.ndarray:
    """Rasterize flat triangles ``corner_xy [T, 3, 2]`` (texel units, y down) at texel centres
    and interpolate ``corner_attrs [T, 3, 7] float32`` linearly over them.

    Returns ``[size, size, 8] float32``: the 7 attributes and, last, the triangle index + 1
    (0 where no triangle covers the texel centre).
    """
    if raster.resolve_impl(impl) == "numpy":
        pts = np.column_stack([corner_xy.reshape(-1, 2), np.ones(corner_xy.size // 2)]).astype(np.float32)
        tri_id = rasterize(pts, np.arange(len(pts), dtype=np.int32).reshape(-1, 3), size, size, impl="numpy").tri_id
        ii, jj = np.nonzero(tri_id >= 0)
        t = tri_id[ii, jj]
        out = np.zeros((size, size, 8), np.float32)
        bary = _affine_barycentrics(corner_xy, t, jj + 0.5, ii + 0.5)
        out[ii, jj, :7] = np.einsum("mk,mkc->mc", bary, corner_attrs[t])
        out[ii, jj, 7] = t + 1
        return out
    import moderngl

    ctx = raster.gl_context()
    cache = raster.gl_cache()
    if "uv_prog" not in cache:
        cache["uv_prog"] = ctx.program(vertex_shader=_UV_VS, fragment_shader=_UV_FS)
    prog = cache["uv_prog"]
    prog["size"].value = (float(size), float(size))
    targets = [ctx.texture((size, size), 4, dtype="f4") for _ in range(2)]
    fbo = ctx.framebuffer(color_attachments=targets)
    data = np.concatenate([corner_xy.reshape(-1, 2), corner_attrs.reshape(-1, 7)], axis=1).astype(np.float32)
    vbo = ctx.buffer(data.tobytes())
    vao = ctx.vertex_array(prog, [(vbo, "2f 4f 3f", "in_xy", "in_a", "in_b")])
    try:
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0)
        ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE | moderngl.BLEND)
        vao.render(moderngl.TRIANGLES)
        out = [np.frombuffer(fbo.read(components=4, attachment=k, dtype="f4"), np.float32) for k in range(2)]
    finally:
        for obj in (vao, vbo, fbo, *targets):
            obj.release()
    return np.concatenate([o.reshape(size, size, 4) for o in out], axis=2)


def unwrap_texture(result: FitResult, image_rgb: np.ndarray, triangles: np.ndarray, uv: np.ndarray,
                   tri_uv: np.ndarray, size: int = 512, impl: str = "egl") -> tuple[np.ndarray, np.ndarray]:
    """Unwrap the photo onto the fitted mesh's UV layout, over the fitted albedo.

    Each texel inside a UV triangle gets the albedo (``result.colours``) and the photo position,
    depth and facing cosine of its surface point, interpolated over the triangle from its
    corners. Where the point is seen in the photo (the photo-space raster shows its triangle or a
    depth within :data:`DEPTH_TOLERANCE`, and no depth edge in its 3 x 3 pixels: silhouettes and
    occluders' edges do not bleed in), the photo (bilinear) is blended over the albedo with
    weight ``smoothstep(FACING_RAMP, cos)``. Texels outside every UV triangle take their
    neighbours' colour (:data:`DILATE_PIXELS`), so that seams do not bleed black.

    Args:
        result: the fit (``vertices``, ``colours``, ``params["pose"]``, ``camera``).
        image_rgb: ``[H, W, 3] uint8`` the photo, ``(W, H) == result.image_size``.
        triangles: ``[t, 3] int`` vertex indices; uv ``[n_uv, 2] float`` (v up); tri_uv ``[t, 3]
            int`` indices into ``uv`` per corner.
        size: texture side in texels.
        impl: ``"egl"`` or ``"numpy"`` for the rasterizations.

    Returns:
        ``texture [size, size, 3] uint8`` RGB, row 0 at v = 1 (as
        :func:`~fv_runtime.render.sample_bilinear` reads it), and ``visibility [size, size]
        float32`` the photo's weight in [0, 1] per texel (0 where the albedo shows).
    """
    image_rgb = np.asarray(image_rgb)
    width, height = (int(s) for s in result.image_size)
    if image_rgb.shape != (height, width, 3) or image_rgb.dtype != np.uint8:
        raise ValueError(f"image_rgb must be [{height}, {width}, 3] uint8 (result.image_size), got "
                         f"{image_rgb.dtype} {image_rgb.shape}")
    raster._check_impl(impl)
    triangles, tri_uv = np.asarray(triangles, np.int64), np.asarray(tri_uv, np.int64)
    # per vertex: photo position and depth, facing cosine, albedo
    cam = model_to_camera(result.vertices, result.params["pose"])
    screen = camera_to_screen(cam, result.camera)
    normals = _camera_normals(result, triangles)
    facing = -(normals * cam).sum(1) / np.maximum(np.linalg.norm(cam, axis=1), 1e-12)
    attrs = np.column_stack([screen, facing, np.clip(result.colours, 0.0, 1.0)]).astype(np.float32)
    corner_xy = np.asarray(uv, np.float64)[tri_uv] * [size, -size] + [0.0, size]  # (u, 1 - v) * size
    texel = _uv_interpolate(corner_xy, attrs[triangles], size, impl)
    sx, sy, depth, cos, albedo = texel[..., 0], texel[..., 1], texel[..., 2], texel[..., 3], texel[..., 4:7]
    t = np.round(texel[..., 7]).astype(np.int64) - 1
    covered = t >= 0
    # visible: inside the photo, and the photo-space raster shows this triangle or this depth
    s = min(1.0, VIS_MAX_SIDE / max(width, height))
    vw, vh = max(1, int(np.ceil(width * s))), max(1, int(np.ceil(height * s)))
    photo_r = rasterize(screen * np.float32([s, s, 1.0]), triangles, vw, vh, impl=impl)
    pj, pi = np.floor(sx * s), np.floor(sy * s)
    inside = covered & (depth > 0) & (pj >= 0) & (pj < vw) & (pi >= 0) & (pi < vh)
    pj, pi = np.where(inside, pj, 0).astype(np.intp), np.where(inside, pi, 0).astype(np.intp)
    tol = DEPTH_TOLERANCE * float(np.linalg.norm(np.ptp(result.vertices, axis=0)))
    seen_tri, seen_depth = photo_r.tri_id[pi, pj], photo_r.depth[pi, pj]
    # ... and no silhouette or occlusion edge next to it (the bilinear sample would mix it in)
    box = np.ones((3, 3), np.uint8)
    with np.errstate(invalid="ignore"):  # inf - inf in the background: not steady
        steady = cv2.dilate(photo_r.depth, box) - cv2.erode(photo_r.depth, box) <= 2.0 * tol
    visible = inside & (seen_tri >= 0) & ((seen_tri == t) | (np.abs(seen_depth - depth) <= tol)) & steady[pi, pj]
    weight = np.where(visible, _smoothstep(*FACING_RAMP, cos), 0.0).astype(np.float32)
    # bilinear photo samples (OpenCV puts the top-left pixel's centre at 0, the raster at 0.5)
    map_x = np.where(inside, sx - 0.5, -1.0).astype(np.float32)
    map_y = np.where(inside, sy - 0.5, -1.0).astype(np.float32)
    photo = cv2.remap(image_rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    colour = albedo + weight[..., None] * (photo.astype(np.float32) * np.float32(1 / 255) - albedo)
    colour = dilate_into(colour, covered, DILATE_PIXELS)
    texture = np.round(np.clip(colour, 0.0, 1.0) * 255.0).astype(np.uint8)
    return texture, weight


def _png(image_rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def check_formats(formats) -> tuple[str, ...]:
    """``formats`` (names of :data:`MESH_FORMATS`) as a tuple; raises ValueError for an unknown
    or empty choice."""
    formats = tuple(formats)
    unknown = [f for f in formats if f not in MESH_FORMATS]
    if unknown or not formats:
        raise ValueError(f"mesh formats must be some of {', '.join(MESH_FORMATS)}, got {', '.join(formats) or 'none'}")
    return formats


def _metres_per_unit(units: str, formats) -> float:
    """Metres per bundle unit where glTF is written (it needs metres); raises ValueError for a
    unit it does not know."""
    from .gltf_io import METRES_PER_UNIT

    if "glb" in formats and units not in METRES_PER_UNIT:
        raise ValueError(f"glTF needs metres: the bundle's unit {units!r} is none of {', '.join(METRES_PER_UNIT)}")
    return METRES_PER_UNIT.get(units, 1.0)


def write_mesh(directory: Path, result: FitResult, triangles: np.ndarray, uv: np.ndarray, tri_uv: np.ndarray,
               texture: np.ndarray, formats=MESH_FORMATS, units: str = "cm", arkit=None, eyes=None) -> Path:
    """Write ``texture.png`` (``texture [S, S, 3] uint8`` RGB) and, per ``formats``, ``mesh.obj``
    (``v`` = ``result.vertices`` in model units, ``vt``, 1-based ``f v/vt`` faces in the given
    counter-clockwise winding, ``mtllib mesh.mtl``, ``usemtl face``) with ``mesh.mtl`` (``map_Kd
    texture.png``), and ``mesh.glb`` (the same mesh in metres, from the bundle's ``units``, with
    vertex normals and the texture embedded) into ``directory``; with ``arkit`` (the fit's
    :class:`~fv_runtime.arkit.ArkitFit`) ``mesh.glb`` is its neutral face with the read-out ARKit
    blendshapes as morph targets at their weights; with ``eyes`` (:func:`~fv_runtime.eye_outputs.eye_meshes`)
    both files get the eyeballs after the face, with ``eyes.png``. Returns the first mesh's path."""
    from .gltf_io import write_glb

    directory, formats = Path(directory), check_formats(formats)
    png = _png(np.asarray(texture, np.uint8))
    write_bytes_atomic(directory / TEXTURE_PNG, png)
    eyes_png = None if eyes is None else _png(np.asarray(eyes.texture, np.uint8))
    if eyes_png is not None:
        write_bytes_atomic(directory / EYES_PNG, eyes_png)
    if "obj" in formats:
        header = (f"fv fit of {result.image_name}\nmodel frame, units of the bundle (see params.json)\n"
                  f"bundle sha256 {result.bundle_sha256}")
        text = obj_text(result.vertices, triangles, uv=uv, tri_uv=tri_uv, header=header, mtl=(MESH_MTL, MATERIAL))
        mtl = f"# fv fit\nnewmtl {MATERIAL}\nKa 0 0 0\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd {TEXTURE_PNG}\n"
        if eyes is not None:
            text += eyes_obj_text(eyes, len(result.vertices), len(uv))
            mtl += eyes_mtl_text()
        write_text_atomic(directory / MESH_OBJ, text)
        write_text_atomic(directory / MESH_MTL, mtl)
    if "glb" in formats:
        base, morphs = result.vertices, None
        if arkit is not None:
            from .gltf_io import MorphTargets

            base = arkit.neutral
            morphs = MorphTargets(arkit.targets(), arkit.names, arkit.weights)
        write_glb(directory / MESH_GLB, base, triangles, uv, tri_uv, vertex_normals(base, triangles), png,
                  _metres_per_unit(units, formats), name=MATERIAL, morphs=morphs,
                  parts=None if eyes is None else eye_glb_parts(eyes, eyes_png))
    return directory / (MESH_OBJ if "obj" in formats else MESH_GLB)


def _floats(a) -> list:
    """A JSON-ready nested list of floats (7 significant digits; non-finite -> None)."""
    arr = np.asarray(a, np.float64)
    if arr.ndim > 1:
        return [_floats(row) for row in arr]
    return [float(f"{v:.7g}") if np.isfinite(v) else None for v in arr.reshape(-1)]


def _version(*dists: str) -> str:
    """The installed version of the first of ``dists`` found (``"?"`` if none)."""
    for dist in dists:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return "?"


def _json_default(obj):
    """``json.dumps`` fallback for numpy scalars and arrays in a config."""
    if isinstance(obj, np.ndarray | np.generic):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


_ARRAY_MARK = re.compile(r'"\\u0000(\d+)\\u0000"')  # the quoted form json.dumps gives a marker


def _json(obj, indent: int | None = None) -> str:
    """``obj`` as JSON text; with ``indent``, every list of numbers (or of such lists: a noise
    map's rows) stays on one line, written by the json module's C encoder: ``params.json`` with
    the detail model's noise maps is then a few hundred lines instead of ~90,000, and written in a
    fraction of the time (the indenting encoder is pure Python)."""
    if indent is None:
        return json.dumps(obj, default=_json_default) + "\n"
    arrays: list[str] = []
    nul = [False]  # a string with a NUL could read as a marker: then no markers at all

    def numeric(x) -> bool:
        return isinstance(x, list) and all(
            (isinstance(v, int | float) and not isinstance(v, bool)) or v is None or numeric(v) for v in x)

    def mark(x):
        if isinstance(x, np.ndarray | np.generic) or isinstance(x, Path):
            x = _json_default(x)
        if isinstance(x, tuple):
            x = list(x)
        if isinstance(x, str):
            nul[0] = nul[0] or "\0" in x
        if isinstance(x, dict):
            nul[0] = nul[0] or any(isinstance(k, str) and "\0" in k for k in x)
            return {k: mark(v) for k, v in x.items()}
        if isinstance(x, list):
            if x and numeric(x):
                arrays.append(json.dumps(x))
                return f"\0{len(arrays) - 1}\0"
            return [mark(v) for v in x]
        return x

    marked = mark(obj)
    if nul[0]:
        return json.dumps(obj, indent=indent, default=_json_default) + "\n"
    text = json.dumps(marked, indent=indent, default=_json_default)
    return _ARRAY_MARK.sub(lambda m: arrays[int(m.group(1))], text) + "\n"


def params_dict(result: FitResult, units: str = "?") -> dict:
    """Everything about the fit but the mesh, JSON-ready (``params.json``).

    Holds every parameter vector by name, the camera, the pose also as ``R [3, 3]`` and ``t [3]``,
    the conventions (``units``: the bundle's length unit), detection scores, stages (with the loss
    history), timings, the resolved config, the bundle's sha256 and the software versions.
    """
    from . import __version__  # here, not at import: the package imports its modules first

    pose = np.asarray(result.params["pose"], np.float64)
    f, cx, cy = (float(c) for c in result.camera)
    return {
        "image": result.image_name,
        "image_size": [int(s) for s in result.image_size],
        "params": {name: _floats(v) for name, v in result.params.items()},
        "camera": {"f": f, "cx": cx, "cy": cy, "image_size": [int(s) for s in result.image_size]},
        "pose": {"euler": _floats(pose[:3]), "rotation": _floats(euler_to_matrix(pose[:3])),
                 "translation": _floats(pose[3:])},
        "conventions": {
            "pose": "pose = (rx, ry, rz, tx, ty, tz): R = Rz @ Ry @ Rx (radians), x_cam = R @ x_model + t",
            "camera": "pinhole looking down -z, y up: u = cx + f X / d, v = cy - f Y / d, d = -Z; u, v in "
                      "image pixels with the top-left pixel's centre at (0.5, 0.5)",
            "units": f"model and translation in {units}",
            "light": "27 second-order SH coefficients, light.reshape(3, 9) per RGB channel, lit in camera "
                     "space (fv_runtime.sh)",
            "colours": "sRGB albedo in [0, 1]",
        },
        "detection_score": float(result.detection_score),
        "presence": float(result.presence),
        "landmark_error_px": _floats([result.landmark_error()])[0],
        "stages": [{**s.to_dict(), "history": _floats(s.history)} for s in result.stages],
        "timings": {k: _floats([v])[0] for k, v in result.timings.items()},
        "config": result.config,
        "bundle_sha256": result.bundle_sha256,
        "arkit": getattr(result, "arkit", None),
        "gaze": None if getattr(result, "gaze", None) is None else {**result.gaze.as_dict(),
                                                                    "convention": GAZE_CONVENTION},
        "versions": {"fv_runtime": __version__, "numpy": np.__version__, "onnxruntime": _version("onnxruntime", "onnxruntime-gpu"),
                     "opencv": cv2.__version__, "python": platform.python_version()},
    }


def landmarks_dict(result: FitResult) -> dict:
    """The ``[468, 2]`` landmarks (``mediapipe``: MediaPipe's; ``refined``: the refiner's or
    ``null``; ``target``: the ones the fit matched; ``fitted``: the model's, projected) and their
    ``[468]`` weights (``landmarks.json``)."""
    refined = None if result.landmarks_refined is None else _floats(result.landmarks_refined)
    return {"pixel_convention": LANDMARK_CONVENTION, "image_size": [int(s) for s in result.image_size],
            "mediapipe": _floats(result.landmarks_mediapipe), "refined": refined,
            "target": _floats(result.landmarks_target), "fitted": _floats(result.landmarks_fitted),
            "weight": _floats(result.landmark_weight)}


def preview_box(landmarks: np.ndarray, width: int, height: int) -> tuple[int, int, int]:
    """``(x0, y0, side)``: the fit's square crop around ``landmarks [n, 2]``
    (:func:`~fv_runtime.crop.crop_box`), moved inside the ``width x height`` image where it fits
    (else centred on it) and no larger than the image's larger side."""
    x0, y0, full = crop_box(landmarks)
    side = min(full, max(width, height))
    corner = []
    for start, extent in ((x0, width), (y0, height)):
        start += (full - side) // 2  # a smaller side stays centred
        corner.append(min(max(start, 0), extent - side) if side <= extent else (extent - side) // 2)
    return corner[0], corner[1], side


def _label(img: np.ndarray, text: str) -> None:
    """Write ``text`` in white on a dark band at the top-left of ``img`` (in place)."""
    scale = img.shape[0] / 768.0
    thick = max(1, round(scale * 1.5))
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    pad = max(2, h // 3)
    img[:h + base + 2 * pad, :w + 2 * pad] //= 3
    cv2.putText(img, text, (pad, pad + h), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick, cv2.LINE_AA)


def _dots(img: np.ndarray, points: np.ndarray, colour, radius: int) -> None:
    for x, y in np.round(points * 16).astype(np.int64):
        cv2.circle(img, (int(x), int(y)), radius * 16, colour, -1, cv2.LINE_AA, shift=4)


def make_preview(result: FitResult, image_rgb: np.ndarray, triangles: np.ndarray, uv: np.ndarray,
                 tri_uv: np.ndarray, texture: np.ndarray, panel: int = 384, impl: str = "egl",
                 visibility: np.ndarray | None = None, details=None, eyes=None) -> np.ndarray:
    """Four ``panel``-pixel views of one square crop around the landmarks the fit matched
    (:func:`preview_box`): (a) the photo, (b) those landmarks (green) and the fitted ones
    (red), (c) the fitted mesh shaded grey at 60 % over the photo, (d) the textured mesh
    over grey, lit by the fitted SH light where the texture holds albedo (``1 - visibility``, taken
    per vertex; the photo part of the texture is already lit; ``visibility=None`` lights all of it).

    Args:
        result, image_rgb: as for :func:`unwrap_texture`.
        triangles, uv, tri_uv: the mesh; texture: ``[S, S, 3] uint8`` from :func:`unwrap_texture`.
        panel: side of each panel in pixels.
        impl: ``"egl"`` or ``"numpy"``.
        visibility: ``[S, S] float`` the photo's weight in the texture, or ``None``.
        details: the bundle's :class:`~fv_runtime.detail_model.DetailModel` when the fit ran
            phases 2 and 3 (``result.detail``): a second row shows base, detailed and refined meshes
            (:func:`~fv_runtime.detail_outputs.detail_preview_row`).
        eyes: the fitted eyeballs (:func:`~fv_runtime.eye_outputs.eye_meshes`), drawn in (c) and (d)
            where they are nearer than the face (through its eye openings), or ``None``.

    Returns:
        ``[panel, 4 * panel, 3] uint8`` RGB (``[2 * panel, 4 * panel, 3]`` with the detail row).
    """
    width, height = (int(s) for s in result.image_size)
    x0, y0, side = preview_box(np.asarray(result.landmarks_target, np.float64), width, height)
    canvas = np.full((side, side, 3), PREVIEW_BACKGROUND, np.uint8)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + side, width), min(y0 + side, height)
    if sx1 > sx0 and sy1 > sy0:
        canvas[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = image_rgb[sy0:sy1, sx0:sx1]
    s = panel / side
    crop = cv2.resize(canvas, (panel, panel), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    f, cx, cy = (float(c) for c in result.camera)
    camera = np.array([f * s, (cx - x0) * s, (cy - y0) * s])
    cam = model_to_camera(result.vertices, result.params["pose"])
    screen = camera_to_screen(cam, camera)
    normals = _camera_normals(result, triangles)

    marks = crop.copy()
    radius = max(1, panel // 192)
    for pts, colour in ((result.landmarks_target, (0, 255, 0)), (result.landmarks_fitted, (255, 0, 0))):
        _dots(marks, (np.asarray(pts, np.float64) - [x0, y0]) * s - 0.5, colour, radius)

    eye_on = None
    if eyes is not None:  # seen through the eye openings: where nearer than the face
        eye_rgba, eye_depth = render_eyes(eyes, lambda v: camera_to_screen(model_to_camera(v, result.params["pose"]),
                                                                           camera), panel, panel, impl)
        eye_on = (eye_rgba[..., 3] > 0) & (eye_depth < rasterize(screen, triangles, panel, panel, impl=impl).depth)
    grey = render_colours(screen, triangles, panel, panel, normals=normals, light_dir=(0.3, 0.4, 1.0), impl=impl)
    overlay = crop.copy()
    on = grey[..., 3] > 0
    if eye_on is not None:
        grey[eye_on, :3], on = eye_rgba[eye_on, :3], on | eye_on
    overlay[on] = np.round(0.6 * grey[on, :3] + 0.4 * crop[on]).astype(np.uint8)

    # the SH light on the albedo part of the texture: per-vertex factor w + (1 - w) * irradiance
    factor = shade(np.ones_like(normals), normals, result.params["light"])
    if visibility is not None:
        vis = cv2.dilate(np.asarray(visibility, np.float32), np.ones((3, 3), np.uint8))  # reach island edges
        corner_uv = np.asarray(uv, np.float64)[np.asarray(tri_uv)].reshape(-1, 2)
        col = np.clip((corner_uv[:, 0] * vis.shape[1]).astype(np.intp), 0, vis.shape[1] - 1)
        row = np.clip(((1.0 - corner_uv[:, 1]) * vis.shape[0]).astype(np.intp), 0, vis.shape[0] - 1)
        w = np.zeros(len(normals), np.float32)
        w[np.asarray(triangles).reshape(-1)] = vis[row, col]
        factor = w[:, None] + (1.0 - w[:, None]) * factor
    lit = render_colours(screen, triangles, panel, panel, np.clip(factor / 2.0, 0, 1), impl=impl)
    tex = render_texture(screen, triangles, panel, panel, texture, uv, tri_uv, impl=impl)
    textured = np.full((panel, panel, 3), PREVIEW_BACKGROUND, np.uint8)
    on = tex[..., 3] > 0
    if eye_on is not None:
        textured[eye_on] = eye_rgba[eye_on, :3]
        on &= ~eye_on
    textured[on] = np.clip(tex[on, :3] * (lit[on, :3] * (2.0 / 255.0)) + 0.5, 0, 255).astype(np.uint8)

    panels = [crop, marks, overlay, textured]
    for img, text in zip(panels, ("input", "landmarks: detected / fitted", "fitted mesh", "texture x SH light")):
        _label(img, text)
    rows = [np.concatenate(panels, axis=1)]
    if details is not None and getattr(result, "detail", None) is not None:
        from .detail_outputs import detail_preview_row

        row, labels = detail_preview_row(result, details, crop, camera, screen, triangles, normals, impl, eyes=eyes)
        for k, text in enumerate(labels):
            _label(row[:, k * panel:(k + 1) * panel], text)
        rows.append(row)
    return np.concatenate(rows, axis=0)


def write_fit_outputs(out_dir: Path, result: FitResult, image_rgb: np.ndarray, model: FaceModel,
                      impl: str = "egl", texture_size: int = 512, formats=MESH_FORMATS,
                      quality: dict | None = None) -> Path:
    """Write ``mesh.obj`` + ``mesh.mtl`` and ``mesh.glb`` (``formats``: either or both),
    ``texture.png``, ``params.json``, ``landmarks.json`` and ``preview.png`` of one fit into
    ``out_dir`` (all or nothing; an existing folder is replaced only once the new one is
    complete), and after phases 2 and 3 the detailed mesh and maps
    (:func:`~fv_runtime.detail_outputs.write_detail_fit`; ``params.json`` gains ``detail``).
    ``quality``: :func:`~fv_runtime.quality.assess_quality` of the fit when the caller has it
    (computed here otherwise). Returns ``out_dir``."""
    out_dir, formats = Path(out_dir), check_formats(formats)
    triangles, uv, tri_uv = model.triangles, model.uv, model.tri_uv
    units = str(model.bundle.manifest.model.get("units", "?"))
    details = None
    with staged_directory(out_dir) as tmp:
        texture, visibility = unwrap_texture(result, image_rgb, triangles, uv, tri_uv, size=texture_size,
                                             impl=impl)
        arkit = read_fit(model.bundle, result.vertices, result.params["exp"]) if "glb" in formats else None
        eyes = eye_meshes(model.bundle, result)
        write_mesh(tmp, result, triangles, uv, tri_uv, texture, formats, units, arkit=arkit, eyes=eyes)
        params = params_dict(result, units=units)
        params["quality"] = quality if quality is not None else assess_quality(result, image_rgb)
        if getattr(result, "detail", None) is not None:
            from .detail_model import DetailModel
            from .detail_outputs import write_detail_fit

            details = DetailModel(model.bundle)
            params["detail"] = write_detail_fit(tmp, result.detail, details,
                                                header=f"fv detailed fit of {result.image_name}\nmodel frame, {units}",
                                                formats=formats, metres_per_unit=_metres_per_unit(units, formats))
        write_text_atomic(tmp / PARAMS_JSON, _json(params, indent=2))
        write_text_atomic(tmp / LANDMARKS_JSON, _json(landmarks_dict(result)))
        preview = make_preview(result, image_rgb, triangles, uv, tri_uv, texture, impl=impl,
                               visibility=visibility, details=details, eyes=eyes)
        write_bytes_atomic(tmp / PREVIEW_PNG, _png(preview))
    return out_dir
