"""Offscreen preview rendering: a mesh with per-vertex colours (:func:`render_colours`) or a
texture (:func:`render_texture`), optionally shaded, composited over an image; and the vertex
normals every part of fv uses (:func:`vertex_normals`).

``impl="egl"`` draws with moderngl on the calling thread's EGL context of :mod:`fv_runtime.raster`
(per-vertex colours from the mesh's vertices and an index buffer; a texture's per-corner
coordinates from three vertices a triangle);
``impl="numpy"`` (and the fallback where no EGL context can be made) is built on
:func:`~fv_runtime.raster.rasterize` and :func:`~fv_runtime.raster.barycentrics` and computes
the same shading, so both give nearly identical images (pixels on silhouettes may differ).

Shading is Lambert plus ambient: ``colour * (AMBIENT + DIFFUSE * max(n . l, 0))`` with ``n``
the interpolated, renormalised per-vertex normal and ``l`` the unit light direction, both in
camera space (the camera looks down -z: a normal ``(0, 0, 1)`` faces the viewer). Without
normals the mesh is drawn unlit (its colour as is). No antialiasing.
"""

from __future__ import annotations

import numpy as np

from fv_runtime import raster
from fv_runtime.raster import barycentrics, check_mesh, depth_range, front_triangles, rasterize

AMBIENT = 0.3
DIFFUSE = 0.7
DEFAULT_COLOUR = (0.8, 0.8, 0.8)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray, dtype=np.float32) -> np.ndarray:
    """Area-weighted unit vertex normals (the one numpy implementation; the gradient graphs'
    torch one, ``fv_export.fit_losses.vertex_normals``, is tied to it by a test).

    Args:
        vertices: ``[n, 3] float`` positions.
        triangles: ``[t, 3] int`` vertex indices; counter-clockwise seen from outside gives
            outward normals.
        dtype: of the result (computed in float64).

    Returns:
        ``[n, 3] dtype``; zeros for vertices used by no triangle of non-zero area.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be [n, 3], got shape {vertices.shape}")
    if triangles.ndim != 2 or triangles.shape[1] != 3:
        raise ValueError(f"triangles must be [t, 3], got shape {triangles.shape}")
    if triangles.size and (triangles.min() < 0 or triangles.max() >= len(vertices)):
        raise ValueError("triangles index vertices out of range")
    v = vertices[triangles]
    face = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])  # length = 2 * area
    idx = triangles.reshape(-1)
    n = np.stack([np.bincount(idx, np.repeat(face[:, k], 3), minlength=len(vertices))
                  for k in range(3)], axis=1)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0).astype(dtype, copy=False)


def sample_bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample ``texture [Ht, Wt, C] uint8`` at ``uv [m, 2]`` (v up, OBJ convention) as GL's
    LINEAR filter with clamp-to-edge does. Returns ``[m, C] float64`` in [0, 1]."""
    ht, wt = texture.shape[:2]
    tex = texture.astype(np.float64) / 255.0
    x = uv[:, 0] * wt - 0.5
    y = (1.0 - uv[:, 1]) * ht - 0.5  # row 0 of the image is v = 1
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    xa, xb = (np.clip(x0 + d, 0, wt - 1).astype(np.int64) for d in (0, 1))
    ya, yb = (np.clip(y0 + d, 0, ht - 1).astype(np.int64) for d in (0, 1))
    top = tex[ya, xa] * (1 - fx) + tex[ya, xb] * fx
    bottom = tex[yb, xa] * (1 - fx) + tex[yb, xb] * fx
    return top * (1 - fy) + bottom * fy


def _per_vertex(name: str, values, n: int) -> np.ndarray:
    """``values [n, 3]`` checked, as ``float32``."""
    v = np.asarray(values, dtype=np.float32)
    if v.shape != (n, 3):
        raise ValueError(f"{name} must be [{n}, 3], got shape {v.shape}")
    return v


