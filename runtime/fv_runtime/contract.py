"""The bundle contract: the one place that says what a bundle's manifest holds.

A bundle is a directory with ``manifest.json``, ONNX graphs and ``.npy`` arrays. The
exporter builds a :class:`Manifest` and writes it with :meth:`Manifest.to_json`; the runtime
reads it back with :meth:`Manifest.from_json`, which validates every field and raises
:class:`BundleError` naming the problem. Nothing about a bundle is inferred from tensor
shapes or node names: every array, graph and dimension is declared here.

Shapes in tensor specs are lists whose entries are ints or symbols; a symbol names an entry
of ``Manifest.dims`` (for example ``["n_vertices", 3]``) or one of :data:`DYNAMIC_DIMS`, a size
that each call chooses (the number of pixels a photometric gradient graph is fed).

Contract history: 1.0 base model; 1.1 adds the fitting graphs (detector, landmarks, gradient
graphs with dynamic dims) and the landmark embedding arrays; 1.2 adds the detail model (graphs of
role ``vjp``, the generators' weights, the UV mask and mean geometry map, ``model["detail"]``;
:class:`DetailNames`); 1.3 adds the optional ARKit readout (the ``arkit_shapes`` array, dims ``n_arkit``,
``model["arkit"]``; :class:`ArkitNames`); 1.4 adds the optional eyes (the ``iris_landmarks`` graph,
MediaPipe's iris model, and the eyeball part: ``eye_*`` arrays, ``model["eyes"]``; :class:`EyeNames`);
1.5 adds the optional fused step graphs of fitting phases 2 and 3 (``g_<kind>_step``, role
``grad``; :meth:`DetailNames.graph`). A runtime of 1.5 reads 1.0 to 1.4 bundles: they have no
detail model before 1.2, no ARKit readout before 1.3, no eyes before 1.4 and no step graphs
before 1.5 (phases 2-3 then chain the forward, ``fit_detail`` and VJP graphs).

The manifest declares the arrays a bundle has; none is required by name. ``landmarks_68`` in
particular is absent from a bundle whose source model has no 68 Multi-PIE points (a FaceVerse
v3 file): what needs it raises :class:`NoLandmarks68Error`.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import PurePosixPath
from typing import Any

CONTRACT_VERSION = "1.5"
MANIFEST_NAME = "manifest.json"
#: ``forward``: maps inputs to outputs; ``grad``: returns a loss and its gradients; ``vjp``: returns
#: outputs and the vector-Jacobian product with a given output gradient (``grad_<output>`` in)
GRAPH_ROLES = ("forward", "grad", "vjp")
DTYPES = ("float16", "float32", "int32", "int64", "uint8")
# ONNX metadata_props keys that every graph of a bundle carries.
META_GRAPH_NAME = "fv.graph_name"
META_CONTRACT_VERSION = "fv.contract_version"
#: shape symbols of graph tensors whose size each call chooses (never in ``Manifest.dims``).
DYNAMIC_DIMS = ("n_pixels",)

_SHA256 = re.compile(r"^[0-9a-f]{64}$")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class BundleError(ValueError):
    """A bundle is malformed, incomplete, tampered with or of an unsupported contract."""


class NoLandmarks68Error(BundleError):
    """A bundle (or base model) has no ``landmarks_68``: its source model had no 68 points."""

    @classmethod
    def of(cls, what: object) -> NoLandmarks68Error:
        """The error for bundle ``what`` (its directory, say), with the one-line message."""
        return cls(f"bundle {what} has no 68-point landmarks (its source model had none)")


def contract_major(version: str) -> int:
    """``"1.0"`` -> ``1``; raises :class:`BundleError` for a malformed version string."""
    m = re.fullmatch(r"(\d+)\.(\d+)", str(version))
    if not m:
        raise BundleError(f"contract version {version!r} is not of the form MAJOR.MINOR")
    return int(m.group(1))


def check_relative_path(path: str, what: str) -> str:
    """Refuse a bundle path that is absolute or climbs out of the bundle directory."""
    if not isinstance(path, str) or not path:
        raise BundleError(f"{what}: file name must be a non-empty string, got {path!r}")
    p = PurePosixPath(path)
    if p.is_absolute() or "\\" in path or ".." in p.parts or path.startswith("~") or ":" in path:
        raise BundleError(f"{what}: file name {path!r} escapes the bundle directory")
    if str(p) != path:
        raise BundleError(f"{what}: file name {path!r} is not in normal form (use {str(p)!r})")
    return path


@dataclass(frozen=True)
class TensorSpec:
    """Name, dtype and shape (ints or symbols of ``Manifest.dims``) of one graph input/output."""

    name: str
    dtype: str
    shape: tuple[int | str, ...]

    @staticmethod
    def from_dict(d: Any, what: str) -> TensorSpec:
        d = _expect_dict(d, what, ("name", "dtype", "shape"))
        name, dtype, shape = d["name"], d["dtype"], d["shape"]
        if not isinstance(name, str) or not _NAME.match(name):
            raise BundleError(f"{what}: tensor name {name!r} is not an identifier")
        if dtype not in DTYPES:
            raise BundleError(f"{what} {name}: dtype {dtype!r} is not one of {', '.join(DTYPES)}")
        if not isinstance(shape, list) or not all(
            (isinstance(s, int) and not isinstance(s, bool) and s >= 0) or isinstance(s, str) for s in shape
        ):
            raise BundleError(f"{what} {name}: shape must be a list of non-negative ints or symbols")
        return TensorSpec(name, dtype, tuple(shape))

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}


@dataclass(frozen=True)
class ArraySpec:
    """One ``.npy`` array of the bundle (bases, means, topology)."""

    file: str
    dtype: str
    shape: tuple[int | str, ...]


@dataclass(frozen=True)
class GraphSpec:
    """One ONNX graph: its file, role and the exact inputs and outputs it must have."""

    file: str
    role: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]


@dataclass(frozen=True)
class Manifest:
    """The parsed ``manifest.json`` of a bundle.

    Attributes:
        contract_version: ``"MAJOR.MINOR"``; the runtime refuses another major.
        model: free-form description: name, units, colour space, coefficient semantics.
        dims: symbol -> size (``n_vertices``, ``n_shape``, ``n_exp``, ``n_tex``, ...).
        arrays: array name -> :class:`ArraySpec`.
        graphs: graph name -> :class:`GraphSpec`.
        files: every file of the bundle except the manifest -> its sha256 (hex).
        licences: file names of the licence notices that travel with the bundle.
        provenance: how the bundle was built (seed, counts, data source, versions, ...).
    """

    contract_version: str
    model: dict[str, Any]
    dims: dict[str, int]
    arrays: dict[str, ArraySpec]
    graphs: dict[str, GraphSpec]
    files: dict[str, str]
    licences: tuple[str, ...] = ()
    provenance: dict[str, Any] = field(default_factory=dict)

    def resolve_shape(self, shape: tuple[int | str, ...], what: str, dynamic: bool = False) -> tuple[int | None, ...]:
        """Replace the symbols of ``shape`` by their sizes in :attr:`dims`; with ``dynamic``,
        a symbol of :data:`DYNAMIC_DIMS` becomes ``None`` (any size)."""
        out = []
        for s in shape:
            if isinstance(s, str):
                if dynamic and s in DYNAMIC_DIMS:
                    out.append(None)
                elif s not in self.dims:
                    raise BundleError(f"{what}: shape symbol {s!r} is not declared in dims")
                else:
                    out.append(self.dims[s])
            else:
                out.append(s)
        return tuple(out)

    def to_json(self) -> str:
        """Serialise deterministically (sorted keys, two-space indent, trailing newline)."""
        d = asdict(self)
        d["arrays"] = {k: {"file": a.file, "dtype": a.dtype, "shape": list(a.shape)} for k, a in self.arrays.items()}
        d["graphs"] = {
            k: {
                "file": g.file,
                "role": g.role,
                "inputs": [t.to_dict() for t in g.inputs],
                "outputs": [t.to_dict() for t in g.outputs],
            }
            for k, g in self.graphs.items()
        }
        d["licences"] = list(self.licences)
        return json.dumps(d, indent=2, sort_keys=True) + "\n"

    @staticmethod
    def from_json(text: str) -> Manifest:
        """Parse and validate manifest text; every problem raises :class:`BundleError`."""
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as exc:
            raise BundleError(f"{MANIFEST_NAME} is not valid JSON: {exc}") from None
        except RecursionError:
            raise BundleError(f"{MANIFEST_NAME} nests arrays or objects too deeply to be a manifest") from None
        d = _expect_dict(raw, MANIFEST_NAME, ("contract_version", "model", "dims", "arrays", "graphs", "files"))
        version = d["contract_version"]
        major = contract_major(version)
        if major != contract_major(CONTRACT_VERSION):
            raise BundleError(
                f"bundle contract version {version} is not supported: this runtime reads major "
                f"version {contract_major(CONTRACT_VERSION)} (contract {CONTRACT_VERSION})"
            )
        dims = _expect_dict(d["dims"], "dims", ())
        for k, v in dims.items():
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise BundleError(f"dims: {k} must be a non-negative int, got {v!r}")
        files = _expect_dict(d["files"], "files", ())
        for name, digest in files.items():
            check_relative_path(name, "files")
            if name == MANIFEST_NAME:
                raise BundleError("files: the manifest must not list itself")
            if not isinstance(digest, str) or not _SHA256.match(digest):
                raise BundleError(f"files: {name} has no valid sha256 (64 lower-case hex digits)")
        arrays = {}
        for name, a in _expect_dict(d["arrays"], "arrays", ()).items():
            a = _expect_dict(a, f"array {name}", ("file", "dtype", "shape"))
            spec = TensorSpec.from_dict({"name": name, "dtype": a["dtype"], "shape": a["shape"]}, "array")
            arrays[name] = ArraySpec(check_relative_path(a["file"], f"array {name}"), spec.dtype, spec.shape)
        graphs = {}
        for name, g in _expect_dict(d["graphs"], "graphs", ()).items():
            g = _expect_dict(g, f"graph {name}", ("file", "role", "inputs", "outputs"))
            if g["role"] not in GRAPH_ROLES:
                raise BundleError(f"graph {name}: role {g['role']!r} is not one of {', '.join(GRAPH_ROLES)}")
            for key in ("inputs", "outputs"):
                if not isinstance(g[key], list) or not g[key]:
                    raise BundleError(f"graph {name}: {key} must be a non-empty list")
            graphs[name] = GraphSpec(
                file=check_relative_path(g["file"], f"graph {name}"),
                role=g["role"],
                inputs=tuple(TensorSpec.from_dict(t, f"graph {name} input") for t in g["inputs"]),
                outputs=tuple(TensorSpec.from_dict(t, f"graph {name} output") for t in g["outputs"]),
            )
        licences = d.get("licences", [])
        if not isinstance(licences, list):
            raise BundleError("licences must be a list of file names")
        manifest = Manifest(
            contract_version=version,
            model=_expect_dict(d["model"], "model", ()),
            dims=dims,
            arrays=arrays,
            graphs=graphs,
            files=files,
            licences=tuple(check_relative_path(f, "licences") for f in licences),
            provenance=_expect_dict(d.get("provenance", {}), "provenance", ()),
        )
        manifest.check_references()
        ArkitNames.check(manifest)
        EyeNames.check(manifest)
        return manifest

    def check_references(self) -> None:
        """Every file an array, graph or licence names must be listed in :attr:`files`."""
        named = [(f"array {k}", a.file) for k, a in self.arrays.items()]
        named += [(f"graph {k}", g.file) for k, g in self.graphs.items()]
        named += [("licences", f) for f in self.licences]
        for what, f in named:
            if f not in self.files:
                raise BundleError(f"{what}: file {f} is not listed (with its sha256) in files")
        for k, a in self.arrays.items():
            self.resolve_shape(a.shape, f"array {k}")
        for k, g in self.graphs.items():
            for t in g.inputs + g.outputs:
                self.resolve_shape(t.shape, f"graph {k} tensor {t.name}", dynamic=True)


def _expect_dict(d: Any, what: str, required: tuple[str, ...]) -> dict[str, Any]:
    if not isinstance(d, dict):
        raise BundleError(f"{what} must be a JSON object, got {type(d).__name__}")
    missing = [k for k in required if k not in d]
    if missing:
        raise BundleError(f"{what} lacks {', '.join(missing)}")
    return d


# Names shared by the exporter and the runtime (one place for each).
class Names:
    """Graph and array names of the base model part of a bundle."""

    BASE_FORWARD = "base_forward"
    MEAN_SHAPE = "mean_shape"  # [n_vertices, 3] float32
    SHAPE_BASIS = "shape_basis"  # [n_shape, 3 * n_vertices] float16, unit-norm rows
    SHAPE_STD = "shape_std"  # [n_shape] float32
    EXP_BASIS = "exp_basis"  # [n_exp, 3 * n_vertices] float16
    EXP_STD = "exp_std"  # [n_exp] float32
    MEAN_TEX = "mean_tex"  # [n_vertices, 3] float32, sRGB in [0, 1]
    TEX_BASIS = "tex_basis"  # [n_tex, 3 * n_vertices] float16
    TEX_STD = "tex_std"  # [n_tex] float32
    TRIANGLES = "triangles"  # [n_triangles, 3] int32
    UV = "uv"  # [n_uv, 2] float32, v up
    TRI_UV = "tri_uv"  # [n_triangles, 3] int32
    LANDMARKS_68 = "landmarks_68"  # [68] int32 vertex indices (Multi-PIE order); absent where the source had none
    # fitting (contract 1.1): the 468 MediaPipe landmarks on the surface, and the graphs
    LM_VERTICES = "lm_vertices"  # [n_landmarks, 3] int32 corners of each landmark's triangle
    LM_BARY = "lm_bary"  # [n_landmarks, 3] float32 barycentric coordinates in it
    LM_WEIGHT = "lm_weight"  # [n_landmarks] float32 fitting weight in [0, 1]
    LM_DEPTH_OFFSET = "lm_depth_offset"  # [n_landmarks] float32 MediaPipe z bias, inter-ocular distances
    FACE_DETECTOR = "face_detector"  # MediaPipe short-range BlazeFace, converted
    FACE_LANDMARKS = "face_landmarks"  # MediaPipe 468-point face mesh, converted
    FIT_LANDMARKS = "fit_landmarks"  # grad graph: landmarks + regularisation
    FIT_PHOTO = "fit_photo"  # grad graph: photometric + landmarks + regularisation
    LANDMARK_REFINER = "landmark_refiner"  # optional: MediaPipe's points -> the embedding's (fv_runtime.refine)
    IRIS_LANDMARKS = "iris_landmarks"  # optional (1.4): MediaPipe's iris model, converted (fv_runtime.iris)
    # coefficient name -> (basis, std, dims symbol)
    COEFFICIENTS = {
        "shape": ("shape_basis", "shape_std", "n_shape"),
        "exp": ("exp_basis", "exp_std", "n_exp"),
        "tex": ("tex_basis", "tex_std", "n_tex"),
    }


class DetailNames:
    """Names of the detail model part of a bundle (contract 1.2), for a generator ``kind``
    (``"detail"``: ``G_detail``; ``"exp"``: ``G_exp``). ``model["detail"]`` describes it:
    ``resolution``, ``map_units`` (``geometry_scale``: network units per cm of a geometry offset
    from the mean face; texture ``2t-1``) and ``generators`` (kind -> ``z_dim``, ``in_channels``,
    ``out_channels``, ``noise_shapes``, ``feature_shapes``, the network settings, provenance)."""

    KINDS = ("detail", "exp")
    UV_SIZE = "uv_size"  # dims symbol: the side R of the detail model's UV maps
    MASK = "detail_mask"  # [uv_size, uv_size] uint8: 1 inside the UV mask
    MEAN_GEOMETRY = "detail_mean_geometry"  # [3, uv_size, uv_size] float32: the mean face's geometry map, cm

    @staticmethod
    def graph(kind: str, what: str) -> str:
        """``g_<kind>_<what>``; ``what`` is ``encoder``, ``forward``, ``vjp`` or (optional, 1.5)
        ``step``, the fused fitting step (``fv_export.detail_step_graphs``)."""
        return f"g_{kind}_{what}"

    @staticmethod
    def weights(kind: str) -> str:
        """The flat ``float32`` weight array of a generator, which its graphs reference."""
        return f"g_{kind}_weights"

    @staticmethod
    def z(kind: str) -> str:
        """The latent input ``[1, z_dim]`` of a generator's forward and VJP graphs."""
        return f"z_{kind}"

    @staticmethod
    def noise(i: int) -> str:
        """The ``i``-th noise map input (``[1, 1, r, r]``, in synthesis order)."""
        return f"noise_{i}"

    @staticmethod
    def feature(resolution: int) -> str:
        """The encoder's feature output at ``resolution`` (an input of the VJP graph)."""
        return f"feature_{resolution}"


