"""The base-model file that ``fv-train base`` writes and ``fv-export base`` reads.

An ``.npz`` of plain arrays (no pickles) plus one JSON string ``meta`` with the provenance
and the licence notices of the data the model derives from. It lives here, in the exporter,
because the dependency direction is training -> export -> runtime: training writes this
format, the exporter reads it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "fv-base-model/1"
OPTIONAL = ("lm_vertices", "lm_bary", "lm_weight", "lm_depth_offset")
#: required arguments that may be ``None`` (then absent from the file)
NULLABLE = ("landmarks_68",)


class ModelFileError(ValueError):
    """A base-model file is missing, malformed or inconsistent."""


@dataclass(frozen=True)
class BaseModelArrays:
    """A PCA base model in one topology (all float32 unless noted).

    Attributes:
        mean_shape: ``[n, 3]`` mean neutral face.
        shape_basis: ``[m, 3n]`` unit-norm principal directions (x, y, z interleaved).
        shape_std: ``[m]`` standard deviation along each direction.
        exp_basis: ``[l, 3n]`` expression directions (offsets from the neutral face).
        exp_std: ``[l]``.
        mean_tex: ``[n, 3]`` mean per-vertex albedo, sRGB in [0, 1].
        tex_basis: ``[k, 3n]``.
        tex_std: ``[k]``.
        triangles: ``[t, 3] int32``; uv ``[n_uv, 2]``; tri_uv ``[t, 3] int32``.
        landmarks_68: ``[68] int32`` vertex indices of the Multi-PIE landmarks, or ``None``
            for a model whose source has no 68 points (a FaceVerse v3 file): its bundle then
            has no ``landmarks_68`` array (see :attr:`has_landmarks_68`). Required, not defaulted:
            a builder says which it is.
        lm_vertices, lm_bary, lm_weight, lm_depth_offset: the optional 468-point MediaPipe
            landmark embedding (``[468, 3] int32`` triangle corners, ``[468, 3]`` barycentrics,
            ``[468]`` weights, ``[468]`` bias of MediaPipe's z against the surface's relative
            depth in inter-ocular distances), added by ``fv-train embed``; a bundle gets fitting
            graphs only with it.
        meta: provenance (JSON-ready dict); ``meta["licence_files"]`` maps a notice's file
            name to its text.
    """

    mean_shape: np.ndarray
    shape_basis: np.ndarray
    shape_std: np.ndarray
    exp_basis: np.ndarray
    exp_std: np.ndarray
    mean_tex: np.ndarray
    tex_basis: np.ndarray
    tex_std: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray
    tri_uv: np.ndarray
    landmarks_68: np.ndarray | None
    lm_vertices: np.ndarray | None = None
    lm_bary: np.ndarray | None = None
    lm_weight: np.ndarray | None = None
    lm_depth_offset: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = self.mean_shape.shape[0] if self.mean_shape.ndim == 2 else -1
        checks = [
            ("mean_shape", self.mean_shape.shape == (n, 3)),
            ("mean_tex", self.mean_tex.shape == (n, 3)),
            ("triangles", self.triangles.ndim == 2 and self.triangles.shape[1] == 3),
            ("uv", self.uv.ndim == 2 and self.uv.shape[1] == 2),
            ("tri_uv", self.tri_uv.shape == self.triangles.shape),
        ]
        if self.landmarks_68 is not None:
            checks.append(("landmarks_68", self.landmarks_68.shape == (68,)))
        for basis in ("shape", "exp", "tex"):
            b, s = getattr(self, f"{basis}_basis"), getattr(self, f"{basis}_std")
            checks.append((f"{basis}_basis", b.ndim == 2 and b.shape[1] == 3 * n and s.shape == (b.shape[0],)))
        embedding = (self.lm_vertices, self.lm_bary, self.lm_weight, self.lm_depth_offset)
        if any(e is not None for e in embedding):
            if any(e is None for e in embedding):
                raise ModelFileError("the landmark embedding needs lm_vertices, lm_bary, lm_weight and "
                                     "lm_depth_offset together")
            k = self.lm_vertices.shape[0] if self.lm_vertices.ndim == 2 else -1
            checks += [("lm_vertices", self.lm_vertices.shape == (k, 3) and self.lm_vertices.min() >= 0
                        and self.lm_vertices.max() < n),
                       ("lm_bary", self.lm_bary.shape == (k, 3)), ("lm_weight", self.lm_weight.shape == (k,)),
                       ("lm_depth_offset", self.lm_depth_offset.shape == (k,))]
        bad = [name for name, ok in checks if not ok]
        if bad:
            raise ModelFileError(f"base model arrays of inconsistent shape: {', '.join(bad)}")
        if self.triangles.size and (self.triangles.min() < 0 or self.triangles.max() >= n):
            raise ModelFileError("triangles refer to vertices that do not exist")
        if self.tri_uv.size and (self.tri_uv.min() < 0 or self.tri_uv.max() >= self.uv.shape[0]):
            raise ModelFileError("tri_uv refers to texture coordinates that do not exist")

    @property
    def has_embedding(self) -> bool:
        return self.lm_vertices is not None

    @property
    def has_landmarks_68(self) -> bool:
        """Whether the model has the 68 Multi-PIE landmark vertices (:attr:`landmarks_68`)."""
        return self.landmarks_68 is not None

    @property
    def n_vertices(self) -> int:
        return int(self.mean_shape.shape[0])

    def dims(self) -> dict[str, int]:
        return {"shape": len(self.shape_std), "exp": len(self.exp_std), "tex": len(self.tex_std)}

    def save(self, path: Path | str) -> None:
        """Write the ``.npz`` (uncompressed; float32/int32 arrays, ``meta`` as JSON text)."""
        arrays = {f.name: getattr(self, f.name) for f in fields(self)
                  if f.name != "meta" and getattr(self, f.name) is not None}
        meta = json.dumps({"format": FORMAT, **self.meta}, sort_keys=True)
        with open(path, "wb") as fh:
            np.savez(fh, meta=np.array(meta), **arrays)

    @staticmethod
    def load(path: Path | str) -> BaseModelArrays:
        """Read a file written by :meth:`save`; raises :class:`ModelFileError` when it is not one."""
        path = Path(path)
        if not path.is_file():
            raise ModelFileError(f"base model file {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as npz:
                data = {k: npz[k] for k in npz.files}
        except (ValueError, OSError) as exc:
            raise ModelFileError(f"{path} is not a base model file (.npz): {exc}") from None
        names = [f.name for f in fields(BaseModelArrays) if f.name not in OPTIONAL + NULLABLE]
        missing = [k for k in names if k not in data]
        if missing:
            raise ModelFileError(f"{path} lacks {', '.join(missing)}")
        meta = json.loads(str(data.pop("meta")))
        if meta.pop("format", None) != FORMAT:
            raise ModelFileError(f"{path} is not in format {FORMAT}")
        if "lm_vertices" in data and "lm_depth_offset" not in data:  # embedded before the depth bias existed
            data["lm_depth_offset"] = np.zeros(len(data["lm_vertices"]), np.float32)
        ints = ("triangles", "tri_uv", "landmarks_68", "lm_vertices")
        kw = {k: data[k].astype(np.int32 if k in ints else np.float32) for k in names + list(OPTIONAL)
              if k != "meta" and k in data}
        kw |= {k: data[k].astype(np.int32) if k in data else None for k in NULLABLE}
        return BaseModelArrays(meta=meta, **kw)
