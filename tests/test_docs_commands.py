"""Every command in the README and docs/ works as written: each line of a ```bash block and each
```python block. The runtime's commands and the Python blocks run (in a scratch folder that sees
the repository's examples; placeholders become the example photo); commands that need hours, the
ICT prior or a file users bring are parsed by their own argument parser, so that a renamed or
removed option fails here; the Quickstart's two scripts are what CI runs."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)
#: placeholders a reader replaces, and what the test puts in their place
PLACEHOLDERS = {"photo.jpg": "examples/face.jpg"}
#: commands that are only parsed, by why they cannot run here
PARSE_ONLY = {
    "fv-train": "builds data and trains for minutes to hours from ../shared",
    "fv-export": "exports from ../shared, trained checkpoints or a FaceVerse file users bring",
    "torchrun": "trains on GPUs",
    "python benchmarks/": "measures for minutes from ../shared",
    "python scripts/": "rebuilds committed artifacts from ../shared",
}
#: runtime commands that name a file users bring: parsed, not run
USER_FILES = ("faceverse-bundle",)
#: commands that CI runs itself (.ci/run)
CI = ("bash scripts/quickstart.sh", "bash scripts/test.sh")


def blocks(language: str) -> list[tuple[str, str]]:
    """``[(document name, block text)]`` of every fenced block in ``language``."""
    return [(doc.relative_to(REPO).as_posix(), m.group(2)) for doc in DOCS
            for m in FENCE.finditer(doc.read_text()) if m.group(1) == language]


def commands() -> list[tuple[str, str]]:
    """``[(document name, command)]``: each line of every bash block, continuations joined and
    comments dropped."""
    found = []
    for doc, text in blocks("bash"):
        for line in text.replace("\\\n", " ").splitlines():
            argv = shlex.split(line, comments=True)
            if argv:
                found.append((doc, shlex.join(argv)))
    return found


def kind(command: str) -> str:
    if command in CI:
        return "ci"
    if command.startswith("fv-runtime"):
        return "parse" if any(f in command for f in USER_FILES) else "run"
    if any(command.startswith(prefix) for prefix in PARSE_ONLY):
        return "parse"
    return "unknown"


def substituted(command: str) -> list[str]:
    return [PLACEHOLDERS.get(a, a) for a in shlex.split(command)]


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    """A folder to run commands in, seeing the repository's ``examples``."""
    root = tmp_path_factory.mktemp("docs")
    (root / "examples").symlink_to(REPO / "examples")
    return root


def test_every_command_is_known_and_ci_runs_the_quickstart():
    found = commands()
    assert len(found) >= 10, found  # the parser finds the docs' commands
    unknown = [c for c in found if kind(c[1]) == "unknown"]
    assert not unknown, f"commands of no category (add one to this test): {unknown}"
    ci = (REPO / ".ci" / "run").read_text()
    assert all(c in ci for c in CI)
    assert {c for _, c in found if kind(c) == "ci"} == set(CI)


RUN = [c for c in commands() if kind(c[1]) == "run"]


@pytest.mark.parametrize("doc,command", RUN, ids=[c for _, c in RUN])
def test_runtime_commands_run_as_written(doc, command, scratch):
    argv = substituted(command)
    done = subprocess.run([sys.executable, "-m", "fv_runtime", *argv[1:]], cwd=scratch, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, f"{doc}: {command}\n{done.stderr[-3000:]}"
    assert "Traceback" not in done.stderr
    if "--json" in argv:
        for line in done.stdout.strip().splitlines():
            assert "error" not in json.loads(line), line
    if "-o" in argv:
        assert any((scratch / argv[argv.index("-o") + 1]).iterdir())


#: parses each command's arguments with its own argparse parser and stops there
PARSE_DRIVER = r"""
import argparse, json, runpy, sys
class Parsed(BaseException):
    pass
def parse_args(self, args=None, namespace=None):
    ns, rest = self.parse_known_args(args, namespace)
    if rest:
        self.error("unrecognized arguments: " + " ".join(rest))
    raise Parsed()
argparse.ArgumentParser.parse_args = parse_args
results = []
for argv in json.loads(sys.argv[1]):
    sys.argv = argv[1:] if argv[0] == "python" else argv
    try:
        if argv[0] == "python":
            runpy.run_path(argv[1], run_name="__main__")
        else:
            runpy.run_module(argv[0], run_name="__main__", alter_sys=True)
        results.append("returned without parsing arguments")
    except Parsed:
        results.append("ok")
    except SystemExit as e:
        results.append(f"exit {e.code}")
print(json.dumps(results))
"""
MODULES = {"fv-train": "fv_training.cli", "fv-export": "fv_export.cli", "fv-runtime": "fv_runtime.cli"}


def parse_argv(command: str) -> list[str]:
    argv = substituted(command)
    if argv[0] == "torchrun":  # torchrun's own options, then -m MODULE and its arguments
        argv = argv[argv.index("-m") + 1:]
    return [MODULES.get(argv[0], argv[0]), *argv[1:]]


def test_the_other_commands_parse_as_written():
    pytest.importorskip("torch")
    found = [c for c in commands() if kind(c[1]) == "parse"]
    assert found
    argvs = [parse_argv(c) for _, c in found]
    done = subprocess.run([sys.executable, "-c", PARSE_DRIVER, json.dumps(argvs)], cwd=REPO, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    results = json.loads(done.stdout.strip().splitlines()[-1])
    failed = [(doc, c, r) for (doc, c), r in zip(found, results) if r != "ok"]
    assert not failed, f"{failed}\n{done.stderr[-3000:]}"


PYTHON = blocks("python")


@pytest.mark.parametrize("doc,code", PYTHON, ids=[f"{d}:{i}" for i, (d, _) in enumerate(PYTHON)])
def test_python_blocks_run_as_written(doc, code, scratch):
    for placeholder, value in PLACEHOLDERS.items():
        code = code.replace(f'"{placeholder}"', f'"{value}"')
    done = subprocess.run([sys.executable, "-c", code], cwd=scratch, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"{doc}:\n{code}\n{done.stderr[-3000:]}"
