"""Shared fixtures: a tiny exported bundle (built once per session), fresh copies of it, and a
seeded random generator."""

from __future__ import annotations

import os
import secrets
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from synthetic import tiny_arkit_shapes, tiny_generator, tiny_model  # noqa: E402

SEED_VARIABLE = "FV_TEST_SEED"


def test_seed() -> int:
    """The seed of a test's random inputs: ``FV_TEST_SEED`` when set (to repeat a failure), else
    a fresh one, so that every run checks new inputs."""
    given = os.environ.get(SEED_VARIABLE, "").strip()
    return int(given) if given else secrets.randbits(32)


test_seed.__test__ = False  # a helper, not a test


@pytest.fixture
def rng(request) -> np.random.Generator:
    """A numpy generator with a fresh seed, printed (pytest shows it with a failure) and kept in
    the test report's properties; ``FV_TEST_SEED=N pytest ...`` repeats a run."""
    seed = test_seed()
    print(f"{SEED_VARIABLE}={seed}  ({request.node.nodeid})")
    request.node.user_properties.append(("seed", seed))
    return np.random.default_rng(seed)


@pytest.fixture(scope="session")
def tiny_bundle_dir(tmp_path_factory) -> Path:
    """A bundle exported from :func:`synthetic.tiny_model`, with the ARKit readout of
    :func:`synthetic.tiny_arkit_shapes` (read-only use)."""
    from fv_export.arkit_bundle import add_arkit_mapping
    from fv_export.bundle_writer import write_base_bundle

    model = tiny_model()
    bundle = write_base_bundle(model, tmp_path_factory.mktemp("tiny") / "bundle")
    add_arkit_mapping(bundle, *tiny_arkit_shapes(model))
    return bundle


@pytest.fixture
def bundle_copy(tiny_bundle_dir, tmp_path) -> Path:
    """A private copy of the tiny bundle that a test may damage."""
    dst = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_dir, dst)
    return dst


@pytest.fixture(scope="session")
def detail_bundle_dir(tmp_path_factory) -> Path:
    """The tiny bundle with tiny G_detail and G_exp generators (read-only use)."""
    from fv_export.bundle_writer import write_base_bundle
    from fv_export.detail_bundle import add_detail_model
    from fv_export.detail_networks import save_generator

    root = tmp_path_factory.mktemp("detail")
    bundle = write_base_bundle(tiny_model(), root / "bundle")
    files = {}
    for kind in ("detail", "exp"):
        files[kind] = root / f"{kind}.pt"
        save_generator(files[kind], tiny_generator(kind), kind, {"geometry_scale": 0.5, "texture": "2t-1"}, {})
    add_detail_model(bundle, files)
    return bundle


@pytest.fixture(scope="session")
def base_only_bundle_dir(tmp_path_factory) -> Path:
    """A copy of the embedded default bundle without its detail model (``fv-export detail
    --remove``): the base model, its fitting graphs and the detector (read-only use)."""
    from fv_export.detail_bundle import remove_detail_model
    from fv_runtime import default_bundle_path

    bundle = tmp_path_factory.mktemp("base_only") / "bundle"
    shutil.copytree(default_bundle_path(), bundle)
    remove_detail_model(bundle)
    return bundle


@pytest.fixture(scope="session")
def default_detail_bundle_dir(tmp_path_factory) -> Path:
    """A copy of the embedded default bundle with tiny G_detail and G_exp generators (16 x 16 UV
    maps; untrained but for output gains that make them visible) and the fit_detail graph."""
    from fv_export.detail_bundle import add_detail_model
    from fv_export.detail_networks import save_generator
    from fv_runtime import default_bundle_path

    root = tmp_path_factory.mktemp("default_detail")
    bundle = root / "bundle"
    shutil.copytree(default_bundle_path(), bundle)
    files = {}
    for kind in ("detail", "exp"):
        files[kind] = root / f"{kind}.pt"
        save_generator(files[kind], tiny_generator(kind, gain=3.0), kind, {"geometry_scale": 0.5, "texture": "2t-1"}, {})
    add_detail_model(bundle, files)
    return bundle
