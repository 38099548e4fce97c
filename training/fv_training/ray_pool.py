"""The dataset pipeline's per-sample work on a Ray cluster: ``fv-train synth ... --ray [ADDRESS]``
and ``fv-train register ... --ray [ADDRESS]`` (docs/ray.md).

:func:`ray_imap` runs the local path's own per-item function on a pool of Ray actors (one per CPU
of the cluster) and gives the results back in the jobs' order, like ``multiprocessing``'s
``Pool.imap``; the caller writes them exactly as the local path does (the same resumable
folders, the same bytes). Ray is imported only when ``--ray`` is given (``pip install fv[ray]``).
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable, Iterable, Iterator
from typing import Any

log = logging.getLogger(__name__)

INSTALL_HINT = "--ray needs Ray: pip install fv[ray]"
IN_FLIGHT = 2  # jobs queued per actor


def add_ray_option(parser: argparse.ArgumentParser) -> None:
    """The ``--ray [ADDRESS]`` option (``None``: not asked; ``""``: a local instance)."""
    parser.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                        help="spread the per-sample work over a Ray cluster (pip install fv[ray]; docs/ray.md): "
                             "ADDRESS of its head, or none to start a local instance; put it after the inputs")


class _Worker:
    """A Ray actor: runs ``setup(*setup_args)`` once, then ``fn(job)`` per call."""

    def __init__(self, fn: Callable[[Any], Any], setup: Callable[..., None] | None, setup_args: tuple):
        logging.getLogger("fv_runtime").setLevel(logging.WARNING)
        logging.getLogger("fv_training").setLevel(logging.WARNING)
        if setup is not None:
            setup(*setup_args)
        self.fn = fn

    def ready(self) -> bool:
        return True

    def run(self, job):
        return self.fn(job)


def ray_imap(fn: Callable[[Any], Any], jobs: Iterable, address: str, setup: Callable[..., None] | None = None,
             setup_args: tuple = (), cpus: int | None = None) -> Iterator:
    """``fn(job)`` for every job, computed by Ray actors, yielded in the jobs' order.

    Args:
        fn: the per-item function (a module-level function, or a closure: it is shipped to each
            actor once, through the object store, with what it holds).
        jobs: its arguments.
        address: the cluster's head (``""``: start a local instance with ``cpus`` CPUs).
        setup: run once in each actor before its first job (e.g. the local pool's initializer).

    An exception in ``fn`` stops the iteration and is raised here (its own type where Ray keeps
    it). The connection is closed when the iterator is exhausted or closed, if it opened it.
    """
    from fv_runtime.batch import connect_ray
    from fv_runtime.config import ConfigError

    jobs = list(jobs)
    if not jobs:
        return
    ray, started = connect_ray(address, cpus, INSTALL_HINT)
    try:
        n = min(max(1, int(ray.cluster_resources().get("CPU", 1))), len(jobs))
        fn_ref = ray.put(fn)
        actor_cls = ray.remote(num_cpus=1)(_Worker)
        actors = [actor_cls.remote(fn_ref, setup, setup_args) for _ in range(n)]
        try:
            ray.get([a.ready.remote() for a in actors])
        except ray.exceptions.RayError as exc:
            raise ConfigError(f"the Ray actors could not start: {exc}") from None
        log.info("ray: %d actor(s) for %d job(s)", n, len(jobs))
        pending: dict[Any, tuple[int, Any]] = {}  # ref -> (job index, actor)
        done: dict[int, Any] = {}  # finished refs waiting for their turn
        nxt = 0

        def submit(actor) -> None:
            nonlocal nxt
            pending[actor.run.remote(jobs[nxt])] = (nxt, actor)
            nxt += 1

        for _ in range(IN_FLIGHT):
            for actor in actors:
                if nxt < len(jobs):
                    submit(actor)
        for k in range(len(jobs)):
            while k not in done:  # keep every actor busy while job k is still running
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                index, actor = pending.pop(ref)
                done[index] = ref
                if nxt < len(jobs):
                    submit(actor)
            try:
                yield ray.get(done.pop(k))
            except ray.exceptions.RayTaskError as exc:
                cause = getattr(exc, "cause", None)
                if isinstance(cause, Exception):
                    raise cause from None
                raise
    finally:
        if started:
            ray.shutdown()
