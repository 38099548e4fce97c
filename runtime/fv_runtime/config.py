"""Validated configuration objects of the runtime's commands (docs/design.md §8).

CLI options arrive as ``None`` when not given; ``from_options`` fills defaults, validates,
and raises :class:`ConfigError` with a message the CLI prints as it is.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any


class ConfigError(ValueError):
    """An option has a value outside what the command accepts."""


@dataclass(frozen=True)
class SampleConfig:
    """Options of ``fv-runtime sample``.

    Attributes:
        seed: seed of the coefficient generator.
        count: number of faces to write (1..10000).
        scale: standard deviation of the coefficients (0 gives the mean face; at most 5).
        expressions: whether to draw expression coefficients too (neutral faces otherwise).
        details: random detail codes drawn over each face (the bundle's detail model; 0: none).
    """

    seed: int = 0
    count: int = 1
    scale: float = 1.0
    expressions: bool = True
    details: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        if not isinstance(self.count, int) or not 1 <= self.count <= 10000:
            raise ConfigError(f"count must be between 1 and 10000, got {self.count!r}")
        if not isinstance(self.scale, (int, float)) or not math.isfinite(self.scale) or not 0 <= self.scale <= 5:
            raise ConfigError(f"scale must be a number between 0 and 5, got {self.scale!r}")
        if isinstance(self.details, bool) or not isinstance(self.details, int) or not 0 <= self.details <= 64:
            raise ConfigError(f"details must be between 0 and 64, got {self.details!r}")

    @staticmethod
    def from_options(
        seed: int | None = None, count: int | None = None, scale: float | None = None, neutral: bool | None = None,
        details: int | None = None,
    ) -> SampleConfig:
        d = SampleConfig()
        return SampleConfig(
            seed=d.seed if seed is None else seed,
            count=d.count if count is None else count,
            scale=d.scale if scale is None else float(scale),
            expressions=d.expressions if not neutral else False,
            details=d.details if details is None else details,
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
