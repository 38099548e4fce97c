"""Shared fixtures: a tiny exported bundle (built once per session) and fresh copies of it."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from synthetic import tiny_model  # noqa: E402


@pytest.fixture(scope="session")
def tiny_bundle_dir(tmp_path_factory) -> Path:
    """A bundle exported from :func:`synthetic.tiny_model` (read-only use)."""
    from fv_export.bundle_writer import write_base_bundle

    return write_base_bundle(tiny_model(), tmp_path_factory.mktemp("tiny") / "bundle")


@pytest.fixture
def bundle_copy(tiny_bundle_dir, tmp_path) -> Path:
    """A private copy of the tiny bundle that a test may damage."""
    dst = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_dir, dst)
    return dst
