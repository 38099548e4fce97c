"""Fuzz test of the bundle loader (:func:`fv_runtime.load_bundle`, the manifest contract and
:class:`fv_runtime.FaceModel`): copies of the tiny test bundle with a manifest field removed, of
the wrong type or out of range, unknown graph roles, file names that escape the bundle, symbolic
links, files with the wrong sha256, arrays of the wrong shape or dtype, truncated ONNX and
``.npy`` files, manifests that are not JSON or not an object. Every case ends in a usable model
or a :class:`BundleError` with a message, never another exception; the cases that damage the
bundle must end in the error. Regression tests of what the fuzzing found close the file.

Settings (bounded examples, no database): ``fuzz_settings.py``.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from hypothesis import event, given
from hypothesis import strategies as st

from fuzz_settings import fuzz
from fv_runtime import BundleError, FaceModel, load_bundle
from fv_runtime.contract import DTYPES, GRAPH_ROLES, MANIFEST_NAME

_counter = itertools.count()
#: manifest parts that are free-form descriptions: changing them may leave a valid bundle
FREE_FORM = ("model", "provenance")


@pytest.fixture(scope="module")
def source(tiny_bundle_dir) -> tuple[Path, dict]:
    return tiny_bundle_dir, json.loads((tiny_bundle_dir / MANIFEST_NAME).read_text())


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz_bundles")


@contextmanager
def _copy(source, work):
    """A fresh copy of the tiny bundle, removed afterwards."""
    root = work / f"b{next(_counter)}"
    shutil.copytree(source[0], root, symlinks=True)
    try:
        yield root
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _outcome(root: Path) -> str:
    """Load the bundle at ``root`` as the runtime uses it: ``"ok"``, or ``"error"`` after a
    BundleError with a message; any other exception fails the test."""
    try:
        bundle = load_bundle(root)
        bundle.check_graphs()
        model = FaceModel(bundle)
        for name in bundle.manifest.arrays:
            bundle.array(name)
        onnx = model.evaluate(**model.random_coefficients(np.random.default_rng(0)))
        ref = model.evaluate(**model.random_coefficients(np.random.default_rng(0)), engine="numpy")
        assert np.isfinite(onnx.vertices).all() and onnx.vertices.shape == ref.vertices.shape
        model.triangles, model.uv, model.tri_uv
    except BundleError as exc:
        assert str(exc).strip(), "a BundleError without a message"
        event(f"BundleError: {str(exc).replace(str(root), '<bundle>')[:60]}")
        return "error"
    event("loaded")
    return "ok"


def _write_manifest(root: Path, manifest) -> None:
    (root / MANIFEST_NAME).write_text(json.dumps(manifest))


def _resha(root: Path, name: str) -> None:
    """Update the manifest's sha256 of ``name`` to the file's bytes (so that the damage inside
    the file is what the loader has to find)."""
    m = json.loads((root / MANIFEST_NAME).read_text())
    m["files"][name] = hashlib.sha256((root / name).read_bytes()).hexdigest()
    _write_manifest(root, m)


def _paths(obj, prefix=()):
    """Every path (tuple of keys and indices) into a JSON value, the root left out."""
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        yield prefix + (k,)
        yield from _paths(v, prefix + (k,))


def _get(obj, path):
    for k in path:
        obj = obj[k]
    return obj


def _manifest_path(source):
    return st.sampled_from(sorted(_paths(source[1]), key=repr))


def _kind(value) -> str:
    return "bool" if isinstance(value, bool) else "number" if isinstance(value, (int, float)) else type(value).__name__


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=6,
)


# the manifest ------------------------------------------------------------------------------


@fuzz(120)
@given(data=st.data())
def test_manifest_field_removed(source, work, data):
    path = data.draw(_manifest_path(source), label="path")
    m = json.loads(json.dumps(source[1]))
    parent = _get(m, path[:-1])
    del parent[path[-1]]
    with _copy(source, work) as root:
        _write_manifest(root, m)
        result = _outcome(root)
    if result == "ok":  # only a free-form part, the licences list (the file stays listed in files and
        # travels), or an array the base model can do without
        assert path[0] in (*FREE_FORM, "licences") or path[:2] in (("arrays", "landmarks_68"),), path


@fuzz(120)
@given(data=st.data())
def test_manifest_field_of_the_wrong_type(source, work, data):
    path = data.draw(_manifest_path(source), label="path")
    m = json.loads(json.dumps(source[1]))
    old = _get(m, path)
    new = data.draw(JSON_VALUES.filter(lambda v: _kind(v) != _kind(old)), label="value")
    _get(m, path[:-1])[path[-1]] = new
    with _copy(source, work) as root:
        _write_manifest(root, m)
        result = _outcome(root)
    if result == "ok":
        assert path[0] in FREE_FORM, (path, new)


def _numbers(obj, prefix=()):
    return [p for p in _paths(obj, prefix) if isinstance(_get(obj, p), int) and not isinstance(_get(obj, p), bool)]


@fuzz(80)
@given(data=st.data())
def test_manifest_number_out_of_range(source, work, data):
    """A dimension or a shape entry negative, off by some, or beyond any real size."""
    m = json.loads(json.dumps(source[1]))
    paths = [p for p in _numbers(m) if p[0] in ("dims", "arrays", "graphs")]
    path = data.draw(st.sampled_from(paths), label="path")
    old = _get(m, path)
    new = data.draw(st.one_of(st.integers(-(2**63), -1), st.integers(old - 3, old + 3), st.integers(2**31, 2**80))
                    .filter(lambda v: v != old), label="value")
    _get(m, path[:-1])[path[-1]] = new
    with _copy(source, work) as root:
        _write_manifest(root, m)
        assert _outcome(root) == "error", (path, new)


@fuzz(40)
@given(version=st.one_of(st.from_regex(r"\A(0|[2-9]|1\d)\.\d{1,3}\Z"), st.text(max_size=8)))
def test_contract_version_out_of_range(source, work, version):
    """Another major version, or no MAJOR.MINOR at all."""
    m = json.loads(json.dumps(source[1]))
    m["contract_version"] = version
    with _copy(source, work) as root:
        _write_manifest(root, m)
        result = _outcome(root)
    assert result == "error" or version.split(".")[0].strip() == "1", version


@fuzz(40)
@given(data=st.data(), role=st.text(max_size=12).filter(lambda r: r not in GRAPH_ROLES))
def test_unknown_graph_role(source, work, data, role):
    m = json.loads(json.dumps(source[1]))
    graph = data.draw(st.sampled_from(sorted(m["graphs"])), label="graph")
    m["graphs"][graph]["role"] = role
    with _copy(source, work) as root:
        _write_manifest(root, m)
        assert _outcome(root) == "error"


ESCAPES = ("../", "../../", "/", "//", "./", "arrays/../", "~/", "C:", "C:\\", "\\", "..\\", "arrays//", "")


@fuzz(80)
@given(data=st.data(), prefix=st.sampled_from(ESCAPES), suffix=st.sampled_from(("", "/", "/..", "/.")))
def test_file_name_escaping_the_bundle(source, work, data, prefix, suffix):
    """A file name of an array, a graph, the licences or the files table that leaves the bundle
    (``../``, absolute, a drive letter, backslashes) or is not in normal form."""
    if prefix == "" and suffix == "":
        suffix = "/.."
    m = json.loads(json.dumps(source[1]))
    slots = [("arrays", k, "file") for k in m["arrays"]] + [("graphs", k, "file") for k in m["graphs"]]
    slots += [("licences", i) for i in range(len(m.get("licences", [])))] + [("files", k) for k in m["files"]]
    slot = data.draw(st.sampled_from(slots), label="slot")
    if slot[0] == "files":  # rename the key, keep its digest
        digest = m["files"].pop(slot[1])
        m["files"][prefix + slot[1] + suffix] = digest
    else:
        _get(m, slot[:-1])[slot[-1]] = prefix + _get(m, slot) + suffix
    with _copy(source, work) as root:
        _write_manifest(root, m)
        assert _outcome(root) == "error", (slot, prefix, suffix)


@fuzz(60)
@given(text=st.one_of(st.text(max_size=64), JSON_VALUES.filter(lambda v: not isinstance(v, dict)).map(json.dumps),
                      st.binary(max_size=64).map(lambda b: b.decode("latin-1"))),
       raw=st.booleans(), garbage=st.binary(max_size=64))
def test_manifest_not_json_or_not_an_object(source, work, text, raw, garbage):
    with _copy(source, work) as root:
        (root / MANIFEST_NAME).write_bytes(garbage if raw else text.encode("utf-8"))
        assert _outcome(root) == "error"


# the files ---------------------------------------------------------------------------------


def _listed(source) -> list[str]:
    return sorted(source[1]["files"])


@fuzz(60)
@given(data=st.data(), kind=st.sampled_from(("outside", "dangling", "loop", "inside", "absolute_inside", "folder_outside")))
def test_symbolic_links(source, work, data, kind):
    """A listed file replaced by a symbolic link: to a copy outside the bundle, to nothing, in a
    loop, to another file of the bundle (relative or absolute), or its folder linked outside.
    Only a link inside the bundle to identical bytes may load."""
    name = data.draw(st.sampled_from(_listed(source)), label="file")
    with _copy(source, work) as root:
        path = root / name
        if kind == "folder_outside":
            if "/" not in name:
                kind = "outside"
            else:
                folder = path.parent
                outside = work / f"outside{next(_counter)}"
                shutil.copytree(folder, outside)
                shutil.rmtree(folder)
                os.symlink(outside, folder)
        other = data.draw(st.sampled_from(_listed(source)), label="target")
        if kind != "folder_outside":
            path.unlink()
        if kind == "outside":
            outside = work / f"outside{next(_counter)}"
            shutil.copy(source[0] / name, outside)
            os.symlink(outside, path)
        elif kind == "dangling":
            os.symlink(root / "nothing-here", path)
        elif kind == "loop":
            os.symlink(path.name + ".loop", path)
            os.symlink(path.name, path.with_name(path.name + ".loop"))
        elif kind in ("inside", "absolute_inside"):
            target = (root / other).resolve() if kind == "absolute_inside" else os.path.relpath(root / other, path.parent)
            os.symlink(target, path)
        result = _outcome(root)
    same = source[1]["files"][name] == source[1]["files"][other]
    if result == "ok":
        assert kind in ("inside", "absolute_inside") and same, (kind, name, other)


@fuzz(60)
@given(data=st.data())
def test_file_with_the_wrong_sha256(source, work, data):
    """One byte of a listed file changed (the manifest left as it was)."""
    name = data.draw(st.sampled_from(_listed(source)), label="file")
    with _copy(source, work) as root:
        b = bytearray((root / name).read_bytes())
        at = data.draw(st.integers(0, len(b) - 1), label="byte")
        b[at] ^= data.draw(st.integers(1, 255), label="xor")
        (root / name).write_bytes(bytes(b))
        assert _outcome(root) == "error", name


ARRAY_DTYPES = (*DTYPES, "float64", "int8", "int16", "uint16", "uint32", "bool", "complex64")


@fuzz(60)
@given(data=st.data(), dtype=st.sampled_from(ARRAY_DTYPES))
def test_array_of_the_wrong_shape_or_dtype(source, work, data, dtype):
    """An array file rewritten (its sha256 updated) with another dtype, shape or rank."""
    name = data.draw(st.sampled_from(sorted(source[1]["arrays"])), label="array")
    file = source[1]["arrays"][name]["file"]
    old = np.load(source[0] / file)
    shape = data.draw(st.one_of(st.just(old.shape),
                                st.lists(st.integers(0, 50), min_size=0, max_size=3).map(tuple)), label="shape")
    if dtype == str(old.dtype) and shape == old.shape:
        shape = shape + (1,)
    with _copy(source, work) as root:
        (root / file).unlink()
        np.save(root / file, np.zeros(shape, dtype), allow_pickle=False)
        _resha(root, file)
        assert _outcome(root) == "error", (name, dtype, shape)


@fuzz(60)
@given(data=st.data(), cut=st.floats(0.0, 1.0, exclude_max=True))
def test_truncated_file(source, work, data, cut):
    """An ONNX graph or an array cut short, its sha256 updated: the loader must find the damage
    itself (a truncated licence text is still a licence text)."""
    name = data.draw(st.sampled_from(_listed(source)), label="file")
    with _copy(source, work) as root:
        raw = (root / name).read_bytes()
        (root / name).write_bytes(raw[: int(cut * len(raw))])
        _resha(root, name)
        result = _outcome(root)
    if name.endswith((".onnx", ".npy")):
        assert result == "error", (name, cut)


# regression tests of what the fuzzing found -------------------------------------------------


def test_symbolic_link_loop(bundle_copy):
    """Raised RuntimeError (Python's "Symlink loop") before."""
    (bundle_copy / "arrays" / "uv.npy").unlink()
    os.symlink("uv2.npy", bundle_copy / "arrays" / "uv.npy")
    os.symlink("uv.npy", bundle_copy / "arrays" / "uv2.npy")
    with pytest.raises(BundleError, match=r"arrays/uv2?\.npy is a symbolic link in a loop"):
        load_bundle(bundle_copy)


def test_manifest_nested_too_deeply(bundle_copy):
    """Raised RecursionError from the JSON parser before."""
    (bundle_copy / MANIFEST_NAME).write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(BundleError, match="nests arrays or objects too deeply"):
        load_bundle(bundle_copy)


def test_base_model_dims_missing(bundle_copy):
    """A manifest whose dims lack ``n_shape`` (its shapes written as numbers) loaded, then
    FaceModel raised KeyError."""
    path = bundle_copy / MANIFEST_NAME
    text = path.read_text()
    m = json.loads(text)
    n = m["dims"].pop("n_shape")
    text = json.dumps(m).replace('"n_shape"', str(n))
    path.write_text(text)
    bundle = load_bundle(bundle_copy)
    with pytest.raises(BundleError, match="dims lacks n_shape, which a base model needs"):
        FaceModel(bundle)


def test_array_data_truncated_behind_a_valid_header(bundle_copy):
    """An array cut after its header (sha256 updated) loaded, then np.load raised ValueError."""
    path = bundle_copy / "arrays" / "uv.npy"
    path.write_bytes(path.read_bytes()[:-8])
    _resha(bundle_copy, "arrays/uv.npy")
    with pytest.raises(BundleError, match=r"array uv: uv\.npy has \d+ bytes, its header says \d+ \(truncated or padded\)"):
        load_bundle(bundle_copy)


@pytest.mark.parametrize("name, bad, message", [
    ("triangles", lambda t: t.__setitem__((0, 0), 999), r"array triangles holds indices in \[\d+, 999\], outside the \d+ vertices"),
    ("tri_uv", lambda t: t.__setitem__((3, 1), -1), r"array tri_uv holds indices in \[-1, \d+\], outside the \d+ UVs"),
])
def test_index_arrays_out_of_range(bundle_copy, name, bad, message):
    """Triangles numbering vertices that do not exist loaded, and a fit crashed later."""
    path = bundle_copy / "arrays" / f"{name}.npy"
    a = np.load(path)
    bad(a)
    np.save(path, a)
    _resha(bundle_copy, f"arrays/{name}.npy")
    with pytest.raises(BundleError, match=message):
        FaceModel.load(bundle_copy)


def test_non_finite_array(bundle_copy):
    path = bundle_copy / "arrays" / "mean_shape.npy"
    a = np.load(path)
    a[0, 0] = np.nan
    np.save(path, a)
    _resha(bundle_copy, "arrays/mean_shape.npy")
    with pytest.raises(BundleError, match=r"array mean_shape: arrays/mean_shape\.npy holds non-finite values"):
        load_bundle(bundle_copy).array("mean_shape")


def test_pipe_in_the_bundle(bundle_copy):
    """A named pipe was skipped (and reading one as a listed file would block)."""
    if not hasattr(os, "mkfifo"):
        pytest.skip("no named pipes here")
    os.mkfifo(bundle_copy / "notes.fifo")
    with pytest.raises(BundleError, match=r"notes\.fifo is neither a file nor a folder"):
        load_bundle(bundle_copy)
