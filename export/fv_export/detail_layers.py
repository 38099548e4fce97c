"""The building blocks of the detail model's conditional StyleGAN (paper §4.2), written for
export to ONNX and for onnxruntime on the CPU (docs/design.md §4):

- equalised learning rate (Karras et al. 2018): weights are stored at unit variance and scaled
  by ``1 / sqrt(fan_in)`` (times a learning-rate multiplier) at every call;
- the *non-fused* modulated convolution (StyleGAN2, Karras et al. 2020): the activations are
  scaled by the style, convolved with the constant weight, then multiplied by the demodulation
  coefficients computed from a precomputed ``sum W^2`` -- the weight stays a constant of the
  graph (onnxruntime's fast NCHWc path needs constant weights), unlike the grouped convolution
  with per-sample weights;
- up-sampling by a stride-2 transposed convolution followed by a fixed ``[1, 3, 3, 1]`` blur
  (a depthwise convolution), and down-sampling by the same blur at stride 2: both export
  cleanly where ``upfirdn2d`` does not;
- noise injection from noise maps that are inputs (so a fit can optimise them).

Tensors are ``NCHW``; ``styles`` are ``[B, w_dim]``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

LRELU_GAIN = math.sqrt(2.0)
DEMOD_EPS = 1e-8
_BLUR_1D = (1.0, 3.0, 3.0, 1.0)


def lrelu(x: torch.Tensor) -> torch.Tensor:
    """Leaky ReLU (slope 0.2) times sqrt(2), StyleGAN's activation with its gain."""
    return F.leaky_relu(x, 0.2) * LRELU_GAIN


class EqualLinear(nn.Module):
    """A fully connected layer with equalised learning rate: ``[B, in] -> [B, out]``."""

    def __init__(self, in_features: int, out_features: int, bias_init: float = 0.0, lr_mul: float = 1.0,
                 activate: bool = False):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(out_features, in_features) / lr_mul)
        self.bias = nn.Parameter(torch.full((out_features,), float(bias_init)))
        self.scale = lr_mul / math.sqrt(in_features)
        self.lr_mul = lr_mul
        self.activate = activate

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.linear(x, self.weight * self.scale, self.bias * self.lr_mul)
        return lrelu(out) if self.activate else out


