"""The conditional StyleGAN of the detail model (paper §4.2, Fig. "architecture"): a mapping
network (``z [B, z_dim]`` from N(0, I) to a style ``w``), a synthesis network of modulated
convolutions with per-layer noise, and an encoder whose multi-scale features of the condition
maps are *added* into the synthesis network at every resolution; and the discriminators.

Two generators use it: ``G_detail`` (condition ``C_detail = [S_base, T_base]``, 6 channels ->
``[S_detail, T_detail]``, 6 channels) and ``G_exp`` (condition ``C_exp = [S_detail + E_base,
E_base]``, 6 channels -> ``S_refine``, 3 channels). With ``residual`` (the default here) the
generator's output is added to the first ``out_channels`` of its condition, so the untrained
network already returns the base maps and the training learns the detail on top (the authors'
network returns absolute maps; ``residual=False`` does that).

Resolutions: the synthesis starts from a learnt ``4 x 4`` constant plus the encoder's ``4 x 4``
feature, and doubles up to ``R`` (a power of two, at least 8): one styled layer at ``4 x 4``, two
per resolution above (the first up-samples), the encoder's feature of that resolution added
between them, and one output layer per resolution summed over up-sampled skips. Channels per
resolution: ``min(channel_base // r, channel_max)``, rounded to a multiple of 8 (onnxruntime's
NCHWc convolutions want multiples of 8 or 16).

Maps are ``NCHW``; all generators' outputs are multiplied by the UV mask ``[1, 1, R, R]``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn
from fv_runtime.contract import DetailNames

from .detail_layers import EqualConv2d, EqualLinear, ResDown, StyledLayer, ToMaps, Upsample, lrelu

#: initial scale of the output layers of a residual generator (its untrained output is close to
#: its condition)
RESIDUAL_INIT_GAIN = 0.01


class NetConfigError(ValueError):
    """A network setting is out of range."""


@dataclass(frozen=True)
class NetConfig:
    """The size of one conditional generator (and its discriminators).

    Attributes:
        resolution: ``R``, the side of the UV maps (a power of two, >= 8).
        in_channels: channels of the condition maps.
        out_channels: channels of the generated maps.
        z_dim: size of the latent code ``z`` (512 in the paper).
        w_dim: size of the style ``w``.
        mapping_layers: fully connected layers of the mapping network (8 in StyleGAN).
        channel_base, channel_max: channels at resolution ``r`` are ``min(channel_base // r, channel_max)``.
        residual: the output is added to the condition's first ``out_channels`` channels.
        mapping_lr_mul: learning-rate multiplier of the mapping network (0.01 in StyleGAN).
    """

    resolution: int = 256
    in_channels: int = 6
    out_channels: int = 6
    z_dim: int = 512
    w_dim: int = 512
    mapping_layers: int = 8
    channel_base: int = 8192
    channel_max: int = 256
    residual: bool = True
    mapping_lr_mul: float = 0.01

    def __post_init__(self) -> None:
        r = self.resolution
        if isinstance(r, bool) or not isinstance(r, int) or r < 8 or r & (r - 1):
            raise NetConfigError(f"resolution must be a power of two >= 8, got {r!r}")
        for name in ("in_channels", "out_channels", "z_dim", "w_dim", "mapping_layers", "channel_base", "channel_max"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise NetConfigError(f"{name} must be a positive integer, got {v!r}")
        if self.residual and self.out_channels > self.in_channels:
            raise NetConfigError("a residual generator needs at least as many condition channels as outputs")

    @property
    def resolutions(self) -> tuple[int, ...]:
        """``(4, 8, ..., R)``."""
        return tuple(2 ** k for k in range(2, int(math.log2(self.resolution)) + 1))

    def channels(self, r: int) -> int:
        """Feature channels at resolution ``r`` (a multiple of 8, at least 8)."""
        c = min(self.channel_base // r, self.channel_max)
        return max(8, c - c % 8)

    @property
    def noise_shapes(self) -> tuple[tuple[int, int, int], ...]:
        """``(1, r, r)`` of every noise map, in the synthesis network's order (named
        ``noise_0``, ``noise_1``, ... in the exported graphs)."""
        out = [(1, 4, 4)]
        for r in self.resolutions[1:]:
            out += [(1, r, r), (1, r, r)]
        return tuple(out)

    def to_dict(self) -> dict:
        return asdict(self)


class MappingNetwork(nn.Module):
    """``z [B, z_dim] -> w [B, w_dim]``: normalised ``z``, then ``mapping_layers`` fully connected
    layers. Keeps ``w_avg`` (a running mean of ``w`` during training) for the truncation trick
    ``w_avg + psi (w - w_avg)``."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        dims = [cfg.z_dim] + [cfg.w_dim] * cfg.mapping_layers
        self.layers = nn.ModuleList(EqualLinear(a, b, lr_mul=cfg.mapping_lr_mul, activate=True)
                                    for a, b in zip(dims[:-1], dims[1:]))
        self.register_buffer("w_avg", torch.zeros(cfg.w_dim))

    def forward(self, z: torch.Tensor, truncation: float = 1.0) -> torch.Tensor:
        x = z * torch.rsqrt((z * z).mean(dim=1, keepdim=True) + 1e-8)
        for layer in self.layers:
            x = layer(x)
        if truncation != 1.0:
            x = self.w_avg + truncation * (x - self.w_avg)
        return x

    @torch.no_grad()
    def track(self, w: torch.Tensor, beta: float = 0.995) -> None:
        """Move ``w_avg`` towards the batch mean of ``w`` (during training; with several
        processes, the mean over all of theirs, so that every process keeps the same ``w_avg``)."""
        mean = w.detach().mean(0)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.all_reduce(mean)
            mean /= torch.distributed.get_world_size()
        self.w_avg.copy_(beta * self.w_avg + (1 - beta) * mean)


