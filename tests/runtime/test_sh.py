"""The runtime's SH shading (fv_runtime.sh): the ambient light and the light layout, by hand."""

import numpy as np
from fv_runtime.sh import N_LIGHT, ambient_light, sh_basis, shade


def unit_normals(rng, n=200):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_ambient_light_gives_its_level_for_every_normal(rng):
    normals = unit_normals(rng)
    for level in (1.0, 0.37, rng.uniform(0.1, 3.0)):
        light = ambient_light(level)
        assert light.shape == (N_LIGHT,) and light.dtype == np.float32
        np.testing.assert_allclose(shade(np.ones((len(normals), 3)), normals, light), level, rtol=1e-6)
    albedo = rng.uniform(0, 1, (len(normals), 3))
    np.testing.assert_allclose(shade(albedo, normals, ambient_light(0.5)), 0.5 * albedo, rtol=1e-6)


def test_light_holds_nine_coefficients_per_channel(rng):
    normals = unit_normals(rng)
    light = rng.normal(size=N_LIGHT)
    got = shade(np.ones((len(normals), 3)), normals, light)
    basis = sh_basis(normals)
    for ch in range(3):
        np.testing.assert_allclose(got[:, ch], basis @ light[9 * ch:9 * ch + 9], rtol=1e-12, atol=1e-12)