class EqualConv2d(nn.Module):
    """A convolution with equalised learning rate, ``same`` padding: ``[B, in, H, W] -> [B, out, H, W]``."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int, bias: bool = True, activate: bool = False):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(out_channels, in_channels, kernel, kernel))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.scale = 1.0 / math.sqrt(in_channels * kernel * kernel)
        self.padding = kernel // 2
        self.activate = activate

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.conv2d(x, self.weight * self.scale, self.bias, padding=self.padding)
        return lrelu(out) if self.activate else out


class Blur(nn.Module):
    """A fixed separable ``[1, 3, 3, 1]`` low-pass filter as a depthwise convolution, normalised
    to ``gain`` (4 after zero insertion or a stride-2 transposed convolution, which spread each
    input over 4 outputs). ``pad``: (before, after) rows and columns; ``stride`` 2 keeps every
    second output (down-sampling)."""

    def __init__(self, channels: int, pad: tuple[int, int], gain: float = 1.0, stride: int = 1):
        super().__init__()
        k = torch.tensor(_BLUR_1D)
        k = torch.outer(k, k)
        k = k / k.sum() * gain
        self.register_buffer("kernel", k[None, None].repeat(channels, 1, 1, 1))
        self.pad = (pad[0], pad[1], pad[0], pad[1])
        self.channels = channels
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.conv2d(F.pad(x, self.pad), self.kernel, stride=self.stride, groups=self.channels)


class ModulatedConv2d(nn.Module):
    """A modulated (and demodulated) convolution, non-fused: ``x [B, in, H, W]`` and ``styles [B,
    w_dim]`` -> ``[B, out, H', W']`` with ``H' = 2 H`` when ``up``.

    ``y = demod * conv(x * s, W)`` with ``s = affine(styles)`` (bias 1) and
    ``demod[b, o] = 1 / sqrt(sum_i s[b, i]^2 sum_k W[o, i, k]^2 + eps)``.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel: int, w_dim: int, demodulate: bool = True,
                 up: bool = False):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(out_channels, in_channels, kernel, kernel))
        self.scale = 1.0 / math.sqrt(in_channels * kernel * kernel)
        self.affine = EqualLinear(w_dim, in_channels, bias_init=1.0)
        self.demodulate = demodulate
        self.up = up
        self.kernel = kernel
        if up:  # transposed 3x3 stride 2 gives 2H + 1; the 4-tap blur brings it to 2H
            self.blur = Blur(out_channels, pad=(1, 1), gain=4.0)

    def forward(self, x: torch.Tensor, styles: torch.Tensor) -> torch.Tensor:
        s = self.affine(styles)  # [B, in]
        w = self.weight * self.scale
        x = x * s[:, :, None, None]
        if self.up:
            x = self.blur(F.conv_transpose2d(x, w.transpose(0, 1), stride=2))  # 2H + 1, then 2H
        else:
            x = F.conv2d(x, w, padding=self.kernel // 2)
        if self.demodulate:
            wsq = (w * w).sum(dim=(2, 3))  # [out, in], a constant of the graph
            d = torch.rsqrt((s * s) @ wsq.t() + DEMOD_EPS)  # [B, out]
            x = x * d[:, :, None, None]
        return x


class StyledLayer(nn.Module):
    """Modulated convolution, per-layer noise (``noise [B, 1, H', W']`` scaled by a learnt
    strength), bias and activation."""

    def __init__(self, in_channels: int, out_channels: int, w_dim: int, up: bool = False):
        super().__init__()
        self.conv = ModulatedConv2d(in_channels, out_channels, 3, w_dim, up=up)
        self.noise_strength = nn.Parameter(torch.zeros(()))
        self.bias = nn.Parameter(torch.zeros(out_channels))

    def forward(self, x: torch.Tensor, styles: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        x = self.conv(x, styles)
        return lrelu(x + self.noise_strength * noise + self.bias[None, :, None, None])


class ToMaps(nn.Module):
    """The output layer of one resolution: a modulated 1x1 convolution without demodulation,
    ``[B, in, H, W] -> [B, out, H, W]``. ``init_gain`` scales the initial weights (small for a
    residual generator, whose untrained output should stay near its condition)."""

    def __init__(self, in_channels: int, out_channels: int, w_dim: int, init_gain: float = 1.0):
        super().__init__()
        self.conv = ModulatedConv2d(in_channels, out_channels, 1, w_dim, demodulate=False)
        with torch.no_grad():
            self.conv.weight.mul_(init_gain)
        self.bias = nn.Parameter(torch.zeros(out_channels))

    def forward(self, x: torch.Tensor, styles: torch.Tensor) -> torch.Tensor:
        return self.conv(x, styles) + self.bias[None, :, None, None]


class Upsample(nn.Module):
    """Doubles the resolution of the skip outputs: zero insertion (each value at the even row and
    column of a 2 x 2 cell of zeros) and the ``[1, 3, 3, 1]`` blur with gain 4: ``[B, C, H, W]
    -> [B, C, 2H, 2W]``. The insertion is a reshape of the values stacked with zeros, which
    exports (with its gradient, a strided slice) as data movement instead of a transposed
    convolution with the identity matrix."""

    def __init__(self, channels: int):
        super().__init__()
        # unused since the insertion is a reshape; kept in the state dict, whose order lays out
        # the bundles' flat weight arrays (fv_export.detail_graphs.weight_table) and checkpoints
        self.register_buffer("eye", torch.eye(channels)[:, :, None, None])
        self.blur = Blur(channels, pad=(2, 1), gain=4.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        x = torch.stack([x, torch.zeros_like(x)], dim=-1).reshape(b, c, h, 2 * w)
        x = torch.stack([x, torch.zeros_like(x)], dim=-2).reshape(b, c, 2 * h, 2 * w)
        return self.blur(x)


class Downsample(nn.Module):
    """Halves the resolution: the ``[1, 3, 3, 1]`` blur at stride 2, ``[B, C, H, W] -> [B, C,
    H / 2, W / 2]``."""

    def __init__(self, channels: int):
        super().__init__()
        self.blur = Blur(channels, pad=(1, 1), stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blur(x)


class ResDown(nn.Module):
    """A residual block that halves the resolution (the encoder's and the discriminators'):
    ``conv3x3 -> conv3x3 -> down`` plus a ``down -> 1x1`` skip, scaled by ``1 / sqrt(2)``."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv0 = EqualConv2d(in_channels, in_channels, 3, activate=True)
        self.conv1 = EqualConv2d(in_channels, out_channels, 3, activate=True)
        self.down = Downsample(out_channels)
        self.skip_down = Downsample(in_channels)
        self.skip = EqualConv2d(in_channels, out_channels, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.down(self.conv1(self.conv0(x)))
        return (y + self.skip(self.skip_down(x))) / math.sqrt(2.0)
