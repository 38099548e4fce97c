"""Loading and validating a bundle directory (see :mod:`fv_runtime.contract`).

:func:`load_bundle` checks the manifest, that the directory holds exactly the listed files,
their sha256, and the header of every array. ONNX sessions are made on first use by
:meth:`Bundle.session`, which checks the graph's metadata and its inputs and outputs against
the manifest.
"""

from __future__ import annotations

import atexit
import hashlib
import logging
import math
import threading
from importlib import resources
from pathlib import Path

import numpy as np

from .contract import (
    CONTRACT_VERSION,
    MANIFEST_NAME,
    META_CONTRACT_VERSION,
    META_GRAPH_NAME,
    BundleError,
    Manifest,
    Names,
    TensorSpec,
    contract_major,
)

log = logging.getLogger(__name__)

#: MediaPipe's small models run on one thread whatever ``Bundle.threads`` says: their runs take
#: 2-5 ms, and splitting them costs more than it gains (2 cores, one run each: face landmarks
#: 2.9 ms on 1 thread against 4.8 ms on 2, the iris model 4.1 against 5.4, the detector 1.8
#: against 2.1); the video tracker runs them in its second thread beside the fit, where this took
#: ``track`` from 23.8 to 26.5-28.2 frames/s (docs/tracking.md). The landmark refiner keeps the
#: threads (10 ms on 2 threads against 16 on one; ``track`` ran slower with it on one).
ONE_THREAD_GRAPHS = frozenset({Names.FACE_DETECTOR, Names.FACE_LANDMARKS, Names.IRIS_LANDMARKS})

_ORT_DTYPES = {
    "tensor(float)": "float32",
    "tensor(float16)": "float16",
    "tensor(int32)": "int32",
    "tensor(int64)": "int64",
    "tensor(uint8)": "uint8",
}


_PRELOADS: dict[threading.Event, threading.Thread] = {}  # Bundle.preload's running threads by their stop flag
_PRELOADS_LOCK = threading.Lock()


@atexit.register
def _stop_preloads() -> None:
    """At exit (a normal end, an error, Ctrl-C), stop every :meth:`Bundle.preload` thread after
    the session it is building (at most about 0.7 s) and wait for it."""
    with _PRELOADS_LOCK:
        running = list(_PRELOADS.items())
    for stop, _ in running:
        stop.set()
    for _, thread in running:
        thread.join()