def _corners(attrs: dict, triangles: np.ndarray) -> dict:
    """``attrs`` with the per-vertex ``colour`` and ``normal`` (``[n, 3]``, :func:`_render`'s
    ``vertex_*`` entries) expanded to the triangles' corners ``[t, 3, 3]``."""
    out = {k: v for k, v in attrs.items() if not k.startswith("vertex_")}
    for name in ("colour", "normal"):
        if f"vertex_{name}" in attrs:
            out[name] = attrs[f"vertex_{name}"][triangles]
    return out


def _texture_attributes(texture, uv, tri_uv, t: int) -> dict:
    """Check a texture and its UV layout; ``{"texture": [Ht, Wt, 3] uint8, "uv": [t, 3, 2]}``."""
    tex = np.asarray(texture)
    if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8:
        raise ValueError(f"texture must be [Ht, Wt, 3] uint8, got {tex.dtype} {tex.shape}")
    uv = np.asarray(uv, dtype=np.float32)
    tri_uv = np.asarray(tri_uv)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must be [n_uv, 2], got shape {uv.shape}")
    if tri_uv.shape != (t, 3) or not np.issubdtype(tri_uv.dtype, np.integer):
        raise ValueError(f"tri_uv must be integer [{t}, 3], got {tri_uv.dtype} {tri_uv.shape}")
    if tri_uv.size and (tri_uv.min() < 0 or tri_uv.max() >= len(uv)):
        raise ValueError(f"tri_uv indexes UVs out of range (there are {len(uv)})")
    return {"texture": np.ascontiguousarray(tex), "uv": uv[tri_uv]}


def _check_light(light_dir) -> np.ndarray:
    light = np.asarray(light_dir, dtype=np.float64).reshape(-1)
    if light.shape != (3,) or not np.all(np.isfinite(light)) or np.linalg.norm(light) == 0:
        raise ValueError(f"light_dir must be a non-zero 3-vector, got {light_dir!r}")
    return light / np.linalg.norm(light)


def _check_background(background, width, height):
    if background is None:
        return None
    bg = np.asarray(background)
    if bg.shape != (height, width, 3) or bg.dtype != np.uint8:
        raise ValueError(f"background must be [{height}, {width}, 3] uint8, got {bg.dtype} "
                         f"{bg.shape}")
    return bg


def render_colours(screen: np.ndarray, triangles: np.ndarray, width: int, height: int,
                   colours: np.ndarray | None = None, normals: np.ndarray | None = None,
                   light_dir=(0.0, 0.0, 1.0), background: np.ndarray | None = None, impl: str = "egl") -> np.ndarray:
    """Render a mesh with per-vertex colours offscreen.

    Args:
        screen: ``[n, 3] float32`` as for :func:`~fv_runtime.raster.rasterize` (pixels, top-left
            origin, y down; z positive depth). Triangles with a vertex at ``z <= 0`` are skipped;
            no back-face culling.
        triangles: ``[t, 3] int32``.
        width, height: image size in pixels.
        colours: ``[n, 3] float`` in [0, 1]; ``None`` draws light grey (:data:`DEFAULT_COLOUR`).
        normals: ``[n, 3] float`` camera-space vertex normals: Lambert plus ambient shading;
            ``None`` draws unlit (the colours as they are).
        light_dir: direction towards the light in camera space; ``(0, 0, 1)`` is from the camera.
        background: ``[H, W, 3] uint8`` image shown where no surface is.
        impl: ``"egl"`` (moderngl; falls back to numpy with a warning) or ``"numpy"``.

    Returns:
        ``[H, W, 4] uint8`` RGBA, alpha 255 on the surface and 0 elsewhere (RGB there is the
        background, or 0).

    Raises:
        ValueError: bad shapes, ranges, dtypes, or impl.
    """
    screen, triangles = check_mesh(screen, triangles)
    n = len(screen)
    attrs = {"vertex_colour": (np.broadcast_to(np.float32(DEFAULT_COLOUR), (n, 3)) if colours is None
                               else _per_vertex("colours", colours, n))}
    return _render(screen, triangles, width, height, attrs, normals, light_dir, background, impl)


