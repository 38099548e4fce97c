"""Step 1 of the registration: 3-D landmarks of a sample, from the runtime's MediaPipe graphs on
the RGB frames of a coarse capture (lifted through depth) or on renders of a scan (lifted
through the triangle-id buffer)."""

from __future__ import annotations

import numpy as np
from fv_runtime.raster import rasterize

from ..models.landmark_embedding import BACKGROUND_GREY, _bary_on_surface, render_view
from ..synth.hybrid_dataset import CoarseCapture
from .template import RegisterConfig, RegistrationError, Template


def lift_with_depth(lm_xy: np.ndarray, depth: np.ndarray, rgb_intrinsics, depth_intrinsics,
                    window: int = 2, max_spread: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Lift image landmarks to camera-frame 3-D points through a registered depth frame.

    Args:
        lm_xy: ``[k, 2]`` continuous pixel coordinates in the colour frame.
        depth: ``[h, w]`` depth in cm along the view axis, 0 = no data.
        rgb_intrinsics, depth_intrinsics: ``(f, cx, cy)`` of the two frames (one camera centre).
        window: half-size of the depth window; the median of its valid depths is used.
        max_spread: drop a landmark whose window's valid depths spread more than this (cm).

    Returns:
        (``[k, 3] float64`` camera-frame points (camera looks down -z, y up), ``[k] bool`` valid).
    """
    f, cx, cy = (float(c) for c in rgb_intrinsics)
    fd, cxd, cyd = (float(c) for c in depth_intrinsics)
    rays = np.stack([(lm_xy[:, 0] - cx) / f, -(lm_xy[:, 1] - cy) / f], axis=1)  # X/d, Y/d
    u = rays[:, 0] * fd + cxd
    v = -rays[:, 1] * fd + cyd
    h, w = depth.shape
    out = np.zeros((len(lm_xy), 3))
    valid = np.zeros(len(lm_xy), bool)
    for k, (x, y) in enumerate(zip(u, v)):
        j, i = int(np.floor(x)), int(np.floor(y))
        if not (0 <= i < h and 0 <= j < w):
            continue
        patch = depth[max(i - window, 0):i + window + 1, max(j - window, 0):j + window + 1]
        vals = patch[patch > 0]
        if not len(vals) or vals.max() - vals.min() > max_spread:
            continue
        d = float(np.median(vals))
        out[k] = (rays[k, 0] * d, rays[k, 1] * d, -d)
        valid[k] = True
    return out, valid


def _median_landmarks(per_view: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per-landmark median of ``[k, 3]`` estimates (NaN = not seen) over views: (``[k, 3]``,
    ``[k] bool`` seen at least once)."""
    stack = np.stack(per_view)
    valid = np.isfinite(stack[..., 0]).any(0)
    out = np.zeros((stack.shape[1], 3))
    out[valid] = np.nanmedian(stack[:, valid], axis=0)
    return out, valid


def capture_landmarks(capture: CoarseCapture, template: Template, config: RegisterConfig) -> tuple[np.ndarray, np.ndarray]:
    """3-D landmarks of a coarse capture in its cloud's frame: the per-landmark median over the
    frames where it was detected and lifted. Returns (``[468, 3]``, ``[468] bool`` valid)."""
    per_frame = []
    for j in range(len(capture.rgb)):
        try:
            xy = template.detect(capture.rgb[j], f"{capture.name} frame {j}", config.refine_landmarks)
        except RegistrationError:
            continue
        pts, ok = lift_with_depth(xy, capture.depth[j], capture.rgb_intrinsics, capture.depth_intrinsics,
                                  config.depth_window, config.max_depth_spread)
        pose = np.asarray(capture.frame_poses[j], np.float64)
        pts = pts @ pose[:3, :3].T + pose[:3, 3]
        pts[~ok] = np.nan
        per_frame.append(pts)
    if not per_frame:
        raise RegistrationError(f"{capture.name}: no face found in any of its {len(capture.rgb)} frames")
    return _median_landmarks(per_frame)


SCAN_VIEWS = ((0.0, 0.0), (-15.0, 0.0), (15.0, 0.0), (0.0, -10.0), (0.0, 10.0))
"""(yaw, pitch) degrees of the renderings a scan's landmarks are detected on."""


def mesh_landmarks(vertices: np.ndarray, triangles: np.ndarray, colours: np.ndarray, template: Template,
                   name: str, size: int = 512, views=SCAN_VIEWS, impl: str = "egl",
                   paint_holes: bool = True, refine: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """3-D landmarks of a coloured mesh facing +z: detected on renderings from a few views
    around the front, each lifted through its triangle-id buffer onto the surface, then the
    per-landmark median over the views (``impl``: the rasterizer, ``"egl"`` falling back to
    ``"numpy"``). With ``paint_holes``, each view is detected twice: the second time with eyes
    and a mouth interior painted behind the mesh where the first detection put them (a scan's
    eyes and mouth are holes, which the detector has never seen on a face). ``refine``: the
    bundle's landmark refiner moves the final detections (:meth:`Template.detect`). Returns
    (``[468, 3]``, ``[468] bool`` valid)."""
    from fv_runtime.detect import EYE_CONTOURS, INNER_LIPS

    from ..synth.synthetic_faces import paint_eyes_and_mouth

    v = np.asarray(vertices, np.float64)
    extent = float(np.linalg.norm(v.max(0) - v.min(0)))
    distance = 3.0 * extent  # the face fills about half the image at focal 1.4 size
    per_view = []
    for yaw, pitch in views:
        rgb, screen, _, _ = render_view(v.astype(np.float32), colours, triangles, yaw, pitch, size=size,
                                        focal=1.4 * size, distance=distance)
        label = f"{name} (yaw {yaw:g}, pitch {pitch:g})"
        try:
            xy = template.detect(rgb, label, refine and not paint_holes)
            if paint_holes:
                background = paint_eyes_and_mouth(np.full_like(rgb, BACKGROUND_GREY),
                                                  [xy[list(e)] for e in EYE_CONTOURS], xy[list(INNER_LIPS)],
                                                  np.random.default_rng(0))
                rgb, _, _, _ = render_view(v.astype(np.float32), colours, triangles, yaw, pitch, size=size,
                                           focal=1.4 * size, distance=distance, background=background)
                xy = template.detect(rgb, label, refine)
        except RegistrationError:
            continue
        raster = rasterize(screen, triangles.astype(np.int32), size, size, impl=impl)
        out = np.full((len(xy), 3), np.nan)
        for k, (x, y) in enumerate(xy):
            i, j = int(np.floor(y)), int(np.floor(x))
            if 0 <= i < size and 0 <= j < size and raster.tri_id[i, j] >= 0:
                t = int(raster.tri_id[i, j])
                out[k] = _bary_on_surface((x, y), t, screen, triangles) @ v[triangles[t]]
        per_view.append(out)
    if not per_view:
        raise RegistrationError(f"no face found on any rendering of {name}")
    return _median_landmarks(per_view)
