"""Pose and pinhole camera in numpy: the runtime's side of the conventions (docs/design.md §6)
that ``fv_export.fit_losses`` implements in torch (a test checks that both agree).

- pose ``[6]``: Euler angles (rx, ry, rz) in radians, ``R = Rz @ Ry @ Rx``, then translation;
- camera ``[3] = (f, cx, cy)`` pixels; the camera looks down -z with y up; a camera-frame
  point projects to ``u = cx + f X / d``, ``v = cy - f Y / d``, depth ``d = -Z``.
"""

from __future__ import annotations

import numpy as np


def euler_to_matrix(angles: np.ndarray) -> np.ndarray:
    """``[3]`` Euler angles -> ``[3, 3]`` rotation ``Rz @ Ry @ Rx`` (float64)."""
    rx, ry, rz = (float(a) for a in angles)
    cx, cy, cz, sx, sy, sz = np.cos(rx), np.cos(ry), np.cos(rz), np.sin(rx), np.sin(ry), np.sin(rz)
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return mz @ my @ mx


def euler_derivatives(angles: np.ndarray) -> np.ndarray:
    """``[3, 3, 3]``: the derivatives of :func:`~fv_runtime.camera.euler_to_matrix`
    (``Rz @ Ry @ Rx``) with respect to ``rx``, ``ry`` and ``rz`` (float64)."""
    rx, ry, rz = (float(a) for a in angles)
    cx, cy, cz, sx, sy, sz = np.cos(rx), np.cos(ry), np.cos(rz), np.sin(rx), np.sin(ry), np.sin(rz)
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    dx = np.array([[0, 0, 0], [0, -sx, -cx], [0, cx, -sx]])
    dy = np.array([[-sy, 0, cy], [0, 0, 0], [-cy, 0, -sy]])
    dz = np.array([[-sz, -cz, 0], [cz, -sz, 0], [0, 0, 0]])
    return np.stack([mz @ my @ dx, mz @ dy @ mx, dz @ my @ mx])


def model_to_camera(vertices: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``[n, 3]`` model-frame points -> ``[n, 3]`` camera-frame points (float32)."""
    r = euler_to_matrix(pose[:3])
    return (np.asarray(vertices, np.float64) @ r.T + np.asarray(pose[3:], np.float64)).astype(np.float32)


def camera_to_screen(points: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """``[n, 3]`` camera-frame points -> ``[n, 3]`` (u, v pixels, positive depth), the input
    the rasterizer takes."""
    p = np.asarray(points, np.float64)
    depth = -p[:, 2]
    f, cx, cy = (float(c) for c in camera)
    return np.stack([cx + f * p[:, 0] / depth, cy - f * p[:, 1] / depth, depth], axis=1).astype(np.float32)


def model_to_screen(vertices: np.ndarray, pose: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """:func:`model_to_camera` then :func:`camera_to_screen`: ``[n, 3]``."""
    return camera_to_screen(model_to_camera(vertices, pose), camera)


def matrix_to_euler(r: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_to_matrix`: ``[3, 3]`` rotation -> ``[3]`` angles (rx, ry, rz),
    ``ry`` in [-pi/2, pi/2] (float64)."""
    r = np.asarray(r, np.float64)
    ry = np.arcsin(np.clip(-r[2, 0], -1.0, 1.0))
    rx = np.arctan2(r[2, 1], r[2, 2])
    rz = np.arctan2(r[1, 0], r[0, 0])
    return np.array([rx, ry, rz])
