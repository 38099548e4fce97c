"""The mutation run's results: one :class:`Outcome` per mutant, the tallies per module and per
bug class, and the report (``docs/mutation.md``, the JSON, the terminal summary) of
``scripts/mutation/run.py``."""

from __future__ import annotations

import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path

from mutants import BUG_CLASSES

REPO = Path(__file__).resolve().parents[2]
KILLED, KILLED_ERROR, SURVIVED, EQUIVALENT, TIMEOUT, STALE = (
    "killed", "killed (error)", "survived", "equivalent", "timeout", "stale")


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
