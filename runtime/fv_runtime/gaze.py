"""Gaze: two angles per eye fitted after the base fit from the iris centres (docs/eyes.md).

For each eye the bundle's eyeball (:mod:`fv_runtime.eyes`), placed on the fitted identity, turns
about its centre by ``(yaw, pitch)``; its iris centre is moved into the camera by the fitted head
pose and projected. The angles minimise

    E(yaw, pitch) = |project(R_head p_iris(yaw, pitch) + t) - q|^2 / sigma_px^2 + |(yaw, pitch)|^2 / sigma_deg^2

with ``q`` the iris model's centre (:mod:`fv_runtime.iris`), by Gauss-Newton with the analytic
Jacobian (:func:`iris_residuals`; a test checks it against finite differences). ``sigma_px`` is
a fraction of the iris radius the iris model saw, so the weak prior counts the same at any photo
size.

**Anchoring.** The eyeballs are placed by the fitted identity, whose eye openings follow the
468 face landmarks; on real photos those can sit several pixels from the eye the iris model sees
(glasses, small eyes), and the iris then reads as turned (both eyes towards the nose: crossed).
The iris model also finds the eye's contour on its own crop. With ``anchor`` (off by default,
:data:`ANCHOR`: it helps the real photos and costs the renders, docs/eyes.md) each eyeball is
moved in the image plane, at its depth, by :data:`ANCHOR_WEIGHT` times the shift of the mean of
its first 16 contour points from the fitted face's same 16 landmarks
(:data:`fv_runtime.iris.CONTOUR_LANDMARKS`, projected), less the shift renders show between the
two (:data:`CONTOUR_BIAS`), at most :data:`ANCHOR_MAX`, towards the opening the iris model sees
(:func:`anchor_eyes`).

By default both eyes are solved jointly (:func:`fit_eyes`, the 4 angles) with a binocular
prior: real eyes fixate one point, so the two gaze rays nearly meet. Its two terms
(:func:`binocular_residuals`)

    ((yaw_L - yaw_R) - v_yaw)^2 / sigma_vergence^2 + ((pitch_L - pitch_R) - v_pitch)^2 / sigma_disparity^2

hold the vergence and the vertical disparity near ``(v_yaw, v_pitch)``, theirs when both eyes
fixate the camera's centre (:func:`fixation_angles`: a few degrees of vergence at 0.5-2 m, no
disparity). They leave the common gaze (where both look) to the irises.

ARKit's eye-look weights from the gaze (:func:`eye_look_weights`): Apple does not give an angle
for weight 1; fv takes :data:`EYE_LOOK_FULL_DEG` for all four directions (eyeLookOut/In from the
yaw, towards the ear or the nose; eyeLookUp/Down from the pitch), clipped to [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import euler_to_matrix, model_to_screen
from .contract import Names
from .eyes import EYE_NAMES, N_EYES, PlacedEyes, eye_model_of, gaze_rotation, gaze_rotation_and_derivatives
from .iris import CONTOUR_LANDMARKS, EyeLandmarks, available as iris_available, eye_landmarks

EYE_LOOK_FULL_DEG = 34.5  # ARKit eyeLook* weight 1 at this angle (as ARKit's recordings relate them, docs/eyes.md)
GAZE_LIMIT_DEG = 50.0  # the fitted angles are clipped to +-this
PRIOR_DEG = 25.0  # sigma_deg of the weak prior towards the rest gaze
PIXEL_SIGMA_IRIS = 0.1  # sigma_px as a fraction of the detected iris radius
ITERATIONS = 10
BINOCULAR = True  # fit_gaze solves both eyes jointly with the binocular prior (docs/eyes.md)
SIGMA_VERGENCE_DEG = 1.0  # the iris step's sigma of (yaw_L - yaw_R) about the camera fixation's
SIGMA_DISPARITY_DEG = 0.5  # the iris step's sigma of (pitch_L - pitch_R) about the camera fixation's
ANCHOR = False  # fit_gaze moves the eyeballs towards the iris model's eye contour (anchor_eyes; off: docs/eyes.md)
ANCHOR_MAX = 0.5  # the anchoring's largest move, model units (cm)
ANCHOR_WEIGHT = 0.5  # the fraction of the contour's shift the eyeballs move by (the two estimates averaged)
#: the iris model's contour less the same landmarks of the true face on renders (benchmarks/gaze_eval.py's
#: generator, seeds 5000-5011, 24 eyes), (towards the nose, down) in eye-corner distances: taken off the shift
CONTOUR_BIAS = (0.053, 0.014)


@dataclass(frozen=True)
class GazeFit:
    """The fitted gaze of both eyes.

    Attributes:
        angles: ``[2, 2] float64`` (yaw, pitch) degrees per eye (0: the subject's left).
        iris_target: ``[2, 2] float64`` the iris model's centres, continuous image pixels.
        iris_fitted: ``[2, 2] float64`` the fitted eyeballs' iris centres projected.
        iris_radius: ``[2] float64`` the iris model's iris radii, pixels.
        eyes: the iris model's points (:class:`~fv_runtime.iris.EyeLandmarks` per eye).
        placed: the eyeballs on the identity (:class:`~fv_runtime.eyes.PlacedEyes`).
    """

    angles: np.ndarray
    iris_target: np.ndarray
    iris_fitted: np.ndarray
    iris_radius: np.ndarray
    eyes: tuple[EyeLandmarks, EyeLandmarks]
    placed: PlacedEyes

    def as_dict(self) -> dict:
        """JSON-ready: per eye ``{"yaw": deg, "pitch": deg, "iris_px": [x, y], "error_px": e}``."""
        return {name: {"yaw": round(float(self.angles[e, 0]), 3), "pitch": round(float(self.angles[e, 1]), 3),
                       "iris_px": [round(float(v), 3) for v in self.iris_target[e]],
                       "error_px": round(float(np.linalg.norm(self.iris_fitted[e] - self.iris_target[e])), 3)}
                for e, name in enumerate(EYE_NAMES)}


def iris_residuals(angles_deg: np.ndarray, centre: np.ndarray, scale: float, lever: np.ndarray,
                   pose: np.ndarray, camera: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One eye's projected iris centre less ``target [2]`` (continuous pixels): ``(r [2], J [2,
    2])``, ``J`` the derivative by ``(yaw, pitch)`` in degrees. ``centre [3]``, ``scale``, ``lever
    [3]``: the placed eyeball (:class:`~fv_runtime.eyes.PlacedEyes`); ``pose [6]``, ``camera [3]``
    as in :mod:`fv_runtime.camera`."""
    r, dr_yaw, dr_pitch = gaze_rotation_and_derivatives(angles_deg)
    head = euler_to_matrix(pose[:3])
    p = head @ (centre + scale * r @ lever) + np.asarray(pose[3:], np.float64)
    dp = head @ (scale * np.stack([dr_yaw @ lever, dr_pitch @ lever], 1))  # [3, 2], per degree
    f, cx, cyy = (float(c) for c in camera)
    d = -p[2]
    uv = np.array([cx + f * p[0] / d, cyy - f * p[1] / d])
    jp = np.array([[f / d, 0.0, f * p[0] / d ** 2], [0.0, -f / d, -f * p[1] / d ** 2]])
    return uv - np.asarray(target, np.float64), jp @ dp


def fit_eye(centre, scale, lever, pose, camera, target, sigma_px: float, prior_deg: float = PRIOR_DEG,
            iterations: int = ITERATIONS) -> np.ndarray:
    """``[2]`` (yaw, pitch) degrees of one eye by Gauss-Newton on the energy of the module
    docstring (from the rest gaze, clipped to +-:data:`GAZE_LIMIT_DEG`)."""
    a = np.zeros(2)
    for _ in range(iterations):
        r, j = iris_residuals(a, centre, scale, lever, pose, camera, target)
        h = j.T @ j / sigma_px ** 2 + np.eye(2) / prior_deg ** 2
        g = j.T @ r / sigma_px ** 2 + a / prior_deg ** 2
        step = np.linalg.solve(h, g)
        a = np.clip(a - step, -GAZE_LIMIT_DEG, GAZE_LIMIT_DEG)
        if np.abs(step).max() < 1e-3:
            break
    return a


def fixation_angles(centres: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``[2, 2] float64`` (yaw, pitch) degrees turning each eye's rest gaze (``+z`` of the model
    frame, :func:`~fv_runtime.eyes.gaze_rotation`) from its centre ``centres [2, 3]`` (model
    frame) to the camera's centre, the head at ``pose [6]``: the angles of both eyes fixating the
    camera."""
    pose = np.asarray(pose, np.float64)
    camera_in_model = euler_to_matrix(pose[:3]).T @ -pose[3:]
    d = camera_in_model - np.asarray(centres, np.float64)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return np.degrees(np.stack([np.arctan2(d[:, 0], d[:, 2]), np.arcsin(np.clip(d[:, 1], -1, 1))], 1))


def binocular_residuals(angles_deg: np.ndarray, fixation_deg: np.ndarray, sigma_vergence: float = SIGMA_VERGENCE_DEG,
                        sigma_disparity: float = SIGMA_DISPARITY_DEG) -> tuple[np.ndarray, np.ndarray]:
    """The binocular prior (module docstring) at ``angles_deg [2, 2]`` (yaw, pitch per eye) about
    the vergence and disparity of ``fixation_deg [2, 2]`` (:func:`fixation_angles`): ``(r [2],
    J [2, 4])``, ``J`` by ``(yaw_L, pitch_L, yaw_R, pitch_R)``."""
    a, f = np.asarray(angles_deg, np.float64), np.asarray(fixation_deg, np.float64)
    k = np.array([1.0 / sigma_vergence, 1.0 / sigma_disparity])
    r = k * ((a[0] - a[1]) - (f[0] - f[1]))
    j = np.zeros((2, 4))
    j[[0, 1], [0, 1]], j[[0, 1], [2, 3]] = k, -k
    return r, j


def fit_eyes(placed: PlacedEyes, pose, camera, target: np.ndarray, sigma_px, prior_deg: float = PRIOR_DEG,
             sigma_vergence: float = SIGMA_VERGENCE_DEG, sigma_disparity: float = SIGMA_DISPARITY_DEG,
             iterations: int = ITERATIONS) -> np.ndarray:
    """``[2, 2]`` (yaw, pitch) degrees of both eyes of ``placed`` jointly by Gauss-Newton (from the
    rest gaze, clipped to +-:data:`GAZE_LIMIT_DEG`): each eye's iris term (``target [2, 2]``
    continuous pixels, ``sigma_px [2]``) and rest prior as in :func:`fit_eye`, and the binocular
    prior (:func:`binocular_residuals`) about the camera fixation's vergence."""
    fixation = fixation_angles(placed.centres, pose)
    sigma_px = np.broadcast_to(np.asarray(sigma_px, np.float64), (N_EYES,))
    a = np.zeros((N_EYES, 2))
    for _ in range(iterations):
        h, g = np.eye(4) / prior_deg ** 2, a.ravel() / prior_deg ** 2
        for e in range(N_EYES):
            r, j = iris_residuals(a[e], placed.centres[e], placed.scales[e], placed.iris[e], pose, camera, target[e])
            s = slice(2 * e, 2 * e + 2)
            h[s, s] += j.T @ j / sigma_px[e] ** 2
            g[s] += j.T @ r / sigma_px[e] ** 2
        rb, jb = binocular_residuals(a, fixation, sigma_vergence, sigma_disparity)
        h += jb.T @ jb
        g += jb.T @ rb
        step = np.linalg.solve(h, g)
        a = np.clip(a - step.reshape(N_EYES, 2), -GAZE_LIMIT_DEG, GAZE_LIMIT_DEG)
        if np.abs(step).max() < 1e-3:
            break
    return a


