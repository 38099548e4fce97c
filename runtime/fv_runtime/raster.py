"""Triangle-id rasterization: which triangle is nearest at each pixel centre, and its depth.

Visibility is discrete (docs/design.md §5): fitting rasterizes outside the gradient graph and feeds the
triangle-id image into it; the graph recomputes barycentrics from the pixel centres and the
projected vertices. :func:`barycentrics` is the numpy reference of that computation.

Conventions shared by every function here:

- ``screen [n, 3] float32``: x, y in pixels (origin at the image's top-left corner, x right,
  y down; pixel ``(i, j)`` has its centre at ``(j + 0.5, i + 0.5)``) and z, the positive
  camera-space depth of a pinhole camera.
- Coverage is tested at pixel centres; the nearest surface wins, depth interpolated
  perspective-correctly (1/z linear in screen space, as a GL perspective depth buffer).
  There is no back-face culling; a triangle with any vertex at ``z <= 0`` is skipped.
- ``impl="egl"`` (moderngl on a headless EGL context, one per thread and reused) and ``impl="numpy"``
  (vectorised reference) share one signature; when no EGL context can be made, ``"egl"``
  falls back to numpy and says so once in the log.
"""

from __future__ import annotations

import logging
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

IMPLS = ("egl", "numpy")
_CHUNK_CANDIDATES = 1 << 21  # candidate pixels per numpy chunk (bounds memory)


@dataclass(frozen=True)
class Raster:
    """The result of :func:`rasterize`.

    Attributes:
        tri_id: ``[H, W] int32`` index of the visible triangle, ``-1`` in the background.
        depth: ``[H, W] float32`` camera depth of the visible surface (positive), ``+inf``
            in the background.
    """

    tri_id: np.ndarray
    depth: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """``[H, W] bool``: True where a triangle covers the pixel centre."""
        return self.tri_id >= 0


# --------------------------------------------------------------------------- validation


