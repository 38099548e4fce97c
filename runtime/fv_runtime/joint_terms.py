"""The per-view terms of the joint stage of :mod:`fv_runtime.multi_view` (one identity from many
photos; docs/multi_view.md): the summed loss of the views and its gradients from the bundle's
single-view graphs (:func:`joint_gradient`), and what weighs or starts each view's terms: the
grown face outline (:func:`grown_face_mask`), the turned views' face-oval weights
(:func:`oval_weights`) and a view's least-squares light (:func:`solve_light`)."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from .camera import euler_to_matrix, model_to_camera, model_to_screen
from .detect import FACE_OVAL
from .fitting import Fitter, PhotoView
from .raster import barycentrics, raster_thread, rasterize
from .render import vertex_normals
from .sh import sh_basis

LIGHT_BAND2 = np.array([9 * c + i for c in range(3) for i in range(4, 9)])  # band-2 entries of light [27]


def joint_gradient(fitter: Fitter, views: Sequence[PhotoView], shared: dict[str, np.ndarray],
                   per_view: Sequence[dict[str, np.ndarray]], rngs: Sequence[np.random.Generator] | None = None,
                   photometric: bool = True, w_shape: float | None = None, w_tex: float | None = None,
                   lm_weights: Sequence[np.ndarray] | None = None, lms_scale: float = 1.0,
                   data_weights: Sequence[float] | None = None, w_exp: float | None = None,
                   w_light2: float = 0.0, pipeline: bool = True, depth_scale: float = 1.0
                   ) -> tuple[float, dict[str, np.ndarray], list[dict[str, np.ndarray]], list[float]]:
    """The summed loss of ``views`` and its gradients, from the bundle's single-view graphs.

    Args:
        fitter: whose bundle and config (weights, pixel budget) the graphs run with.
        views: the photos' :class:`PhotoView` s.
        shared: ``shape [n_shape]`` and, with ``photometric``, ``tex [n_tex]`` (float32).
        per_view: per view, ``exp [n_exp]``, ``pose [6]`` and, with ``photometric``, ``light [27]``.
        rngs: per view, the generator of its pixel sampling (used where more pixels are covered
            than ``max_pixels``); default generators seeded from the config's seed.
        photometric: ``fit_photo`` (landmarks + photometric) or ``fit_landmarks`` (landmarks).
        w_shape, w_tex: the regularisers' weights for the whole sum (default the config's); each
            view is fed a ``1 / len(views)`` share.
        lm_weights: per view, ``[468] float32`` landmark weights (default the embedding's).
        lms_scale: multiplies the landmark terms' weights (2-D and depth) of every view.
        data_weights: per view, a factor on its data terms (landmarks and photometric; default 1).
        w_exp: the weight of every view's expression regulariser ``w_exp |exp_k|^2`` (default the
            config's; each view has its own expression, so it is not shared out).
        w_light2: with ``photometric``, ``w_light2 |light_k[band 2]|^2`` is added to every view's
            loss (:data:`LIGHT_BAND2`; computed here, not in the graph).
        depth_scale: multiplies the depth term's weight of every view (on top of ``lms_scale``).
        pipeline: with ``photometric`` and several views, rasterize the next view's mesh in the
            process's raster thread (:func:`fv_runtime.raster.raster_thread`) while this view's
            graph runs; the same numbers as one view after the other (tested).

    Returns:
        ``(loss, shared gradients, per-view gradients, per-view losses)``; the shared gradients
        are the sums over the views.
    """
    cfg = fitter.config
    n = len(views)
    ws = (cfg.w_shape if w_shape is None else w_shape) / n
    wt = (cfg.w_tex if w_tex is None else w_tex) / n
    if rngs is None:
        rngs = [np.random.default_rng(cfg.seed + k) for k in range(n)]
    total, losses = 0.0, []
    g_shared = {k: np.zeros_like(v, dtype=np.float32) for k, v in shared.items()}
    g_views = []
    params = [{**shared, **own} for own in per_view]

    def pixels(k):  # view k's rasterization and pixel sample at its parameters
        view = views[k]
        return fitter.photo_pixels(view.camera, view.crop, view.face_mask, params[k], rngs[k],
                                   what=f"the mesh in {view.image.name}")

    pool = raster_thread() if photometric and pipeline and n > 1 else None
    pending = pool.submit(pixels, 0) if pool is not None else None
    for k, (view, own) in enumerate(zip(views, per_view)):
        p = params[k]
        if photometric:
            feeds = fitter.photo_feeds(view.target, view.depth, view.camera, w_shape=ws, w_tex=wt)
        else:
            feeds = fitter.landmark_feeds(view.target, view.depth, view.camera, w_shape=ws)
        if w_exp is not None:
            feeds["w_exp"] = np.asarray(w_exp, np.float32)
        scale = 1.0 if data_weights is None else float(data_weights[k])
        for name, extra in (("w_lms", 1.0), ("w_depth", depth_scale)):
            feeds[name] = np.asarray(feeds[name] * (lms_scale * scale * extra), np.float32)
        if photometric:
            feeds["w_photo"] = np.asarray(feeds["w_photo"] * scale, np.float32)
        if lm_weights is not None:
            feeds["lm_weight"] = np.asarray(lm_weights[k], np.float32)
        if photometric:
            if pending is not None:
                px = pending.result()  # raises the view's StageStop, in the views' order
                pending = pool.submit(pixels, k + 1) if k + 1 < n else None
            else:
                px = pixels(k)
            loss, grads, _ = fitter.photo_run(feeds, px, p)
        else:
            loss, grads, _ = fitter.landmark_gradient(feeds, p)
        if photometric and w_light2:
            band2 = np.asarray(p["light"], np.float64)[LIGHT_BAND2]
            loss = float(loss) + w_light2 * float(band2 @ band2)
            grads = dict(grads)
            grads["light"] = np.asarray(grads["light"], np.float32).copy()
            grads["light"][LIGHT_BAND2] += (2.0 * w_light2 * band2).astype(np.float32)
        total += loss
        losses.append(loss)
        for name in g_shared:
            g_shared[name] += grads[name]
        g_views.append({name: grads[name] for name in own})
    return total, g_shared, g_views, losses


def solve_light(fitter: Fitter, view: PhotoView, shape: np.ndarray, exp: np.ndarray, tex: np.ndarray,
                pose: np.ndarray) -> np.ndarray | None:
    """``[27] float32``: the light that minimises the photometric term of ``view`` (the squared
    RGB error over the covered pixels inside ``view.face_mask``) for the mesh of ``shape``,
    ``exp``, ``tex`` under ``pose``, shaded as the ``fit_photo`` graph shades it (albedo and
    normal interpolated perspective-correctly, the normal renormalised, order-2 SH per channel);
    ``None`` where fewer than 100 pixels are covered."""
    size = fitter.config.render_size
    face = fitter.model.evaluate(shape, exp, tex)
    tris = fitter.model.triangles
    screen = model_to_screen(face.vertices, pose, view.camera)
    tri_id = rasterize(screen, tris, size, size, impl=fitter.config.impl).tri_id
    inside = (tri_id >= 0) & view.face_mask
    if inside.sum() < 100:
        return None
    bary = barycentrics(screen, tris, tri_id)[inside]  # [p, 3]
    corners = tris[tri_id[inside]]  # [p, 3]
    normals = vertex_normals(model_to_camera(face.vertices, pose), tris)
    n = np.einsum("pk,pkc->pc", bary, normals[corners])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    albedo = np.einsum("pk,pkc->pc", bary, face.colours[corners])
    basis = sh_basis(n)  # [p, 9]
    rgb = view.crop.rgb[inside].astype(np.float64)
    light = np.zeros((3, 9))
    for c in range(3):
        a = albedo[:, c:c + 1] * basis
        light[c] = np.linalg.lstsq(a.T @ a + 1e-6 * np.eye(9), a.T @ rgb[:, c], rcond=None)[0]
    return light.reshape(-1).astype(np.float32)


def grown_face_mask(view: PhotoView, grow: float) -> np.ndarray:
    """``[R, R] bool``: the crop pixels of ``view`` inside its detected face outline (the convex
    hull of the face-oval landmarks) scaled by ``1 + grow`` about the outline's centroid, and
    inside the photo."""
    points = view.target[list(FACE_OVAL)].astype(np.float64) - 0.5
    centre = points.mean(0)
    hull = cv2.convexHull(((points - centre) * (1.0 + grow) + centre).astype(np.float32))
    mask = np.zeros(view.face_mask.shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(hull).astype(np.int32), 1)
    return (mask > 0) & view.crop.valid


def oval_weights(fitter: Fitter, shape: np.ndarray, pose: np.ndarray, falloff: float) -> np.ndarray:
    """``[468] float32`` the embedding's landmark weights with the face-oval ones of a view at
    ``pose [6]`` scaled by ``clip(c / c0, 0, 1) ** falloff``, 1 where ``c >= c0`` (see :class:`~fv_runtime.multi_view.JointConfig`), the
    normals those of the neutral face of ``shape``."""
    weights = np.asarray(fitter.lm_weight, np.float32).copy()
    if falloff == 0:
        return weights
    verts = fitter.model.evaluate(shape).vertices
    normals = vertex_normals(verts, fitter.model.triangles)
    oval = np.asarray(FACE_OVAL)
    idx, bary = fitter.lm_vertices[oval], fitter.lm_bary[oval]
    points = (verts[idx] * bary[..., None]).sum(1)
    nrm = (normals[idx] * bary[..., None]).sum(1)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12

    def facing(angles):
        r = euler_to_matrix(np.asarray(angles, np.float64))
        cam = points @ r.T + pose[3:]
        ray = -cam / (np.linalg.norm(cam, axis=1, keepdims=True) + 1e-12)
        return ((nrm @ r.T) * ray).sum(1)

    c, c0 = facing(pose[:3]), facing(np.zeros(3))
    # no worse than unturned: 1; else the cosine's share of the unturned one (0 where that is edge-on)
    ratio = np.where(c >= c0, 1.0, np.clip(c / np.where(c0 > 1e-3, c0, np.inf), 0.0, 1.0))
    weights[oval] *= (ratio ** falloff).astype(np.float32)
    return weights


def debiased_targets(fitter: Fitter, view: PhotoView, exp: np.ndarray, pose: np.ndarray, lean: float,
                     depth_lean: float) -> tuple[np.ndarray, np.ndarray]:
    """``view``'s landmark targets with the detector's lean toward the mean face taken out:
    ``(target [468, 2]``, ``depth [468])`` crop pixels.

    The detector puts a landmark at ``d = t - lean (t - m)`` plus an error of its own (``t``
    the true face's, ``m`` the mean face's under the same expression ``exp`` and ``pose [6]``,
    here the view's phase-1 ones), so ``(d - lean m) / (1 - lean)`` is the estimate of ``t``;
    ``depth_lean`` the same for the relative depths."""
    points = fitter._landmark_points(fitter.model.evaluate(None, exp).vertices)
    screen = model_to_screen(points, pose, view.camera)
    z = screen[:, 2].astype(np.float64)
    mean_depth = view.camera[0] * (z - z.mean()) / z.mean()
    target = (view.target - lean * screen[:, :2]) / (1.0 - lean)
    depth = (view.depth - depth_lean * mean_depth) / (1.0 - depth_lean)
    return target.astype(np.float32), depth.astype(np.float32)
