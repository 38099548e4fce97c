"""Cases tried per category by the fuzz tests of the image reader and the bundle loader.

Runs ``pytest --hypothesis-show-statistics`` on ``tests/runtime/test_fuzz_image_io.py`` and
``tests/runtime/test_fuzz_bundle.py`` and prints one Markdown row per hypothesis test: the
examples that passed, failed and were discarded (invalid), and the outcome of the whole run.
``--scale K`` runs K times the suite's number of examples (``FV_FUZZ_SCALE``).

    .venv/bin/python benchmarks/fuzz_counts.py [--scale 1]
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

log = logging.getLogger("fuzz_counts")
ROOT = Path(__file__).resolve().parents[1]
FILES = ("tests/runtime/test_fuzz_image_io.py", "tests/runtime/test_fuzz_bundle.py")
_TEST = re.compile(r"^(tests/\S+)::(\w+):\s*$")
_COUNTS = re.compile(r"(\d+) passing, (\d+) failing, and (\d+) invalid test cases")


def parse(text: str) -> dict[str, list[int]]:
    """``file::test`` -> ``[passing, failing, invalid]`` summed over hypothesis's phases."""
    out: dict[str, list[int]] = {}
    current = None
    for line in text.splitlines():
        m = _TEST.match(line.strip())
        if m:
            current = f"{Path(m.group(1)).name}::{m.group(2)}"
            out[current] = [0, 0, 0]
            continue
        m = _COUNTS.search(line)
        if m and current is not None:
            out[current] = [a + int(b) for a, b in zip(out[current], m.groups())]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=1.0, help="multiple of the suite's examples (default 1)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    env = {**os.environ, "FV_FUZZ_SCALE": str(args.scale)}
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--hypothesis-show-statistics", *FILES]
    run = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    counts = parse(run.stdout)
    if not counts:
        log.error("no hypothesis statistics in pytest's output:\n%s", run.stdout[-3000:] + run.stderr[-3000:])
        return 1
    summary = [line for line in run.stdout.splitlines() if re.search(r"\d+ (passed|failed)", line)]
    print("| test | cases passed | failed | discarded |")
    print("|---|---:|---:|---:|")
    for name, (passing, failing, invalid) in counts.items():
        print(f"| `{name}` | {passing:,} | {failing:,} | {invalid:,} |")
    total = sum(c[0] for c in counts.values())
    print(f"\n{total:,} generated cases passed in {len(counts)} fuzz tests; pytest: {summary[-1] if summary else '?'}")
    return run.returncode


if __name__ == "__main__":
    sys.exit(main())