class ArkitNames:
    """Names of the ARKit readout part of a bundle (contract 1.3, optional; docs/bundle.md,
    docs/arkit.md). ``model["arkit"]`` holds ``names`` (the blendshapes, in :data:`ALL`'s order)
    and a description of the readout; :data:`SHAPES` holds each blendshape's vertex offsets on the
    mean face (``[n_arkit, n_coords]``, like a basis row). The weights of a fitted expression are
    the bounded least squares ``argmin_{w in [0, 1]} |sum_k w_k P(J T_k) - (exp * exp_std) @
    exp_basis|``: ``J`` the deformation transfer to the fitted identity, ``P`` the projection
    onto the expression space (:mod:`fv_runtime.arkit`)."""

    SHAPES = "arkit_shapes"  # [n_arkit, n_coords] float16, model units
    DIM = "n_arkit"  # dims symbol: the number of blendshapes
    #: ARKit's 52 blendshape names (ARFaceAnchor.BlendShapeLocation) in the column order of the
    #: ARKit-recording apps' CSV files (Live Link Face)
    ALL = (
        "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeSquintLeft",
        "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
        "eyeSquintRight", "eyeWideRight", "jawForward", "jawRight", "jawLeft", "jawOpen", "mouthClose",
        "mouthFunnel", "mouthPucker", "mouthRight", "mouthLeft", "mouthSmileLeft", "mouthSmileRight",
        "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft",
        "mouthStretchRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
        "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
        "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft",
        "browOuterUpRight", "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft",
        "noseSneerRight", "tongueOut",
    )

    @staticmethod
    def check(manifest: Manifest) -> None:
        """Refuse an ARKit part that is half there or inconsistent: ``model["arkit"]`` without the
        array or the other way round, names that are not distinct ARKit names in :data:`ALL`'s
        order, or an array that is not ``float16 [n_arkit, n_coords]`` with ``n_arkit`` the names'
        count. A bundle without either has no ARKit readout (contract 1.2 and older)."""
        info, spec = manifest.model.get("arkit"), manifest.arrays.get(ArkitNames.SHAPES)
        if info is None and spec is None:
            return
        if info is None or spec is None:
            raise BundleError(f"the ARKit readout needs both model['arkit'] and the array {ArkitNames.SHAPES}")
        names = info.get("names") if isinstance(info, dict) else None
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise BundleError("model['arkit']['names'] must be a non-empty list of ARKit blendshape names")
        unknown = [n for n in names if n not in ArkitNames.ALL]
        if unknown:
            raise BundleError(f"model['arkit']['names']: {', '.join(unknown[:3])} are not ARKit blendshape names")
        order = [ArkitNames.ALL.index(n) for n in names]
        if order != sorted(set(order)):
            raise BundleError("model['arkit']['names'] must be distinct and in ARKit's order (ArkitNames.ALL)")
        if manifest.dims.get(ArkitNames.DIM) != len(names):
            raise BundleError(f"dims {ArkitNames.DIM} must be {len(names)}, the number of model['arkit']['names']")
        if spec.dtype != "float16" or tuple(spec.shape) != (ArkitNames.DIM, "n_coords"):
            raise BundleError(f"array {ArkitNames.SHAPES} must be float16 [{ArkitNames.DIM}, n_coords], the manifest "
                              f"says {spec.dtype}{list(spec.shape)}")


