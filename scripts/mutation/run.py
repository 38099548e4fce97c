"""Mutation run over the fitting core: apply each mutant of :mod:`mutants` to a copy of the
source tree, run the tests that should catch it, and report the score per module and per bug
class. A script to run once by hand (minutes to hours on a laptop), not part of CI.

Usage (from the repository root)::

    .venv/bin/python scripts/mutation/run.py                      # every mutant
    .venv/bin/python scripts/mutation/run.py --only camera-euler-order,sh-c0
    .venv/bin/python scripts/mutation/run.py --module runtime/fv_runtime/adam.py --jobs 2
    .venv/bin/python scripts/mutation/run.py --check              # which mutants still apply (no tests)

Options: ``--out docs/mutation-results.json`` and ``--markdown docs/mutation.md`` (the report;
the JSON is rewritten after each mutant, so an interrupted run keeps what it did),
``--timeout 300`` (seconds per pytest run), ``--jobs 1`` (worker copies run side by side),
``--seed N`` (sets ``FV_TEST_SEED`` for the tests' seeded ``rng`` fixture), ``--baseline`` (only
time the unmutated test selections, to estimate a run), ``--keep`` (leave the copies in the work
folder). Exit code: 0 done, 1 bad or stale list (``--check``), 2 a failing baseline.

How a mutant runs. Each worker owns a copy of ``runtime/``, ``export/``, ``training/``, ``tests/``,
``examples/`` (a photo the refiner test reads) and ``pyproject.toml`` in a temporary folder (no
``.git``, no ``.venv``, no ``__pycache__``); the ~30 MB default bundle under
``runtime/fv_runtime/data`` is copied once per worker, and between mutants only the mutated file is
written back. The first worker's copy is a snapshot of the working tree taken at the start; the
others are copied from it, so every worker tests the same code. A mutant is a ``find`` ->
``replace`` edit of one module; ``find`` must occur exactly once in the snapshot or the mutant is
*stale* (reported, not run: the code moved on, e.g. a refactor renamed what it looks for; the report
says where else the snippet occurs, if anywhere). Then
``python -m pytest -x -q -rfE -p no:cacheprovider --basetemp=<worker>-pytest <tests>`` runs in the copy.
Status: *killed* (pytest failed), *killed (error)* (no test failed but pytest did not pass either:
an import or collection error, a fixture error; it counts as killed), *survived* (pytest passed),
*equivalent* (survived, and the mutant carries a note saying why it cannot change behaviour),
*timeout* (over ``--timeout``; not counted as killed), *stale*. Score per module: killed /
(mutants - equivalent - stale). Before any mutant, each distinct test selection runs once on the
unmutated copy; if one fails the run stops (a failing baseline would "kill" every mutant). A
selection entry whose test *file* is missing from the snapshot (renamed or removed) is left out
with a warning, and named in the report; a missing test inside an existing file fails the
baseline.

Import isolation (verified, and checked again at the start of every run). The venv holds the
project as an editable install: ``__editable__.fv-0.1.0.pth`` appends an ``_EditableFinder`` to
``sys.meta_path`` that maps ``fv_runtime``, ``fv_export`` and ``fv_training`` to /work/main. It is
appended *after* the standard ``PathFinder``, and a meta-path finder is only asked when the ones
before it find nothing, so a package found on ``sys.path`` wins. The tests therefore run with
``PYTHONPATH=<copy>/runtime:<copy>/export:<copy>/training``: ``PathFinder`` finds the copied
packages there and the editable finder is never consulted (no ``-I``, sitecustomize or ``.pth``
trick is needed; subprocesses that the tests start inherit the variable). Verified by running
``python -c "import fv_runtime; print(fv_runtime.__file__)"`` with that environment (it prints the
copy's path; the runner refuses to start otherwise, for all three packages) and by a mutant that
puts ``raise`` at the top of ``camera.py``, which is killed. ``PYTHONDONTWRITEBYTECODE=1`` keeps
``.pyc`` files out of the copy: a stale cache can never stand in for a mutated file (two mutants of
one file may have the same size and the same mtime second). The MediaPipe models and the ICT prior
are found by the tests beside the repository (``../shared``), which the copy does not have, so
``FV_MEDIAPIPE_DIR`` and ``FV_ICT_DIR`` are set to where the real repository finds them.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.dont_write_bytecode = True  # no __pycache__ beside the scripts
sys.path.insert(0, str(Path(__file__).resolve().parent))

from mutants import MUTANTS, Mutant, check_mutants  # noqa: E402
from report import (  # noqa: E402
    EQUIVALENT, KILLED, KILLED_ERROR, STALE, SURVIVED, TIMEOUT, Outcome, machine_info, markdown, print_baseline_times,
    print_summary, write_json,
)

REPO = Path(__file__).resolve().parents[2]
COPIED = ("runtime", "export", "training", "tests", "examples", "pyproject.toml")
PACKAGE_ROOTS = {"fv_runtime": "runtime", "fv_export": "export", "fv_training": "training"}
IGNORED = shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache", "*.egg-info")
PYTEST_ARGS = ("-m", "pytest", "-x", "-q", "-rfE", "-p", "no:cacheprovider")  # -rfE: FAILED/ERROR summary lines
@dataclass
class PytestRun:
    """One pytest subprocess: exit code (``None`` on timeout), wall time and output."""

    rc: int | None
    seconds: float
    output: str
    failures: list[str] = field(default_factory=list)

    @property
    def first_line(self) -> str:
        """The first ``FAILED``/``ERROR`` line of pytest's summary, else the last output line."""
        if self.failures:
            return self.failures[0]
        lines = [ln.strip() for ln in self.output.splitlines() if ln.strip()]
        errors = [ln for ln in lines if ln.startswith("E ")]  # e.g. an import error in a conftest
        return errors[0] if errors else (lines[-1] if lines else "")


