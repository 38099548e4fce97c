"""Import the released FaceVerse model files (versions 0 to 4) as a :class:`BaseModelArrays`.

The authors distribute their models as ``.npy`` files that hold one pickled ``dict`` (written
with ``np.save(..., allow_pickle=True)``). Unpickling runs code named by the file, so these
files are never given to ``np.load(allow_pickle=True)``: :func:`safe_load_npy_dict` reads the
``.npy`` header itself and unpickles the payload with :class:`RestrictedUnpickler`, which
admits only what numpy arrays, dtypes and plain containers need and refuses anything else.

Layouts (detected from the keys, :func:`detect_version`):

* v0/v1 (``faceverse_base_v0.npy``, ``faceverse_base_v1.npy``): ``meanshape``, ``meantex``,
  ``idBase``, ``exBase``, ``texBase`` (bases ``[3N, k]``), ``tri``, ``point_buf``,
  ``skinmask``, ``keypoints`` (66 OpenSeeFace points), ``uv`` (integer pixels per vertex).
  v0 has 120/64/200 dims, v1 150/74/251.
* v2 (``faceverse_simple_v2.npy``): the v1 keys plus ``select_id``, ``tri_select``,
  ``point_buf_select``, ``keypoints_select``, ``skinmask_select``; 150/52/251 (ARKit
  blendshapes). The full mesh is imported, not the simplified selection.
* v3 (``faceverse_v3_*.npy``): ``meanshape [N,3]``, ``meantex``, ``idBase``, ``exBase_52``,
  ``texBase``, ``tri``, ``point_buf``, ``mediapipe_keypoints`` (478), ``ver_inds``,
  ``tri_inds``, ``uvtex``, ``parsing``, ``face_mask``, ``exp_name_list_52``. No 68-point
  landmarks: the model's ``landmarks_68`` is ``None`` and its bundle has no such array (so too
  for a v0-v2 file whose ``keypoints`` are neither 66 nor 68 points).
* v4: ``meanshape``, ``meantex``, ``idBase``, ``exBase``, ``texBase``, ``tri``,
  ``keypoints_mediapipe``, ``keypoints``, ``keypoints_68``, ``keypoints_name_list``,
  ``parsing`` (a dict with ``'skin'``); 156/177/251.

Linear model and coefficients: FaceVerse evaluates ``v = mean + B @ alpha`` with ``B`` of shape
``[3N, k]`` (x, y, z interleaved per vertex). We store ``basis[i] = B[:, i] / |B[:, i]|`` and
``std[i] = |B[:, i]|`` (after the unit and axis conversion), so that our
``mean + (c * std) @ basis`` equals theirs for ``c = alpha``: a coefficient vector of the
authors' code is a coefficient vector of the bundle. FaceVerse coefficients are not
unit-variance (the ARKit expressions live in [0, 1]), so ``N(0, 1)`` draws of the bundle are
only roughly plausible faces for these models.

Units and axes (see :data:`RAW_UNIT_CM` and :data:`RAW_AXES`): the v3 loader multiplies shape
and bases by 0.01 and flips y and z before rendering with an OpenCV-style camera 10 units
away, which fits raw millimetres with y up and z out of the face (ours) -- hence
``0.1 cm/unit`` and no flip for v3/v4. The v1 loader starts its fit rotated by pi about x
(y and z flipped) for an OpenGL-style camera and does not rescale; third-party v2 loaders flip
y and z too -- hence raw y down / z into the face for v0-v2; their scale is not evident from
the loaders (assumed decimetres). Because these are inferences, every import checks the result
against the file's own landmark indices (chin below brow, nose in front, left eye at +x) and
corrects the axis signs when they disagree. The unit, unless given (``unit_cm``), is the power
of ten that puts the mean face's outer eye corners a human 6-14 cm apart (the layout's usual
unit when that fits; refused when no power of ten does); a given unit that does not is refused
with the scale that would give 9.5 cm.
"""

from __future__ import annotations

import hashlib
import io
import logging
import pickle
from pathlib import Path
from typing import Any

import numpy as np
from numpy.lib import format as npy_format

