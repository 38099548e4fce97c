"""The torch UV-map operations against the runtime's numpy ones, on fresh random maps."""

import numpy as np
import torch

from fv_export.uv_ops import normal_map
from fv_runtime.uv_maps import normal_map as numpy_normal_map


def _random_maps(rng, size=24, batch=2):
    """Smooth random surfaces over a grid (z a random quadratic plus noise) and masks with holes
    and isolated texels."""
    v, u = np.meshgrid(np.linspace(-1, 1, size), np.linspace(-1, 1, size), indexing="ij")
    maps, masks = [], []
    for _ in range(batch):
        c = rng.normal(0, 0.5, 6)
        z = c[0] * u + c[1] * v + c[2] * u * u + c[3] * v * v + c[4] * u * v + 0.02 * rng.normal(size=u.shape)
        maps.append(np.stack([5 * u, -5 * v, 3 * z], -1))
        masks.append(rng.uniform(size=u.shape) > 0.15)
    return np.stack(maps).astype(np.float32), np.stack(masks)


def test_torch_normal_map_is_the_numpy_one(rng):
    geometry, mask = _random_maps(rng)
    got = normal_map(torch.from_numpy(geometry).permute(0, 3, 1, 2),
                     torch.from_numpy(mask[:, None].astype(np.float32))).permute(0, 2, 3, 1).numpy()
    for b in range(len(geometry)):
        want = numpy_normal_map(geometry[b], mask[b])
        np.testing.assert_allclose(got[b], want, atol=2e-5)
        assert np.all(got[b][~mask[b]] == 0)
        m = np.pad(mask[b], 1)
        rows = m[:-2, 1:-1] | m[2:, 1:-1]  # a neighbour above or below
        cols = m[1:-1, :-2] | m[1:-1, 2:]  # ... and left or right: a unit normal
        lengths = np.linalg.norm(got[b], axis=-1)
        np.testing.assert_allclose(lengths[mask[b] & rows & cols], 1.0, atol=1e-4)
        assert np.all(lengths[mask[b] & ~(rows & cols)] == 0)


def test_normal_map_gradients_are_finite(rng):
    geometry, mask = _random_maps(rng, size=16, batch=1)
    g = torch.from_numpy(geometry).permute(0, 3, 1, 2).clone().requires_grad_(True)
    n = normal_map(g, torch.from_numpy(mask[:, None].astype(np.float32)))
    (n * torch.from_numpy(rng.normal(size=n.shape).astype(np.float32))).sum().backward()
    assert torch.isfinite(g.grad).all() and g.grad.abs().max() > 0
