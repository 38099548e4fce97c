"""The hybrid dataset on disk: coarse captures, detailed scans, registrations.

A dataset is a folder::

    DIR/manifest.json        {"format": FORMAT, "version": 1, "kind": ..., "config": {...}}
    DIR/samples/NAME.npz     one sample per file, written atomically

``kind`` is ``"coarse"``, ``"detailed"`` or ``"registered"``. A build writes the manifest first
and then the samples one by one, so an interrupted build resumes where it stopped
(:class:`DatasetWriter` skips the samples already written, and refuses to resume a folder built
with another configuration). Units are centimetres throughout, like the ICT prior.

Sample layouts (every array field is a key of the ``.npz``; ``meta`` is stored as JSON):

- :class:`CoarseCapture`: a simulated consumer RGB-D capture of one neutral person, its frames
  fused by ICP into one coloured point cloud (paper §3.1), plus the ground truth synthesis kept.
- :class:`DetailedScan`: a dense multi-view-like scan of one identity in one of the 21
  expressions, in its own topology, with a texture, plus the ground-truth correspondence of
  every scan vertex on the template surface.
- :class:`Registration`: the template (ICT face topology) registered to one sample.
"""

from __future__ import annotations

import io
import json
import logging
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from fv_runtime.atomic import write_bytes_atomic, write_text_atomic

log = logging.getLogger(__name__)

FORMAT = "fv-hybrid-dataset"
VERSION = 1
KINDS = ("coarse", "detailed", "registered")


class DatasetError(ValueError):
    """A dataset folder or sample file is missing, of another kind, or malformed."""


@dataclass
class CoarseCapture:
    """One neutral person captured by the simulated RGB-D sensor.

    Frames: ``k`` registered RGB-D frames (colour and depth share each camera); camera ``j``
    looks down its -z axis with y up (the runtime's convention, ``fv_runtime.camera``).

    Attributes:
        name: sample name (the file stem).
        points: ``[p, 3] float32`` fused point cloud, cm, in the frame of camera 0.
        normals: ``[p, 3] float32`` unit normals of ``points`` (towards the cameras).
        colours: ``[p, 3] float32`` sRGB in [0, 1] of ``points``.
        rgb: ``[k, H, W, 3] uint8`` colour frames.
        rgb_intrinsics: ``[3] float32`` (f, cx, cy) of the colour frames, pixels.
        depth: ``[k, h, w] float32`` depth frames in cm along the view axis, 0 = no data.
        depth_intrinsics: ``[3] float32`` (f, cx, cy) of the depth frames, pixels.
        frame_poses: ``[k, 4, 4] float32`` camera-j-to-cloud transforms estimated by the
            fusion ICP (``frame_poses[0]`` is the identity).
        gt_vertices: ``[n, 3] float32`` the true face surface in the template topology, in the
            cloud's frame.
        gt_albedo: ``[n, 3] float32`` the true per-vertex albedo, sRGB in [0, 1].
        meta: JSON-friendly record (seed, identity record, true frame poses, sensor settings).
    """

    name: str
    points: np.ndarray
    normals: np.ndarray
    colours: np.ndarray
    rgb: np.ndarray
    rgb_intrinsics: np.ndarray
    depth: np.ndarray
    depth_intrinsics: np.ndarray
    frame_poses: np.ndarray
    gt_vertices: np.ndarray
    gt_albedo: np.ndarray
    meta: dict = field(default_factory=dict)


@dataclass
class DetailedScan:
    """One identity in one expression, scanned densely in the scan's own topology.

    Attributes:
        name: sample name (the file stem), e.g. ``id0007_exp03``.
        identity: identity name shared by the 21 scans of one person.
        expression: index into :data:`fv_training.synth.expressions.EXPRESSION_NAMES` (0 = neutral).
        split: ``"train"`` or ``"test"``.
        vertices: ``[m, 3] float32`` scan vertices, cm.
        triangles: ``[f, 3] int32`` scan triangles, counter-clockwise seen from outside.
        uv: ``[m, 2] float32`` per-vertex texture coordinates in [0, 1] (v up).
        texture: ``[T, T, 3] uint8`` sRGB texture image (row 0 = top, v = 1).
        gt_vertices: ``[n, 3] float32`` the smooth surface the scan was made from, in the
            template topology, in the scan's frame (fine detail not included).
        gt_triangle: ``[m] int32`` for each scan vertex, the template triangle its source point
            lies on.
        gt_bary: ``[m, 3] float32`` barycentric coordinates of that point in that triangle.
        meta: JSON-friendly record (seed, identity record, expression weights, detail settings).
    """

    name: str
    identity: str
    expression: int
    split: str
    vertices: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray
    texture: np.ndarray
    gt_vertices: np.ndarray
    gt_triangle: np.ndarray
    gt_bary: np.ndarray
    meta: dict = field(default_factory=dict)