def render_texture(screen: np.ndarray, triangles: np.ndarray, width: int, height: int, texture: np.ndarray,
                   uv: np.ndarray, tri_uv: np.ndarray, normals: np.ndarray | None = None,
                   light_dir=(0.0, 0.0, 1.0), background: np.ndarray | None = None, impl: str = "egl") -> np.ndarray:
    """Render a textured mesh offscreen: as :func:`render_colours`, with the colour sampled
    bilinearly from ``texture [Ht, Wt, 3] uint8`` (row 0 at the top) at ``uv [n_uv, 2]`` (v up,
    OBJ convention) through per-corner indices ``tri_uv [t, 3]``."""
    screen, triangles = check_mesh(screen, triangles)
    attrs = _texture_attributes(texture, uv, tri_uv, len(triangles))
    return _render(screen, triangles, width, height, attrs, normals, light_dir, background, impl)


def _render(screen, triangles, width, height, attrs, normals, light_dir, background, impl) -> np.ndarray:
    """Check the shared arguments and render ``attrs`` (per-vertex ``vertex_colour [n, 3]``, or
    ``texture`` + per-corner ``uv [t, 3, 2]``) with either implementation, the ``normals`` per
    vertex (``vertex_normal``); composite over ``background``."""
    width, height = raster._check_size(width, height)
    raster._check_impl(impl)
    if normals is not None:
        attrs["vertex_normal"] = _per_vertex("normals", normals, len(screen))
    light = _check_light(light_dir)
    bg = _check_background(background, width, height)
    if raster.resolve_impl(impl) == "egl":
        rgba = _render_egl(screen, triangles, attrs, light, width, height)
    else:
        rgba = _render_numpy(screen, triangles, attrs, light, width, height)
    if bg is not None:
        rgba[..., :3] = np.where(rgba[..., 3:] > 0, rgba[..., :3], bg)
    return rgba


# --------------------------------------------------------------------------- numpy


def _render_numpy(screen, triangles, attrs, light, width, height) -> np.ndarray:
    attrs = _corners(attrs, triangles)
    r = rasterize(screen, triangles, width, height, impl="numpy")
    bary = barycentrics(screen, triangles, r.tri_id).astype(np.float64)
    ii, jj = np.nonzero(r.tri_id >= 0)
    t = r.tri_id[ii, jj]
    b = bary[ii, jj][:, :, None]  # [m, 3, 1]

    def interp(name):
        return (attrs[name][t].astype(np.float64) * b).sum(axis=1)

    if "texture" in attrs:
        colour = sample_bilinear(attrs["texture"], interp("uv"))
    else:
        colour = interp("colour")
    if "normal" in attrs:
        n = interp("normal")
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
        colour = colour * (AMBIENT + DIFFUSE * np.maximum(n @ light, 0.0))[:, None]
    rgba = np.zeros((height, width, 4), np.uint8)
    rgba[ii, jj, :3] = np.round(np.clip(colour, 0.0, 1.0) * 255.0).astype(np.uint8)
    rgba[ii, jj, 3] = 255
    return rgba


# --------------------------------------------------------------------------- EGL

_FS = """#version 330
uniform bool use_texture;
uniform bool use_normal;
uniform vec3 light;
uniform float ambient;
uniform float diffuse;
uniform sampler2D tex;
in vec3 v_colour;
in vec3 v_normal;
in vec2 v_uv;
out vec4 frag;
void main() {
    vec3 c = use_texture ? texture(tex, vec2(v_uv.x, 1.0 - v_uv.y)).rgb : v_colour;
    if (use_normal) {
        float len = length(v_normal);
        vec3 n = len > 0.0 ? v_normal / len : vec3(0.0);
        c *= ambient + diffuse * max(dot(n, light), 0.0);
    }
    frag = vec4(clamp(c, 0.0, 1.0), 1.0);
}
"""