def anchor_eyes(placed: PlacedEyes, eyes, face_contour_px: np.ndarray, pose, camera, max_move: float | None = None,
                weight: float | None = None, bias=None) -> tuple[PlacedEyes, np.ndarray]:
    """``placed`` with each eyeball moved in the camera's image plane (at its depth) by ``weight``
    times the shift of the mean of the iris model's first 16 eye-contour points (``eyes[e].contour``,
    OpenCV pixel indices) from the fitted face's ``face_contour_px [2, 16, 2]`` (continuous pixels,
    the same landmarks; point 0 the outer corner, 8 the inner), less ``bias`` (towards the nose,
    down; in corner distances), the move clipped to ``max_move`` model units; and the moves ``[2,
    3]`` (model frame). ``None``: :data:`ANCHOR_MAX`, :data:`ANCHOR_WEIGHT`, :data:`CONTOUR_BIAS`."""
    max_move = ANCHOR_MAX if max_move is None else max_move
    weight = ANCHOR_WEIGHT if weight is None else weight
    bias = np.asarray(CONTOUR_BIAS if bias is None else bias, np.float64)
    pose = np.asarray(pose, np.float64)
    head = euler_to_matrix(pose[:3])
    f = float(camera[0])
    moves = np.zeros((N_EYES, 3))
    for e in range(N_EYES):
        face = np.asarray(face_contour_px[e], np.float64)
        width = max(float(np.linalg.norm(face[8] - face[0])), 1e-9)
        nasal = (face[8] - face[0]) / width
        down = np.array([-nasal[1], nasal[0]])
        down = down if down[1] >= 0 else -down  # image y grows down
        shift = weight * ((np.asarray(eyes[e].contour[:16, :2], np.float64) + 0.5).mean(0) - face.mean(0)
                          - width * (bias[0] * nasal + bias[1] * down))
        depth = -(head @ placed.centres[e] + pose[3:])[2]
        move = head.T @ np.array([shift[0], -shift[1], 0.0]) * depth / f
        norm = np.linalg.norm(move)
        moves[e] = move if norm <= max_move else move * (max_move / norm)
    return PlacedEyes(centres=placed.centres + moves, scales=placed.scales, rest=placed.rest, iris=placed.iris), moves


