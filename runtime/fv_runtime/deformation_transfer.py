"""First-order deformation transfer: moving vertex offsets defined on one face onto another of the
same topology (docs/default_model.md: how the default model's expressions were made identity-aware;
docs/arkit.md: how the ARKit readout follows the fitted identity).

Per triangle the local linear map between the template and the target,
``J = [e1', e2', n'] [e1, e2, n]^-1`` (two edges and the normal scaled by the square root of its
length), averaged over the triangles around each vertex; an offset ``d`` of the template becomes
``J d`` on the target, so that the same expression moves a wider face more widely.
"""

from __future__ import annotations

import numpy as np


def _triangle_frames(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """``[t, 3, 3]`` matrices whose columns are two edges and the scaled normal of each triangle."""
    v0, v1, v2 = (vertices[triangles[:, i]] for i in range(3))
    e1, e2 = v1 - v0, v2 - v0
    normal = np.cross(e1, e2)
    normal /= np.sqrt(np.linalg.norm(normal, axis=1, keepdims=True)) + 1e-12
    return np.stack([e1, e2, normal], axis=2)


def deformation_jacobians(template: np.ndarray, target: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Per-vertex local linear maps from ``template`` to ``target`` (both ``[n, 3]``): ``[n, 3, 3]``
    float64."""
    a = _triangle_frames(template.astype(np.float64), triangles)
    b = _triangle_frames(target.astype(np.float64), triangles)
    jac_t = b @ np.linalg.inv(a)
    n = template.shape[0]
    acc = np.zeros((n, 3, 3))
    count = np.zeros(n)
    for c in range(3):
        np.add.at(acc, triangles[:, c], jac_t)
        np.add.at(count, triangles[:, c], 1.0)
    return acc / np.maximum(count, 1.0)[:, None, None]


def transfer_offsets(jacobians: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Offsets ``[k, n, 3]`` of the template moved by ``jacobians [n, 3, 3]``: ``[k, n, 3]``."""
    return np.einsum("vab,evb->eva", jacobians, offsets)
