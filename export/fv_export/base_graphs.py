"""The torch forward of the base model, traced into the bundle's ``base_forward`` graph.

    vertices [n, 3] = mean_shape + (shape * shape_std) @ shape_basis + (exp * exp_std) @ exp_basis
    colours  [n, 3] = mean_tex + (tex * tex_std) @ tex_basis

Buffers carry the bundle's array names and dtypes (bases in float16, cast to float32 in the
graph), so that :func:`fv_export.onnx_graphs.link_arrays` can point them at the ``.npy`` files.
"""

from __future__ import annotations

import numpy as np
import torch

from fv_runtime.contract import Names

BASE_ARRAYS = (
    Names.MEAN_SHAPE, Names.SHAPE_BASIS, Names.SHAPE_STD, Names.EXP_BASIS, Names.EXP_STD,
    Names.MEAN_TEX, Names.TEX_BASIS, Names.TEX_STD,
)


class BaseForward(torch.nn.Module):
    """``(shape [m], exp [l], tex [k]) -> (vertices [n, 3], colours [n, 3])``, float32."""

    def __init__(self, arrays: dict[str, np.ndarray]):
        super().__init__()
        for name in BASE_ARRAYS:
            self.register_buffer(name, torch.from_numpy(np.array(arrays[name])))

    def _offset(self, coeff: torch.Tensor, name: str) -> torch.Tensor:
        basis, std, _ = Names.COEFFICIENTS[name]
        return (coeff * getattr(self, std)) @ getattr(self, basis).float()

    def forward(self, shape: torch.Tensor, exp: torch.Tensor, tex: torch.Tensor):
        verts = self.mean_shape.reshape(-1) + self._offset(shape, "shape") + self._offset(exp, "exp")
        cols = self.mean_tex.reshape(-1) + self._offset(tex, "tex")
        return verts.reshape(-1, 3), cols.reshape(-1, 3)