from .base_model_file import BaseModelArrays, ModelFileError

log = logging.getLogger(__name__)


class FaceVerseError(ModelFileError):
    """A FaceVerse file is missing, malformed, of an unknown layout or not safe to unpickle."""


# --------------------------------------------------------------------------- safe loading

def _numpy_globals() -> dict[tuple[str, str], Any]:
    try:
        from numpy._core import multiarray as ma  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core import multiarray as ma
    try:
        from numpy._core.numeric import _frombuffer
    except ImportError:  # pragma: no cover
        from numpy.core.numeric import _frombuffer
    import builtins
    import codecs
    import collections

    allowed: dict[tuple[str, str], Any] = {}
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(mod, "_reconstruct")] = ma._reconstruct
        allowed[(mod, "scalar")] = ma.scalar
    for mod in ("numpy.core.numeric", "numpy._core.numeric"):
        allowed[(mod, "_frombuffer")] = _frombuffer
    allowed[("numpy", "ndarray")] = np.ndarray
    allowed[("numpy", "dtype")] = np.dtype
    # Python 2 pickles of byte strings (protocol 2) go through _codecs.encode
    allowed[("_codecs", "encode")] = codecs.encode
    allowed[("collections", "OrderedDict")] = collections.OrderedDict
    for name in ("dict", "list", "tuple", "set", "frozenset", "str", "int", "float", "bool",
                 "complex", "bytes", "bytearray", "slice"):
        allowed[("builtins", name)] = getattr(builtins, name)
        allowed[("__builtin__", name)] = allowed[("builtins", name)]
    return allowed


_ALLOWED = _numpy_globals()


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only the globals of :data:`_ALLOWED` (numpy array
    reconstruction, dtypes, numpy scalars, plain containers) and refuses every other."""

    def find_class(self, module: str, name: str) -> Any:
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise FaceVerseError(f"the FaceVerse loader refuses to unpickle {module}.{name}: only numpy arrays "
                                 "and plain containers are allowed") from None

    def persistent_load(self, pid: Any) -> Any:
        raise FaceVerseError("the FaceVerse loader refuses persistent ids in a pickle")


def safe_load_npy_dict(path: Path | str) -> dict:
    """Read a ``.npy`` file holding one pickled ``dict`` without running arbitrary code.

    Raises :class:`FaceVerseError` when the file is missing, not a ``.npy``, not a 0-d object
    array, holds anything but arrays and plain containers, or is not a ``dict``.
    """
    path = Path(path)
    if not path.is_file():
        raise FaceVerseError(f"FaceVerse model file {path} does not exist")
    with open(path, "rb") as fh:
        try:
            version = npy_format.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = npy_format.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, _, dtype = npy_format.read_array_header_2_0(fh)
            else:
                raise ValueError(f"unsupported .npy format version {version}")
        except ValueError as exc:
            raise FaceVerseError(f"{path} is not a .npy file: {exc}") from None
        if dtype != np.dtype(object) or shape != ():
            raise FaceVerseError(f"{path} holds a {dtype} array of shape {shape}, not a pickled dictionary "
                                 "(a 0-d object array)")
        try:
            obj = RestrictedUnpickler(io.BufferedReader(fh), encoding="latin1").load()
        except FaceVerseError as exc:
            raise FaceVerseError(f"{path}: {exc}") from None
        except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
                OverflowError, UnicodeDecodeError, MemoryError) as exc:  # a malformed pickle
            raise FaceVerseError(f"{path}: unreadable pickle payload: {type(exc).__name__}: {exc}") from None
    if isinstance(obj, np.ndarray) and obj.dtype == object and obj.shape == ():
        obj = obj.item()
    if not isinstance(obj, dict):
        raise FaceVerseError(f"{path} does not hold a dictionary but a {type(obj).__name__}")
    return obj


# --------------------------------------------------------------------------- layouts

#: keys each layout needs (the importer reads these)
REQUIRED = {
    1: ("meanshape", "meantex", "idBase", "exBase", "texBase", "tri", "keypoints"),
    2: ("meanshape", "meantex", "idBase", "exBase", "texBase", "tri", "keypoints", "select_id"),
    3: ("meanshape", "meantex", "idBase", "exBase_52", "texBase", "tri", "mediapipe_keypoints"),
    4: ("meanshape", "meantex", "idBase", "exBase", "texBase", "tri", "keypoints_mediapipe", "keypoints_68"),
}
#: keys that identify a layout (one of them suffices)
MARKERS = {
    4: ("keypoints_mediapipe", "keypoints_68", "keypoints_name_list"),
    3: ("mediapipe_keypoints", "exBase_52", "exp_name_list_52"),
    2: ("select_id", "tri_select", "point_buf_select", "keypoints_select", "skinmask_select"),
    1: ("exBase", "keypoints", "uv", "point_buf", "skinmask"),
}
#: centimetres per raw unit, by layout (v0 shares v1's). v3/v4: millimetres, fairly sure (the
#: v3 loader's 0.01 factor with its camera 10 units away); v0-v2: assumed decimetres, unsure.
RAW_UNIT_CM = {1: 10.0, 2: 10.0, 3: 0.1, 4: 0.1}
#: sign of (x, y, z) from raw to our axes (x to the face's left, y up, z out of the face).
#: v0-v2 raw: y down, z into the face (their loaders flip both); v3/v4 raw: ours.
RAW_AXES = {1: (1, -1, -1), 2: (1, -1, -1), 3: (1, 1, 1), 4: (1, 1, 1)}
#: expression key per layout
EXP_KEY = {1: "exBase", 2: "exBase", 3: "exBase_52", 4: "exBase"}
MEDIAPIPE_KEY = {3: "mediapipe_keypoints", 4: "keypoints_mediapipe"}
N_MEDIAPIPE = 468
#: plausible distance of the outer eye corners of the mean face, centimetres
EYE_DISTANCE_CM = (6.0, 14.0)
TYPICAL_EYE_DISTANCE_CM = 9.5

LICENCE_FILE = "LICENSE.faceverse.txt"
LICENCE_TEXT = """\
FaceVerse model
===============