def default_bundle_path() -> Path:
    """The bundle shipped inside the package (``fv_runtime/data/default_bundle``)."""
    return Path(str(resources.files("fv_runtime") / "data" / "default_bundle"))


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class Bundle:
    """A validated bundle directory.

    Attributes:
        root: the bundle directory.
        manifest: its parsed :class:`~fv_runtime.contract.Manifest`.
        sha256: sha256 of ``manifest.json``; as the manifest lists the sha256 of every other
            file, this identifies the whole bundle.
        threads: onnxruntime threads of each session made from now on (``None``: onnxruntime's
            default, one per core), but those of :data:`ONE_THREAD_GRAPHS`, which always run on
            one; a Ray actor sets the CPUs it was given (docs/ray.md).
    """

    def __init__(self, root: Path, manifest: Manifest, sha256: str):
        self.root = root
        self.manifest = manifest
        self.sha256 = sha256
        self._arrays: dict[str, np.ndarray] = {}
        self._sessions: dict[str, object] = {}
        self._session_locks: dict[str, threading.Lock] = {}
        self._locks_lock = threading.Lock()
        self.threads: int | None = None

    def __repr__(self) -> str:
        return f"Bundle({str(self.root)!r}, sha256={self.sha256[:12]})"

    def array(self, name: str) -> np.ndarray:
        """The array ``name``, loaded once and read-only, with the manifest's dtype and shape;
        raises :class:`BundleError` for an unknown name or non-finite floating-point values."""
        if name not in self._arrays:
            spec = self.manifest.arrays.get(name)
            if spec is None:
                raise BundleError(f"bundle {self.root} has no array {name!r}")
            try:
                arr = np.load(self.root / spec.file, allow_pickle=False)
            except (OSError, ValueError) as exc:  # changed on disk since load_bundle checked it
                raise BundleError(f"array {name}: {spec.file} cannot be read: {exc}") from None
            if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                raise BundleError(f"array {name}: {spec.file} holds non-finite values (NaN or infinity)")
            arr.setflags(write=False)
            self._arrays[name] = arr
        return self._arrays[name]

    def session(self, name: str):
        """The onnxruntime session of graph ``name``, made once and checked against the manifest
        (thread-safe: a session another thread is making is waited for, not made twice)."""
        if name in self._sessions:
            return self._sessions[name]
        with self._locks_lock:
            lock = self._session_locks.setdefault(name, threading.Lock())
        with lock:
            return self._make_session(name)

    def preload(self, names) -> threading.Thread:
        """Make the sessions of the graphs ``names`` in a background thread (onnxruntime releases
        the GIL while it builds one: about 0.7 s for each of the fused detail step graphs), so
        that a later stage finds them made; a graph that fails to load is left for
        :meth:`session` to report when it is asked for. The thread stops between graphs when the
        process exits (:func:`_stop_preloads`: onnxruntime aborts the process if the
        interpreter ends under a session it is building). Returns the (daemon) thread."""
        stop = threading.Event()

        def work():
            try:
                for name in names:
                    if stop.is_set():
                        return
                    try:
                        self.session(name)
                    except BundleError:
                        pass
            finally:
                with _PRELOADS_LOCK:
                    _PRELOADS.pop(stop, None)
        thread = threading.Thread(target=work, name="fv-preload", daemon=True)
        with _PRELOADS_LOCK:
            _PRELOADS[stop] = thread
        thread.start()
        return thread

    def _make_session(self, name: str):
        """:meth:`session`'s work, under that graph's lock."""
        if name not in self._sessions:
            import onnxruntime as ort

            spec = self.manifest.graphs.get(name)
            if spec is None:
                raise BundleError(f"bundle {self.root} has no graph {name!r}")
            opts = ort.SessionOptions()
            opts.log_severity_level = 3
            # a fit alternates between several graphs and numpy: threads that spin after a run
            # take the cores from the next graph's threads (phases 2-3 ran 1.9x slower with it on)
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
            if name in ONE_THREAD_GRAPHS:
                opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
            elif self.threads is not None:
                opts.intra_op_num_threads, opts.inter_op_num_threads = int(self.threads), 1
            try:
                sess = ort.InferenceSession(str(self.root / spec.file), opts, providers=["CPUExecutionProvider"])
            except Exception as exc:  # onnxruntime raises its own exception types
                raise BundleError(f"graph {name} ({spec.file}) cannot be loaded: {exc}") from None
            meta = sess.get_modelmeta().custom_metadata_map
            if meta.get(META_GRAPH_NAME) != name:
                raise BundleError(
                    f"graph {name}: {spec.file} says it is graph {meta.get(META_GRAPH_NAME)!r} in its metadata"
                )
            version = meta.get(META_CONTRACT_VERSION, "missing")
            if version == "missing" or contract_major(version) != contract_major(CONTRACT_VERSION):
                raise BundleError(f"graph {name}: contract version {version} in its metadata, expected {CONTRACT_VERSION}")
            self._check_io(name, "inputs", spec.inputs, sess.get_inputs())
            self._check_io(name, "outputs", spec.outputs, sess.get_outputs())
            self._sessions[name] = sess
        return self._sessions[name]

    def _check_io(self, graph: str, what: str, expected: tuple[TensorSpec, ...], actual: list) -> None:
        exp_names = [t.name for t in expected]
        act_names = [a.name for a in actual]
        if exp_names != act_names:
            raise BundleError(f"graph {graph}: {what} are {act_names} but the manifest says {exp_names}")
        for t, a in zip(expected, actual):
            dtype = _ORT_DTYPES.get(a.type, a.type)
            shape = self.manifest.resolve_shape(t.shape, f"graph {graph}", dynamic=True)
            act_shape = tuple(s if isinstance(s, int) else None for s in a.shape)
            if dtype != t.dtype or len(act_shape) != len(shape) or any(
                s is not None and e is not None and s != e for s, e in zip(act_shape, shape)
            ):
                raise BundleError(
                    f"graph {graph}: {what[:-1]} {t.name} is {dtype}{list(a.shape)} "
                    f"but the manifest says {t.dtype}{list(shape)}"
                )

    def check_graphs(self) -> None:
        """Load every graph once (raises :class:`BundleError` for the first bad one)."""
        for name in self.manifest.graphs:
            self.session(name)