def check_mesh(screen: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate and convert ``screen [n, 3]`` and ``triangles [t, 3]``.

    Returns ``(screen float32 [n, 3], triangles int32 [t, 3])``; raises ``ValueError`` naming
    the problem (wrong shape, indices out of range, non-finite referenced vertices).
    """
    screen = np.asarray(screen)
    triangles = np.asarray(triangles)
    if screen.ndim != 2 or screen.shape[1] != 3:
        raise ValueError(f"screen must be [n, 3], got shape {screen.shape}")
    if not np.issubdtype(screen.dtype, np.number):
        raise ValueError(f"screen must be numeric, got dtype {screen.dtype}")
    if triangles.ndim != 2 or triangles.shape[1] != 3:
        raise ValueError(f"triangles must be [t, 3], got shape {triangles.shape}")
    if triangles.size and not np.issubdtype(triangles.dtype, np.integer):
        raise ValueError(f"triangles must be integer indices, got dtype {triangles.dtype}")
    triangles = triangles.astype(np.int32, copy=False)
    if triangles.size:
        lo, hi = int(triangles.min()), int(triangles.max())
        if lo < 0 or hi >= screen.shape[0]:
            raise ValueError(
                f"triangles index vertices {lo}..{hi} but screen has {screen.shape[0]} vertices")
        finite = np.isfinite(screen).all(axis=1)
        if not finite.all() and not finite[triangles].all():
            raise ValueError("screen has non-finite coordinates at vertices used by triangles")
    return np.ascontiguousarray(screen, dtype=np.float32), np.ascontiguousarray(triangles)


def _check_size(width: int, height: int) -> tuple[int, int]:
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    return int(width), int(height)


def _check_impl(impl: str) -> None:
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")


def front_triangles(screen: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """``[k] int64`` indices of the triangles whose three vertices have ``z > 0``."""
    if not len(triangles):
        return np.zeros(0, np.int64)
    return np.flatnonzero(np.all(screen[triangles, 2] > 0, axis=1))


def depth_range(screen: np.ndarray, triangles: np.ndarray) -> tuple[float, float]:
    """``(near, far)`` planes that enclose every vertex of ``triangles`` with a margin."""
    z = screen[triangles, 2]
    zmin, zmax = float(z.min()), float(z.max())
    return zmin * 0.99, max(zmax * 1.01, zmin * 1.0001)


# --------------------------------------------------------------------------- EGL context

_ctx_failed = False
_ctx_error = [""]
_warned = False
_raster_pool: dict[int, ThreadPoolExecutor] = {}  # by process id: a forked child has not its parent's thread
_raster_pool_lock = threading.Lock()


def raster_thread() -> ThreadPoolExecutor:
    """The process's one thread that rasterizes beside a graph run (phases 2-3's fused steps, the
    joint stage's views), made on first use and kept, with its EGL context, for every fit (a
    thread and a context per fitter would be made again for each)."""
    with _raster_pool_lock:
        pid = os.getpid()
        if pid not in _raster_pool:
            _raster_pool.clear()
            _raster_pool[pid] = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fv-raster")
        return _raster_pool[pid]


_local = threading.local()  # this thread's context (.ctx) and the GL objects made in it (.cache)


def gl_context():
    """This thread's moderngl EGL context, created on its first use in the thread; ``None`` if
    impossible (once one cannot be made, no thread makes another; a thread keeps the one it
    has). One per thread: a context is current in one thread, and ``track`` renders its
    overlay in a thread of its own (docs/tracking.md)."""
    global _ctx_failed
    ctx = getattr(_local, "ctx", None)
    if ctx is None and not _ctx_failed:  # a thread whose context works keeps it
        try:
            import moderngl

            ctx = moderngl.create_standalone_context(backend="egl", require=330)
            log.debug("EGL context: %s", ctx.info.get("GL_RENDERER"))
        except Exception as e:  # noqa: BLE001 - any failure means "no GL here"
            _ctx_failed = True
            log.debug("no EGL context: %s", e)
            _ctx_error[0] = f"{type(e).__name__}: {e}"
            return None
        _local.ctx, _local.cache = ctx, {}
    return ctx


def release_gl_context() -> None:
    """Release this thread's context and the GL objects kept with it (a thread that rendered
    calls this before it ends; the next :func:`gl_context` in it makes a new one)."""
    ctx = getattr(_local, "ctx", None)
    if ctx is not None:
        _local.ctx, _local.cache = None, {}
        ctx.release()


def gl_cache() -> dict:
    """The GL objects (programs, framebuffers) kept by name for reuse with this thread's
    :func:`gl_context`, which must have been made."""
    return _local.cache


def egl_available() -> bool:
    """True when a moderngl EGL context can be made in this process."""
    return gl_context() is not None


def egl_error() -> str:
    """Why the EGL context could not be made (empty when it could, or was not tried)."""
    return _ctx_error[0]


def resolve_impl(impl: str) -> str:
    """``impl`` after the EGL fallback: ``"numpy"`` when ``"egl"`` is asked but unavailable
    (logging a warning the first time)."""
    global _warned
    _check_impl(impl)
    if impl == "egl" and gl_context() is None:
        if not _warned:
            log.warning("EGL context unavailable (%s); falling back to the numpy rasterizer",
                        egl_error() or "unknown error")
            _warned = True
        return "numpy"
    return impl


# Clip space: x, y map pixels to NDC (window y = image y, so rows read back top-first),
# w = z gives perspective-correct interpolation, and z_clip = a*z + b makes the depth buffer
# store a + b/z (monotonic in z, linear in 1/z).
VERTEX_CLIP_GLSL = """
uniform vec2 size;
uniform vec2 depth_ab;
vec4 screen_to_clip(vec3 p) {
    return vec4((2.0 * p.x / size.x - 1.0) * p.z, (2.0 * p.y / size.y - 1.0) * p.z,
                depth_ab.x * p.z + depth_ab.y, p.z);
}
"""

_ID_VS = "#version 330\n" + VERTEX_CLIP_GLSL + """
in vec3 in_pos;
void main() { gl_Position = screen_to_clip(in_pos); }
"""

_ID_FS = """#version 330
layout(location = 0) out int out_id;
layout(location = 1) out float out_depth;
void main() {
    out_id = gl_PrimitiveID + 1;
    out_depth = 1.0 / gl_FragCoord.w;
}
"""

def depth_ab(near: float, far: float) -> tuple[float, float]:
    """Coefficients ``(a, b)`` of ``z_clip = a*z + b`` mapping ``near -> -1``, ``far -> +1``."""
    return (far + near) / (far - near), -2.0 * far * near / (far - near)


def _id_framebuffer(ctx, width: int, height: int):
    cached = gl_cache().setdefault("id_fbo", {})
    key = (width, height)
    if cached.get("size") != key:
        for obj in cached.get("objects", ()):
            obj.release()
        tid = ctx.texture(key, 1, dtype="i4")
        dep = ctx.texture(key, 1, dtype="f4")
        zb = ctx.depth_renderbuffer(key)
        fbo = ctx.framebuffer(color_attachments=[tid, dep], depth_attachment=zb)
        cached.update(size=key, objects=(fbo, tid, dep, zb), fbo=fbo)
    return cached["fbo"]


def _rasterize_egl(screen, triangles, kept, width, height) -> Raster:
    import moderngl

    ctx = gl_context()
    cache = gl_cache()
    if "id_prog" not in cache:
        cache["id_prog"] = ctx.program(vertex_shader=_ID_VS, fragment_shader=_ID_FS)
    prog = cache["id_prog"]
    fbo = _id_framebuffer(ctx, width, height)
    fbo.use()
    fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
    if len(kept):
        tris = np.ascontiguousarray(triangles[kept], dtype=np.int32)
        prog["size"].value = (float(width), float(height))
        prog["depth_ab"].value = depth_ab(*depth_range(screen, tris))
        vbo = ctx.buffer(screen.tobytes())
        ibo = ctx.buffer(tris.tobytes())
        vao = ctx.vertex_array(prog, [(vbo, "3f", "in_pos")], index_buffer=ibo,
                               index_element_size=4)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        ctx.depth_func = "<"
        vao.render(moderngl.TRIANGLES)
        for obj in (vao, ibo, vbo):
            obj.release()
    raw = np.frombuffer(fbo.read(components=1, attachment=0, dtype="i4"), np.int32)
    ids = raw.reshape(height, width)
    tri_id = np.full((height, width), -1, np.int32)
    hit = ids > 0
    tri_id[hit] = kept[ids[hit] - 1]
    depth = np.frombuffer(fbo.read(components=1, attachment=1, dtype="f4"), np.float32)
    depth = np.where(hit, depth.reshape(height, width), np.float32(np.inf)).astype(np.float32)
    return Raster(tri_id=tri_id, depth=depth)


# --------------------------------------------------------------------------- numpy


def _double_area(p: np.ndarray) -> np.ndarray:
    """``[k] float64`` signed double area ``cross(p1 - p0, p2 - p0)`` of ``p [k, 3, 2]``."""
    u, w = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    return u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]


def _rasterize_numpy(screen, triangles, kept, width, height) -> Raster:
    tri_id = np.full(height * width, -1, np.int64)
    zbuf = np.full(height * width, np.inf, np.float64)
    if not len(kept):
        return Raster(tri_id.reshape(height, width).astype(np.int32),
                      zbuf.reshape(height, width).astype(np.float32))
    v = screen.astype(np.float64)[triangles[kept]]  # [k, 3, 3]
    xy, inv_z = v[..., :2], 1.0 / v[..., 2]
    area = _double_area(xy)
    # pixel-centre bounding boxes: columns j with xmin <= j + 0.5 <= xmax
    j0 = np.maximum(np.ceil(xy[..., 0].min(1) - 0.5), 0)
    j1 = np.minimum(np.floor(xy[..., 0].max(1) - 0.5), width - 1)
    i0 = np.maximum(np.ceil(xy[..., 1].min(1) - 0.5), 0)
    i1 = np.minimum(np.floor(xy[..., 1].max(1) - 0.5), height - 1)
    ok = (area != 0) & (j1 >= j0) & (i1 >= i0)
    idx = np.flatnonzero(ok)
    if not len(idx):
        return Raster(tri_id.reshape(height, width).astype(np.int32),
                      zbuf.reshape(height, width).astype(np.float32))
    bw = (j1 - j0 + 1)[idx].astype(np.int64)
    bh = (i1 - i0 + 1)[idx].astype(np.int64)
    # bin by power-of-two box size so that padding wastes at most 4x
    key = np.ceil(np.log2(bw)).astype(np.int64) * 64 + np.ceil(np.log2(bh)).astype(np.int64)
    order = np.argsort(key, kind="stable")
    keys_sorted = key[order]
    starts = np.flatnonzero(np.r_[True, keys_sorted[1:] != keys_sorted[:-1]])
    ends = np.r_[starts[1:], len(order)]
    for s, e in zip(starts, ends):
        group = order[s:e]
        gw, gh = int(bw[group].max()), int(bh[group].max())
        step = max(1, _CHUNK_CANDIDATES // (gw * gh))
        for c in range(0, len(group), step):
            sel = idx[group[c:c + step]]
            _raster_chunk(xy[sel], inv_z[sel], area[sel], kept[sel], j0[sel], i0[sel],
                          gw, gh, width, height, tri_id, zbuf)
    return Raster(tri_id.reshape(height, width).astype(np.int32),
                  zbuf.reshape(height, width).astype(np.float32))


def _raster_chunk(xy, inv_z, area, tids, j0, i0, gw, gh, width, height, tri_id, zbuf):
    """Rasterize ``k`` triangles over padded ``gh x gw`` boxes into the flat buffers."""
    jj = j0[:, None, None] + np.arange(gw)[None, None, :]  # [k, 1, gw]
    ii = i0[:, None, None] + np.arange(gh)[None, :, None]  # [k, gh, 1]
    px, py = jj + 0.5, ii + 0.5
    sgn = np.sign(area)[:, None, None]
    inside = (jj < width) & (ii < height)
    lam = []
    for a, b in ((1, 2), (2, 0), (0, 1)):  # edge function opposite vertex 0, 1, 2
        ax, ay = xy[:, a, 0, None, None], xy[:, a, 1, None, None]
        dx = (xy[:, b, 0] - xy[:, a, 0])[:, None, None] * sgn
        dy = (xy[:, b, 1] - xy[:, a, 1])[:, None, None] * sgn
        w = dx * (py - ay) - dy * (px - ax)
        # tie rule for centres exactly on an edge: neighbours across a shared edge see it
        # in opposite directions, so exactly one of them takes the pixel
        top_left = (dy < 0) | ((dy == 0) & (dx > 0))
        inside &= (w > 0) | ((w == 0) & top_left)
        lam.append(w)
    k, r, c = np.nonzero(inside)
    if not len(k):
        return
    aa = np.abs(area)[k]
    l0, l1, l2 = (lam[m][k, r, c] / aa for m in range(3))
    iz = l0 * inv_z[k, 0] + l1 * inv_z[k, 1] + l2 * inv_z[k, 2]
    depth = 1.0 / iz
    pix = (i0[k] + r).astype(np.int64) * width + (j0[k] + c).astype(np.int64)
    t = tids[k]
    # per pixel keep the nearest fragment (lowest triangle index on ties)
    o = np.lexsort((t, depth, pix))
    pix, depth, t = pix[o], depth[o], t[o]
    first = np.r_[True, pix[1:] != pix[:-1]]
    pix, depth, t = pix[first], depth[first], t[first]
    cur_d, cur_t = zbuf[pix], tri_id[pix]
    win = (depth < cur_d) | ((depth == cur_d) & ((cur_t < 0) | (t < cur_t)))
    zbuf[pix[win]] = depth[win]
    tri_id[pix[win]] = t[win]


# --------------------------------------------------------------------------- public API


def rasterize(screen: np.ndarray, triangles: np.ndarray, width: int, height: int,
              impl: str = "egl") -> Raster:
    """Rasterize triangles by their nearest surface at each pixel centre.

    Args:
        screen: ``[n, 3] float32`` x, y in pixels (top-left origin, y down), z positive depth.
        triangles: ``[t, 3] int32`` vertex indices.
        width, height: image size in pixels.
        impl: ``"egl"`` (moderngl; falls back to numpy with a warning) or ``"numpy"``.

    Returns:
        :class:`Raster` with ``tri_id [H, W] int32`` (-1 background) and ``depth [H, W]
        float32`` (+inf background).

    Raises:
        ValueError: bad shapes, out-of-range indices, non-finite vertices, bad size or impl.
    """
    width, height = _check_size(width, height)
    _check_impl(impl)
    screen, triangles = check_mesh(screen, triangles)
    kept = front_triangles(screen, triangles)
    if resolve_impl(impl) == "egl":
        return _rasterize_egl(screen, triangles, kept, width, height)
    return _rasterize_numpy(screen, triangles, kept, width, height)


def barycentrics(screen: np.ndarray, triangles: np.ndarray, tri_id: np.ndarray) -> np.ndarray:
    """Perspective-correct barycentric coordinates at each covered pixel centre.

    With screen-space weights ``l_k`` at the pixel centre ``(j + 0.5, i + 0.5)``, the result is
    ``b_k = (l_k / z_k) / sum_m (l_m / z_m)``, so ``sum_k b_k * attr_k`` interpolates an
    attribute linearly over the 3-D triangle.

    Args:
        screen: ``[n, 3] float32`` as for :func:`rasterize`.
        triangles: ``[t, 3] int32``.
        tri_id: ``[H, W] int`` triangle index per pixel, -1 for background.

    Returns:
        ``[H, W, 3] float32``; zeros in the background. Not clamped: a pixel centre that the
        rasterizer assigned to a triangle within rounding of its edge may get a tiny negative.
    """
    screen, triangles = check_mesh(screen, triangles)
    tri_id = np.asarray(tri_id)
    if tri_id.ndim != 2 or not np.issubdtype(tri_id.dtype, np.integer):
        raise ValueError(f"tri_id must be an integer [H, W] image, got {tri_id.dtype} "
                         f"{tri_id.shape}")
    height, width = tri_id.shape
    out = np.zeros((height, width, 3), np.float32)
    ii, jj = np.nonzero(tri_id >= 0)
    if not len(ii):
        return out
    t = tri_id[ii, jj].astype(np.int64)
    if t.max() >= len(triangles):
        raise ValueError(f"tri_id refers to triangle {t.max()} but there are {len(triangles)}")
    out[ii, jj] = point_barycentrics(screen, triangles, t, np.stack([jj + 0.5, ii + 0.5], 1))
    return out


def point_barycentrics(screen: np.ndarray, triangles: np.ndarray, tri: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Perspective-correct barycentric coordinates of image points in given triangles (the
    numpy reference of the gradient graphs' interpolation, docs/design.md §5).

    Args:
        screen: ``[n, 3]`` as for :func:`rasterize` (pixels, positive depth).
        triangles: ``[t, 3] int``.
        tri: ``[m] int`` a triangle per point.
        xy: ``[m, 2]`` image points (continuous pixels).

    Returns:
        ``[m, 3] float64``: ``b_k = (l_k / z_k) / sum_j (l_j / z_j)`` with ``l`` the screen-space
        (affine) barycentrics; zeros for a degenerate triangle.
    """
    v = np.asarray(screen, np.float64)[np.asarray(triangles)[np.asarray(tri)]]  # [m, 3, 3]
    xy = np.asarray(xy, np.float64)
    px, py = xy[:, 0], xy[:, 1]
    area = _double_area(v[..., :2])
    lam = []
    for a, b in ((1, 2), (2, 0), (0, 1)):  # edge function opposite vertex 0, 1, 2
        dx, dy = v[:, b, 0] - v[:, a, 0], v[:, b, 1] - v[:, a, 1]
        lam.append(dx * (py - v[:, a, 1]) - dy * (px - v[:, a, 0]))
    lam = np.stack(lam, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = lam / area[:, None]
        w = lam / v[:, :, 2]
        bary = w / w.sum(axis=1, keepdims=True)
    return np.nan_to_num(bary, nan=0.0, posinf=0.0, neginf=0.0)
