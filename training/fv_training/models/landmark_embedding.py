"""Where the 468 MediaPipe face-mesh landmarks lie on our model's surface.

Method: render the mean face and a set of random faces of the model from several views (by
default with Lambert shading on grey; ``fv-train embed`` renders them photo-like, with random
SH light, a procedural background and eyes and mouth painted behind the mesh's holes, as
:mod:`fv_training.synth.synthetic_faces` does); run the ONNX face detector and landmark model on each
render; back-project every landmark through the triangle-id buffer to its triangle and
perspective-correct barycentrics at the landmark's sub-pixel position, which name the same
surface point on every face of the topology; map those onto the mean face, take the
per-landmark median over all renders where the landmark falls on the mesh, and snap the
median to the nearest point of the surface (triangle + barycentrics).

Weights come from how well the embedding explains the detections: project it on every
rendered face with that render's pose and measure the distance to the detected landmark in
inter-ocular distances; with ``r`` the root-median-square of those over all renders,
``w = 1 / (1 + (r / RESIDUAL_SCALE)^2)``. Face-oval landmarks, which follow the silhouette
and so move over the surface with the pose, and landmarks that MediaPipe places
inconsistently across identities get low weights by this rule. Landmarks never seen on the
mesh get weight 0.
"""

from __future__ import annotations

import dataclasses
import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fv_runtime.camera import euler_to_matrix, model_to_screen
from fv_runtime.detect import LEFT_EYE_OUTER, RIGHT_EYE_OUTER, NoFaceError, find_faces
from fv_runtime.raster import point_barycentrics, rasterize
from fv_runtime.render import render_colours, vertex_normals

from ..synth.synthetic_faces import render_photo_like

log = logging.getLogger(__name__)

N_LANDMARKS = 468
RESIDUAL_SCALE = 0.01  # a landmark whose reprojection error is 1% of the eye distance gets weight 1/2
EMBED_FACES = 24  # random faces (besides the mean) whose renders build the default embedding
DEFAULT_VIEWS = ((0, 0), (-20, 0), (20, 0), (0, -12), (0, 12), (-35, 0), (35, 0), (-15, 10), (15, -10))


class EmbeddingError(RuntimeError):
    """The embedding cannot be built (models missing, no landmark found on any view)."""


@dataclass(frozen=True)
class LandmarkEmbedding:
    """Attributes:
    lm_vertices: ``[468, 3] int32`` the corners of the triangle each landmark lies on.
    lm_bary: ``[468, 3] float32`` barycentric coordinates in that triangle.
    lm_weight: ``[468] float32`` fitting weight in [0, 1].
    spread_cm: ``[468] float32`` median distance of the per-view points from their median.
    views_seen: ``[468] int32`` in how many renders the landmark fell on the mesh.
    residual_iod: ``[468] float32`` root-median-square reprojection error over all renders, in
        inter-ocular distances (what the weight is computed from).
    depth_offset_iod: ``[468] float32`` median over all renders of MediaPipe's z minus the
        embedding's relative depth ``f (d - d_mean) / d_mean`` (both centred), in inter-ocular
        distances: the detector's depth bias, which the fit subtracts.
    """

    lm_vertices: np.ndarray
    lm_bary: np.ndarray
    lm_weight: np.ndarray
    spread_cm: np.ndarray
    views_seen: np.ndarray
    residual_iod: np.ndarray | None = None
    depth_offset_iod: np.ndarray | None = None


BACKGROUND_GREY = 110  # of :func:`render_view`