def parse_failures(output: str) -> list[str]:
    """The ``FAILED ...`` and ``ERROR ...`` lines of pytest's short summary (``-ra``)."""
    return [ln.strip() for ln in output.splitlines() if ln.startswith(("FAILED ", "ERROR "))]


# --------------------------------------------------------------------------- environment


def find_data_dir(variable: str, relative: str) -> str | None:
    """Where the real repository's tests find a data folder: ``$variable``, else ``relative``
    inside or beside the repository (as ``tests/synthetic.py`` looks)."""
    for candidate in (os.environ.get(variable), REPO / relative, REPO.parent / relative):
        if candidate and Path(candidate).is_dir():
            return str(Path(candidate).resolve())
    return None


def copy_tree(source: Path, root: Path) -> None:
    """Copy the parts of the source tree the tests need from ``source`` into ``root``."""
    root.mkdir(parents=True, exist_ok=True)
    for name in COPIED:
        src = source / name
        if src.is_dir():
            shutil.copytree(src, root / name, ignore=IGNORED, symlinks=True)
        elif src.is_file():
            shutil.copy2(src, root / name)


class Worker:
    """A private copy of the source tree in which mutants are applied and tests run."""

    def __init__(self, root: Path, source: Path, python: str, seed: int | None):
        self.root = root
        self.python = python
        self.basetemp = root.parent / f"{root.name}-pytest"
        for old in (root, self.basetemp):  # a --workdir used before
            shutil.rmtree(old, ignore_errors=True)
        copy_tree(source, root)
        self.env = self._environment(seed)
        self.originals: dict[str, str] = {}

    def _environment(self, seed: int | None) -> dict[str, str]:
        env = dict(os.environ)
        paths = [str(self.root / d) for d in PACKAGE_ROOTS.values()]
        if env.get("PYTHONPATH"):
            paths.append(env["PYTHONPATH"])
        env["PYTHONPATH"] = os.pathsep.join(paths)
        env["PYTHONDONTWRITEBYTECODE"] = "1"
        for variable, relative in (("FV_MEDIAPIPE_DIR", "shared/data/mediapipe"),
                                   ("FV_ICT_DIR", "shared/data/ict-facekit-light")):
            found = find_data_dir(variable, relative)
            if found:
                env[variable] = found
        if seed is not None:
            env["FV_TEST_SEED"] = str(seed)
        return env

    def check_isolation(self) -> dict[str, str]:
        """Import the three packages in a subprocess with this worker's environment; raise
        ``RuntimeError`` unless each comes from the copy. Returns package -> file."""
        code = ("import json, fv_runtime, fv_export, fv_training; "
                "print(json.dumps({m.__name__: m.__file__ for m in (fv_runtime, fv_export, fv_training)}))")
        proc = subprocess.run([self.python, "-c", code], cwd=self.root, env=self.env, capture_output=True,
                              text=True, timeout=300)
        if proc.returncode != 0:
            raise RuntimeError(f"importing the copied packages failed:\n{proc.stderr[-2000:]}")
        files = json.loads(proc.stdout.strip().splitlines()[-1])
        for name, file in files.items():
            want = (self.root / PACKAGE_ROOTS[name]).resolve()
            if want not in Path(file).resolve().parents:
                raise RuntimeError(f"{name} imports from {file}, not from the copy under {want}: "
                                   "the editable install wins over PYTHONPATH here")
        return files

    def text(self, module: str) -> str | None:
        """The unmutated text of ``module`` in this copy (``None`` if the file is missing)."""
        if module not in self.originals:
            path = self.root / module
            if not path.is_file():
                return None
            self.originals[module] = path.read_text()
        return self.originals[module]

    def apply(self, mutant: Mutant) -> None:
        """Write the mutated module (the mutant must apply: see :func:`stale_reason`)."""
        text = self.text(mutant.module)
        (self.root / mutant.module).write_text(text.replace(mutant.find, mutant.replace, 1))

    def restore(self, module: str) -> None:
        """Write ``module`` back as it was."""
        if module in self.originals:
            (self.root / module).write_text(self.originals[module])

    def pytest(self, tests: list[str], timeout: float) -> PytestRun:
        """Run pytest on ``tests`` in the copy (the whole process group is killed on timeout)."""
        cmd = [self.python, *PYTEST_ARGS, f"--basetemp={self.basetemp}", *tests]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=self.root, env=self.env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, start_new_session=True)
        try:
            output, _ = proc.communicate(timeout=timeout)
            rc = proc.returncode
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            output, _ = proc.communicate()
            rc = None
        run = PytestRun(rc, time.perf_counter() - t0, output or "")
        run.failures = parse_failures(run.output)
        return run


