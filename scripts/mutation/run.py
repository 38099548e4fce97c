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
import datetime
import json
import os
import platform
import queue
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path

sys.dont_write_bytecode = True  # no __pycache__ beside the scripts
sys.path.insert(0, str(Path(__file__).resolve().parent))

from mutants import BUG_CLASSES, MUTANTS, Mutant, check_mutants  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
COPIED = ("runtime", "export", "training", "tests", "examples", "pyproject.toml")
PACKAGE_ROOTS = {"fv_runtime": "runtime", "fv_export": "export", "fv_training": "training"}
IGNORED = shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache", "*.egg-info")
PYTEST_ARGS = ("-m", "pytest", "-x", "-q", "-rfE", "-p", "no:cacheprovider")  # -rfE: FAILED/ERROR summary lines
KILLED, KILLED_ERROR, SURVIVED, EQUIVALENT, TIMEOUT, STALE = (
    "killed", "killed (error)", "survived", "equivalent", "timeout", "stale")


# --------------------------------------------------------------------------- results


@dataclass
class Outcome:
    """What happened to one mutant."""

    id: str
    module: str
    bug_class: str
    description: str
    tests: list[str]
    status: str = ""
    seconds: float = 0.0
    first_failure: str = ""
    detail: str = ""
    equivalent: str | None = None

    @property
    def is_killed(self) -> bool:
        return self.status in (KILLED, KILLED_ERROR)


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


def tally(outcomes: list[Outcome]) -> dict:
    """Counts and score of a group of outcomes."""
    n = len(outcomes)
    count = {s: sum(o.status == s for o in outcomes) for s in (KILLED, KILLED_ERROR, SURVIVED, EQUIVALENT, TIMEOUT,
                                                               STALE)}
    killed = count[KILLED] + count[KILLED_ERROR]
    denominator = n - count[EQUIVALENT] - count[STALE]
    not_run = sum(o.status == "" for o in outcomes)
    return {"mutants": n, "killed": killed, "killed_error": count[KILLED_ERROR], "survived": count[SURVIVED],
            "equivalent": count[EQUIVALENT], "timeout": count[TIMEOUT], "stale": count[STALE], "not_run": not_run,
            "score": (killed / denominator) if denominator > 0 else None}


def grouped(outcomes: list[Outcome], key) -> dict[str, list[Outcome]]:
    groups: dict[str, list[Outcome]] = {}
    for o in outcomes:
        groups.setdefault(key(o), []).append(o)
    return groups


def _score(t: dict) -> str:
    return "n/a" if t["score"] is None else f"{100 * t['score']:.0f} %"


MODULE_COLUMNS = ("module", "mutants", "killed", "survived", "equivalent", "stale", "timeout", "score")


def module_rows(outcomes: list[Outcome]) -> list[list[str]]:
    """The per-module table (and a total row)."""
    rows = []
    for module, group in sorted(grouped(outcomes, lambda o: o.module).items()):
        t = tally(group)
        rows.append([module, *(str(t[c]) for c in MODULE_COLUMNS[1:-1]), _score(t)])
    t = tally(outcomes)
    rows.append(["total", *(str(t[c]) for c in MODULE_COLUMNS[1:-1]), _score(t)])
    return rows


CLASS_COLUMNS = ("bug class", "mutants", "killed", "survived", "equivalent", "stale", "caught")


def class_rows(outcomes: list[Outcome]) -> list[list[str]]:
    """The per-bug-class table: every class of :data:`BUG_CLASSES`, caught = at least one
    killed mutant (``NO`` shows a class no test catches, ``none run`` one without mutants)."""
    groups = grouped(outcomes, lambda o: o.bug_class)
    rows = []
    for name in BUG_CLASSES:
        group = groups.get(name, [])
        t = tally(group)
        caught = "yes" if t["killed"] else ("none run" if not group or t["stale"] == len(group) else "NO")
        rows.append([name, *(str(t[c]) for c in CLASS_COLUMNS[1:-1]), caught])
    return rows


def text_table(header, rows) -> str:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    line = lambda r: "  ".join(str(x).ljust(w) for x, w in zip(r, widths))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths]), *map(line, rows)])


def md_table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(x).replace("|", "\\|") for x in r) + " |" for r in rows]
    return "\n".join(out)


def machine_info(argv: list[str]) -> dict:
    """CPU count, versions, date, command and source revision of this run."""
    def version(dist):
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return "?"

    def git(*args):
        try:
            return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True,
                                  timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return "?"

    changed = git("status", "--porcelain")
    return {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
            "numpy": version("numpy"), "onnxruntime": version("onnxruntime"), "torch": version("torch"),
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "command": " ".join(shlex.quote(a) for a in [sys.executable, "scripts/mutation/run.py", *argv]),
            "revision": git("rev-parse", "--short", "HEAD") + (
                f" + {len(changed.splitlines())} uncommitted file(s)" if changed and changed != "?" else "")}