def _listed_files(root: Path) -> set[str]:
    """The regular files under ``root`` (relative POSIX names), the manifest left out.

    Raises BundleError for a symbolic link that leads outside ``root`` or in a loop, and for
    anything that is neither a file nor a folder (a pipe, socket or device)."""
    out = set()
    inside = root.resolve()
    for p in root.rglob("*"):
        name = p.relative_to(root).as_posix()
        if p.is_symlink():
            try:
                target = p.resolve(strict=True)
            except FileNotFoundError:
                raise BundleError(f"bundle {root}: {name} is a symbolic link to nothing") from None
            except (RuntimeError, OSError):  # Python < 3.13 raises RuntimeError for a loop
                raise BundleError(f"bundle {root}: {name} is a symbolic link in a loop") from None
            if inside not in target.parents:
                raise BundleError(f"bundle {root}: {name} links outside the bundle directory")
        if p.is_file():
            out.add(name)
        elif not p.is_dir():
            raise BundleError(f"bundle {root}: {name} is neither a file nor a folder (a pipe, socket or device)")
    out.discard(MANIFEST_NAME)
    return out


def load_bundle(path: Path | str | None = None) -> Bundle:
    """Load and validate the bundle at ``path`` (the embedded default when ``None``).

    Raises:
        BundleError: for a missing directory or manifest, a malformed manifest, an unknown
            contract major version, a missing or extra file, a sha256 mismatch, a file name
            or symbolic link that escapes the directory, a file that cannot be read, or an
            array whose dtype, shape or data size differ from the manifest.
    """
    root = Path(path) if path is not None else default_bundle_path()
    if not root.is_dir():
        raise BundleError(f"bundle directory {root} does not exist")
    manifest_path = root / MANIFEST_NAME
    if not manifest_path.is_file():
        raise BundleError(f"{root} is not a bundle: it has no {MANIFEST_NAME}")
    try:
        return _load(root, manifest_path)
    except OSError as exc:  # a file that cannot be read (permissions, I/O error, a name too long)
        raise BundleError(f"bundle {root}: {exc.filename or ''} cannot be read: {exc.strerror or exc}") from None


def _load(root: Path, manifest_path: Path) -> Bundle:
    """:func:`load_bundle` once ``root`` and its manifest are known to exist."""
    text = manifest_path.read_bytes()
    try:
        manifest = Manifest.from_json(text.decode("utf-8"))
    except UnicodeDecodeError:
        raise BundleError(f"{manifest_path} is not UTF-8 text") from None
    present = _listed_files(root)
    missing = sorted(set(manifest.files) - present)
    if missing:
        raise BundleError(f"bundle {root} lacks file(s) its manifest lists: {', '.join(missing)}")
    extra = sorted(present - set(manifest.files))
    if extra:
        raise BundleError(f"bundle {root} holds file(s) its manifest does not list: {', '.join(extra)}")
    for name, digest in manifest.files.items():
        file = root / name
        if root.resolve() not in file.resolve().parents:
            raise BundleError(f"bundle {root}: {name} resolves outside the bundle directory")
        actual = sha256_file(file)
        if actual != digest:
            raise BundleError(f"bundle {root}: sha256 of {name} is {actual[:16]}..., the manifest says {digest[:16]}...")
    for name, spec in manifest.arrays.items():
        _check_array_header(root / spec.file, name, spec.dtype, manifest.resolve_shape(spec.shape, f"array {name}"))
    log.debug("loaded bundle %s", root)
    return Bundle(root, manifest, hashlib.sha256(text).hexdigest())


def read_npy_header(path: Path) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """``(shape, fortran_order, dtype, data_offset)`` of a ``.npy`` file, without reading its
    data; ``data_offset`` is where the raw array bytes start (ONNX external data points there)."""
    with open(path, "rb") as fh:
        version = np.lib.format.read_magic(fh)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read(fh)
        return tuple(shape), fortran, dtype, fh.tell()


def _check_array_header(path: Path, name: str, dtype: str, shape: tuple[int, ...]) -> None:
    try:
        got_shape, fortran, got_dtype, offset = read_npy_header(path)
    except (ValueError, OSError) as exc:
        raise BundleError(f"array {name}: {path.name} is not a .npy file: {exc}") from None
    if fortran or got_dtype.hasobject:
        raise BundleError(f"array {name}: {path.name} must be C-ordered plain numbers")
    if str(got_dtype) != dtype or tuple(got_shape) != shape:
        raise BundleError(
            f"array {name}: {path.name} holds {got_dtype}{list(got_shape)}, the manifest says {dtype}{list(shape)}"
        )
    expected = offset + math.prod(shape) * got_dtype.itemsize
    size = path.stat().st_size
    if size != expected:
        raise BundleError(f"array {name}: {path.name} has {size:,} bytes, its header says {expected:,} "
                          f"(truncated or padded)")
