"""``fv-runtime fit --ray [ADDRESS]``: fit many photos with a pool of Ray actors (docs/ray.md).

Ray is an optional extra (``pip install fv[ray]``), imported only here and only when ``--ray`` is
given: the runtime never loads it otherwise (``tests/runtime/test_no_torch.py``).

- Inputs: image files, folders (:func:`~fv_runtime.image_io.expand_inputs`) and lists of paths
  (``.txt``: one path a line, ``#`` comments; ``.csv``: the ``path`` or ``image`` column, else
  the first; relative paths are relative to the list's folder).
- Each actor holds one :class:`~fv_runtime.fitting.Fitter` (its ONNX sessions made once, with
  as many onnxruntime threads as the CPUs Ray gives the actor) and runs
  :func:`~fv_runtime.fit_job.fit_photo`, the local ``fit``'s own function: the same
  ``OUT/<stem>/`` folders, each written atomically by the actor (the output folder and the
  photos must be on storage every node sees).
- Resumable: a photo whose folder is complete (:func:`~fv_runtime.fit_job.is_complete`: the same
  image, bundle sha256 and resolved options) is skipped.
- Failures: ``OUT/failures.json``, a JSON list with one ``{"image", "error"}`` entry a line;
  the status is 1 when any photo failed (a stale file of an earlier run is removed when none did).
"""

from __future__ import annotations

import csv
import json
import logging
import os
import platform
import time
from collections import deque
from pathlib import Path

from .atomic import write_text_atomic
from .config import ConfigError
from .contract import BundleError
from .fit_config import FitConfig

log = logging.getLogger(__name__)

FAILURES_JSON = "failures.json"
LIST_SUFFIXES = (".txt", ".csv")
IN_FLIGHT = 2  # photos queued per actor: the next one waits on the actor while the last result travels
INSTALL_HINT = "fit --ray needs Ray: pip install fv[ray]"


def read_path_list(path: Path) -> list[Path]:
    """The paths listed in a ``.txt`` (one a line; blank lines and ``#`` comments skipped) or
    ``.csv`` file (the column headed ``path`` or ``image``, else the first column, a header row
    naming neither being kept as a path), relative ones taken from the list's folder.

    Raises:
        ImageError: the list cannot be read or lists nothing.
    """
    from .image_io import ImageError

    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ImageError(f"list {path} cannot be read: {exc}") from None
    if path.suffix.lower() == ".csv":
        rows = [r for r in csv.reader(text.splitlines()) if r and any(c.strip() for c in r)]
        column = 0
        if rows:
            header = [c.strip().lower() for c in rows[0]]
            for name in ("path", "image"):
                if name in header:
                    column, rows = header.index(name), rows[1:]
                    break
        entries = [r[column].strip() for r in rows if len(r) > column and r[column].strip()]
    else:
        entries = [s for s in (line.strip() for line in text.splitlines()) if s and not s.startswith("#")]
    if not entries:
        raise ImageError(f"list {path} names no images")
    return [p if p.is_absolute() else path.parent / p for p in map(Path, entries)]


def batch_inputs(args: list[str]) -> list[Path]:
    """The photos named by ``args`` (files, folders, ``.txt``/``.csv`` lists), in order, each once,
    as absolute paths (actors do not share the driver's working directory)."""
    from .image_io import expand_inputs

    named: list[Path] = []
    for arg in args:
        p = Path(arg)
        named.extend(read_path_list(p) if p.is_file() and p.suffix.lower() in LIST_SUFFIXES else [p])
    return [p.absolute() for p in expand_inputs(named)]