def render_view(vertices, colours, triangles, yaw_deg, pitch_deg, size=512, focal=1400.0, distance=60.0,
                background: np.ndarray | None = None):
    """Render the face from a view: returns (``[size,size,3] uint8`` RGB, screen ``[n,3]``,
    pose ``[6]``, camera ``[3]``). ``background``: ``[size, size, 3] uint8`` behind the face
    (plain grey when ``None``)."""
    pose = np.array([np.radians(pitch_deg), np.radians(yaw_deg), 0, 0, 0, -distance], np.float64)
    centre = vertices.mean(axis=0)
    pose[3:] = -euler_to_matrix(pose[:3]) @ centre + np.array([0, 0, -distance])
    camera = np.array([focal, size / 2, size / 2])
    screen = model_to_screen(vertices, pose, camera)
    cam_normals = vertex_normals(vertices, triangles) @ euler_to_matrix(pose[:3]).T
    if background is None:
        background = np.full((size, size, 3), BACKGROUND_GREY, np.uint8)
    rgba = render_colours(screen, triangles, size, size, np.clip(colours, 0, 1),
                          normals=cam_normals.astype(np.float32), light_dir=(0.3, 0.4, 1.0), background=background)
    return rgba[..., :3].copy(), screen, pose, camera


def _point_on_surface(xy, tri, screen, vertices, triangles):
    """The model-frame surface point under image point ``xy [2]`` in triangle ``tri``."""
    return _bary_on_surface(xy, tri, screen, triangles) @ vertices[triangles[tri]]


def closest_surface_points(points, vertices, triangles):
    """For each of ``points [L,3]``: the nearest point on the mesh as (triangle index ``[L]``,
    barycentrics ``[L,3]``). Exact point-triangle distance over the triangles near the point."""
    v = vertices.astype(np.float64)
    tri_centres = v[triangles].mean(axis=1)
    out_tri = np.zeros(len(points), np.int64)
    out_bary = np.zeros((len(points), 3))
    for i, p in enumerate(np.asarray(points, np.float64)):
        near = np.argsort(((tri_centres - p) ** 2).sum(1))[:64]
        best = (np.inf, 0, None)
        for t in near:
            q, bary = _closest_on_triangle(p, *v[triangles[t]])
            d = ((q - p) ** 2).sum()
            if d < best[0]:
                best = (d, t, bary)
        out_tri[i], out_bary[i] = best[1], best[2]
    return out_tri, out_bary


