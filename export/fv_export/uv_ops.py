"""UV-map operations in torch for the detail model's training and its exported graphs: the
normal map of a geometry map, as :func:`fv_runtime.uv_maps.normal_map` computes it in numpy
(a test ties the two). Maps are ``NCHW``: ``[B, C, R, R]``, row 0 at the top (v = 1)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from fv_runtime.uv_maps import NORMAL_EPS


def _shift(x: torch.Tensor, dim: int, step: int) -> torch.Tensor:
    """``x`` moved so that entry ``i`` holds ``x[i + step]`` along ``dim`` (2: rows, 3: columns),
    zeros past the edge; ``step`` is +1 or -1."""
    n = x.shape[dim]
    if step > 0:
        body = x.narrow(dim, 1, n - 1)
        pad = (0, 1, 0, 0) if dim == 3 else (0, 0, 0, 1)
    else:
        body = x.narrow(dim, 0, n - 1)
        pad = (1, 0, 0, 0) if dim == 3 else (0, 0, 1, 0)
    return F.pad(body, pad)


def central_difference(g: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """``(g[+1] - g[-1]) / 2`` along ``dim`` where both neighbours are in ``mask`` (``[B or 1, 1,
    R, R]`` of 0/1), one-sided where only one is, zero where neither is (or outside the mask)."""
    has_f = _shift(mask, dim, +1) * mask
    has_b = _shift(mask, dim, -1) * mask
    fwd, bwd = _shift(g, dim, +1), _shift(g, dim, -1)
    both = has_f * has_b
    return both * (fwd - bwd) * 0.5 + has_f * (1 - has_b) * (fwd - g) + has_b * (1 - has_f) * (g - bwd)


def normal_map(geometry: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Unit normals ``[B, 3, R, R]`` of geometry maps ``[B, 3, R, R]`` (model-frame positions):
    ``normalise(d/dcolumn x -d/drow)`` from :func:`central_difference`, zero outside ``mask``
    (``[B or 1, 1, R, R]``, 0/1)."""
    du = central_difference(geometry, mask, 3)
    dv = -central_difference(geometry, mask, 2)
    n = torch.cross(du, dv, dim=1)
    length2 = (n * n).sum(dim=1, keepdim=True)
    return n * torch.rsqrt(length2 + NORMAL_EPS) * mask
