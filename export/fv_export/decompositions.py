"""Decompositions of the backward ATen ops that ``torch._decomp.core_aten_decompositions`` leaves
alone, so that a traced gradient (``make_fx`` of ``torch.func.vjp`` or ``grad``) exports to ONNX
as ordinary forward ops (docs/design.md §4).

- ``aten.convolution_backward``: the gradient with respect to the input is a convolution with
  the flipped kernel (of a stride-1 convolution), a transposed convolution with the same weight
  (of other convolutions), or a convolution (of a transposed convolution); with respect to the weight, a convolution over the batch axis (groups 1, no
  transposition); with respect to the bias, a sum.
- ``aten.leaky_relu_backward``: the output gradient times ``slope + (1 - slope) [x > 0]``, a
  product where the core table has a ``Where`` (onnxruntime's ``Where`` is ten times slower than
  a ``Mul`` of the same size: a fifth of the fused detail step graphs' element-wise time).
- ``aten.sum`` over the channels of a 4-D tensor (the noise maps' gradients): a matmul with a
  row of ones, which onnxruntime runs several times faster than a ``ReduceSum`` over axis 1.

:func:`gradient_decompositions` is the table to trace with.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch._decomp import core_aten_decompositions

aten = torch.ops.aten


def _conv_input_grad(grad_output, input, weight, stride, padding, dilation, transposed, groups):
    """``d loss / d input`` of ``conv2d`` (``transposed`` False) or ``conv_transpose2d``.

    Of a stride-1 convolution it is a convolution too, with the kernel flipped in space and each
    group's in/out channels swapped, padded by ``dilation (k - 1) - padding``: the same numbers
    as the transposed convolution, but onnxruntime runs a ``Conv`` of a constant weight on its
    blocked-layout (NCHWc) kernels and a ``ConvTranspose`` by im2col, several times slower (the
    fused detail step graphs spent a fifth of their time in ``ConvTranspose``)."""
    if transposed:
        return F.conv2d(grad_output, weight, None, stride, padding, dilation, groups)
    k = weight.shape[2:]
    flipped_pad = [dilation[i] * (int(k[i]) - 1) - padding[i] for i in range(2)]
    if all(st == 1 for st in stride) and min(flipped_pad) >= 0:
        c_out, c_in_g = int(weight.shape[0]), int(weight.shape[1])
        swapped = weight.reshape(groups, c_out // groups, c_in_g, *k).transpose(1, 2)  # per group: in <-> out
        swapped = swapped.reshape(groups * c_in_g, c_out // groups, *k)
        return F.conv2d(grad_output, swapped.flip(2, 3), None, 1, flipped_pad, dilation, groups)
    out = grad_output.shape[2:]
    output_padding = [int(input.shape[2 + i]) - ((int(out[i]) - 1) * stride[i] - 2 * padding[i] + dilation[i] * (k[i] - 1)
                                                   + 1) for i in range(2)]
    return F.conv_transpose2d(grad_output, weight, None, stride, padding, output_padding, groups, dilation)


def _conv_weight_grad(grad_output, input, weight, stride, padding, dilation, transposed, groups):
    """``d loss / d weight`` of a plain ``conv2d`` (groups 1): the input and the output gradient
    correlated over the batch axis."""
    if transposed or groups != 1:
        raise NotImplementedError("weight gradients of grouped or transposed convolutions are not decomposed")
    g = F.conv2d(input.transpose(0, 1), grad_output.transpose(0, 1), None, dilation, padding, stride)
    return g.transpose(0, 1)[:, :, : weight.shape[2], : weight.shape[3]]


def convolution_backward(grad_output, input, weight, bias_sizes, stride, padding, dilation, transposed, output_padding,
                         groups, output_mask):
    """The decomposition of ``aten.convolution_backward`` (2-D convolutions)."""
    if len(weight.shape) != 4:
        raise NotImplementedError("only 2-D convolutions are decomposed")
    grad_input = grad_weight = grad_bias = None
    if output_mask[0]:
        grad_input = _conv_input_grad(grad_output, input, weight, stride, padding, dilation, transposed, groups)
    if output_mask[1]:
        grad_weight = _conv_weight_grad(grad_output, input, weight, stride, padding, dilation, transposed, groups)
    if output_mask[2]:
        grad_bias = grad_output.sum(dim=(0, 2, 3))
    return grad_input, grad_weight, grad_bias


def leaky_relu_backward(grad_output, self, negative_slope, self_is_result):
    """The decomposition of ``aten.leaky_relu_backward``: ``grad_output [...]`` times the slope at
    ``self`` (the input, or the result where ``self_is_result``: the same sign for a positive
    slope), ``negative_slope`` where ``self <= 0`` as in the core table."""
    step = (self > 0).to(grad_output.dtype)
    return grad_output * (step * (1.0 - negative_slope) + negative_slope)


def channel_sum(x, dim, keepdim=False, *, dtype=None):
    """The decomposition of ``aten.sum.dim_IntList``: a 4-D ``x [1, C, H, W]`` (batch 1, as the
    graphs are traced) summed over ``dim == [1]`` as ``ones [1, C] @ x [C, H W]``; any other sum
    as the core op."""
    dims = [d % x.dim() for d in dim] if dim else []
    if x.dim() != 4 or x.shape[0] != 1 or dims != [1] or dtype is not None or not x.dtype.is_floating_point:
        return NotImplemented
    _, c, h, w = x.shape
    out = torch.ones(1, c, dtype=x.dtype) @ x.reshape(c, h * w)  # [1, H W]
    return out.reshape(1, 1, h, w) if keepdim else out.reshape(1, h, w)


def gradient_decompositions() -> dict:
    """``core_aten_decompositions()`` plus :func:`convolution_backward`,
    :func:`leaky_relu_backward` and :func:`channel_sum`."""
    table = dict(core_aten_decompositions())
    table[aten.convolution_backward.default] = convolution_backward
    table[aten.leaky_relu_backward.default] = leaky_relu_backward
    table[aten.sum.dim_IntList] = channel_sum
    return table