_VS = "#version 330\n" + raster.VERTEX_CLIP_GLSL + """
in vec3 in_pos;
in vec3 in_colour;
in vec3 in_normal;
in vec2 in_uv;
out vec3 v_colour;
out vec3 v_normal;
out vec2 v_uv;
void main() {
    gl_Position = screen_to_clip(in_pos);
    v_colour = in_colour;
    v_normal = in_normal;
    v_uv = in_uv;
}
"""

def _framebuffer(ctx, width, height):
    cached = raster.gl_cache().setdefault("render_fbo", {})
    key = (width, height)
    if cached.get("size") != key:
        for obj in cached.get("objects", ()):
            obj.release()
        colour = ctx.texture(key, 4, dtype="f1")
        zb = ctx.depth_renderbuffer(key)
        fbo = ctx.framebuffer(color_attachments=[colour], depth_attachment=zb)
        cached.update(size=key, objects=(fbo, colour, zb), fbo=fbo)
    return cached["fbo"]


def _render_egl(screen, triangles, attrs, light, width, height) -> np.ndarray:
    import moderngl

    ctx = raster.gl_context()
    cache = raster.gl_cache()
    if "render_prog" not in cache:
        cache["render_prog"] = ctx.program(vertex_shader=_VS, fragment_shader=_FS)
    prog = cache["render_prog"]
    fbo = _framebuffer(ctx, width, height)
    fbo.use()
    fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
    kept = front_triangles(screen, triangles)
    if len(kept):
        if "uv" in attrs:  # texture coordinates per corner: every corner a vertex of its own
            k, corners = len(kept), triangles[kept]
            normal = (attrs["vertex_normal"][corners].reshape(-1, 3) if "vertex_normal" in attrs
                      else np.zeros((3 * k, 3)))
            data = np.concatenate([screen[corners].reshape(-1, 3), np.zeros((3 * k, 3)), normal,
                                   attrs["uv"][kept].reshape(-1, 2)], axis=1)
            indices = None
        else:  # per-vertex colours and normals: the vertices once, the triangles as indices
            n = len(screen)
            normal = attrs.get("vertex_normal", np.zeros((n, 3), np.float32))
            data = np.concatenate([screen, attrs["vertex_colour"], normal, np.zeros((n, 2), np.float32)], axis=1)
            indices = ctx.buffer(np.ascontiguousarray(triangles[kept], dtype=np.int32).tobytes())
        data = np.ascontiguousarray(data, dtype=np.float32)
        prog["size"].value = (float(width), float(height))
        prog["depth_ab"].value = raster.depth_ab(*depth_range(screen, triangles[kept]))
        prog["light"].value = tuple(float(x) for x in light)
        prog["ambient"].value = AMBIENT
        prog["diffuse"].value = DIFFUSE
        prog["use_normal"].value = "vertex_normal" in attrs
        prog["use_texture"].value = "texture" in attrs
        release = []
        if "texture" in attrs:
            tex_img = attrs["texture"]
            tex = ctx.texture((tex_img.shape[1], tex_img.shape[0]), 3, tex_img.tobytes(),
                              alignment=1)
            tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            tex.repeat_x = tex.repeat_y = False
            tex.use(location=0)
            prog["tex"].value = 0
            release.append(tex)
        vbo = ctx.buffer(data.tobytes())
        vao = ctx.vertex_array(prog, [(vbo, "3f 3f 3f 2f", "in_pos", "in_colour", "in_normal", "in_uv")],
                               index_buffer=indices, index_element_size=4)
        if indices is not None:
            release.append(indices)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        ctx.depth_func = "<"
        vao.render(moderngl.TRIANGLES)
        for obj in [vao, vbo, *release]:
            obj.release()
    raw = np.frombuffer(fbo.read(components=4, attachment=0), np.uint8)
    return raw.reshape(height, width, 4).copy()