@dataclass
class Registration:
    """The template registered to one sample (coarse capture, detailed scan or user scan).

    Attributes:
        name: the registered sample's name.
        source_kind: ``"coarse"``, ``"detailed"`` or ``"user"``.
        vertices: ``[n, 3] float32`` template-topology vertices, cm, in the sample's frame.
        colours: ``[n, 3] float32`` sRGB in [0, 1] sampled from the sample's colours, or zeros
            when the sample has none.
        landmarks: ``[k, 3] float32`` the 3-D landmarks used (target side), in the sample's frame.
        identity: identity name (detailed scans; the sample name otherwise).
        expression: expression index (detailed scans; 0 otherwise).
        split: ``"train"``, ``"test"`` (detailed scans) or ``"train"``.
        error_mean: mean distance to the ground truth correspondences, mm (NaN without one).
        error_p95: 95th percentile of that distance, mm (NaN without ground truth).
        meta: JSON-friendly record (stage residuals, timings, settings).
        displacement: ``[R, R] float16`` the sample's fine detail in the template's UV layout:
            mm along the normal of the up-sampled registration, NaN where the UV grid has no
            vertex (:mod:`fv_training.registration.uv_upsampling`); ``[0, 0]`` when not computed.
        observed: ``[n] bool`` the registered vertices the sample's points cover (within
            ``RegisterConfig.observed_mm``); elsewhere the vertices are the registration's
            extrapolation, which the paper model's shape PCA treats as missing. ``[0]`` when
            not computed (registrations written before the field existed): all observed.
    """

    name: str
    source_kind: str
    vertices: np.ndarray
    colours: np.ndarray
    landmarks: np.ndarray
    identity: str
    expression: int = 0
    split: str = "train"
    error_mean: float = float("nan")
    error_p95: float = float("nan")
    meta: dict = field(default_factory=dict)
    displacement: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float16))
    observed: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


SAMPLE_TYPES = {"coarse": CoarseCapture, "detailed": DetailedScan, "registered": Registration}
_IMAGE_FIELDS = {"rgb", "texture"}  # stored PNG-encoded (lossless, several times smaller)
_LATER_FIELDS = {"displacement", "observed"}  # fields added after the first datasets: their default when absent
_OLD_KEYS = {"colours": "colors"}  # field -> the key files written before its rename hold it under


