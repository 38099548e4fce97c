"""The eyeballs of a bundle (contract 1.4, optional; docs/eyes.md): placed by the fitted identity,
turned by the gaze.

An identity's neutral face ``S [n_vertices, 3]`` places eye ``e`` rigidly: ``(c, s) =
eye_placement[e] @ [(S[eye_socket] - mean_shape[eye_socket]).ravel(), 1]`` (centre and scale,
a linear map fitted by the exporter over the prior's identities), and its vertices are ``c + s
R(gaze) (eye_vertices[e] - centre[e])`` with ``centre[e]`` the rest centre (``model["eyes"]``).
The gaze of an eye is ``(yaw, pitch)`` in degrees: ``R = Ry(yaw) @ Rx(-pitch)`` in the model
frame (x to the face's left, y up, z out of the face), so yaw > 0 turns the eye towards +x and
pitch > 0 turns it up; ``(0, 0)`` is the rest orientation (ICT's eyes looking straight ahead).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from .bundle import Bundle
from .contract import EyeNames, Names

N_EYES = 2
EYE_NAMES = ("left", "right")  # the subject's own: index 0 at +x


def gaze_rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """``[3, 3] float64`` ``Ry(yaw) @ Rx(-pitch)``: the rest axis ``+z`` goes to ``(sin y cos p,
    sin p, cos y cos p)``."""
    return gaze_rotation_and_derivatives((yaw_deg, pitch_deg))[0]


def gaze_rotation_and_derivatives(angles_deg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`gaze_rotation` of ``angles_deg = (yaw, pitch)`` and its derivatives by yaw and by
    pitch (per degree), each ``[3, 3] float64``."""
    yaw, pitch = np.radians(np.asarray(angles_deg, np.float64))
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cp, sp], [0, -sp, cp]])  # Rx(-pitch)
    dry = np.array([[-sy, 0, cy], [0, 0, 0], [-cy, 0, -sy]])
    drx = np.array([[0, 0, 0], [0, -sp, cp], [0, -cp, -sp]])
    k = np.pi / 180.0
    return ry @ rx, dry @ rx * k, ry @ drx * k


@dataclass(frozen=True)
class PlacedEyes:
    """Both eyeballs placed on one identity.

    Attributes:
        centres: ``[2, 3] float64`` the eyeballs' centres (model frame, model units).
        scales: ``[2] float64`` their scales about them.
        rest: ``[2, n_eye_vertices, 3] float64`` the bundle's eyeballs less their rest centres.
        iris: ``[2, 3] float64`` the rest iris centres less the rest centres (the lever the gaze turns).
    """

    centres: np.ndarray
    scales: np.ndarray
    rest: np.ndarray
    iris: np.ndarray

    def vertices(self, gaze: np.ndarray | None = None) -> np.ndarray:
        """``[2, n_eye_vertices, 3] float32`` the eyeballs turned by ``gaze [2, 2]`` (degrees;
        ``None``: at rest)."""
        out = []
        for e in range(N_EYES):
            r = np.eye(3) if gaze is None else gaze_rotation(*gaze[e])
            out.append(self.centres[e] + self.scales[e] * self.rest[e] @ r.T)
        return np.asarray(out, np.float32)

    def iris_points(self, gaze: np.ndarray | None = None) -> np.ndarray:
        """``[2, 3] float64`` the iris centres turned by ``gaze [2, 2]`` (degrees)."""
        return np.array([self.centres[e] + self.scales[e] * (
            (np.eye(3) if gaze is None else gaze_rotation(*gaze[e])) @ self.iris[e]) for e in range(N_EYES)])


class EyeModel:
    """The eyeball part of a bundle (raises BundleError through :meth:`Bundle.array` for a damaged one)."""

    def __init__(self, bundle: Bundle):
        info = bundle.manifest.model["eyes"]
        self.bundle = bundle
        self.vertices = bundle.array(EyeNames.VERTICES).astype(np.float64)  # [2, n, 3]
        self.triangles = bundle.array(EyeNames.TRIANGLES).astype(np.int32)  # [2, T, 3]
        self.uv = bundle.array(EyeNames.UV).astype(np.float32)
        self.tri_uv = bundle.array(EyeNames.TRI_UV).astype(np.int32)
        self.texture = bundle.array(EyeNames.TEXTURE)
        self.socket = bundle.array(EyeNames.SOCKET).astype(np.int64)
        self.placement = bundle.array(EyeNames.PLACEMENT).astype(np.float64)  # [2, 4, 3k + 1]
        self.rest_centres = np.asarray(info["centre"], np.float64)
        self.rest_iris = np.asarray(info["iris"], np.float64)
        self.mean_socket = bundle.array(Names.MEAN_SHAPE)[self.socket].astype(np.float64)

    @staticmethod
    def available(bundle: Bundle) -> bool:
        """Whether ``bundle`` has eyeballs."""
        return "eyes" in bundle.manifest.model

    def place(self, neutral: np.ndarray) -> PlacedEyes:
        """The eyeballs of the identity whose neutral face is ``neutral [n_vertices, 3]``."""
        feats = np.r_[(np.asarray(neutral, np.float64)[self.socket] - self.mean_socket).ravel(), 1.0]
        p = self.placement @ feats  # [2, 4]
        return PlacedEyes(centres=p[:, :3], scales=p[:, 3], rest=self.vertices - self.rest_centres[:, None],
                          iris=self.rest_iris - self.rest_centres)


_models: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def eye_model_of(bundle: Bundle) -> EyeModel | None:
    """The bundle's :class:`EyeModel` (made once per bundle), ``None`` without eyes."""
    if not EyeModel.available(bundle):
        return None
    if bundle not in _models:
        _models[bundle] = EyeModel(bundle)
    return _models[bundle]