def _closest_on_triangle(p, a, b, c):
    """Closest point to ``p`` on triangle abc and its barycentrics (Ericson, RTCD §5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0 and d2 <= 0:
        return a, np.array([1.0, 0, 0])
    bp = p - b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0 and d4 <= d3:
        return b, np.array([0, 1.0, 0])
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        t = d1 / (d1 - d3)
        return a + t * ab, np.array([1 - t, t, 0])
    cp = p - c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0 and d5 <= d6:
        return c, np.array([0, 0, 1.0])
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        t = d2 / (d2 - d6)
        return a + t * ac, np.array([1 - t, 0, t])
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return b + t * (c - b), np.array([0, 1 - t, t])
    denom = 1.0 / (va + vb + vc)
    s, t = vb * denom, vc * denom
    return a + s * ab + t * ac, np.array([1 - s - t, s, t])


def _bary_on_surface(xy, tri, screen, triangles) -> np.ndarray:
    """Perspective-correct barycentrics ``[3]`` of image point ``xy`` in triangle ``tri``."""
    return point_barycentrics(screen, triangles, np.array([tri]), np.asarray(xy, np.float64)[None])[0]


def build_landmark_embedding(vertices, colours, triangles, detector_session, landmark_session,
                             views=DEFAULT_VIEWS, size=512, faces=(), render=None) -> LandmarkEmbedding:
    """Run the method of the module docstring.

    Args:
        vertices, colours: ``[n, 3]`` the mean face (cm) and its albedo; the embedding lives on it.
        triangles: ``[t, 3]``.
        detector_session, landmark_session: the two ONNX sessions.
        views: ``(yaw, pitch)`` degrees of the renders.
        size: render side in pixels.
        faces: more ``(vertices, colours)`` in the same topology (other identities and
            expressions); their renders add samples (as triangle + barycentrics, mapped onto
            the mean face) and residuals for the weights.
        render: ``render(vertices, colours, yaw, pitch, size) -> (image, screen, pose, camera)``;
            default :func:`render_view` (grey background, Lambert light).
    """
    render = render or (lambda v, c, yaw, pitch, sz: render_view(v, c, triangles, yaw, pitch, size=sz))
    meshes = [(vertices, colours), *faces]
    samples = [[] for _ in range(N_LANDMARKS)]  # per landmark: points on the mean face
    observed = []  # (mesh index, screen-space pose, camera, detected [468, 2])
    for mi, (verts, cols) in enumerate(meshes):
        for yaw, pitch in views:
            image, screen, pose, camera = render(verts, cols, yaw, pitch, size)
            try:
                face = find_faces(image, detector_session, landmark_session, image_name=f"view {yaw},{pitch}")[0]
            except NoFaceError:
                log.warning("face %d: no face detected in the render at yaw %s, pitch %s", mi, yaw, pitch)
                continue
            detected = face.landmarks[:, :2] + np.float32(0.5)  # OpenCV pixel indices -> continuous
            observed.append((mi, pose, camera, detected, face.landmarks[:, 2].astype(np.float64)))
            tri_id = rasterize(screen, triangles, size, size).tri_id
            for k, (x, y) in enumerate(detected):
                i, j = int(np.floor(y)), int(np.floor(x))
                if 0 <= i < size and 0 <= j < size and tri_id[i, j] >= 0:
                    t = tri_id[i, j]
                    samples[k].append(_bary_on_surface((x, y), t, screen, triangles) @ vertices[triangles[t]])
        log.info("face %d of %d: %d views, %d landmarks seen", mi + 1, len(meshes), len(views),
                 sum(1 for s in samples if s))
    seen = np.array([len(s) for s in samples], np.int32)
    if (seen == 0).all():
        raise EmbeddingError("no landmark was found on any render of the face")
    median = np.array([np.median(s, axis=0) if s else vertices.mean(0) for s in samples])
    spread = np.array([np.median(np.linalg.norm(np.asarray(s) - m, axis=1)) if s else np.inf
                       for s, m in zip(samples, median)], np.float32)
    tri, bary = closest_surface_points(median, vertices, triangles)
    residual, depth_offset = _residuals(meshes, observed, triangles[tri], bary)
    weight = np.where(seen > 0, 1.0 / (1.0 + (residual / RESIDUAL_SCALE) ** 2), 0.0)
    return LandmarkEmbedding(
        lm_vertices=triangles[tri].astype(np.int32),
        lm_bary=bary.astype(np.float32),
        lm_weight=weight.astype(np.float32),
        spread_cm=np.where(np.isfinite(spread), spread, -1).astype(np.float32),
        views_seen=seen,
        residual_iod=residual.astype(np.float32),
        depth_offset_iod=depth_offset.astype(np.float32),
    )


def _residuals(meshes, observed, lm_vertices, lm_bary) -> tuple[np.ndarray, np.ndarray]:
    """Per landmark, over all renders, in inter-ocular distances: the root-median-square
    distance between the embedding projected on each rendered face and the detection, and the
    median bias of the detection's z against the embedding's relative depth."""
    errs, depth_bias = [], []
    for mi, pose, camera, detected, z in observed:
        points = np.einsum("lk,lkc->lc", lm_bary, meshes[mi][0][lm_vertices].astype(np.float64))
        iod = np.linalg.norm(detected[RIGHT_EYE_OUTER] - detected[LEFT_EYE_OUTER])
        screen = model_to_screen(points, pose, camera)
        errs.append(np.linalg.norm(screen[:, :2] - detected, axis=1) / iod)
        rel = camera[0] * (screen[:, 2] - screen[:, 2].mean()) / screen[:, 2].mean()
        depth_bias.append((z - z.mean() - rel) / iod)
    return np.sqrt(np.median(np.square(errs), axis=0)), np.median(depth_bias, axis=0)


MEDIAPIPE_SOURCES = {"face_detector": "face_detection_short_range.tflite", "face_landmarks": "face_landmark.tflite"}


def mediapipe_sessions(mediapipe_dir, work_dir):
    """Convert the two MediaPipe models of ``mediapipe_dir`` to ONNX in ``work_dir`` and return
    their onnxruntime sessions ``(detector, landmarks)``."""
    import onnxruntime as ort

    from fv_export.tflite_to_onnx import convert_tflite

    sessions = []
    for name, source in MEDIAPIPE_SOURCES.items():
        src = Path(mediapipe_dir) / source
        if not src.is_file():
            raise EmbeddingError(f"{src} does not exist (the MediaPipe models are needed for the embedding)")
        out = convert_tflite(src, Path(work_dir) / f"{name}.onnx", name, {})
        sessions.append(ort.InferenceSession(str(out.onnx_path), providers=["CPUExecutionProvider"]))
    return tuple(sessions)


def embed_model(model, mediapipe_dir, n_faces: int = EMBED_FACES, seed: int = 0):
    """``model`` (:class:`~fv_export.base_model_file.BaseModelArrays`) with the landmark
    embedding added (and recorded in ``meta["landmark_embedding"]``): built from renders of the
    mean face and of ``n_faces`` random faces of the model (N(0, 1) identity and albedo, half
    expression)."""
    if model.landmarks_68 is None:  # the photo-like renders paint eyes and mouth at them
        raise EmbeddingError(f"model {model.meta.get('name', '?')} has no 68-point landmarks (its source model had "
                             "none): the photo-like renders of the embedding need them")
    rng = np.random.default_rng(seed)
    faces = []
    for _ in range(n_faces):
        shape, exp, tex = (rng.standard_normal(len(s)) * s for s in (model.shape_std, model.exp_std, model.tex_std))
        verts = model.mean_shape.reshape(-1) + shape @ model.shape_basis + 0.5 * exp @ model.exp_basis
        faces.append((verts.reshape(-1, 3), (model.mean_tex.reshape(-1) + tex @ model.tex_basis).reshape(-1, 3)))
    def render(verts, cols, yaw, pitch, size):  # photo-like: SH light, background, painted eyes and mouth
        image, _, pose, camera = render_view(verts, cols, model.triangles, yaw, pitch, size=size)
        image, screen = render_photo_like(verts, cols, model.triangles, model.landmarks_68, pose, camera, size, rng)
        return image, screen, pose, camera

    with tempfile.TemporaryDirectory() as tmp:
        det, lms = mediapipe_sessions(mediapipe_dir, tmp)
        emb = build_landmark_embedding(model.mean_shape, model.mean_tex, model.triangles, det, lms, faces=faces,
                                       render=render)
    meta = dict(model.meta)
    seen = emb.spread_cm[emb.spread_cm >= 0]
    meta["landmark_embedding"] = {
        "method": "median back-projection of MediaPipe landmarks over photo-like renders of the mean face and "
                  "random faces; weights from the reprojection residuals (fv_training.models.landmark_embedding)",
        "views": [list(v) for v in DEFAULT_VIEWS],
        "faces": 1 + n_faces,
        "seed": seed,
        "median_spread_cm": round(float(np.median(seen)), 4) if len(seen) else None,
        "median_residual_iod": round(float(np.median(emb.residual_iod)), 5),
        "depth_offset_rms_iod": round(float(np.sqrt(np.mean(emb.depth_offset_iod ** 2))), 5),
        "residual_scale_iod": RESIDUAL_SCALE,
        "unused": int((emb.lm_weight == 0).sum()),
    }
    return dataclasses.replace(model, lm_vertices=emb.lm_vertices, lm_bary=emb.lm_bary,
                               lm_weight=emb.lm_weight, lm_depth_offset=emb.depth_offset_iod, meta=meta)