def existing_tests(worker: Worker, tests: list[str]) -> tuple[list[str], list[str]]:
    """``(kept, missing)``: the selection entries whose test file exists in the snapshot, and the
    others (a renamed or removed test file; a missing node id inside an existing file is left to
    the baseline, which then fails)."""
    kept, missing = [], []
    for t in tests:
        (kept if (worker.root / t.split("::")[0]).exists() else missing).append(t)
    return kept, missing


def stale_reason(worker: Worker, mutant: Mutant) -> str | None:
    """Why ``mutant`` cannot be applied to the snapshot (``None`` when it applies)."""
    text = worker.text(mutant.module)
    if text is None:
        return f"{mutant.module} does not exist"
    count = text.count(mutant.find)
    if count == 1:
        return None
    reason = f"find occurs {count} times in {mutant.module}"
    elsewhere = [str(p.relative_to(worker.root)) for d in PACKAGE_ROOTS.values()
                 for p in sorted((worker.root / d).rglob("*.py"))
                 if str(p.relative_to(worker.root)) != mutant.module and mutant.find in p.read_text()]
    if count == 0 and elsewhere:
        reason += f" (it occurs in {', '.join(elsewhere[:3])}: moved?)"
    return reason


# --------------------------------------------------------------------------- running


def classify(mutant: Mutant, run: PytestRun) -> tuple[str, str]:
    """``(status, detail)`` of a mutant from its pytest run."""
    if run.rc is None:
        return TIMEOUT, ""
    if run.rc == 0:
        return (EQUIVALENT if mutant.equivalent else SURVIVED), ""
    note = "" if not mutant.equivalent else "marked equivalent but killed: the note is wrong"
    if run.failures and any(f.startswith("FAILED ") for f in run.failures):
        return KILLED, note
    return KILLED_ERROR, (note or f"pytest exit code {run.rc}")


