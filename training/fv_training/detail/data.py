"""Training data of the detail model (paper §4.2): UV maps of base-model fits and of the
detailed faces they should become.

Two sources of the same pairs. ``"registration"`` (:mod:`.registration_data`): the registered
and up-sampled scans of the hybrid dataset, as the paper builds them. ``"synthesis"`` (this
module; the faster one, minutes instead of the registration's hours on 2 cores): the detailed
set's ground truth, without scanning and registering it. For each detailed person (:mod:`fv_training.synth.detailed_scan`,
the same seeds, identities and expressions as ``fv-train synth detailed``) and each of the 21
expressions, at the texels of the bundle's UV layout (:mod:`fv_runtime.uv_maps`, resolution
``R``):

- ``geometry [21, 3, R, R]``: the true detailed surface, the smooth expression surface plus the
  person's pores and wrinkles along its normals (cm, model frame, less the mean face's geometry
  map ``mean_geometry.npy``: every geometry map here is an offset from the mean face, which keeps
  float16's rounding under 0.01 mm for offsets under 4 cm, under 0.005 mm under 2 cm);
- ``texture [3, R, R]``: the true albedo (sRGB in [0, 1], pores darkened);
- ``base_geometry [3, R, R]``: the base model's fit of the neutral face at expression 0, as the
  runtime's condition is (less the mean; the shape part of a ridge fit of shape and expression
  coefficients to the true neutral surface), and ``exp_offset [21, 3, R, R]``: ``E_base``, the
  expression part of the fit of each expression with that shape held (relative to expression 0,
  as phase 1's expression offset is; for the neutral, what its fit's expression coefficients take
  up). ``G_detail``'s target is the true neutral less ``E_base`` of the neutral: the detailed face
  at expression 0, to which the runtime adds phase 1's ``E_base``;
- ``base_texture [3, R, R]``: the base model's fit of the albedo (texture coefficients by ridge
  regression on the true per-vertex albedo).

The coarse set gives conditions without targets (the paper's incomplete supervision): here
``n_coarse`` random faces of the base model (shape and texture from N(0, 1), neutral), standing
in for base fits of coarse captures. Train and test identities are the detailed set's splits
(``n_train`` then ``n_test``, as ``benchmarks/scan_fit.py`` uses them).

A folder: ``manifest.json`` (the settings, the bundle's sha256, the layout's size and texel
count), ``mean_geometry.npy`` (``[3, R, R] float32``, the mean face's geometry map), ``mask.npy``
(``[R, R] bool``, the UV mask), ``identities/<name>.npz`` (float16 maps, one per person, written atomically; a rerun
skips the ones done and refuses other settings), ``coarse.npz``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from fv_runtime.atomic import write_bytes_atomic, write_text_atomic
from fv_runtime.bundle import Bundle
from fv_runtime.contract import Names
from fv_runtime.render import vertex_normals
from fv_runtime.uv_maps import UVLayout, bundle_layout

from ..models.ict_prior import FacePrior
from ..synth.detailed_scan import N_EXPRESSIONS, DetailedConfig, expression_surface, synth_person
from ..synth.scan_detail import sample_map, wrinkle_activations

log = logging.getLogger(__name__)

SOURCES = ("synthesis", "registration")
DATA_FORMAT = "fv-detail-data/2"  # 2: base_geometry at expression 0, E_base relative to it
MANIFEST = "manifest.json"
RIDGE = 1e-3  # ridge weight of the base fits (unit-variance coefficients)


class DetailDataError(ValueError):
    """Detail training data cannot be built or read (bad settings, a folder of other settings)."""


@dataclass(frozen=True)
class DetailDataConfig:
    """Settings of the detail model's training data.

    Attributes:
        resolution: ``R``, the side of the UV maps.
        n_train, n_test: detailed identities of each split (the detailed set's; source
            ``registration``: at most that many of each split of the registered set).
        n_coarse: conditions without targets (random base-model faces; source ``registration``:
            at most that many coarse registrations).
        seed: the detailed set's master seed (and the coarse faces').
        source: where the targets come from (:data:`SOURCES`).
        texture_size, pore_resolution, pore_depth_mm, wrinkle_depth_mm, expression_jitter: as in
            :class:`~fv_training.synth.detailed_scan.DetailedConfig` (source ``synthesis`` only).
    """

    resolution: int = 256
    n_train: int = 110
    n_test: int = 18
    n_coarse: int = 1000
    seed: int = 0
    source: str = "synthesis"
    texture_size: int = 512
    pore_resolution: int = 2048
    pore_depth_mm: float = 0.05
    wrinkle_depth_mm: float = 0.4
    expression_jitter: float = 0.1

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise DetailDataError(f"source must be one of {', '.join(SOURCES)}, got {self.source!r}")
        for name in ("n_train", "n_test", "n_coarse"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise DetailDataError(f"{name.replace('_', '-')} must be a non-negative integer, got {v!r}")
        if self.n_train + self.n_test < 1:
            raise DetailDataError("the data need at least one detailed identity")
        r = self.resolution
        if isinstance(r, bool) or not isinstance(r, int) or r < 8 or r > 2048 or r & (r - 1):
            raise DetailDataError(f"resolution must be a power of two in [8, 2048] (the generators' maps), got {r!r}")
        try:
            self.detailed  # the detailed set's settings check themselves
        except ValueError as exc:
            raise DetailDataError(str(exc)) from None

    @property
    def detailed(self) -> DetailedConfig:
        """The detailed set's settings these data follow."""
        return DetailedConfig(n_train=self.n_train, n_test=self.n_test, seed=self.seed, texture_size=self.texture_size,
                              pore_resolution=self.pore_resolution, pore_depth_mm=self.pore_depth_mm,
                              wrinkle_depth_mm=self.wrinkle_depth_mm, expression_jitter=self.expression_jitter)

    def identity_names(self) -> list[tuple[str, str]]:
        """``(name, split)`` of every detailed identity, in order."""
        return [(f"id{i:04d}", "train" if i < self.n_train else "test") for i in range(self.n_train + self.n_test)]

    def to_dict(self) -> dict:
        return asdict(self)