def face_contour_px(bundle, vertices: np.ndarray, pose, camera) -> np.ndarray | None:
    """``[2, 16, 2]`` the fitted face's landmarks at :data:`fv_runtime.iris.CONTOUR_LANDMARKS`
    (``vertices [n, 3]`` model frame, through the bundle's landmark embedding), projected
    (continuous pixels); ``None`` where the embedding has fewer than the 468 landmarks."""
    if Names.LM_VERTICES not in bundle.manifest.arrays or Names.LM_BARY not in bundle.manifest.arrays:
        return None
    corners, bary = bundle.array(Names.LM_VERTICES), bundle.array(Names.LM_BARY)
    if len(corners) < 468:
        return None
    idx = np.asarray(CONTOUR_LANDMARKS)
    pts = (np.asarray(vertices, np.float64)[corners[idx]] * bary[idx][..., None]).sum(2)  # [2, 16, 3]
    return model_to_screen(pts.reshape(-1, 3), np.asarray(pose, np.float64),
                           np.asarray(camera, np.float64))[:, :2].reshape(N_EYES, 16, 2)


def fit_gaze(bundle, image_rgb: np.ndarray, landmarks: np.ndarray, neutral: np.ndarray, pose: np.ndarray,
             camera: np.ndarray, binocular: bool = BINOCULAR, face_vertices: np.ndarray | None = None,
             anchor: bool = ANCHOR) -> GazeFit | None:
    """The gaze of the face with ``landmarks [468, 2+]`` (OpenCV pixel indices) in ``image_rgb``,
    fitted with identity ``neutral [n_vertices, 3]`` (the fitted shape, no expression), head
    ``pose [6]`` and ``camera [3]`` (the photo's); ``None`` for a bundle without eyes or iris model.
    ``binocular``: both eyes jointly with the binocular prior (:func:`fit_eyes`), else each eye
    alone (:func:`fit_eye`). ``anchor``: the eyeballs moved behind the iris model's eye contour
    (:func:`anchor_eyes`), the fitted face's contour landmarks taken from ``face_vertices [n, 3]``
    (the fitted face with its expression; ``None``: ``neutral``)."""
    model = eye_model_of(bundle)
    if model is None or not iris_available(bundle):
        return None
    placed = model.place(neutral)
    eyes = eye_landmarks(bundle, image_rgb, landmarks)
    if anchor:
        contour = face_contour_px(bundle, neutral if face_vertices is None else face_vertices, pose, camera)
        if contour is not None:
            placed, _ = anchor_eyes(placed, eyes, contour, pose, camera)
    target = np.array([e.centre + 0.5 for e in eyes])  # OpenCV indices -> continuous pixels
    radius = np.array([max(e.radius, 0.5) for e in eyes])
    if binocular:
        angles = fit_eyes(placed, pose, camera, target, PIXEL_SIGMA_IRIS * radius)
    else:
        angles = np.array([fit_eye(placed.centres[e], placed.scales[e], placed.iris[e], pose, camera, target[e],
                                   PIXEL_SIGMA_IRIS * radius[e]) for e in range(N_EYES)])
    fitted = np.array([iris_residuals(angles[e], placed.centres[e], placed.scales[e], placed.iris[e], pose, camera,
                                      target[e])[0] for e in range(N_EYES)]) + target
    return GazeFit(angles=angles, iris_target=target, iris_fitted=fitted, iris_radius=radius, eyes=eyes, placed=placed)


