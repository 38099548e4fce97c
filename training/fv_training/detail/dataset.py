"""Batches of the detail model's training data (:mod:`.data`) in the networks' units.

Network units (one place for them): geometry maps are offsets from the mean face's geometry map
times :data:`GEOMETRY_SCALE` (cm -> about [-1, 1]); texture maps are ``2 t - 1`` (sRGB [0, 1] ->
[-1, 1]); everything is zero outside the UV mask. Channel layouts:

- ``G_detail``: condition ``[S_base, T_base]`` (6: the base fit at expression 0), target
  ``[S_detail, T_detail]`` (6: the true detailed neutral less the neutral's ``E_base``, i.e. the
  detailed face at the base's expression 0);
- ``G_exp``: condition ``[S_detail + E_base, E_base]`` (6), target ``S_refine`` (3: the true
  detailed expression), with ``S_detail`` as above and ``E_base`` the base model's expression
  offset of one of the 20 expressions.

Paired samples are the training identities (their neutral for ``G_detail``, their 20 other
expressions for ``G_exp``); ``G_detail`` also draws conditions without targets from the coarse
faces (:data:`COARSE_FRACTION` of each batch's conditions).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from fv_runtime.contract import DetailNames

from .data import DATA_FORMAT, MANIFEST, DetailDataError

GEOMETRY_SCALE = 0.5  # network units per cm of a geometry offset
#: the units above as the generator files and the bundle record them
MAP_UNITS = {"geometry_scale": GEOMETRY_SCALE, "geometry": "offset from the mean face's geometry map, cm x scale",
             "texture": "2t-1"}
COARSE_FRACTION = 0.5
KINDS = DetailNames.KINDS


def to_net_geometry(offset_cm):
    """Geometry offsets (cm) -> network units."""
    return offset_cm * GEOMETRY_SCALE


def from_net_geometry(x):
    """Network units -> geometry offsets (cm)."""
    return x / GEOMETRY_SCALE


def to_net_texture(t):
    """sRGB [0, 1] -> [-1, 1]."""
    return t * 2.0 - 1.0


def from_net_texture(x):
    """[-1, 1] -> sRGB [0, 1]."""
    return (x + 1.0) * 0.5


@dataclass
class Batch:
    """One batch in network units: ``condition [B, 6, R, R]``; ``target [B, C, R, R]`` or ``None``
    for conditions without targets; ``exp_offset [B, 3, R, R]`` (``G_exp``: ``E_base``, for its
    normal discriminator; ``None`` for ``G_detail``)."""

    condition: torch.Tensor
    target: torch.Tensor | None
    exp_offset: torch.Tensor | None = None


class DetailDataset:
    """The data folder of :func:`~fv_training.detail.data.build_detail_data`, loaded into memory
    (float16), for one generator (``kind``: ``"detail"`` or ``"exp"``) and one split.

    Attributes:
        mask: ``[1, 1, R, R] float32`` the UV mask.
        mean_geometry: ``[1, 3, R, R] float32`` the mean face's geometry map (cm).
    """

    def __init__(self, folder: Path | str, kind: str, split: str = "train"):
        if kind not in KINDS:
            raise DetailDataError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
        folder = Path(folder)
        if not (folder / MANIFEST).is_file():
            raise DetailDataError(f"{folder} is not a detail data folder (no {MANIFEST}; build it with fv-train detail-data)")
        self.manifest = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
        if self.manifest.get("format") != DATA_FORMAT:
            raise DetailDataError(f"{folder} holds detail data of format {self.manifest.get('format')!r}, this fv reads "
                                  f"{DATA_FORMAT!r}: build it again with fv-train detail-data")
        self.kind = kind
        self.mask = torch.from_numpy(np.load(folder / "mask.npy").astype(np.float32))[None, None]
        self.mean_geometry = torch.from_numpy(np.load(folder / "mean_geometry.npy"))[None]
        people = []
        for path in sorted((folder / "identities").glob("*.npz")):
            with np.load(path) as z:
                if str(z["split"]) == split:
                    people.append({k: z[k] for k in ("geometry", "texture", "base_geometry", "exp_offset", "base_texture")})
        if not people:
            raise DetailDataError(f"{folder} has no {split} identities")
        self.people = people
        with np.load(folder / "coarse.npz") as z:
            self.coarse = {k: z[k] for k in ("base_geometry", "base_texture")}

    @property
    def resolution(self) -> int:
        return int(self.mask.shape[-1])

    def __len__(self) -> int:
        per = 1 if self.kind == "detail" else self.people[0]["geometry"].shape[0] - 1
        return len(self.people) * per

    def _t(self, a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.asarray(a, np.float32))

    def pair(self, index: int) -> Batch:
        """Paired sample ``index`` (``0 <= index < len(self)``) as a batch of one."""
        m = self.mask
        if self.kind == "detail":
            p = self.people[index]
            cond = torch.cat([to_net_geometry(self._t(p["base_geometry"])), to_net_texture(self._t(p["base_texture"]))])
            target = torch.cat([to_net_geometry(self._detail_neutral(p)), to_net_texture(self._t(p["texture"]))])
            return Batch(cond[None] * m, target[None] * m)
        n_exp = self.people[0]["geometry"].shape[0] - 1
        p, e = self.people[index // n_exp], 1 + index % n_exp
        detail = to_net_geometry(self._detail_neutral(p))
        offset = to_net_geometry(self._t(p["exp_offset"][e]))
        cond = torch.cat([detail + offset, offset])
        return Batch(cond[None] * m, to_net_geometry(self._t(p["geometry"][e]))[None] * m, offset[None] * m)

    def _detail_neutral(self, p: dict) -> torch.Tensor:
        """``[3, R, R]`` cm: the true detailed neutral less the neutral's ``E_base``."""
        return self._t(p["geometry"][0]) - self._t(p["exp_offset"][0])

    def unpaired(self, index: int) -> torch.Tensor:
        """Coarse condition ``index`` (``G_detail`` only): ``[1, 6, R, R]``."""
        g, t = self.coarse["base_geometry"][index], self.coarse["base_texture"][index]
        return torch.cat([to_net_geometry(self._t(g)), to_net_texture(self._t(t))])[None] * self.mask

    def sample(self, batch: int, rng: np.random.Generator, rank: int = 0, world: int = 1) -> tuple[Batch, Batch | None]:
        """A random batch of pairs and (``G_detail``, when there are coarse faces) a batch of
        conditions without targets, ``round(COARSE_FRACTION * batch)`` of them. With several
        processes each draws from its own ``rank``-th share of the samples."""
        idx = rng.integers(0, len(self), batch) // world * world + rank
        idx = np.minimum(idx, len(self) - 1)
        pairs = [self.pair(int(i)) for i in idx]
        out = Batch(torch.cat([b.condition for b in pairs]), torch.cat([b.target for b in pairs]),
                    None if pairs[0].exp_offset is None else torch.cat([b.exp_offset for b in pairs]))
        n_coarse = len(self.coarse["base_geometry"])
        k = int(round(COARSE_FRACTION * batch))
        if self.kind != "detail" or n_coarse == 0 or k == 0:
            return out, None
        cond = torch.cat([self.unpaired(int(i)) for i in rng.integers(0, n_coarse, k)])
        return out, Batch(cond, None)

    def absolute_geometry(self, x: torch.Tensor) -> torch.Tensor:
        """Network-unit geometry ``[B, 3, R, R]`` -> model-frame positions (cm), for normal maps."""
        return (from_net_geometry(x) + self.mean_geometry) * self.mask