class BaseFitter:
    """Ridge-regression fits of the bundle's linear model: geometry (shape + expression, or the
    expression alone with the shape held) and albedo, on per-vertex targets of its topology."""

    def __init__(self, bundle: Bundle):
        self._set(bundle.array)

    @classmethod
    def of_model(cls, model) -> BaseFitter:
        """The fitter of a base-model file's arrays (:class:`fv_export.base_model_file.BaseModelArrays`)."""
        fitter = cls.__new__(cls)
        fitter._set(lambda name: getattr(model, name))
        return fitter

    def _set(self, a) -> None:
        self.mean = a(Names.MEAN_SHAPE).astype(np.float64).reshape(-1)
        self.mean_tex = a(Names.MEAN_TEX).astype(np.float64).reshape(-1)
        self.shape = (a(Names.SHAPE_BASIS).astype(np.float64) * a(Names.SHAPE_STD)[:, None]).T  # [3n, k]
        self.exp = (a(Names.EXP_BASIS).astype(np.float64) * a(Names.EXP_STD)[:, None]).T
        self.tex = (a(Names.TEX_BASIS).astype(np.float64) * a(Names.TEX_STD)[:, None]).T

    @staticmethod
    def _ridge(basis: np.ndarray, target: np.ndarray) -> np.ndarray:
        k = basis.shape[1]
        return np.linalg.solve(basis.T @ basis + RIDGE * np.eye(k), basis.T @ target)

    def fit_geometry(self, vertices: np.ndarray, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(shape offset, expression offset), each ``[n, 3]``, of the fit to ``vertices [n, 3]``
        (to the ``rows [n] bool`` vertices only when given)."""
        basis = np.concatenate([self.shape, self.exp], 1)
        r = _rows(rows)
        c = self._ridge(basis[r], (np.asarray(vertices, np.float64).reshape(-1) - self.mean)[r])
        ks = self.shape.shape[1]
        return (self.shape @ c[:ks]).reshape(-1, 3), (self.exp @ c[ks:]).reshape(-1, 3)

    def fit_expression(self, vertices: np.ndarray, shape_offset: np.ndarray, rows: np.ndarray | None = None
                       ) -> np.ndarray:
        """The expression offset ``[n, 3]`` of the fit to ``vertices`` with the shape held."""
        target = np.asarray(vertices, np.float64).reshape(-1) - self.mean - shape_offset.reshape(-1)
        r = _rows(rows)
        return (self.exp @ self._ridge(self.exp[r], target[r])).reshape(-1, 3)

    def fit_albedo(self, colours: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """The fitted per-vertex albedo ``[n, 3]`` for ``colours [n, 3]`` (fitted on the
        ``rows [n] bool`` vertices only when given: the observed ones)."""
        target = np.asarray(colours, np.float64).reshape(-1) - self.mean_tex
        r = _rows(rows)
        return (self.mean_tex + self.tex @ self._ridge(self.tex[r], target[r])).reshape(-1, 3)


def _rows(vertices: np.ndarray | None):
    """``[n] bool`` vertices -> the ``[3n]`` rows of their coordinates (all for ``None``)."""
    return slice(None) if vertices is None else np.repeat(np.asarray(vertices, bool), 3)


def _maps(layout: UVLayout, texel_values: np.ndarray) -> np.ndarray:
    """``[m, c]`` texel values -> ``[c, R, R] float16`` (zero outside the mask)."""
    return np.moveaxis(layout.to_map(texel_values), -1, 0).astype(np.float16)


def detailed_surface(layout: UVLayout, surface: np.ndarray, triangles: np.ndarray, detail, weights: dict,
                     gate: np.ndarray) -> np.ndarray:
    """``[m, 3]`` the true detailed surface at the texels: the smooth ``surface [n, 3]`` there,
    moved along its normals by the person's ``detail`` (pores and wrinkles for the expression's
    ``weights``, wrinkles gated by ``gate [n]``)."""
    point = layout.sample(surface)
    normal = layout.sample(vertex_normals(surface, triangles, dtype=np.float64))
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    d = detail.displacement(layout.uv(), wrinkle_activations(weights), layout.sample(gate[:, None])[:, 0])
    return point + d[:, None].astype(np.float64) * normal


def identity_maps(prior: FacePrior, fitter: BaseFitter, layout: UVLayout, identity: int,
                  config: DetailDataConfig) -> dict[str, np.ndarray]:
    """Every map of the module docstring for one detailed identity (float16)."""
    detailed = config.detailed
    person = synth_person(prior, identity, detailed)
    mean = layout.sample(fitter.mean.reshape(-1, 3))
    geometry, exp_offset = [], []
    shape_off = None
    for e in range(N_EXPRESSIONS):
        surface, weights, gate = expression_surface(prior, person, identity, e, detailed)
        true = detailed_surface(layout, surface, prior.triangles, person.detail, weights, gate)
        geometry.append(_maps(layout, true - mean))
        if e == 0:
            shape_off, exp_e = fitter.fit_geometry(surface)
        else:
            exp_e = fitter.fit_expression(surface, shape_off)
        exp_offset.append(_maps(layout, layout.sample(exp_e)))
    base_offset = shape_off
    vertex_albedo = np.stack([sample_map(person.albedo[..., c], prior.vertex_uv()) for c in range(3)], 1)
    texels_uv = layout.uv()
    true_albedo = np.stack([sample_map(person.albedo[..., c], texels_uv) for c in range(3)], 1)
    return {"geometry": np.stack(geometry), "texture": _maps(layout, true_albedo),
            "base_geometry": _maps(layout, layout.sample(base_offset)), "exp_offset": np.stack(exp_offset),
            "base_texture": _maps(layout, layout.sample(fitter.fit_albedo(vertex_albedo)))}


def coarse_maps(bundle: Bundle, layout: UVLayout, config: DetailDataConfig) -> dict[str, np.ndarray]:
    """``n_coarse`` random neutral faces of the base model as condition maps: ``base_geometry``
    (less the mean face) and ``base_texture``, ``[K, 3, R, R] float16``."""
    from fv_runtime.model import FaceModel

    model = FaceModel(bundle)
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 1]))
    geometry, texture = [], []
    mean = model.evaluate().vertices
    for _ in range(config.n_coarse):
        c = model.random_coefficients(rng)
        face = model.evaluate(c["shape"], None, c["tex"])
        geometry.append(_maps(layout, layout.sample(face.vertices - mean)))
        texture.append(_maps(layout, layout.sample(np.clip(face.colours, 0.0, 1.0))))
    shape = (0, 3, config.resolution, config.resolution)
    return {"base_geometry": np.stack(geometry) if geometry else np.zeros(shape, np.float16),
            "base_texture": np.stack(texture) if texture else np.zeros(shape, np.float16)}


def _npy_bytes(array: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def prepare_folder(out: Path, manifest: dict, layout: UVLayout, mean_shape: np.ndarray) -> None:
    """Start the data folder ``out`` (its manifest, ``mean_geometry.npy`` of ``mean_shape [n, 3]``
    and ``mask.npy``) or check that the one there has this ``manifest`` (a resumed build).

    Raises:
        DetailDataError: the folder holds data of other settings, another bundle or source.
    """
    (out / "identities").mkdir(parents=True, exist_ok=True)
    if (out / MANIFEST).is_file():
        old = json.loads((out / MANIFEST).read_text(encoding="utf-8"))
        if old != manifest:
            raise DetailDataError(f"{out} holds detail data of other settings, another bundle or another source; "
                                  "use another folder")
        return
    write_bytes_atomic(out / "mean_geometry.npy", _npy_bytes(np.moveaxis(layout.unwrap(mean_shape), -1, 0)
                                                              .astype(np.float32)))
    write_bytes_atomic(out / "mask.npy", _npy_bytes(layout.mask))
    write_text_atomic(out / MANIFEST, json.dumps(manifest, indent=2) + "\n")


def build_detail_data(out_dir: Path | str, prior: FacePrior, bundle: Bundle, config: DetailDataConfig,
                      progress=None) -> Path:
    """Write (or complete) the data folder of the module docstring; returns it.

    Raises:
        DetailDataError: the folder holds data of other settings or of another bundle, or the
            prior's topology is not the bundle's.
    """
    out = Path(out_dir)
    if config.source != "synthesis":
        raise DetailDataError(f"build_detail_data builds the synthesis source; source {config.source!r} is "
                              "fv_training.detail.registration_data.build_registration_data")
    if prior.n_vertices != bundle.manifest.dims["n_vertices"]:
        raise DetailDataError(f"the prior has {prior.n_vertices} vertices, the bundle {bundle.manifest.dims['n_vertices']}:"
                              " the detail data need the bundle's topology")
    layout = bundle_layout(bundle, config.resolution)
    manifest = {"format": DATA_FORMAT, "config": config.to_dict(), "bundle_sha256": bundle.sha256,
                "texels": layout.n_texels}
    prepare_folder(out, manifest, layout, bundle.array(Names.MEAN_SHAPE))
    fitter = BaseFitter(bundle)
    names = config.identity_names()
    for k, (name, split) in enumerate(names):
        path = out / "identities" / f"{name}.npz"
        if not path.is_file():
            maps = identity_maps(prior, fitter, layout, k, config)
            write_bytes_atomic(path, _npz_bytes({**maps, "split": np.asarray(split)}))
        if progress:
            progress("identities", k + 1, len(names))
    if not (out / "coarse.npz").is_file():
        write_bytes_atomic(out / "coarse.npz", _npz_bytes(coarse_maps(bundle, layout, config)))
    return out
