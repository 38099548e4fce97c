"""Gradient graphs for fitting (docs/design.md §4): one ONNX graph per stage returning the loss and
its gradients with respect to the stage's parameters.

Each stage is a torch loss function over named inputs (parameters, per-call data, and bundle
arrays). ``torch.func.grad_and_value`` differentiates it, ``make_fx`` with the core ATen
decompositions traces loss and gradients into one graph, and the dynamo exporter writes it
(``optimize=False``). Bundle arrays are traced as graph inputs (so a float16 basis stays
float16 and is not folded into a float32 constant) and then turned into external
initializers that point at the bundle's ``.npy`` files.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch
from torch._decomp import core_aten_decompositions
from torch.func import grad_and_value
from torch.fx.experimental.proxy_tensor import make_fx

from . import fit_losses as fl
from .onnx_graphs import OPSET, ExportError, npy_data_offset, quiet_tracing

GEOMETRY_ARRAYS = ("mean_shape", "shape_basis", "shape_std", "exp_basis", "exp_std")
TEXTURE_ARRAYS = ("mean_tex", "tex_basis", "tex_std")
LANDMARK_ARRAYS = ("lm_vertices", "lm_bary")


def landmarks_loss(shape, exp, pose, lm_target, lm_weight, lm_depth, camera, w_lms, w_depth, w_shape, w_exp,
                   mean_shape, shape_basis, shape_std, exp_basis, exp_std, lm_vertices, lm_bary):
    """Stage (a): landmarks (2-D and relative depth) only. Returns (loss, projected landmarks ``[L, 2]``)."""
    points = fl.landmark_points_cols(shape, exp, mean_shape, shape_basis, shape_std, exp_basis, exp_std,
                                   lm_vertices.long(), lm_bary)
    l_2d, l_depth, uv = fl.landmark_term(points, pose, camera, lm_target, lm_weight, lm_depth)
    return w_lms * l_2d + w_depth * l_depth + w_shape * fl.l2(shape) + w_exp * fl.l2(exp), uv


def photometric_loss(shape, exp, tex, pose, light, pixel_xy, pixel_tri, pixel_rgb, pixel_weight,
                     lm_target, lm_weight, lm_depth, camera, w_photo, w_lms, w_depth, w_shape, w_exp, w_tex,
                     mean_shape, shape_basis, shape_std, exp_basis, exp_std, mean_tex, tex_basis, tex_std,
                     triangles, lm_vertices, lm_bary):
    """Stage (b): photometric + landmarks + regularisation. Returns (loss, rendered ``[p, 3]``,
    projected landmarks ``[L, 2]``)."""
    verts = fl.face_vertices(shape, exp, mean_shape, shape_basis, shape_std, exp_basis, exp_std)
    cols = fl.face_colours(tex, mean_tex, tex_basis, tex_std)
    rendered = fl.shade_pixels_cols(verts, cols, pose, light, camera, triangles.long(), pixel_xy, pixel_tri.long())
    l_photo = fl.photometric_term(rendered, pixel_rgb, pixel_weight)
    l_2d, l_depth, uv = fl.landmark_term(fl.surface_points_cols(verts, lm_vertices.long(), lm_bary), pose, camera,
                                         lm_target, lm_weight, lm_depth)
    loss = (w_photo * l_photo + w_lms * l_2d + w_depth * l_depth + w_shape * fl.l2(shape) + w_exp * fl.l2(exp)
            + w_tex * fl.l2(tex))
    return loss, (rendered.T, uv)


@dataclass(frozen=True)
class Stage:
    """A fitting stage: its loss function, parameter names (differentiated), data input
    names (per call), bundle array names, auxiliary output names and dynamic dimensions."""

    name: str
    loss: object
    params: tuple[str, ...]
    data: tuple[str, ...]
    arrays: tuple[str, ...]
    aux: tuple[str, ...]
    dynamic: dict[str, dict[int, str]]

    @property
    def inputs(self) -> tuple[str, ...]:
        return self.params + self.data + self.arrays

    @property
    def outputs(self) -> tuple[str, ...]:
        return ("loss",) + tuple(f"grad_{p}" for p in self.params) + self.aux


STAGES = {
    "fit_landmarks": Stage(
        name="fit_landmarks", loss=landmarks_loss,
        params=("shape", "exp", "pose"),
        data=("lm_target", "lm_weight", "lm_depth", "camera", "w_lms", "w_depth", "w_shape", "w_exp"),
        arrays=GEOMETRY_ARRAYS + LANDMARK_ARRAYS,
        aux=("landmarks_2d",), dynamic={},
    ),
    "fit_photo": Stage(
        name="fit_photo", loss=photometric_loss,
        params=("shape", "exp", "tex", "pose", "light"),
        data=("pixel_xy", "pixel_tri", "pixel_rgb", "pixel_weight", "lm_target", "lm_weight", "lm_depth", "camera",
              "w_photo", "w_lms", "w_depth", "w_shape", "w_exp", "w_tex"),
        arrays=GEOMETRY_ARRAYS + TEXTURE_ARRAYS + ("triangles",) + LANDMARK_ARRAYS,
        aux=("rendered", "landmarks_2d"),
        dynamic={"pixel_xy": {0: "n_pixels"}, "pixel_tri": {0: "n_pixels"}, "pixel_rgb": {0: "n_pixels"},
                 "pixel_weight": {0: "n_pixels"}},
    ),
}


def grad_function(stage: Stage):
    """``f(*stage.inputs) -> (loss, *grads, *aux)`` for tracing."""
    n_params = len(stage.params)
    g = grad_and_value(stage.loss, argnums=tuple(range(n_params)), has_aux=True)

    def wrapped(*args):
        grads, (loss, aux) = g(*args)
        aux = aux if isinstance(aux, tuple) else (aux,)
        return (loss, *grads, *aux)

    return wrapped


def trace_stage(stage: Stage, example: dict[str, torch.Tensor]) -> onnx.ModelProto:
    """Trace loss and gradients of ``stage`` at the example inputs into an ONNX model."""
    args = tuple(example[name] for name in stage.inputs)
    symbolic = bool(stage.dynamic)
    with quiet_tracing():
        gm = make_fx(grad_function(stage), decomposition_table=core_aten_decompositions(),
                     tracing_mode="symbolic" if symbolic else "real")(*args)
        dims = {}
        dynamic_shapes = None
        if symbolic:
            dynamic_shapes = tuple(
                {axis: dims.setdefault(sym, torch.export.Dim(sym)) for axis, sym in stage.dynamic[n].items()}
                if n in stage.dynamic else None
                for n in stage.inputs
            )
        program = torch.onnx.export(gm, args, dynamo=True, optimize=False, opset_version=OPSET,
                                    input_names=list(stage.inputs), output_names=list(stage.outputs),
                                    dynamic_shapes=dynamic_shapes)
    proto = program.model_proto
    names = [i.name for i in proto.graph.input]
    if names != list(stage.inputs):
        raise ExportError(f"stage {stage.name}: traced inputs {names} differ from {list(stage.inputs)}")
    return proto


def inputs_to_external(model: onnx.ModelProto, arrays: dict[str, tuple[str, Path]]) -> None:
    """Turn graph inputs named like bundle arrays into initializers stored in those ``.npy``
    files (``arrays``: name -> (location relative to the graph, path)). Modifies ``model``."""
    keep = []
    for inp in model.graph.input:
        if inp.name not in arrays:
            keep.append(inp)
            continue
        location, path = arrays[inp.name]
        stored = np.load(path, mmap_mode="r", allow_pickle=False)
        elem = onnx.helper.np_dtype_to_tensor_dtype(stored.dtype)
        if inp.type.tensor_type.elem_type != elem:
            raise ExportError(f"graph input {inp.name} is not {stored.dtype} like the bundle array")
        init = onnx.TensorProto(name=inp.name, data_type=elem, dims=list(stored.shape))
        init.data_location = onnx.TensorProto.EXTERNAL
        for key, value in (("location", location), ("offset", str(npy_data_offset(path))),
                           ("length", str(stored.nbytes))):
            entry = init.external_data.add()
            entry.key, entry.value = key, value
        model.graph.initializer.append(init)
    missing = sorted(set(arrays) - {i.name for i in model.graph.input})
    if missing:
        raise ExportError(f"the traced graph has no input for {', '.join(missing)}")
    del model.graph.input[:]
    model.graph.input.extend(keep)