def eye_look_weights(angles: np.ndarray) -> dict[str, float]:
    """ARKit's eight eyeLook weights from ``angles [2, 2]`` (yaw, pitch degrees; eye 0 the
    subject's left): weight 1 at :data:`EYE_LOOK_FULL_DEG`. The left eye looks out (towards its
    ear, +x) for yaw > 0, the right eye in (towards the nose) for yaw > 0."""
    def w(x: float) -> float:
        return round(float(np.clip(x / EYE_LOOK_FULL_DEG, 0.0, 1.0)), 4)

    out = {}
    for e, side in enumerate(("Left", "Right")):
        yaw, pitch = (float(v) for v in angles[e])
        toward_ear = yaw if e == 0 else -yaw
        out.update({f"eyeLookDown{side}": w(-pitch), f"eyeLookIn{side}": w(-toward_ear),
                    f"eyeLookOut{side}": w(toward_ear), f"eyeLookUp{side}": w(pitch)})
    return out


def with_eye_look(arkit: dict[str, float] | None, gaze: GazeFit | None) -> dict[str, float] | None:
    """``arkit`` (the read-out weights, or ``None``) with the eyeLook weights replaced by the
    gaze's (:func:`eye_look_weights`); unchanged without a gaze."""
    if arkit is None or gaze is None:
        return arkit
    return {**arkit, **{k: v for k, v in eye_look_weights(gaze.angles).items() if k in arkit}}


__all__ = ["GazeFit", "anchor_eyes", "binocular_residuals", "face_contour_px", "eye_look_weights", "fit_eye", "fit_eyes", "fit_gaze", "fixation_angles",
           "gaze_rotation", "iris_residuals", "with_eye_look"]