class FitWorker:
    """A Ray actor's state: one :class:`~fv_runtime.fitting.Fitter`, built once.

    Args:
        bundle: the bundle directory (``None``: the node's embedded default).
        sha256: the bundle the driver checked; a node whose bundle differs raises BundleError.
        config: the fit's :class:`FitConfig`; formats, all_faces: as for ``fit``.
        threads: onnxruntime threads per session (the actor's CPUs).
    """

    def __init__(self, bundle: str | None, sha256: str, config: FitConfig, formats: tuple[str, ...],
                 all_faces: bool, threads: int):
        from .bundle import load_bundle
        from .fitting import Fitter

        logging.getLogger("fv_runtime").setLevel(logging.WARNING)
        b = load_bundle(bundle)
        if b.sha256 != sha256:
            raise BundleError(f"the bundle {b.root} on node {platform.node()} is {b.sha256[:12]}, "
                              f"the driver's is {sha256[:12]}: install the same fv (or pass --bundle on shared storage)")
        b.threads = threads
        self.fitter = Fitter(b, config)
        self.formats, self.all_faces = formats, all_faces

    def ready(self) -> str:
        return platform.node()

    def fit(self, path: str, out: str) -> dict:
        """Fit one photo into ``out``: ``{"image", "faces": [summary...], "warnings", "seconds"}``
        or, when the photo failed, ``{"image", "error", "seconds"}`` (``seconds``: the actor's wall
        time for it, ``cpu_seconds`` its CPU time, every thread; a bundle or configuration error is
        raised)."""
        from .cli import _photo_error, face_summary
        from .fit_job import fit_photo

        t0, c0 = time.perf_counter(), time.process_time()
        try:
            faces, notes = fit_photo(self.fitter, Path(path), Path(out), self.formats, self.all_faces)
            reply = {"faces": [face_summary(f) for f in faces],
                     "warnings": list(notes) + [w for f in faces for w in f.quality["warnings"]]}
        except (BundleError, ConfigError):
            raise
        except Exception as exc:  # this photo failed; the actor goes on with the next
            reply = {"error": _photo_error(exc)}
        return {"image": path, **reply, "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0}


def check_address(address: str) -> None:
    """Refuse an ``--ray`` ADDRESS that is an existing path: ``--ray`` took an input as the address."""
    if address and Path(address).exists():
        raise ConfigError(f"--ray took {address!r} as the cluster's address: put --ray after the inputs "
                          f"(or write --ray=ADDRESS)")


def connect_ray(address: str, cpus: int | None = None, hint: str = INSTALL_HINT):
    """``(ray, started)``: Ray connected to the cluster at ``address`` (``""``: a new local
    instance with ``cpus`` CPUs, default all), and whether this call made the connection (and so
    must end it with ``ray.shutdown()``). An existing connection (a program that called
    ``ray.init`` itself) is used as it is. Raises ConfigError (with ``hint`` when Ray is not
    installed, or when no connection could be made)."""
    check_address(address)
    try:
        import ray
    except ImportError:
        raise ConfigError(hint) from None
    if ray.is_initialized():
        if address:
            log.warning("Ray is already initialised in this process; %s is not used", address)
        return ray, False
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    common = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    try:
        if address:
            ray.init(address=address, **common)
        else:
            if cpus is not None and cpus < 1:
                raise ConfigError(f"--ray-cpus must be at least 1, got {cpus}")
            ray.init(num_cpus=cpus or os.cpu_count() or 1, **common)
    except ConfigError:
        raise
    except Exception as exc:  # Ray raises ConnectionError, RuntimeError, ValueError ...
        where = f"the Ray cluster at {address}" if address else "a local Ray instance"
        raise ConfigError(f"could not connect to {where}: {exc}") from None
    return ray, True


def _write_failures(out_root: Path, failures: list[dict]) -> None:
    path = out_root / FAILURES_JSON
    if failures:
        out_root.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, "[\n" + ",\n".join(json.dumps(f) for f in failures) + "\n]\n")
    elif path.exists():
        path.unlink()
        log.info("no photo failed: removed the %s of an earlier run", path)


