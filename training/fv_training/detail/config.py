"""Settings of the detail model's training (``fv-train detail``, ``fv-train exp``): the network
size presets and the training options, validated once (docs/design.md §8).

Presets (``--config``):

- ``tiny``: a few thousand parameters, for the tests (seconds per step at R = 16 or 32);
- ``cpu``: what 2 CPU cores train into a usable model in about two hours (R = 128, narrow
  networks, batch 4): the default bundle's generators;
- ``full``: the paper's size for GPUs (z 512, w 512, 8 mapping layers, StyleGAN2's channels up to
  512; R = 256 or more).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from fv_export.detail_networks import NetConfig

#: preset -> NetConfig fields (resolution and channels come from the data and the generator kind)
PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {"z_dim": 16, "w_dim": 16, "mapping_layers": 2, "channel_base": 128, "channel_max": 16},
    "cpu": {"z_dim": 512, "w_dim": 128, "mapping_layers": 4, "channel_base": 2048, "channel_max": 64},
    "full": {"z_dim": 512, "w_dim": 512, "mapping_layers": 8, "channel_base": 16384, "channel_max": 512},
}
#: kind -> (condition channels, output channels)
CHANNELS = {"detail": (6, 6), "exp": (6, 3)}


class TrainConfigError(ValueError):
    """A training option is out of range or does not match a resumed run."""


@dataclass(frozen=True)
class TrainConfig:
    """Options of one generator's training.

    Attributes:
        kind: ``"detail"`` (``G_detail``) or ``"exp"`` (``G_exp``).
        preset: the network size (:data:`PRESETS`).
        resolution: ``R`` of the data.
        iterations: generator (and discriminator) steps in all (8000: about two hours of the cpu
            preset at R = 128 on 2 cores, 0.9 s a step for G_detail); a resumed run may raise it.
        batch: samples per step and process.
        lr: Adam's learning rate (StyleGAN2: 0.002), betas ``(0, 0.99)``.
        lambda_geometry: ``lambda_s`` (``G_detail``) or ``lambda_e`` (``G_exp``).
        lambda_texture: ``lambda_t`` (``G_detail``).
        r1_gamma, r1_interval: the R1 weight and its lazy interval (StyleAvatar: 10 every 16).
        pl_weight, pl_interval: the path-length weight and its lazy interval (StyleGAN2: 2 every 4).
        ema_kimg: half-life of the generator's EMA in thousands of images.
        normal_discriminator: train with the normal discriminator (off: the paper's ablation).
        seed: of the weights, the batches and the noise.
        log_interval, sample_interval, checkpoint_interval: steps between log lines, sample
            grids and checkpoints.
    """

    kind: str = "detail"
    preset: str = "cpu"
    resolution: int = 128
    iterations: int = 8000
    batch: int = 4
    lr: float = 0.002
    lambda_geometry: float = 10.0
    lambda_texture: float = 10.0
    r1_gamma: float = 10.0
    r1_interval: int = 16
    pl_weight: float = 2.0
    pl_interval: int = 4
    ema_kimg: float = 2.0
    normal_discriminator: bool = True
    seed: int = 0
    log_interval: int = 50
    sample_interval: int = 1000
    checkpoint_interval: int = 500

    def __post_init__(self) -> None:
        if self.kind not in CHANNELS:
            raise TrainConfigError(f"kind must be one of {', '.join(CHANNELS)}, got {self.kind!r}")
        if self.preset not in PRESETS:
            raise TrainConfigError(f"config must be one of {', '.join(PRESETS)}, got {self.preset!r}")
        for name in ("iterations", "batch", "r1_interval", "pl_interval", "log_interval", "sample_interval",
                     "checkpoint_interval"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise TrainConfigError(f"{name.replace('_', '-')} must be a positive integer, got {v!r}")
        for name in ("lr", "ema_kimg"):
            if not getattr(self, name) > 0:
                raise TrainConfigError(f"{name.replace('_', '-')} must be positive, got {getattr(self, name)!r}")
        for name in ("lambda_geometry", "lambda_texture", "r1_gamma", "pl_weight"):
            if not getattr(self, name) >= 0:
                raise TrainConfigError(f"{name.replace('_', '-')} must be non-negative, got {getattr(self, name)!r}")
        self.net  # validates the network

    @property
    def net(self) -> NetConfig:
        """The generator's :class:`~fv_export.detail_networks.NetConfig`."""
        cin, cout = CHANNELS[self.kind]
        return NetConfig(resolution=self.resolution, in_channels=cin, out_channels=cout, **PRESETS[self.preset])

    @staticmethod
    def from_options(**options: Any) -> TrainConfig:
        """From CLI options (``None`` = the default); unknown names raise."""
        known = {f.name for f in fields(TrainConfig)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise TrainConfigError(f"unknown training option(s): {', '.join(unknown)}")
        return TrainConfig(**{k: v for k, v in options.items() if v is not None})

    def to_dict(self) -> dict:
        return asdict(self)

    def check_resume(self, saved: dict) -> None:
        """Refuse to resume a run of other settings (``iterations`` and the intervals of logs,
        samples and checkpoints may change)."""
        free = {"iterations", "log_interval", "sample_interval", "checkpoint_interval"}
        mine = {k: v for k, v in self.to_dict().items() if k not in free}
        theirs = {k: v for k, v in saved.items() if k not in free}
        diff = sorted(k for k in mine if mine.get(k) != theirs.get(k))
        if diff:
            shown = ", ".join(f"{k} {theirs.get(k)!r} (now {mine[k]!r})" for k in diff)
            raise TrainConfigError(f"the run folder holds a run of other settings: {shown}; use another folder")

    def with_iterations(self, n: int) -> TrainConfig:
        return replace(self, iterations=n)
