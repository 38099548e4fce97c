"""Running a test once per implementation (``impl="egl" | "numpy"``)."""

import pytest

IMPLS = ["egl", "numpy"]


def parametrize_impl(fn):
    """Run ``fn`` with the ``impl`` fixture set to each of :data:`IMPLS`."""
    return pytest.mark.parametrize("impl", IMPLS, indirect=True)(fn)