The shape, expression and texture model in this bundle was converted from a FaceVerse model
file ({source}, FaceVerse layout v{version}, sha256 {sha256}).

FaceVerse is the work of its authors (Lizhen Wang, Zhiyuan Chen, Tao Yu, Chenguang Ma, Liang Li
and Yebin Liu: "FaceVerse: a Fine-grained and Detail-controllable 3D Face Morphable Model from
a Hybrid Dataset", CVPR 2022; https://github.com/LizhenWangT/FaceVerse). The model data belong
to them and are subject to the terms under which they distribute it. Their repository states
that the model is available for non-commercial research purposes. Anyone who uses, copies or
redistributes this bundle must have obtained the model from the authors and must accept and
comply with the authors' terms; this notice does not grant any right to the model data.

The conversion (unit and axis changes, renormalised bases) was made by fv's importer and is
not endorsed by the FaceVerse authors.
"""


def detect_version(data: dict) -> int:
    """The layout (1 for v0/v1, 2, 3 or 4) of a FaceVerse dictionary; raises
    :class:`FaceVerseError` listing the keys found when none fits."""
    keys = set(map(str, data))
    for version in (4, 3, 2):
        if keys & set(MARKERS[version]):
            return version
    if {"meanshape", "idBase", "exBase"} <= keys:
        return 1
    raise FaceVerseError("unknown FaceVerse layout: found keys " + ", ".join(sorted(keys)))


def _get(data: dict, key: str, version: int) -> np.ndarray:
    if key not in data:
        raise FaceVerseError(f"the FaceVerse v{version} file lacks key {key!r} (found: {', '.join(sorted(map(str, data)))})")
    value = data[key]
    if not isinstance(value, np.ndarray):
        try:
            value = np.asarray(value)
        except (ValueError, TypeError):
            raise FaceVerseError(f"{key!r} is a {type(value).__name__}, not an array") from None
    if value.dtype == object:
        raise FaceVerseError(f"{key!r} is an object array, expected numbers")
    return value


def _indices(arr: np.ndarray, key: str, n: int) -> np.ndarray:
    arr = np.asarray(arr).reshape(-1)
    if arr.size and (not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr))):
        raise FaceVerseError(f"{key!r} holds non-integer vertex indices")
    arr = arr.astype(np.int64)
    if arr.size and (arr.min() < 0 or arr.max() >= n):
        raise FaceVerseError(f"{key!r} refers to vertices outside 0..{n - 1}")
    return arr


def _basis(raw: np.ndarray, key: str, n: int, scale: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """``[3N, k]`` -> (unit rows ``[k, 3N]``, norms ``[k]``) after per-coordinate ``scale``."""
    if raw.ndim != 2 or raw.shape[0] != 3 * n:
        raise FaceVerseError(f"{key!r} has shape {raw.shape}, expected [{3 * n}, k] (3 x {n} vertices)")
    b = raw.astype(np.float64).reshape(n, 3, -1) * np.asarray(scale, np.float64).reshape(1, -1, 1)
    b = b.reshape(3 * n, -1).T
    if not np.isfinite(b).all():
        raise FaceVerseError(f"{key!r} has non-finite values")
    norms = np.linalg.norm(b, axis=1)
    rows = np.divide(b, norms[:, None], out=np.zeros_like(b), where=norms[:, None] > 0)
    return rows.astype(np.float32), norms.astype(np.float32)


def _points(raw: np.ndarray, key: str, n: int | None = None) -> np.ndarray:
    arr = np.asarray(raw)
    if arr.ndim == 1 and arr.size % 3 == 0:
        arr = arr.reshape(-1, 3)
    if arr.ndim == 2 and arr.shape[0] == 1 and arr.shape[1] % 3 == 0:
        arr = arr.reshape(-1, 3)
    if arr.ndim != 2 or arr.shape[1] != 3 or (n is not None and arr.shape[0] != n):
        want = f"[{n}, 3] or [{3 * n}]" if n is not None else "[N, 3] or [3N]"
        raise FaceVerseError(f"{key!r} has shape {np.shape(raw)}, expected {want}")
    if not np.isfinite(arr.astype(np.float64)).all():
        raise FaceVerseError(f"{key!r} has non-finite values")
    return arr.astype(np.float64)


# landmark probes: (index of a point on the subject's left, on the subject's right,
# top, bottom, front, back-left, back-right) in the file's own landmark numbering
_PROBES_MEDIAPIPE = {"left": 263, "right": 33, "top": 10, "bottom": 152, "front": 1, "sides": (234, 454)}
_PROBES_68 = {"left": 45, "right": 36, "top": 27, "bottom": 8, "front": 30, "sides": (0, 16)}


def _axis_signs(verts: np.ndarray, lm: np.ndarray, probes: dict) -> np.ndarray:
    """Signs (x, y, z) that make the landmarks agree with our axes (+1 where they already do)."""
    p = verts[lm]
    sx = np.sign(p[probes["left"], 0] - p[probes["right"], 0])
    sy = np.sign(p[probes["top"], 1] - p[probes["bottom"], 1])
    sides = p[list(probes["sides"]), 2].mean()
    sz = np.sign(p[probes["front"], 2] - sides)
    return np.array([s if s != 0 else 1.0 for s in (sx, sy, sz)])


def _outward_winding(verts: np.ndarray, tri: np.ndarray) -> bool:
    """Whether the triangles are mostly counter-clockwise seen from outside: area-weighted
    normals point away from the centroid (and, for a face mask, towards +z)."""
    if tri.size == 0:
        return True
    a, b, c = verts[tri[:, 0]], verts[tri[:, 1]], verts[tri[:, 2]]
    normals = np.cross(b - a, c - a)
    centres = (a + b + c) / 3.0
    radial = float(np.einsum("ij,ij->", normals, centres - verts.mean(0)))
    return radial >= 0 if abs(radial) > 1e-12 else float(normals[:, 2].sum()) >= 0


def _planar_uv(verts: np.ndarray) -> np.ndarray:
    """Front projection onto x, y, normalised to [0, 1] (a fallback layout, v up)."""
    xy = verts[:, :2]
    lo, hi = xy.min(0), xy.max(0)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    return ((xy - lo) / span).astype(np.float32)


def _pixel_uv(raw: np.ndarray, n: int) -> np.ndarray:
    """Integer pixel coordinates per vertex -> [0, 1], v up. The texture size is inferred as
    ``max + 1`` (199 for v1, 256 for v0), pixel centres at ``(i + 0.5) / size``."""
    uv = np.asarray(raw, np.float64)
    if uv.ndim != 2 or uv.shape != (n, 2):
        raise FaceVerseError(f"'uv' has shape {uv.shape}, expected [{n}, 2]")
    if uv.max() <= 1.0 and uv.min() >= 0.0:  # already normalised
        out = uv.copy()
        out[:, 1] = 1.0 - out[:, 1]
        return out.astype(np.float32)
    size = float(np.floor(uv.max())) + 1.0
    out = (uv + 0.5) / size
    out[:, 1] = 1.0 - out[:, 1]
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def _landmarks_68(data: dict, version: int, n: int, verts: np.ndarray) -> np.ndarray | None:
    """``[68] int32`` Multi-PIE landmark vertices of the file, or ``None`` where it has no 68
    points (v3, or ``keypoints`` of neither 66 nor 68 points)."""
    if "keypoints_68" in data:
        lm = _indices(_get(data, "keypoints_68", version), "keypoints_68", n)
        if lm.size == 68:
            return lm.astype(np.int32)
        raise FaceVerseError(f"'keypoints_68' has {lm.size} indices, expected 68")
    if "keypoints" in data and version in (1, 2):
        kp = _indices(_get(data, "keypoints", version), "keypoints", n)
        if kp.size == 68:
            return kp.astype(np.int32)
        if kp.size == 66:
            # OpenSeeFace's 66 points are the 68 Multi-PIE points without the inner mouth corners
            # (68-indices 60 and 64): stand in the vertex nearest the inner lip points around each.
            lm = np.insert(kp, [60, 63], [0, 0])  # positions 60 and 64 after insertion
            for corner, around in ((60, (48, 61, 67)), (64, (54, 63, 65))):
                target = verts[lm[list(around)]].mean(0)
                lm[corner] = int(np.argmin(((verts - target) ** 2).sum(1)))
            return lm.astype(np.int32)
        log.warning("keypoints has %d indices, neither 66 nor 68: the model gets no 68-point landmarks", kp.size)
        return None
    log.info("the FaceVerse v%d file has no 68-point landmarks: the model gets none "
             "(fitting uses the MediaPipe embedding instead)", version)
    return None


class _EyeDistanceError(FaceVerseError):
    """The outer eye corners are not a human distance apart; ``raw_distance`` in raw units."""

    def __init__(self, message: str, raw_distance: float):
        super().__init__(message)
        self.raw_distance = raw_distance


def power_of_ten_unit(raw_distance: float) -> float | None:
    """The power of ten (cm per raw unit) that puts outer eye corners ``raw_distance`` raw units
    apart within :data:`EYE_DISTANCE_CM` (at most one does: the range spans less than a factor
    of ten), or None."""
    lo, hi = EYE_DISTANCE_CM
    if not np.isfinite(raw_distance) or raw_distance <= 0:
        return None
    k = int(np.ceil(np.log10(lo / raw_distance)))
    unit = 10.0 ** k
    return unit if lo <= raw_distance * unit <= hi else None


def convert_faceverse(data: dict, source: str = "faceverse.npy", sha256: str = "",
                      unit_cm: float | None = None) -> BaseModelArrays:
    """Convert a FaceVerse dictionary to our base model (units cm, our axes, unit-norm bases).

    ``unit_cm``: centimetres per raw unit of the file. Without it the unit is inferred from the
    file's own landmarks: the power of ten that puts the mean face's outer eye corners a human
    6-14 cm apart (:func:`power_of_ten_unit`; refused when none does); a file without landmarks
    takes its layout's :data:`RAW_UNIT_CM`. The bundle's provenance records the unit and how it
    was chosen.
    """
    if unit_cm is not None:
        return _convert(data, source, sha256, unit_cm, "given")
    version = detect_version(data)
    try:
        model = _convert(data, source, sha256, RAW_UNIT_CM[version], "inferred from the outer eye corners")
    except _EyeDistanceError as exc:
        unit = power_of_ten_unit(exc.raw_distance)
        if unit is None:
            raise FaceVerseError(f"no power of ten of centimetres per raw unit puts the mean face's outer eye corners "
                                 f"({exc.raw_distance:.4g} raw units apart) a human {EYE_DISTANCE_CM[0]:g}-"
                                 f"{EYE_DISTANCE_CM[1]:g} cm apart: give the unit (fv-export faceverse --unit-cm CM)"
                                 ) from None
        model = _convert(data, source, sha256, unit, "inferred from the outer eye corners")
    how = model.meta["source"]["raw_unit_from"]
    if how.startswith("inferred"):
        log.info("FaceVerse v%d: %g cm per raw unit, inferred from the outer eye corners (the layout's usual unit is "
                 "%g)", version, model.meta["source"]["raw_unit_cm"], RAW_UNIT_CM[version])
    else:
        log.warning("FaceVerse v%d: no landmarks to check the unit with; assuming the layout's %g cm per raw unit "
                    "(--unit-cm overrides)", version, RAW_UNIT_CM[version])
    return model


def _convert(data: dict, source: str, sha256: str, unit_cm: float, unit_from: str) -> BaseModelArrays:
    """:func:`convert_faceverse` with ``unit_cm`` centimetres per raw unit (``unit_from``: how it
    was chosen, for the provenance)."""
    version = detect_version(data)
    for key in REQUIRED[version]:
        _get(data, key, version)
    mean_raw = _points(_get(data, "meanshape", version), "meanshape")
    n = mean_raw.shape[0]
    unit = float(unit_cm)
    if not np.isfinite(unit) or unit <= 0:
        raise FaceVerseError(f"unit_cm must be a positive number, got {unit_cm}")
    signs = np.array(RAW_AXES[version], np.float64)

    # landmark indices of the file: used for the orientation check and the embedding
    mp_idx = None
    if version in MEDIAPIPE_KEY:
        mp_idx = _indices(_get(data, MEDIAPIPE_KEY[version], version), MEDIAPIPE_KEY[version], n)
        if mp_idx.size < N_MEDIAPIPE:
            raise FaceVerseError(f"{MEDIAPIPE_KEY[version]!r} has {mp_idx.size} indices, expected 468 or 478")
        mp_idx = mp_idx[:N_MEDIAPIPE]  # 468..477 are the iris points, which our landmarks do not use
    probe_lm = None
    if mp_idx is not None:
        probe_lm, probes = mp_idx, _PROBES_MEDIAPIPE
    elif "keypoints" in data:
        kp = _indices(_get(data, "keypoints", version), "keypoints", n)
        if kp.size in (66, 68):
            probe_lm, probes = kp, _PROBES_68
    if probe_lm is not None:
        fix = _axis_signs(mean_raw * signs, probe_lm, probes)
        if not np.all(fix > 0):
            log.warning("FaceVerse v%d: the file's landmarks disagree with the assumed axes %s; flipping %s",
                        version, RAW_AXES[version], "".join(a for a, f in zip("xyz", fix) if f < 0))
            signs = signs * fix
    scale = signs * unit

    mean_shape = (mean_raw * scale).astype(np.float32)
    shape_basis, shape_std = _basis(_get(data, "idBase", version), "idBase", n, scale)
    exp_key = EXP_KEY[version]
    exp_basis, exp_std = _basis(_get(data, exp_key, version), exp_key, n, scale)

    tex_raw = _points(_get(data, "meantex", version), "meantex", n)
    tex_base_raw = _get(data, "texBase", version)
    tex_scale = 1.0 / 255.0 if float(np.abs(tex_raw).max()) > 1.5 else 1.0  # 0..255 (their files) or 0..1
    mean_tex = (tex_raw * tex_scale).astype(np.float32)
    tex_basis, tex_std = _basis(tex_base_raw, "texBase", n, tex_scale)

    tri = np.asarray(_get(data, "tri", version))
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise FaceVerseError(f"'tri' has shape {tri.shape}, expected [T, 3]")
    if tri.size and tri.min() >= 1 and tri.max() == n:  # 1-based (Matlab) indices
        tri = tri - 1
    tri = _indices(tri, "tri", n).reshape(-1, 3).astype(np.int32)
    if not _outward_winding(mean_shape.astype(np.float64), tri):
        tri = tri[:, [0, 2, 1]].copy()

    if "uv" in data and version in (1, 2):
        uv = _pixel_uv(_get(data, "uv", version), n)
    else:
        uv = _planar_uv(mean_shape)
    landmarks_68 = _landmarks_68(data, version, n, mean_shape.astype(np.float64))

    # scale sanity check on the outer eye corners of the mean face
    eyes = None
    if mp_idx is not None:
        eyes = mp_idx[[_PROBES_MEDIAPIPE["left"], _PROBES_MEDIAPIPE["right"]]]
    elif landmarks_68 is not None:
        eyes = landmarks_68[[_PROBES_68["left"], _PROBES_68["right"]]]
    if eyes is not None:
        dist = float(np.linalg.norm(mean_shape[eyes[0]] - mean_shape[eyes[1]]))
        lo, hi = EYE_DISTANCE_CM
        if not lo <= dist <= hi:
            suggested = unit * TYPICAL_EYE_DISTANCE_CM / dist if dist > 0 else float("nan")
            raise _EyeDistanceError(f"with {unit:g} cm per raw unit the mean face's outer eye corners are {dist:.3g} "
                                    f"cm apart (a human face: {lo:g}-{hi:g} cm); the file is in other units: try "
                                    f"unit_cm={suggested:.3g} (fv-export faceverse --unit-cm {suggested:.3g})",
                                    dist / unit)
    elif unit_from.startswith("inferred"):
        unit_from = "the layout's default (the file has no landmarks to infer it from)"

    emb: dict[str, np.ndarray] = {}
    if mp_idx is not None:
        emb = {
            "lm_vertices": np.repeat(mp_idx[:, None], 3, axis=1).astype(np.int32),
            "lm_bary": np.tile(np.array([1.0, 0.0, 0.0], np.float32), (N_MEDIAPIPE, 1)),
            "lm_weight": np.ones(N_MEDIAPIPE, np.float32),
            "lm_depth_offset": np.zeros(N_MEDIAPIPE, np.float32),
        }
    name = f"faceverse-v{0 if version == 1 and shape_std.shape[0] == 120 else version}"
    meta = {
        "name": name,
        "units": "cm",
        "source": {"file": source, "sha256": sha256, "faceverse_layout": version,
                   "raw_unit_cm": unit, "raw_unit_from": unit_from, "axis_signs_raw_to_ours": [int(s) for s in signs],
                   "texture_scale": tex_scale},
        "coefficients": "FaceVerse's own coefficients (basis rows are their columns normalised, std their norms)",
        "licence_files": {LICENCE_FILE: LICENCE_TEXT.format(source=source, version=version, sha256=sha256 or "?")},
    }
    try:
        return BaseModelArrays(
            mean_shape=mean_shape, shape_basis=shape_basis, shape_std=shape_std,
            exp_basis=exp_basis, exp_std=exp_std, mean_tex=mean_tex, tex_basis=tex_basis, tex_std=tex_std,
            triangles=tri, uv=uv, tri_uv=tri.copy(), landmarks_68=landmarks_68, meta=meta, **emb)
    except ModelFileError as exc:
        raise FaceVerseError(f"converted FaceVerse v{version} model is inconsistent: {exc}") from None


def import_faceverse(path: Path | str, unit_cm: float | None = None) -> BaseModelArrays:
    """Read and convert a FaceVerse ``.npy`` model file (see :func:`convert_faceverse`)."""
    path = Path(path)
    data = safe_load_npy_dict(path)
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    return convert_faceverse(data, source=path.name, sha256=sha, unit_cm=unit_cm)
