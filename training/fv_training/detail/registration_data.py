"""Training data of the detail model from the registered hybrid dataset (source ``"registration"``,
paper §4.2): the pairs of :mod:`.data`, in its format, from what ``fv-train register`` made of the
detailed and coarse sets instead of from the synthesis's ground truth.

For each detailed identity (the registered set's; its ``train`` and ``test`` splits kept apart as
``benchmarks/scan_fit.py`` keeps them) and each of its first ``expressions`` expressions:

- the **condition** is the base model's fit to the registration, as
  :func:`~fv_training.evaluation.scan_fitting.fit_scan` fits a scan (landmark-free rigid start,
  then shape, expression and pose by Gauss-Newton through closest points; the registration's
  observed narrow-face triangles are the scan): ``base_geometry`` the shape part of the neutral's
  fit, ``exp_offset[e]`` the expression part of the fit of expression ``e`` with that shape held
  (the neutral's: what its fit's expression takes up), ``base_texture`` the texture coefficients
  by ridge regression on the registration's observed per-vertex colours
  (:meth:`~fv_training.detail.data.BaseFitter.fit_albedo`);
- the **target** ``geometry[e]`` is the registration up-sampled in UV and moved along its normals
  by its displacement map (:mod:`fv_training.registration.uv_upsampling`: step 5 of the
  registration), at the maps' texels: the template-resolution registration sampled there
  (:meth:`fv_runtime.uv_maps.UVLayout.sample`), plus the displacement (bilinear in the
  displacement map, exact where ``R`` is the registration's ``--uv-size``; no detail where the
  up-sampling matched nothing) along the UV-grid mesh's normals; taken into the model frame by
  the inverse of that expression's fitted pose. ``texture`` is the scan's own texture at the
  closest point of the scan to each neutral target texel (its UVs interpolated there), the
  registration's per-vertex colours where the scan is farther than the registration's
  ``observed_mm`` (holes, the scan's border);
- ``observed [E, R, R] bool`` (an extra key; training ignores it): the texels whose target lies on
  the scan (within ``observed_mm``), the others are the registration's extrapolation.

The coarse registrations give conditions without targets (``coarse.npz``): the shape part of the
base model's fit to each and its fitted texture, as above.

The folder is :mod:`.data`'s (manifest, ``mean_geometry.npy``, ``mask.npy``, ``identities/``,
``coarse.npz``); the manifest's ``config.source`` is ``"registration"`` and its ``registration``
block names the folders and the model (its sha256), so a generator trained on it records where
its data came from. A rerun skips the identities written and refuses other settings.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from fv_export.base_model_file import BaseModelArrays
from fv_runtime.atomic import write_bytes_atomic, write_text_atomic
from fv_runtime.bundle import Bundle
from fv_runtime.contract import Names
from fv_runtime.render import vertex_normals
from fv_runtime.uv_maps import UVLayout, build_uv_layout

from ..evaluation.scan_fitting import LinearFaceModel, ScanFitConfig, fit_scan
from ..evaluation.surface_query import ScanFitError, SurfaceQuery
from ..registration.register import texture_colours
from ..synth.detailed_scan import N_EXPRESSIONS
from ..synth.hybrid_dataset import DatasetError, DatasetInfo, Registration, open_dataset
from ..synth.identity_variation import NARROW_FACE_VERTICES
from .data import DATA_FORMAT, BaseFitter, DetailDataConfig, DetailDataError, _maps, _npz_bytes, prepare_folder

log = logging.getLogger(__name__)

_SAMPLE = re.compile(r"^(?P<identity>.+)_exp(?P<expression>\d+)$")  # fv_training.synth.detailed_scan.sample_name
REPORT = "report.json"


@dataclass(frozen=True)
class RegistrationSourceConfig:
    """Where source ``registration`` reads from.

    Attributes:
        registered: the detailed set's registrations (``fv-train register`` of ``fv-train synth
            detailed``, with up-sampling: ``--uv-size`` above 0).
        registered_coarse: the coarse set's registrations, conditions without targets ("": none).
        model: base-model file (``fv-train base``) whose fits are the conditions ("": the
            bundle's model).
        scans: the detailed dataset whose textures the targets take ("": the one the
            registration recorded).
        expressions: expressions 0..E-1 of each identity (21: all; G_exp needs at least 2).
    """

    registered: str = ""
    registered_coarse: str = ""
    model: str = ""
    scans: str = ""
    expressions: int = N_EXPRESSIONS

    def __post_init__(self) -> None:
        e = self.expressions
        if isinstance(e, bool) or not isinstance(e, int) or not 1 <= e <= N_EXPRESSIONS:
            raise DetailDataError(f"expressions must be an integer in [1, {N_EXPRESSIONS}], got {e!r}")

    def given(self) -> list[str]:
        """The options set to something other than their default (``--name`` spelling)."""
        default = RegistrationSourceConfig()
        return [f"--{k.replace('_', '-')}" for k, v in asdict(self).items() if v != getattr(default, k)]


# ------------------------------------------------------------------ inputs
def model_of_bundle(bundle: Bundle) -> BaseModelArrays:
    """The base model of a bundle as base-model arrays (what a ``--model`` file holds)."""
    a = bundle.array
    has68 = Names.LANDMARKS_68 in bundle.manifest.arrays
    f32 = {n: np.asarray(a(n), np.float32) for n in (Names.MEAN_SHAPE, Names.SHAPE_BASIS, Names.SHAPE_STD,
                                                       Names.EXP_BASIS, Names.EXP_STD, Names.MEAN_TEX,
                                                       Names.TEX_BASIS, Names.TEX_STD, Names.UV)}
    return BaseModelArrays(**f32, triangles=np.asarray(a(Names.TRIANGLES), np.int32),
                           tri_uv=np.asarray(a(Names.TRI_UV), np.int32),
                           landmarks_68=np.asarray(a(Names.LANDMARKS_68), np.int32) if has68 else None)


def _load_model(source: RegistrationSourceConfig, bundle: Bundle) -> tuple[BaseModelArrays, dict]:
    if not source.model:
        return model_of_bundle(bundle), {"file": "bundle", "sha256": bundle.sha256}
    path = Path(source.model)
    if not path.is_file():
        raise DetailDataError(f"--model {path}: no such base-model file (fv-train base writes one)")
    return BaseModelArrays.load(path), {"file": str(path.resolve()), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def _open_registered(path: str, kind: str, option: str) -> DatasetInfo:
    if not path:
        raise DetailDataError(f"source registration needs {option} (a folder fv-train register wrote)")
    try:
        info = open_dataset(path, "registered")
    except DatasetError as exc:
        raise DetailDataError(f"{option} {path} is not a registration output of fv-train register ({exc})") from None
    if info.config.get("source_kind") != kind:
        raise DetailDataError(f"{option} {path} holds registrations of the {info.config.get('source_kind')} set; "
                              f"{option} takes those of the {kind} set")
    return info


def _check_registration(reg: Registration, n_vertices: int, folder: Path, need_detail: bool) -> None:
    if reg.vertices.shape != (n_vertices, 3):
        raise DetailDataError(f"{folder}: registration {reg.name} has {reg.vertices.shape[0]} vertices, the base model "
                              f"{n_vertices}: registrations of another topology (register with the model's bundle)")
    if need_detail and reg.displacement.size == 0:
        raise DetailDataError(f"{folder}: registration {reg.name} has no up-sampled detail (registered with "
                              "--uv-size 0); rerun fv-train register on the detailed set with --uv-size 256 "
                              "into a new folder")


# ------------------------------------------------------------------ the maps
def resample_displacement(displacement: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The displacement map ``[S, S]`` (mm, NaN where the up-sampling has no value) at texture
    coordinates ``uv [m, 2]`` (v up): bilinear over the finite texels around each point, exact at
    the map's texel centres. Returns ``[m] float64``, NaN where none of the four is finite."""
    d = np.asarray(displacement, np.float64)
    size = d.shape[0]
    ok = np.isfinite(d)
    value = np.where(ok, d, 0.0)
    x = np.asarray(uv[:, 0], np.float64) * size - 0.5
    y = (1.0 - np.asarray(uv[:, 1], np.float64)) * size - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    total, weight = np.zeros(len(uv)), np.zeros(len(uv))
    for dy in (0, 1):
        for dx in (0, 1):
            w = (1.0 - np.abs(x - (x0 + dx))) * (1.0 - np.abs(y - (y0 + dy)))
            r = np.clip(y0 + dy, 0, size - 1).astype(np.int64)
            c = np.clip(x0 + dx, 0, size - 1).astype(np.int64)
            total += w * value[r, c]
            weight += w * ok[r, c]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(weight > 1e-9, total / weight, np.nan)


def detailed_target(layout: UVLayout, reg: Registration) -> tuple[np.ndarray, np.ndarray]:
    """The registration's up-sampled detailed surface at the texels, in the sample's frame:
    ``([m, 3] float64 cm, [m] bool`` where the displacement has a value)."""
    base = layout.sample(reg.vertices)
    normal = vertex_normals(base, layout.triangles, dtype=np.float64)
    d_mm = resample_displacement(reg.displacement, layout.uv())
    has = np.isfinite(d_mm)
    return base + np.where(has, d_mm / 10.0, 0.0)[:, None] * normal, has


def closest_on_scan(scan, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The closest point of the scan (a :class:`~fv_training.synth.hybrid_dataset.DetailedScan`)
    to each of ``points [m, 3]`` (its frame, cm): ``(distance [m] mm, its texture coordinates
    [m, 2])``."""
    dist, tri, bary = SurfaceQuery(scan.triangles, len(scan.vertices)).query(points, scan.vertices)
    return dist * 10.0, np.einsum("mk,mkc->mc", bary, scan.uv.astype(np.float64)[scan.triangles[tri]])


def scan_texture(scan, points: np.ndarray, fallback: np.ndarray, max_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The scan's texture at its closest surface point to each of ``points [m, 3]`` (the scan's
    frame, cm), ``fallback [m, 3]`` where that point is farther than ``max_mm``. Returns
    ``([m, 3] float64 sRGB, [m] bool on the scan)``."""
    dist, uv = closest_on_scan(scan, points)
    seen = dist <= max_mm
    return np.where(seen[:, None], texture_colours(uv, scan.texture), fallback), seen


@dataclass(frozen=True)
class RegistrationFit:
    """The base model's fit to one registration.

    Attributes:
        shape, exp: ``[n, 3] float64`` the shape and expression offsets (model frame, cm).
        rotation, translation: ``[3, 3]``, ``[3]``: the registration's frame to the model's,
            ``x_model = rotation x + translation``.
    """

    shape: np.ndarray
    exp: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray

    def to_model(self, points: np.ndarray) -> np.ndarray:
        """``points [m, 3]`` of the registration's frame in the model frame."""
        return np.asarray(points, np.float64) @ self.rotation.T + self.translation


#: rounds of the fit in correspondence (ridge fit, then the rigid pose by Procrustes)
CORRESPONDENCE_ROUNDS = 3
#: the scan fit that starts it (its pose; the coefficients are refined in correspondence after it)
START_FIT = ScanFitConfig(n_points=2000, iterations=6)


class RegistrationFitter:
    """The base model's fits to registrations (module docstring).

    Geometry: :func:`~fv_training.evaluation.scan_fitting.fit_scan` of the base model (or, for an
    expression, of the base model with the neutral's shape held) to the registration's observed
    narrow-face triangles gives the pose and a first fit; the registration is in the model's
    topology, so the fit is then refined in its vertex correspondence, :data:`CORRESPONDENCE_ROUNDS`
    rounds of the ridge fit of :class:`~fv_training.detail.data.BaseFitter` (the synthesis
    source's) on the observed vertices and the rigid pose by Procrustes: condition and target
    texels are then the same point of the face, not closest points that slide along it.
    Texture: the same ridge fit of the observed per-vertex colours.
    """

    def __init__(self, model: BaseModelArrays, fit_config: ScanFitConfig = START_FIT):
        self.linear = LinearFaceModel.from_base_model(model, "base")
        self.ridge = BaseFitter.of_model(model)
        self.config = fit_config
        self.query = SurfaceQuery(self.linear.triangles, self.linear.n_vertices, fit_config.impl, fit_config.knn)
        self.region = np.zeros(self.linear.n_vertices, bool)
        self.region[:NARROW_FACE_VERTICES] = True

    def observed(self, reg: Registration) -> np.ndarray:
        """``[n] bool`` the registration's observed vertices (all for older registrations)."""
        return reg.observed if reg.observed.size else np.ones(len(reg.vertices), bool)

    def fit(self, reg: Registration, shape: np.ndarray | None = None) -> RegistrationFit:
        """The fit to ``reg`` (with the shape held at ``shape [n, 3]`` when given)."""
        from ..evaluation.face_metric import umeyama

        tris = self.linear.triangles
        rows = self.region & self.observed(reg)
        keep = rows[tris].all(1)
        if not keep.any():
            raise DetailDataError(f"registration {reg.name}: no observed face triangle to fit")
        model = self.linear if shape is None else self.with_shape(shape)
        try:
            start = fit_scan(model, reg.vertices, tris[keep], self.config, self.query)
        except ScanFitError as exc:
            raise DetailDataError(f"registration {reg.name}: the base fit failed ({exc})") from None
        rot = start.rotation.T / start.scale  # x = (y - t) @ R / s + c
        trans = start.centre - start.translation @ start.rotation / start.scale
        v = np.asarray(reg.vertices, np.float64)
        mean = self.linear.mean.astype(np.float64)
        for _ in range(CORRESPONDENCE_ROUNDS):
            x = v @ rot.T + trans
            if shape is None:
                s_off, e_off = self.ridge.fit_geometry(x, rows)
            else:
                s_off, e_off = shape, self.ridge.fit_expression(x, shape, rows)
            _, r, t = umeyama(x[rows], (mean + s_off + e_off)[rows], with_scale=False)
            rot, trans = r @ rot, r @ trans + t
        return RegistrationFit(s_off, e_off, rot, trans)

    def with_shape(self, offset: np.ndarray) -> LinearFaceModel:
        """The base model with its shape held at ``offset [n, 3]``: expression and pose fitted."""
        lin = self.linear
        return LinearFaceModel("base, shape held", (lin.mean + offset).astype(np.float32),
                               np.zeros((0, lin.shape_modes.shape[1]), np.float32), lin.exp_modes, lin.triangles,
                               lin.region)

    def texture(self, reg: Registration) -> np.ndarray:
        """``[n, 3]`` the fitted per-vertex albedo of the registration's observed colours."""
        return self.ridge.fit_albedo(reg.colours, self.observed(reg))


def identity_maps(regs: list[Registration], scans: DatasetInfo, fitter: RegistrationFitter, layout: UVLayout,
                  observed_mm: float) -> dict[str, np.ndarray]:
    """Every map of :mod:`.data`'s format (and ``observed``) for one identity's registrations
    ``regs`` (expressions 0, 1, ... in order) of the scans in ``scans``."""
    mean = layout.sample(fitter.linear.mean.astype(np.float64))
    geometry, exp_offset, observed = [], [], []
    fit0 = fitter.fit(regs[0])
    texture = None
    for e, reg in enumerate(regs):
        fit = fit0 if e == 0 else fitter.fit(reg, fit0.shape)
        target, _ = detailed_target(layout, reg)
        try:
            scan = scans.load(reg.name)
        except DatasetError as exc:
            raise DetailDataError(f"the scan of registration {reg.name}, whose texture the target takes: {exc}; "
                                  "give --scans DIR (the detailed set fv-train register read)") from None
        if e == 0:
            texture, seen = scan_texture(scan, target, layout.sample(reg.colours), observed_mm)
        else:
            seen = closest_on_scan(scan, target)[0] <= observed_mm
        observed.append(layout.to_map(seen[:, None], fill=False)[..., 0].astype(bool))
        geometry.append(_maps(layout, fit.to_model(target) - mean))
        exp_offset.append(_maps(layout, layout.sample(fit.exp)))
    return {"geometry": np.stack(geometry), "texture": _maps(layout, np.clip(texture, 0.0, 1.0)),
            "base_geometry": _maps(layout, layout.sample(fit0.shape)), "exp_offset": np.stack(exp_offset),
            "base_texture": _maps(layout, layout.sample(fitter.texture(regs[0]))), "observed": np.stack(observed)}


def coarse_maps(regs, fitter: RegistrationFitter, layout: UVLayout, resolution: int) -> dict[str, np.ndarray]:
    """Conditions without targets from coarse registrations: ``base_geometry`` (the shape part of
    each one's base fit) and ``base_texture`` (its fitted albedo), ``[K, 3, R, R] float16``."""
    geometry, texture = [], []
    for reg in regs:
        geometry.append(_maps(layout, layout.sample(fitter.fit(reg).shape)))
        texture.append(_maps(layout, layout.sample(np.clip(fitter.texture(reg), 0.0, 1.0))))
    shape = (0, 3, resolution, resolution)
    return {"base_geometry": np.stack(geometry) if geometry else np.zeros(shape, np.float16),
            "base_texture": np.stack(texture) if texture else np.zeros(shape, np.float16)}


# ------------------------------------------------------------------ the build
def select_identities(info: DatasetInfo, config: DetailDataConfig, expressions: int
                      ) -> tuple[list[tuple[str, str, list[str]]], dict[str, str]]:
    """The registered identities the data use: ``[(identity, split, [sample name of expression
    0, 1, ...])]`` (the first ``n_train`` and ``n_test`` of each split, by name, among those with
    every expression registered) and the identities left out with why."""
    samples: dict[str, dict[int, str]] = {}
    for name in info.names():
        m = _SAMPLE.match(name)
        if m is None:
            raise DetailDataError(f"{info.root}: {name} is not a detailed scan's registration (ID_expNN)")
        samples.setdefault(m["identity"], {})[int(m["expression"])] = name
    chosen, skipped, count = [], {}, {"train": 0, "test": 0}
    cap = {"train": config.n_train, "test": config.n_test}
    for identity in sorted(samples):
        missing = [e for e in range(expressions) if e not in samples[identity]]
        if missing:
            skipped[identity] = f"expressions {missing} not registered"
            continue
        names = [samples[identity][e] for e in range(expressions)]
        split = str(info.load(names[0]).split)
        if split not in cap:
            raise DetailDataError(f"{info.root}: registration {names[0]} is of split {split!r}, not train or test")
        if count[split] < cap[split]:
            count[split] += 1
            chosen.append((identity, split, names))
    return chosen, skipped


def build_registration_data(out_dir: Path | str, bundle: Bundle, config: DetailDataConfig,
                            source: RegistrationSourceConfig, progress=None,
                            fit_config: ScanFitConfig = START_FIT) -> Path:
    """Write (or complete) the data folder of the module docstring from the registrations of
    ``source``; the base model is ``source.model`` or ``bundle``'s. Returns the folder.

    Raises:
        DetailDataError: a folder that is not a registration output (or of the other set), a
            registration of another topology than the model's, registrations without up-sampled
            detail (``--uv-size 0``), scans that cannot be found, or an output folder of other
            settings.
    """
    if config.source != "registration":
        raise DetailDataError(f"build_registration_data builds source registration, the settings say {config.source!r}")
    out = Path(out_dir)
    detailed = _open_registered(source.registered, "detailed", "--registered")
    if not detailed.config.get("register", {}).get("uv_size", 0):
        raise DetailDataError(f"--registered {source.registered}: registered with --uv-size 0, without the up-sampled "
                              "detail the targets are; rerun fv-train register on the detailed set with --uv-size 256 "
                              "into a new folder")
    coarse = _open_registered(source.registered_coarse, "coarse", "--registered-coarse") if source.registered_coarse else None
    scans_dir = source.scans or detailed.config.get("source", "")
    try:
        scans = open_dataset(scans_dir, "detailed")
    except DatasetError as exc:
        raise DetailDataError(f"the detailed scans whose textures the targets take: {exc}; give --scans DIR") from None
    model, model_record = _load_model(source, bundle)
    try:
        layout = build_uv_layout(model.mean_shape, model.triangles, model.uv, model.tri_uv, config.resolution)
    except ValueError as exc:
        raise DetailDataError(f"the base model's UV layout: {exc}") from None
    observed_mm = float(detailed.config["register"].get("observed_mm", 2.0))
    record = {**asdict(source), "registered": str(detailed.root.resolve()), "scans": str(scans.root.resolve()),
              "registered_coarse": str(coarse.root.resolve()) if coarse else "", "model": model_record,
              "template_sha256": detailed.config.get("template_sha256"),
              "uv_size": detailed.config["register"]["uv_size"], "observed_mm": observed_mm}
    manifest = {"format": DATA_FORMAT, "config": config.to_dict(), "registration": record, "texels": layout.n_texels}
    chosen, skipped = select_identities(detailed, config, source.expressions)
    for identity, why in skipped.items():
        log.warning("detail data: identity %s left out: %s", identity, why)
    if not chosen:
        raise DetailDataError(f"--registered {source.registered}: no identity with expressions 0..{source.expressions - 1} "
                              "registered")
    if record["uv_size"] < config.resolution:
        log.warning("detail data: the registration's up-sampling (%d texels) is coarser than the maps (%d): the targets "
                    "hold no detail finer than it", record["uv_size"], config.resolution)
    prepare_folder(out, manifest, layout, model.mean_shape)
    fitter = RegistrationFitter(model, fit_config)
    seconds = {}
    for k, (identity, split, names) in enumerate(chosen):
        path = out / "identities" / f"{identity}.npz"
        if not path.is_file():
            t0 = time.perf_counter()
            regs = [detailed.load(n) for n in names]
            for reg in regs:
                _check_registration(reg, model.n_vertices, detailed.root, need_detail=True)
                if reg.split != split:
                    raise DetailDataError(f"{detailed.root}: {reg.name} is in split {reg.split}, its neutral in {split}")
            maps = identity_maps(regs, scans, fitter, layout, observed_mm)
            write_bytes_atomic(path, _npz_bytes({**maps, "split": np.asarray(split)}))
            seconds[identity] = time.perf_counter() - t0
            log.info("detail data: %s (%s) in %.1f s", identity, split, seconds[identity])
        if progress:
            progress("identities", k + 1, len(chosen))
    if not (out / "coarse.npz").is_file():
        regs = []
        if coarse is not None:
            for name in coarse.names()[:config.n_coarse]:
                regs.append(coarse.load(name))
                _check_registration(regs[-1], model.n_vertices, coarse.root, need_detail=False)
        t0 = time.perf_counter()
        write_bytes_atomic(out / "coarse.npz", _npz_bytes(coarse_maps(regs, fitter, layout, config.resolution)))
        seconds["coarse"] = time.perf_counter() - t0
        if progress:
            progress("coarse conditions", len(regs), len(regs))
    report_path = out / REPORT
    report = json.loads(report_path.read_text(encoding="utf-8")) if report_path.is_file() else {"seconds": {}}
    report["seconds"].update(seconds)
    report.update(identities={i: s for i, s, _ in chosen}, skipped=skipped)
    write_text_atomic(report_path, json.dumps(report, indent=1) + "\n")
    return out