def write_json(path: Path, outcomes: list[Outcome], baselines: dict, info: dict) -> None:
    payload = {
        "machine": info,
        "summary": {"modules": {m: tally(g) for m, g in sorted(grouped(outcomes, lambda o: o.module).items())},
                    "bug_classes": {c: tally(grouped(outcomes, lambda o: o.bug_class).get(c, []))
                                    for c in BUG_CLASSES},
                    "total": tally(outcomes)},
        "baselines": [{"tests": list(s), "rc": r.rc, "seconds": round(r.seconds, 2)} for s, r in baselines.items()],
        "mutants": [asdict(o) for o in outcomes],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=1) + "\n")
    tmp.replace(path)


def markdown(outcomes: list[Outcome], baselines: dict, info: dict) -> str:
    """The report: tables, then the surviving, timed-out and stale mutants, then the machine."""
    lines = ["# Mutation run over the fitting core", "",
             "Scripted mutants (`scripts/mutation/mutants.py`), run by `scripts/mutation/run.py`; "
             "score = killed / (mutants - equivalent - stale). A mutant is killed when its tests fail "
             "(\"killed (error)\": an import, collection or fixture error; counted as killed).", "",
             "## Per module", "", md_table(MODULE_COLUMNS, module_rows(outcomes)), "",
             "## Per bug class", "", "`caught`: at least one mutant of the class is killed.", "",
             md_table(CLASS_COLUMNS, class_rows(outcomes)), ""]
    for title, status, empty in (("Surviving mutants (need a test)", SURVIVED, "None."),
                                 ("Equivalent mutants (survived; cannot change behaviour)", EQUIVALENT, "None.")):
        group = [o for o in outcomes if o.status == status]
        lines += [f"## {title}", ""] + ([] if group else [empty])
        for o in group:
            lines += [f"- **{o.id}** ({o.module}, {o.bug_class}): {o.description}"
                      + (f" *Why equivalent:* {o.equivalent}" if o.equivalent and status == EQUIVALENT else "")
                      + f" Tests run: `{' '.join(o.tests)}`."]
        lines += [""]
    not_run = sum(o.status == "" for o in outcomes)
    if not_run:
        lines += [f"**{not_run} mutant(s) not run (the run was interrupted).**", ""]
    for title, status in (("Timed out", TIMEOUT), ("Stale (not applied)", STALE)):
        group = [o for o in outcomes if o.status == status]
        if group:
            lines += [f"## {title}", ""] + [f"- **{o.id}** ({o.module}): {o.detail or o.description}"
                                             for o in group] + [""]
    wrong = [o for o in outcomes if o.is_killed and o.equivalent]
    if wrong:
        lines += ["## Marked equivalent but killed", ""] + [f"- **{o.id}**: {o.first_failure}" for o in wrong] + [""]
    killed = [o for o in outcomes if o.is_killed]
    if killed:
        lines += ["## Killed mutants and the first failing test", "",
                  md_table(("mutant", "status", "seconds", "first failure"),
                           [[o.id, o.status, f"{o.seconds:.1f}", o.first_failure[:160]] for o in killed]), ""]
    if baselines:
        lines += ["## Test selections (unmutated baseline)", "",
                  md_table(("seconds", "tests"), [[f"{r.seconds:.1f}", " ".join(s)] for s, r in baselines.items()]),
                  ""]
    lines += ["## Machine", ""] + [f"- {k}: `{v}`" for k, v in info.items()] + [""]
    return "\n".join(lines)


def print_baseline_times(baselines: dict, outcomes: list[Outcome]) -> None:
    """Each selection's unmutated time and how many mutants use it; the sum is the run's upper
    bound (a killed mutant stops at its first failing test, so a real run takes less)."""
    total = 0.0
    print("\nseconds  mutants  tests")
    for selection, run in baselines.items():
        n = sum(tuple(o.tests) == selection and o.status != STALE for o in outcomes)
        total += n * run.seconds
        print(f"{run.seconds:7.1f}  {n:7d}  {' '.join(selection)}")
    print(f"upper bound with one job (every mutant survives): {total / 60:.0f} min, plus the baselines "
          f"({sum(r.seconds for r in baselines.values()) / 60:.1f} min)")


def print_summary(outcomes: list[Outcome]) -> None:
    print("\nper module:\n" + text_table(MODULE_COLUMNS, module_rows(outcomes)))
    rows = class_rows(outcomes)
    print("\nper bug class:\n" + text_table(CLASS_COLUMNS, rows))
    print("\nbug classes with a killed mutant: " + (", ".join(r[0] for r in rows if r[-1] == "yes") or "none"))
    missing = [r[0] for r in rows if r[-1] == "NO"]
    if missing:
        print("bug classes with mutants but none killed: " + ", ".join(missing))
    survivors = [o for o in outcomes if o.status == SURVIVED]
    if survivors:
        print("\nsurvived (need a test):")
        for o in survivors:
            print(f"  {o.id:34s} {o.module}: {o.description}")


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
