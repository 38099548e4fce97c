"""Gaze: two angles per eye fitted after the base fit from the iris centres (docs/eyes.md).

For each eye the bundle's eyeball (:mod:`fv_runtime.eyes`), placed on the fitted identity, turns
about its centre by ``(yaw, pitch)``; its iris centre is moved into the camera by the fitted head
pose and projected. The angles minimise

    E(yaw, pitch) = |project(R_head p_iris(yaw, pitch) + t) - q|^2 / sigma_px^2 + |(yaw, pitch)|^2 / sigma_deg^2

with ``q`` the iris model's centre (:mod:`fv_runtime.iris`), by Gauss-Newton with the analytic
Jacobian (:func:`iris_residuals`; a test checks it against finite differences). ``sigma_px`` is
a fraction of the iris radius the iris model saw, so the weak prior counts the same at any photo
size.

ARKit's eye-look weights from the gaze (:func:`eye_look_weights`): Apple does not give an angle
for weight 1; fv takes :data:`EYE_LOOK_FULL_DEG` for all four directions (eyeLookOut/In from the
yaw, towards the ear or the nose; eyeLookUp/Down from the pitch), clipped to [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import euler_to_matrix
from .eyes import EYE_NAMES, N_EYES, PlacedEyes, eye_model_of, gaze_rotation
from .iris import EyeLandmarks, available as iris_available, eye_landmarks

EYE_LOOK_FULL_DEG = 30.0  # ARKit eyeLook* weight 1 at this angle (fv's choice, docs/eyes.md)
GAZE_LIMIT_DEG = 50.0  # the fitted angles are clipped to +-this
PRIOR_DEG = 25.0  # sigma_deg of the weak prior towards the rest gaze
PIXEL_SIGMA_IRIS = 0.1  # sigma_px as a fraction of the detected iris radius
ITERATIONS = 10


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
    yaw, pitch = np.radians(np.asarray(angles_deg, np.float64))
    cy_, sy_, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    ry = np.array([[cy_, 0, sy_], [0, 1, 0], [-sy_, 0, cy_]])
    rx = np.array([[1, 0, 0], [0, cp, sp], [0, -sp, cp]])
    dry = np.array([[-sy_, 0, cy_], [0, 0, 0], [-cy_, 0, -sy_]])
    drx = np.array([[0, 0, 0], [0, -sp, cp], [0, -cp, -sp]])
    head = euler_to_matrix(pose[:3])
    p = head @ (centre + scale * ry @ rx @ lever) + np.asarray(pose[3:], np.float64)
    dp = head @ (scale * np.stack([dry @ rx @ lever, ry @ drx @ lever], 1)) * (np.pi / 180.0)  # [3, 2]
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


def fit_gaze(bundle, image_rgb: np.ndarray, landmarks: np.ndarray, neutral: np.ndarray, pose: np.ndarray,
             camera: np.ndarray) -> GazeFit | None:
    """The gaze of the face with ``landmarks [468, 2+]`` (OpenCV pixel indices) in ``image_rgb``,
    fitted with identity ``neutral [n_vertices, 3]`` (the fitted shape, no expression), head
    ``pose [6]`` and ``camera [3]`` (the photo's); ``None`` for a bundle without eyes or iris model."""
    model = eye_model_of(bundle)
    if model is None or not iris_available(bundle):
        return None
    placed = model.place(neutral)
    eyes = eye_landmarks(bundle, image_rgb, landmarks)
    target = np.array([e.centre + 0.5 for e in eyes])  # OpenCV indices -> continuous pixels
    radius = np.array([max(e.radius, 0.5) for e in eyes])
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


__all__ = ["GazeFit", "eye_look_weights", "fit_eye", "fit_gaze", "gaze_rotation", "iris_residuals", "with_eye_look"]
