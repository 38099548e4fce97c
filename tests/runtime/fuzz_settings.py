"""Hypothesis settings shared by the fuzz tests (``test_fuzz_*.py``).

No example database and no ``.hypothesis`` folder in the working tree (a clean clone stays clean,
and the suite runs with ``-p no:cacheprovider``): hypothesis's other caches go to a temporary
folder, removed at exit, unless ``HYPOTHESIS_STORAGE_DIRECTORY`` names one. No deadline (timings are no test here), and a fresh random seed each run, printed by hypothesis
with any failure. ``FV_FUZZ_SCALE`` (default 1) multiplies every test's number of examples for a
longer run: ``FV_FUZZ_SCALE=20 pytest tests/runtime/test_fuzz_image_io.py``.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

from hypothesis import HealthCheck, settings
from hypothesis.configuration import set_hypothesis_home_dir

SCALE_VARIABLE = "FV_FUZZ_SCALE"

if not os.environ.get("HYPOTHESIS_STORAGE_DIRECTORY"):
    _home = tempfile.mkdtemp(prefix="fv-hypothesis-")
    atexit.register(shutil.rmtree, _home, ignore_errors=True)
    set_hypothesis_home_dir(_home)


def fuzz(examples: int) -> settings:
    """Settings for a fuzz test of about ``examples`` cases (times ``FV_FUZZ_SCALE``)."""
    scale = float(os.environ.get(SCALE_VARIABLE, "1") or 1)
    return settings(
        max_examples=max(1, round(examples * scale)),
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
    )