class ConditionEncoder(nn.Module):
    """Multi-scale features of the condition maps: ``[B, in, R, R]`` -> ``{r: [B, channels(r), r,
    r]}`` for every resolution ``r`` from ``R`` down to 4 (a 1x1 input layer, then residual
    blocks that halve the resolution)."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.resolutions = cfg.resolutions
        top = cfg.resolution
        self.input = EqualConv2d(cfg.in_channels, cfg.channels(top), 1, activate=True)
        self.blocks = nn.ModuleList(ResDown(cfg.channels(r), cfg.channels(r // 2)) for r in reversed(self.resolutions[1:]))

    def forward(self, condition: torch.Tensor) -> list[torch.Tensor]:
        """Features ordered like :attr:`NetConfig.resolutions` (4 first)."""
        x = self.input(condition)
        feats = [x]
        for block in self.blocks:
            x = block(x)
            feats.append(x)
        return feats[::-1]


class ConditionalGenerator(nn.Module):
    """``G(condition, z, noise) -> maps``: :class:`MappingNetwork`, :class:`ConditionEncoder` and
    the synthesis network of the module docstring.

    Call with ``condition [B, in, R, R]``, ``z [B, z_dim]``, ``noise`` (a list of ``[B, 1, r, r]``
    in :attr:`NetConfig.noise_shapes` order, or ``None`` for fresh N(0, 1) maps) and ``mask [1 or B,
    1, R, R]`` (0/1; ``None``: all ones). Returns ``[B, out, R, R]``. :meth:`synthesize` takes the
    style and the encoder's features directly (what the fitting graphs export: the encoder runs
    once per fit).
    """

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.cfg = cfg
        self.mapping = MappingNetwork(cfg)
        self.encoder = ConditionEncoder(cfg)
        res = cfg.resolutions
        self.const = nn.Parameter(torch.randn(1, cfg.channels(4), 4, 4))
        self.first = StyledLayer(cfg.channels(4), cfg.channels(4), cfg.w_dim)
        gain = RESIDUAL_INIT_GAIN if cfg.residual else 1.0
        self.to_maps = nn.ModuleList([ToMaps(cfg.channels(4), cfg.out_channels, cfg.w_dim, gain)])
        self.ups, self.convs, self.skips = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        for r in res[1:]:
            self.ups.append(StyledLayer(cfg.channels(r // 2), cfg.channels(r), cfg.w_dim, up=True))
            self.convs.append(StyledLayer(cfg.channels(r), cfg.channels(r), cfg.w_dim))
            self.to_maps.append(ToMaps(cfg.channels(r), cfg.out_channels, cfg.w_dim, gain))
            self.skips.append(Upsample(cfg.out_channels))

    def random_noise(self, batch: int, generator: torch.Generator | None = None,
                     device: torch.device | str | None = None) -> list[torch.Tensor]:
        """Fresh N(0, 1) noise maps for a batch, in :attr:`NetConfig.noise_shapes` order (drawn on
        the CPU with ``generator``, then moved to ``device``)."""
        return [torch.randn((batch,) + s, generator=generator).to(device) for s in self.cfg.noise_shapes]

    def synthesize(self, w: torch.Tensor, features: list[torch.Tensor], noise: list[torch.Tensor],
                   condition: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """The synthesis network: style ``w [B, w_dim]``, the encoder's ``features`` (4 first),
        ``noise`` and the ``condition`` (for the residual) -> ``[B, out, R, R]``."""
        x = self.const.expand(w.shape[0], -1, -1, -1) + features[0]
        x = self.first(x, w, noise[0])
        out = self.to_maps[0](x, w)
        for k, (up, conv, to_maps, skip) in enumerate(zip(self.ups, self.convs, self.to_maps[1:], self.skips)):
            x = up(x, w, noise[1 + 2 * k])
            x = x + features[k + 1]
            x = conv(x, w, noise[2 + 2 * k])
            out = skip(out) + to_maps(x, w)
        if self.cfg.residual:
            out = out + condition[:, :self.cfg.out_channels]
        return out if mask is None else out * mask

    def encode(self, condition: torch.Tensor) -> list[torch.Tensor]:
        """The encoder's features of ``condition`` (4 first)."""
        return self.encoder(condition)

    def synthesize_z(self, z: torch.Tensor, features: list[torch.Tensor], noise: list[torch.Tensor],
                     condition: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`synthesize` of the style of ``z [B, z_dim]`` (no truncation): what the fitting
        graphs differentiate."""
        return self.synthesize(self.mapping(z), features, noise, condition, mask)

    def forward(self, condition: torch.Tensor, z: torch.Tensor, noise: list[torch.Tensor] | None = None,
                mask: torch.Tensor | None = None, truncation: float = 1.0, return_w: bool = False):
        if condition.shape[1:] != (self.cfg.in_channels, self.cfg.resolution, self.cfg.resolution):
            raise NetConfigError(f"condition must be [B, {self.cfg.in_channels}, {self.cfg.resolution}, "
                                 f"{self.cfg.resolution}], got {list(condition.shape)}")
        w = self.mapping(z, truncation)
        noise = self.random_noise(z.shape[0], device=z.device) if noise is None else noise
        out = self.synthesize(w, self.encoder(condition), noise, condition, mask)
        return (out, w) if return_w else out


class Discriminator(nn.Module):
    """StyleGAN2's residual discriminator: ``[B, channels, R, R] -> [B]`` logits (a 1x1 input
    layer, residual blocks down to ``4 x 4``, the minibatch standard deviation as one more
    feature, a 3x3 convolution and two fully connected layers). ``D_detail`` sees 12 channels
    (condition and output), ``Dn_detail`` 3 (the output's normal map), ``D_exp`` 9, ``Dn_exp`` 6
    (normal map and expression offset)."""

    def __init__(self, cfg: NetConfig, channels: int, mbstd_group: int = 4):
        super().__init__()
        res = cfg.resolutions
        self.input = EqualConv2d(channels, cfg.channels(cfg.resolution), 1, activate=True)
        self.blocks = nn.ModuleList(ResDown(cfg.channels(r), cfg.channels(r // 2)) for r in reversed(res[1:]))
        c4 = cfg.channels(4)
        self.mbstd_group = mbstd_group
        self.conv = EqualConv2d(c4 + 1, c4, 3, activate=True)
        self.fc = EqualLinear(c4 * 16, c4, activate=True)
        self.out = EqualLinear(c4, 1)

    def minibatch_std(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` with one more channel: the mean standard deviation over groups of samples."""
        b, c, h, w = x.shape
        g = min(self.mbstd_group, b)
        while b % g:
            g -= 1
        y = x.reshape(g, b // g, c, h, w)
        y = (y.var(dim=0, unbiased=False) + 1e-8).sqrt().mean(dim=(1, 2, 3))  # [b // g]
        y = y.repeat(g).reshape(b, 1, 1, 1).expand(b, 1, h, w)
        return torch.cat([x, y], dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.input(x)
        for block in self.blocks:
            x = block(x)
        x = self.conv(self.minibatch_std(x))
        return self.out(self.fc(x.flatten(1))).squeeze(1)


GENERATOR_FORMAT = "fv-detail-generator/1"
KINDS = DetailNames.KINDS  # "detail": G_detail, "exp": G_exp


def save_generator(path, generator: ConditionalGenerator, kind: str, maps: dict, meta: dict) -> None:
    """Write a trained generator (``torch.save``, written atomically): its ``kind``
    (``"detail"``: ``G_detail``, ``"exp"``: ``G_exp``), network settings and weights, the map
    normalisation it was trained with (``maps``: ``geometry_scale`` network units per cm of a
    geometry offset from the mean face, ``texture`` ``"2t-1"``) and ``meta`` (training settings,
    data provenance)."""
    import io
    from pathlib import Path

    from fv_runtime.atomic import write_bytes_atomic

    if kind not in KINDS:
        raise NetConfigError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    buffer = io.BytesIO()
    torch.save({"format": GENERATOR_FORMAT, "kind": kind, "net": generator.cfg.to_dict(),
                "state": {k: v.detach().cpu() for k, v in generator.state_dict().items()}, "maps": dict(maps),
                "meta": dict(meta)}, buffer)
    write_bytes_atomic(Path(path), buffer.getvalue())


def load_generator(path) -> tuple[ConditionalGenerator, dict]:
    """``(generator in eval mode, the rest of the file: kind, net, maps, meta)`` of
    :func:`save_generator`'s file; raises :class:`NetConfigError` for anything else."""
    import pickle
    from pathlib import Path

    try:
        blob = torch.load(Path(path), map_location="cpu", weights_only=True)
        if blob.get("format") != GENERATOR_FORMAT:
            raise KeyError("format")
        g = ConditionalGenerator(NetConfig(**blob["net"]))
        g.load_state_dict(blob["state"])
    except FileNotFoundError:
        raise NetConfigError(f"{path} does not exist") from None
    except (OSError, RuntimeError, KeyError, TypeError, ValueError, AttributeError, pickle.UnpicklingError) as exc:
        raise NetConfigError(f"{path} is not a detail generator file (fv-train detail / exp): {exc}") from None
    info = {k: blob[k] for k in ("kind", "net", "maps", "meta")}
    return g.eval().requires_grad_(False), info


__all__ = ["ConditionEncoder", "ConditionalGenerator", "Discriminator", "GENERATOR_FORMAT", "MappingNetwork",
           "NetConfig", "NetConfigError", "load_generator", "lrelu", "save_generator"]