def run_pool(workers: list[Worker], jobs: list, work) -> list:
    """Run ``work(worker, job)`` for every job on the workers (one thread each); results in
    job order. Stops handing out jobs after a KeyboardInterrupt."""
    results = [None] * len(jobs)
    todo: queue.Queue = queue.Queue()
    for k, job in enumerate(jobs):
        todo.put((k, job))
    stop = threading.Event()

    def loop(worker):
        while not stop.is_set():
            try:
                k, job = todo.get_nowait()
            except queue.Empty:
                return
            results[k] = work(worker, job)

    threads = [threading.Thread(target=loop, args=(w,), daemon=True) for w in workers]
    for t in threads:
        t.start()
    try:
        for t in threads:
            while t.is_alive():
                t.join(0.5)
    except KeyboardInterrupt:
        stop.set()
        print("\ninterrupted: finishing the runs in progress ...", flush=True)
        for t in threads:
            t.join()
    return results


def run_baselines(workers: list[Worker], selections: list[tuple[str, ...]], timeout: float) -> dict:
    """Each distinct selection once on the unmutated copies: selection -> :class:`PytestRun`."""
    lock = threading.Lock()

    def work(worker, selection):
        run = worker.pytest(list(selection), timeout)
        state = "ok" if run.rc == 0 else ("TIMEOUT" if run.rc is None else "FAILED")
        with lock:
            tail = [ln.strip() for ln in run.output.splitlines() if ln.strip()][-1:] or [""]
            print(f"  baseline {state:7s} {run.seconds:6.1f}s  {' '.join(selection)}\n"
                  f"           {tail[0][:150]}", flush=True)
        return run

    return dict(zip(selections, run_pool(workers, selections, work)))


def run_mutants(workers: list[Worker], outcomes: list[Outcome], mutants: dict[str, Mutant], timeout: float,
                save) -> None:
    """Apply and test every non-stale mutant (``outcomes`` are filled in place; ``save()`` is
    called after each one, so an interrupted run keeps what it did)."""
    pending = [o for o in outcomes if o.status != STALE]
    lock = threading.Lock()
    done = [0]

    def work(worker, outcome):
        mutant = mutants[outcome.id]
        worker.apply(mutant)
        try:
            run = worker.pytest(outcome.tests, timeout)
        finally:
            worker.restore(mutant.module)
        outcome.status, outcome.detail = classify(mutant, run)
        outcome.seconds = round(run.seconds, 2)
        outcome.first_failure = run.first_line if outcome.is_killed else ""
        with lock:
            done[0] += 1
            print(f"[{done[0]:3d}/{len(pending)}] {outcome.id:34s} {outcome.status:15s} {run.seconds:6.1f}s  "
                  f"{outcome.first_failure[:110]}", flush=True)
            save()
        return outcome

    run_pool(workers, pending, work)


# --------------------------------------------------------------------------- reports


# --------------------------------------------------------------------------- main


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", help="comma-separated mutant ids")
    p.add_argument("--module", action="append", help="only the mutants of this module (repeatable, or comma-separated)")
    p.add_argument("--jobs", type=int, default=1, help="worker copies running side by side (default 1)")
    p.add_argument("--out", default="docs/mutation-results.json", help="JSON results (relative to the repository)")
    p.add_argument("--markdown", default="docs/mutation.md", help="markdown report (relative to the repository)")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds per pytest run (default 300)")
    p.add_argument("--seed", type=int, help="FV_TEST_SEED for the tests' seeded rng fixture")
    p.add_argument("--python", default=sys.executable, help="interpreter that runs pytest (default: this one)")
    p.add_argument("--workdir", help="folder for the copies (default: a new temporary folder)")
    p.add_argument("--keep", action="store_true", help="keep the copies after the run")
    p.add_argument("--check", action="store_true", help="only report which mutants apply (no tests run)")
    p.add_argument("--baseline", action="store_true",
                   help="only run the unmutated test selections and print their times (to estimate a run)")
    args = p.parse_args(argv)
    if args.jobs < 1:
        p.error("--jobs must be at least 1")
    return args


def select(mutants: list[Mutant], args) -> list[Mutant]:
    """The mutants that ``--only`` and ``--module`` pick (all when neither is given)."""
    chosen = mutants
    if args.only:
        ids = [s.strip() for s in args.only.split(",") if s.strip()]
        known = {m.id for m in mutants}
        unknown = [i for i in ids if i not in known]
        if unknown:
            raise SystemExit(f"unknown mutant id(s): {', '.join(unknown)}")
        chosen = [m for m in chosen if m.id in ids]
    if args.module:
        modules = {s.strip() for arg in args.module for s in arg.split(",") if s.strip()}
        unknown = modules - {m.module for m in mutants}
        if unknown:
            raise SystemExit(f"no mutants for module(s): {', '.join(sorted(unknown))}")
        chosen = [m for m in chosen if m.module in modules]
    return chosen


