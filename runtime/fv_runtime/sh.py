"""Second-order spherical-harmonics lighting in numpy: the runtime's copy of the shading that
``fv_export.fit_losses.sh_basis`` puts in the gradient graphs (a test checks they agree). The
albedo is sRGB and multiplied by the irradiance as it is, without linearisation (docs/design.md §6).

``light [27]`` holds 9 coefficients per RGB channel (``light.reshape(3, 9)``); a surface with
albedo ``a`` and unit camera-space normal ``n`` has colour ``a * (sh_basis(n) @ light.reshape(3, 9).T)``.
"""

from __future__ import annotations

import math

import numpy as np

N_LIGHT = 27
_A0, _A1, _A2 = math.pi, 2 * math.pi / 3, math.pi / 4
_C0 = 1 / math.sqrt(4 * math.pi)
_C1 = math.sqrt(3 / (4 * math.pi))
_C2 = 3 * math.sqrt(5 / (12 * math.pi))


def sh_basis(normals: np.ndarray) -> np.ndarray:
    """Lambertian-convolved real SH basis of unit normals ``[p, 3]`` -> ``[p, 9] float64``."""
    n = np.asarray(normals, np.float64)
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    return np.stack([
        np.full_like(x, _A0 * _C0),
        -_A1 * _C1 * y, _A1 * _C1 * z, -_A1 * _C1 * x,
        _A2 * _C2 * x * y, -_A2 * _C2 * y * z, _A2 * 0.5 * _C2 / math.sqrt(3) * (3 * z * z - 1),
        -_A2 * _C2 * x * z, _A2 * 0.5 * _C2 * (x * x - y * y),
    ], axis=1)


def ambient_light(level: float = 1.0) -> np.ndarray:
    """``[27] float32`` light whose irradiance is ``level`` for every normal (white ambient)."""
    light = np.zeros(N_LIGHT, np.float32)
    light[[0, 9, 18]] = level / (_A0 * _C0)
    return light


def shade(albedo: np.ndarray, normals: np.ndarray, light: np.ndarray) -> np.ndarray:
    """``albedo [p, 3]`` lit by ``light [27]`` at unit camera-space ``normals [p, 3]`` -> ``[p, 3]``."""
    light = np.asarray(light, np.float64).reshape(3, 9)
    return np.asarray(albedo, np.float64) * (sh_basis(normals) @ light.T)
