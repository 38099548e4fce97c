"""Fixtures of the runtime tests."""

import sys
from pathlib import Path

import pytest

from fv_runtime import raster

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture
def impl(request):
    """The implementation a test runs with; EGL tests skip (saying why) without a context."""
    if request.param == "egl" and not raster.egl_available():
        pytest.skip(f"no EGL context: {raster.egl_error()}")
    return request.param
