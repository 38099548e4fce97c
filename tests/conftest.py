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

from synthetic import tiny_arkit_shapes, tiny_model  # noqa: E402

SEED_VARIABLE = "FV_TEST_SEED"

# Which worker runs a test when the suite runs in parallel (``pytest -n 2 --dist loadgroup``, as
# scripts/test.sh does): a file's tests stay together (its module fixtures are built once), the
# files of one expensive session fixture go to one worker (each worker builds its own), and
# the files that start a local Ray instance share one.
SHARED_FIXTURE_GROUPS = ("default_detail_bundle_dir", "detail_bundle_dir")
RAY_FILES = ("test_batch.py", "test_ray_pool.py")


def pytest_collection_modifyitems(config, items):
    """Give every test an ``xdist_group``: the first of :data:`SHARED_FIXTURE_GROUPS` that a test
    of its file uses, ``ray`` for :data:`RAY_FILES`, else its file."""
    by_file = {}
    for item in items:
        by_file.setdefault(item.path, set()).update(item.fixturenames)
    for item in items:
        used = by_file[item.path]
        group = next((f for f in SHARED_FIXTURE_GROUPS if f in used), None)
        if group is None:
            group = "ray" if item.path.name in RAY_FILES else str(item.path.relative_to(config.rootpath))
        item.add_marker(pytest.mark.xdist_group(group))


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


def tiny_generator_files(root: Path, gain: float | None = None) -> dict[str, Path]:
    """``{kind: root/<kind>.pt}``: :func:`synthetic.tiny_generator` files of G_detail and G_exp
    (map units: geometry scale 0.5, texture 2t-1) for ``fv-export detail``; ``gain`` as there."""
    from fv_export.detail_networks import save_generator
    from synthetic import tiny_generator

    files = {}
    for kind in ("detail", "exp"):
        files[kind] = root / f"{kind}.pt"
        g = tiny_generator(kind) if gain is None else tiny_generator(kind, gain=gain)
        save_generator(files[kind], g, kind, {"geometry_scale": 0.5, "texture": "2t-1"}, {})
    return files


@pytest.fixture(scope="session")
def detail_bundle_dir(tiny_bundle_dir, tmp_path_factory) -> Path:
    """The tiny bundle after ``fv-export detail --detail --exp`` with
    :func:`tiny_generator_files` (read-only use). The command runs once a session: the export is
    the suite's second most expensive step, and tests/export/test_detail_graphs.py checks what
    it added against :func:`tiny_bundle_dir`."""
    from fv_export.cli import main

    root = tmp_path_factory.mktemp("detail")
    bundle = root / "bundle"
    shutil.copytree(tiny_bundle_dir, bundle)
    files = tiny_generator_files(root)
    code = main(["detail", "--bundle", str(bundle), "--detail", str(files["detail"]), "--exp", str(files["exp"])])
    assert code == 0, f"fv-export detail on a copy of the tiny bundle exited {code}"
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
    from fv_runtime import default_bundle_path

    root = tmp_path_factory.mktemp("default_detail")
    bundle = root / "bundle"
    shutil.copytree(default_bundle_path(), bundle)
    add_detail_model(bundle, tiny_generator_files(root, gain=3.0))
    return bundle