class EyeNames:
    """Names of the eyeball part of a bundle (contract 1.4, optional; docs/eyes.md, docs/bundle.md).

    Two eyeballs (index 0 the subject's left eye, +x; 1 the right), each a mesh of its own:
    :data:`VERTICES` their neutral vertices on the mean face, :data:`TRIANGLES` / :data:`UV` /
    :data:`TRI_UV` the shared topology and texture coordinates (the right eye's triangles are the
    left's, wound for its mirrored geometry), :data:`TEXTURE` the eyeball texture (sRGB).
    A fitted identity places them rigidly: :data:`PLACEMENT` row ``k`` of eye ``e`` maps the
    identity's socket vertices (:data:`SOCKET`, offsets from the mean face, xyz interleaved, then a
    constant 1) to ``(cx, cy, cz, s)``: the eyeball's centre and its scale about the rest centre.
    ``model["eyes"]`` holds per eye the rest ``centre`` and ``iris`` (the iris centre, the point
    the iris model's centre sees) and the words of the gaze convention (:mod:`fv_runtime.eyes`).
    """

    VERTICES = "eye_vertices"  # [2, n_eye_vertices, 3] float32, model units
    TRIANGLES = "eye_triangles"  # [2, n_eye_triangles, 3] int32 (per eye: the winding differs)
    UV = "eye_uv"  # [n_eye_uv, 2] float32, v up
    TRI_UV = "eye_tri_uv"  # [n_eye_triangles, 3] int32
    TEXTURE = "eye_texture"  # [eye_texture_size, eye_texture_size, 3] uint8 sRGB, row 0 at v = 1
    SOCKET = "eye_socket"  # [n_eye_socket] int32 face vertex indices
    PLACEMENT = "eye_placement"  # [2, 4, n_eye_features] float32
    ARRAYS = {
        VERTICES: ("float32", (2, "n_eye_vertices", 3)),
        TRIANGLES: ("int32", (2, "n_eye_triangles", 3)),
        UV: ("float32", ("n_eye_uv", 2)),
        TRI_UV: ("int32", ("n_eye_triangles", 3)),
        TEXTURE: ("uint8", ("eye_texture_size", "eye_texture_size", 3)),
        SOCKET: ("int32", ("n_eye_socket",)),
        PLACEMENT: ("float32", (2, 4, "n_eye_features")),
    }

    @staticmethod
    def check(manifest: Manifest) -> None:
        """Refuse an eye part that is half there or inconsistent: ``model["eyes"]`` without all
        of :data:`ARRAYS` or the other way round, arrays of another dtype or shape, or a
        ``model["eyes"]`` without a rest ``centre`` and ``iris`` (two 3-vectors each). A bundle
        without either has no eyes (contract 1.3 and older)."""
        info = manifest.model.get("eyes")
        present = [k for k in EyeNames.ARRAYS if k in manifest.arrays]
        if info is None and not present:
            return
        if info is None or len(present) != len(EyeNames.ARRAYS):
            missing = [k for k in EyeNames.ARRAYS if k not in manifest.arrays]
            raise BundleError("the eyes need model['eyes'] and the arrays " + ", ".join(EyeNames.ARRAYS)
                              + (f" (missing: {', '.join(missing)})" if missing else " (model['eyes'] is missing)"))
        for name, (dtype, shape) in EyeNames.ARRAYS.items():
            spec = manifest.arrays[name]
            if spec.dtype != dtype or tuple(spec.shape) != shape:
                raise BundleError(f"array {name} must be {dtype}{list(shape)}, the manifest says "
                                  f"{spec.dtype}{list(spec.shape)}")
        if manifest.dims.get("n_eye_features") != 3 * manifest.dims.get("n_eye_socket", -1) + 1:
            raise BundleError("dims n_eye_features must be 3 * n_eye_socket + 1")
        for key in ("centre", "iris"):
            value = info.get(key) if isinstance(info, dict) else None
            if not (isinstance(value, list) and len(value) == 2 and all(
                    isinstance(v, list) and len(v) == 3 and all(isinstance(x, int | float) and not isinstance(x, bool)
                                                                for x in v) for v in value)):
                raise BundleError(f"model['eyes']['{key}'] must be two 3-vectors (left eye, right eye)")