def main(argv: list[str] | None = None, mutants: list[Mutant] | None = None) -> int:
    """Run the mutants (``mutants``: another list than :data:`MUTANTS`, for a scratch check of
    the runner). Returns the exit code: 0 done, 1 bad mutant list, 2 failing baseline."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    mutants = MUTANTS if mutants is None else mutants
    problems = check_mutants(mutants)
    if problems:
        print("bad mutant list:\n  " + "\n  ".join(problems))
        return 1
    chosen = select(mutants, args)
    by_id = {m.id: m for m in chosen}
    workdir = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="fv-mutation-"))
    workdir.mkdir(parents=True, exist_ok=True)
    workers: list[Worker] = []
    try:
        print(f"copying the source tree into {workdir} ...", flush=True)
        first = Worker(workdir / "w0", REPO, args.python, args.seed)
        workers.append(first)
        outcomes = [Outcome(m.id, m.module, m.bug_class, m.description, list(m.selection()), equivalent=m.equivalent)
                    for m in chosen]
        dropped = set()
        for o in outcomes:
            o.tests, missing = existing_tests(first, o.tests)
            dropped.update(missing)
            reason = stale_reason(first, by_id[o.id]) or ("" if o.tests else "none of its test files exists")
            if reason:
                o.status, o.detail = STALE, reason
        for t in sorted(dropped):
            print(f"  WARNING: test file of {t} does not exist: left out of the selections that name it", flush=True)
        if args.check:
            for o in outcomes:
                print(f"{o.id:34s} {'STALE: ' + o.detail if o.status == STALE else 'applies'}")
            n_stale = sum(o.status == STALE for o in outcomes)
            print(f"\n{len(outcomes) - n_stale} of {len(outcomes)} mutants apply")
            return 1 if n_stale else 0
        for o in outcomes:
            if o.status == STALE:
                print(f"  stale: {o.id} ({o.detail})", flush=True)
        workers += [Worker(workdir / f"w{k}", first.root, args.python, args.seed)
                    for k in range(1, min(args.jobs, max(1, len(outcomes))))]
        for w in workers:
            files = w.check_isolation()
        print(f"isolation ({len(workers)} worker(s)), last: " + ", ".join(f"{k} -> {v}" for k, v in files.items()),
              flush=True)
        info = machine_info(argv)
        if dropped:
            info["tests left out (file missing)"] = " ".join(sorted(dropped))
        out, md = REPO / args.out, REPO / args.markdown
        selections = sorted({tuple(o.tests) for o in outcomes if o.status != STALE})
        print(f"{len(outcomes)} mutants ({sum(o.status == STALE for o in outcomes)} stale), "
              f"{len(selections)} test selection(s); baselines:", flush=True)
        baselines = run_baselines(workers, selections, args.timeout)
        failing = {s: r for s, r in baselines.items() if r.rc != 0}
        if args.baseline:
            print_baseline_times(baselines, outcomes)
            return 2 if failing else 0
        if failing:
            print("\nREFUSING TO RUN THE MUTANTS: the unmutated tests do not pass, so every mutant would "
                  "look killed. Fix these first:")
            for s, r in failing.items():
                print(f"  {' '.join(s)}\n    -> {'timeout' if r.rc is None else r.first_line}")
            return 2
        lock = threading.Lock()

        def save():
            with lock:
                write_json(out, outcomes, baselines, info)

        run_mutants(workers, outcomes, by_id, args.timeout, save)
        write_json(out, outcomes, baselines, info)
        md.parent.mkdir(parents=True, exist_ok=True)
        md.write_text(markdown(outcomes, baselines, info))
        print_summary(outcomes)
        print(f"\nwrote {out} and {md}")
        return 0
    finally:
        if args.keep:
            print(f"copies kept in {workdir}")
        elif args.workdir:  # the user's folder: only what the workers made
            for w in workers:
                shutil.rmtree(w.root, ignore_errors=True)
                shutil.rmtree(w.basetemp, ignore_errors=True)
        else:
            shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(main())
