"""The base face model of a bundle: coefficients in, vertices and colours out.

    vertices = mean_shape + (shape * shape_std) @ shape_basis + (exp * exp_std) @ exp_basis
    colours  = mean_tex + (tex * tex_std) @ tex_basis

Coefficients are unit-variance (a face drawn from N(0, 1) is a plausible face). The ONNX
forward graph of the bundle is the fast path (``engine="onnx"``); the same formula in numpy over
the bundle's arrays is the reference path (``engine="numpy"``). (``engine``, not ``impl``: in
the rasterizer and renderer ``impl`` chooses between EGL and numpy.)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .bundle import Bundle, load_bundle
from .contract import BundleError, Names, NoLandmarks68Error

ENGINES = ("onnx", "numpy")


class ParameterError(ValueError):
    """A coefficient array has the wrong shape, dtype or non-finite values."""


@dataclass(frozen=True)
class Face:
    """One evaluated face.

    Attributes:
        vertices: ``[n_vertices, 3] float32`` in the bundle's units (``model["units"]``).
        colours: ``[n_vertices, 3] float32`` per-vertex albedo, sRGB, nominally in [0, 1]
            (the linear model can leave that range slightly; writers clip).
    """

    vertices: np.ndarray
    colours: np.ndarray


class FaceModel:
    """A base model (shape, expression, texture PCA) read from a bundle.

    Example:
        >>> model = FaceModel.load()            # the embedded default bundle
        >>> face = model.evaluate(shape=np.zeros(model.dims["shape"]))
        >>> face.vertices.shape                 # (n_vertices, 3)
    """

    def __init__(self, bundle: Bundle):
        """Raises :class:`~fv_runtime.contract.BundleError` where the bundle lacks a dimension of
        the base model, or its triangles, UV triangles, 68 landmarks or landmark triangles index
        past the vertices or UVs they number."""
        self.bundle = bundle
        m = bundle.manifest
        needed = [sym for _, _, sym in Names.COEFFICIENTS.values()] + ["n_vertices"]
        missing = [sym for sym in needed if sym not in m.dims]
        if missing:
            raise BundleError(f"bundle {bundle.root}: dims lacks {', '.join(missing)}, which a base model needs")
        self.dims = {name: m.dims[sym] for name, (_, _, sym) in Names.COEFFICIENTS.items()}
        self.n_vertices = m.dims["n_vertices"]
        self._check_indices()

    def _check_indices(self) -> None:
        """Every index array of the base model within the range of what it numbers."""
        arrays = self.bundle.manifest.arrays
        ranges = [(n, self.n_vertices, "vertices") for n in (Names.TRIANGLES, Names.LANDMARKS_68, Names.LM_VERTICES)]
        if Names.UV in arrays:
            ranges.append((Names.TRI_UV, len(self.bundle.array(Names.UV)), "UVs"))
        for name, count, what in ranges:
            if name not in arrays:
                continue
            a = self.bundle.array(name)
            if a.size and (a.min() < 0 or a.max() >= count):
                raise BundleError(f"bundle {self.bundle.root}: array {name} holds indices in [{a.min()}, {a.max()}], "
                                  f"outside the {count} {what}")

    @classmethod
    def load(cls, path: Path | str | None = None) -> FaceModel:
        """Load the bundle at ``path`` (the embedded default when ``None``)."""
        return cls(load_bundle(path))

    @property
    def triangles(self) -> np.ndarray:
        """``[n_triangles, 3] int32`` vertex indices, counter-clockwise seen from outside."""
        return self.bundle.array(Names.TRIANGLES)

    @property
    def uv(self) -> np.ndarray:
        """``[n_uv, 2] float32`` texture coordinates (v up)."""
        return self.bundle.array(Names.UV)

    @property
    def tri_uv(self) -> np.ndarray:
        """``[n_triangles, 3] int32`` indices into :attr:`uv` for each triangle corner."""
        return self.bundle.array(Names.TRI_UV)

    @property
    def has_landmarks_68(self) -> bool:
        """Whether the bundle has :attr:`landmarks_68` (a bundle whose source model had no 68
        Multi-PIE points, a FaceVerse v3 file, has none)."""
        return Names.LANDMARKS_68 in self.bundle.manifest.arrays

    @property
    def landmarks_68(self) -> np.ndarray:
        """``[68] int32`` vertex index of each Multi-PIE landmark.

        Raises :class:`~fv_runtime.contract.NoLandmarks68Error` (a ``BundleError``) when the
        bundle has none; check :attr:`has_landmarks_68` first where that is expected.
        """
        if not self.has_landmarks_68:
            raise NoLandmarks68Error.of(self.bundle.root)
        return self.bundle.array(Names.LANDMARKS_68)

    def coefficients(self, shape=None, exp=None, tex=None) -> dict[str, np.ndarray]:
        """Validate coefficient arrays; ``None`` means all zeros (the mean).

        Returns ``{"shape": [n_shape], "exp": [n_exp], "tex": [n_tex]}`` float32 arrays.
        Raises :class:`ParameterError` naming the parameter for a wrong length, a non-numeric
        dtype or non-finite values.
        """
        given = {"shape": shape, "exp": exp, "tex": tex}
        out = {}
        for name, value in given.items():
            n = self.dims[name]
            if value is None:
                out[name] = np.zeros(n, np.float32)
                continue
            arr = np.asarray(value)
            if arr.dtype.kind not in "iuf":
                raise ParameterError(f"{name}: expected numbers, got dtype {arr.dtype}")
            if arr.shape != (n,):
                raise ParameterError(f"{name}: expected {n} coefficients (shape ({n},)), got shape {arr.shape}")
            arr = arr.astype(np.float32)
            if not np.isfinite(arr).all():
                raise ParameterError(f"{name}: coefficients must be finite")
            out[name] = arr
        return out

    def random_coefficients(self, rng: np.random.Generator, scale: float = 1.0) -> dict[str, np.ndarray]:
        """Coefficients drawn from N(0, scale^2): ``{"shape", "exp", "tex"}`` float32 arrays."""
        return {k: (rng.standard_normal(n) * scale).astype(np.float32) for k, n in self.dims.items()}

    def evaluate(self, shape=None, exp=None, tex=None, engine: str = "onnx") -> Face:
        """Vertices and colours for the given coefficients (``None`` = zeros).

        Args:
            shape: ``[n_shape]`` identity coefficients.
            exp: ``[n_exp]`` expression coefficients.
            tex: ``[n_tex]`` albedo coefficients.
            engine: ``"onnx"`` (the bundle's forward graph) or ``"numpy"`` (reference).
        """
        coeffs = self.coefficients(shape, exp, tex)
        if engine == "onnx":
            verts, cols = self.bundle.session(Names.BASE_FORWARD).run(None, coeffs)
        elif engine == "numpy":
            verts, cols = self._evaluate_numpy(coeffs)
        else:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
        return Face(np.asarray(verts, np.float32), np.asarray(cols, np.float32))

    def _evaluate_numpy(self, coeffs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        a = self.bundle.array

        def offset(name: str) -> np.ndarray:
            basis, std, _ = Names.COEFFICIENTS[name]
            return (coeffs[name] * a(std)) @ a(basis).astype(np.float32)

        verts = a(Names.MEAN_SHAPE).reshape(-1) + offset("shape") + offset("exp")
        cols = a(Names.MEAN_TEX).reshape(-1) + offset("tex")
        return verts.reshape(-1, 3), cols.reshape(-1, 3)