def _encode_images(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[..., H, W, 3] uint8`` -> (concatenated PNG bytes ``[total] uint8``, offsets ``[k+1]``)."""
    import cv2

    stack = images.reshape((-1,) + images.shape[-3:])
    blobs = []
    for img in stack:
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))
        if not ok:
            raise DatasetError("could not PNG-encode an image")
        blobs.append(buf.reshape(-1))
    offsets = np.cumsum([0] + [len(b) for b in blobs]).astype(np.int64)
    return np.concatenate(blobs), offsets


def _decode_images(data: np.ndarray, offsets: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    import cv2

    out = [cv2.imdecode(data[a:b], cv2.IMREAD_COLOR)[..., ::-1] for a, b in zip(offsets[:-1], offsets[1:])]
    return np.stack(out).reshape(shape)


def sample_to_bytes(sample) -> bytes:
    """The ``.npz`` bytes of a sample (images PNG-encoded, ``meta`` as JSON, strings as str)."""
    arrays = {}
    for f in fields(sample):
        value = getattr(sample, f.name)
        if f.name == "meta":
            arrays["meta_json"] = np.frombuffer(json.dumps(value).encode("utf-8"), np.uint8)
        elif f.name in _IMAGE_FIELDS:
            value = np.asarray(value, np.uint8)
            arrays[f"{f.name}_png"], arrays[f"{f.name}_offsets"] = _encode_images(value)
            arrays[f"{f.name}_shape"] = np.asarray(value.shape, np.int64)
        elif isinstance(value, str):
            arrays[f.name] = np.asarray(value)
        else:
            arrays[f.name] = np.asarray(value)
    buf = io.BytesIO()
    np.savez_compressed(buf, kind=np.asarray(_kind_of(sample)), **arrays)
    return buf.getvalue()


def _kind_of(sample) -> str:
    for kind, cls in SAMPLE_TYPES.items():
        if isinstance(sample, cls):
            return kind
    raise TypeError(f"not a dataset sample: {type(sample).__name__}")


def load_sample(path: Path | str, kind: str | None = None):
    """Read one sample file; ``kind`` (if given) must match the file's kind."""
    path = Path(path)
    try:
        npz = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: not a readable sample file ({exc})") from None
    with npz:
        file_kind = str(npz["kind"]) if "kind" in npz else None
        if file_kind not in SAMPLE_TYPES:
            raise DatasetError(f"{path}: not a dataset sample (kind {file_kind!r})")
        if kind is not None and file_kind != kind:
            raise DatasetError(f"{path}: a {file_kind} sample, expected {kind}")
        cls = SAMPLE_TYPES[file_kind]
        values = {}
        for f in fields(cls):
            try:
                if f.name == "meta":
                    values["meta"] = json.loads(npz["meta_json"].tobytes().decode("utf-8"))
                elif f.name in _IMAGE_FIELDS:
                    values[f.name] = _decode_images(npz[f"{f.name}_png"], npz[f"{f.name}_offsets"],
                                                    tuple(npz[f"{f.name}_shape"]))
                else:
                    key = f.name if f.name in npz or f.name not in _OLD_KEYS else _OLD_KEYS[f.name]
                    a = npz[key]
                    values[f.name] = a.item() if a.ndim == 0 else a
            except KeyError:
                if f.name in _LATER_FIELDS:  # added later: older files lack it
                    values[f.name] = f.default_factory()
                    continue
                raise DatasetError(f"{path}: the {file_kind} sample lacks {f.name!r}") from None
    return cls(**values)


@dataclass(frozen=True)
class DatasetInfo:
    """A dataset folder's manifest: ``kind``, the build ``config`` and the folder."""

    root: Path
    kind: str
    config: dict

    def sample_path(self, name: str) -> Path:
        return self.root / "samples" / f"{name}.npz"

    def names(self) -> list[str]:
        """Names of the samples written so far, sorted."""
        return sorted(p.stem for p in (self.root / "samples").glob("*.npz"))

    def load(self, name: str):
        return load_sample(self.sample_path(name), self.kind)

    def __iter__(self):
        for name in self.names():
            yield self.load(name)


def open_dataset(root: Path | str, kind: str | None = None) -> DatasetInfo:
    """Open an existing dataset folder (``kind``, if given, must match)."""
    root = Path(root)
    manifest = root / "manifest.json"
    if not manifest.is_file():
        raise DatasetError(f"{root} is not a dataset folder (no manifest.json)")
    try:
        data = json.loads(manifest.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise DatasetError(f"{manifest}: not valid JSON ({exc})") from None
    if data.get("format") != FORMAT:
        raise DatasetError(f"{manifest}: not an fv dataset manifest")
    if data.get("version") != VERSION:
        raise DatasetError(f"{manifest}: dataset version {data.get('version')}, this fv reads {VERSION}")
    if data.get("kind") not in KINDS:
        raise DatasetError(f"{manifest}: unknown kind {data.get('kind')!r}")
    if kind is not None and data["kind"] != kind:
        raise DatasetError(f"{root} holds a {data['kind']} dataset, expected {kind}")
    return DatasetInfo(root, data["kind"], data.get("config", {}))


class DatasetWriter:
    """Writes a dataset folder sample by sample; resumes an interrupted build.

    Args:
        root: the dataset folder (created if missing).
        kind: one of :data:`KINDS`.
        config: the build's configuration (JSON-friendly); a folder that already holds a
            manifest is resumed only when its kind and config are equal, else DatasetError.
    """

    def __init__(self, root: Path | str, kind: str, config: dict):
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        self.root = Path(root)
        config = json.loads(json.dumps(config))  # normalise tuples -> lists
        manifest = self.root / "manifest.json"
        if manifest.exists():
            info = open_dataset(self.root)
            if info.kind != kind or info.config != config:
                raise DatasetError(
                    f"{self.root} already holds a {info.kind} dataset built with other settings; "
                    "choose another folder or delete it"
                )
        elif self.root.exists() and any(self.root.iterdir()):
            raise DatasetError(f"{self.root} exists and is not an fv dataset folder; choose an empty or new folder")
        else:
            (self.root / "samples").mkdir(parents=True, exist_ok=True)
            write_text_atomic(manifest, json.dumps({"format": FORMAT, "version": VERSION, "kind": kind,
                                                    "config": config}, indent=1) + "\n")
        (self.root / "samples").mkdir(parents=True, exist_ok=True)
        self.info = DatasetInfo(self.root, kind, config)

    def has(self, name: str) -> bool:
        return self.info.sample_path(name).is_file()

    def write(self, sample) -> Path:
        """Write one sample atomically; returns its path."""
        return self.write_encoded(*encode_sample(sample, self.info.kind))

    def write_encoded(self, name: str, data: bytes) -> Path:
        """Write the sample ``name`` already encoded by :func:`encode_sample`, atomically."""
        path = self.info.sample_path(name)
        write_bytes_atomic(path, data)
        return path


def encode_sample(sample, kind: str) -> tuple[str, bytes]:
    """``(name, .npz bytes)`` of a sample for a dataset of ``kind`` (TypeError for another kind)."""
    if SAMPLE_TYPES[kind] is not type(sample):
        raise TypeError(f"a {kind} dataset takes {SAMPLE_TYPES[kind].__name__} samples")
    return sample.name, sample_to_bytes(sample)


def _make_group(make, kind, note, jobs) -> list[tuple[str, bytes, object]]:
    """One person's samples of :func:`build_samples`, made and encoded on a Ray actor:
    ``(name, .npz bytes, note(sample))`` per ``(index, name)`` of ``jobs``."""
    out = []
    for job in jobs:
        sample = make(*job)
        out.append((*encode_sample(sample, kind), None if note is None else note(sample)))
    return out


def build_samples(writer: DatasetWriter, names: list[str], make, label: str = "samples",
                  log_every_s: float = 10.0, note=None, ray_address: str | None = None, person=None) -> dict:
    """Make and write every sample of ``names`` not yet in the folder, logging progress and ETA.

    Args:
        writer: the :class:`DatasetWriter`.
        names: every sample name of the full build, in build order.
        make: ``make(index, name) -> sample`` (index into ``names``; must be deterministic for a
            given index so that a resumed build equals an uninterrupted one; with Ray it runs in
            other processes, so it must not rely on changing the caller's state: ``note`` gives
            what the caller wants to know of each sample).
        label: what is being built, for the log.
        note: ``note(sample) -> small value`` (statistics), computed where the sample is made;
            the values come back in ``"notes"``, in build order.
        ray_address: make and encode the samples on Ray actors (``""``: a local instance;
            :func:`fv_training.ray_pool.ray_imap`), one person's missing samples a job (so that
            an actor's per-person cache serves them); this process writes the bytes, in order.
        person: ``person(index) -> key`` of the person a sample shows (default: one person a sample).

    Returns:
        ``{"total", "skipped", "written", "seconds", "notes"}``.
    """
    import time

    todo = [(i, n) for i, n in enumerate(names) if not writer.has(n)]
    skipped = len(names) - len(todo)
    if skipped:
        log.info("%s: %d of %d already in %s, resuming", label, skipped, len(names), writer.root)
    t0 = last = time.monotonic()
    kind = writer.info.kind
    if ray_address is None:
        encoded = (_make_group(make, kind, note, [job])[0] for job in todo)
    else:
        from functools import partial
        from itertools import groupby

        from ..ray_pool import ray_imap

        key = person or (lambda index: index)
        jobs = [list(g) for _, g in groupby(todo, key=lambda job: key(job[0]))]
        encoded = (e for batch in ray_imap(partial(_make_group, make, kind, note), jobs, ray_address) for e in batch)
    notes = []
    for done, (name, data, value) in enumerate(encoded, 1):
        notes.append(value)
        writer.write_encoded(name, data)
        now = time.monotonic()
        if now - last >= log_every_s or done == len(todo):
            rate = done / max(now - t0, 1e-9)
            log.info("%s: %d/%d (%.2f/s, %s left)", label, skipped + done, len(names), rate,
                     _duration((len(todo) - done) / rate))
            last = now
    return {"total": len(names), "skipped": skipped, "written": len(todo), "seconds": time.monotonic() - t0,
            "notes": notes if note is not None else []}


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"