def run_batch(args, config: FitConfig, formats: tuple[str, ...]) -> int:
    """``fv-runtime fit --ray``: fit ``args.images`` into ``args.out`` on Ray; returns the exit
    status (1 when any photo failed). Raises ConfigError (Ray missing, bad ``--actors``, no
    connection) and BundleError before anything is fitted."""
    from .cli import _photo_error
    from .fitting import Fitter
    from .image_io import unique_stems
    from .fit_job import is_complete
    from .progress import BatchProgress

    if getattr(args, "same_person", False):
        raise ConfigError("--same-person fits the photos together, in one process: it does not go with --ray")
    if args.actor_cpus < 1:
        raise ConfigError(f"--actor-cpus must be at least 1, got {args.actor_cpus}")
    if args.actors is not None and args.actors < 1:
        raise ConfigError(f"--actors must be at least 1, got {args.actors}")
    check_address(args.ray)
    try:  # fail before any work when Ray is missing
        import ray  # noqa: F401
    except ImportError:
        raise ConfigError(INSTALL_HINT) from None
    paths = batch_inputs(args.images)
    fitter = Fitter(args.bundle, config)  # the bundle is checked here, before Ray starts
    expected, sha = fitter.resolved_config(), fitter.bundle.sha256
    out_root = Path(args.out).absolute()
    jobs, skipped = deque(), 0
    for path, stem in zip(paths, unique_stems(paths)):
        if is_complete(out_root / stem, path.name, sha, expected, formats, args.all_faces):
            skipped += 1
        else:
            jobs.append((path, out_root / stem))
    log.info("fit --ray: %d photo(s), %d already complete in %s, %d to fit", len(paths), skipped, out_root, len(jobs))
    if not jobs:
        _write_failures(out_root, [])
        return 0
    ray, started = connect_ray(args.ray, args.ray_cpus)
    failures: list[dict] = []
    progress = BatchProgress(len(jobs), enabled=not args.quiet)
    try:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        n = min(args.actors or max(1, cpus // args.actor_cpus), len(jobs))
        bundle = None if args.bundle is None else str(Path(args.bundle).absolute())
        actor_cls = ray.remote(num_cpus=args.actor_cpus, max_restarts=-1, max_task_retries=0)(FitWorker)
        actors = [actor_cls.remote(bundle, sha, config, formats, args.all_faces, args.actor_cpus) for _ in range(n)]
        try:
            nodes = ray.get([a.ready.remote() for a in actors])
        except ray.exceptions.RayError as exc:
            raise ConfigError(f"the fitting actors could not start: {exc}") from None
        log.info("fit --ray: %d actor(s) of %d CPU(s) on %d node(s) (%d CPUs in the cluster)", n,
                 args.actor_cpus, len(set(nodes)), cpus)
        pending: dict = {}

        def submit(actor) -> None:
            path, out = jobs.popleft()
            pending[actor.fit.remote(str(path), str(out))] = (path, actor)

        for _ in range(IN_FLIGHT):
            for actor in actors:
                if jobs:
                    submit(actor)
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            path, actor = pending.pop(ref)
            try:
                reply = ray.get(ref)
            except ray.exceptions.RayTaskError as exc:
                cause = exc.cause if isinstance(getattr(exc, "cause", None), Exception) else exc
                if isinstance(cause, (BundleError, ConfigError)):
                    raise cause from None
                reply = {"image": str(path), "error": _photo_error(cause)}
            except ray.exceptions.RayError as exc:  # the actor died (it is restarted for the next photo)
                reply = {"image": str(path), "error": f"the Ray worker failed: {type(exc).__name__}: {exc}"}
            if jobs:
                submit(actor)
            if "error" in reply:
                failures.append({"image": reply["image"], "error": reply["error"]})
                log.error("fv-runtime fit: %s: %s", reply["image"], reply["error"])
                if args.json:
                    print(json.dumps(failures[-1]), flush=True)
                progress.update(0, failed=True)
                continue
            for warning in reply["warnings"]:
                log.warning("%s: %s", path.name, warning)
            for face in reply["faces"]:
                log.debug("%s: wrote %s (landmark error %.2f px)", path.name, face["output"], face["landmark_error_px"])
                if args.json:
                    print(json.dumps(face), flush=True)
            progress.update(len(reply["faces"]))
        rate = progress.rate()
    finally:
        progress.close()
        if failures:  # also when interrupted: what failed so far
            _write_failures(out_root, failures)
        if started:
            ray.shutdown()
    _write_failures(out_root, failures)
    log.info("fit --ray: %d face(s) from %d photo(s) at %.2f faces/s; %d failed, %d skipped", progress.faces,
             len(paths) - skipped - len(failures), rate, len(failures), skipped)
    if failures:
        log.error("fv-runtime fit: %d of %d image(s) failed; see %s", len(failures), len(paths),
                  out_root / FAILURES_JSON)
    return 1 if failures else 0
