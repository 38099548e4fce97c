"""``fv-runtime fit`` interrupted (SIGINT, SIGKILL) while it writes its output, and two ``fit``
processes writing the same output folder at once (:mod:`fv_runtime.atomic`).

Each case runs real ``python -m fv_runtime fit`` processes on the example photo with the default
bundle (the tiny test bundle has no face detector to fit with), ``--stages base`` and few
iterations: about 1.5 s a process. The signal is sent the moment the process's hidden staging
folder appears -- while it writes the outputs -- after a further random delay (the seed is
printed; ``FV_TEST_SEED`` repeats it).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fv_runtime.cli import main
from fv_runtime.image_io import expand_inputs
from fv_runtime.meshio import read_obj
from fv_runtime.model import FaceModel

pytestmark = pytest.mark.skipif(os.name != "posix", reason="POSIX signals")

PHOTO = Path(__file__).parents[2] / "examples" / "face.jpg"
FAST = ["--stages", "base", "--landmark-iterations", "30", "--photo-iterations", "3", "--texture-size", "128",
        "--impl", "numpy"]
OUTPUTS = {"eyes.png", "landmarks.json", "mesh.glb", "mesh.mtl", "mesh.obj", "params.json", "preview.png", "texture.png"}


def _fit(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "fv_runtime", "fit", str(PHOTO), "-o", str(out), *FAST, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _stages(out: Path) -> list[str]:
    return sorted(n for n in os.listdir(out) if n.startswith(".face.tmp-")) if out.is_dir() else []


def _wait_for_stage(proc: subprocess.Popen, out: Path, timeout: float = 60.0) -> bool:
    """Poll until the process's staging folder exists (True) or the process ended (False)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if _stages(out):
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.001)
    pytest.fail("fit neither staged its output nor ended")


def _check_complete(folder: Path) -> dict:
    """``folder`` holds every output of one fit, consistent with itself: the mesh is the model
    evaluated at the parameters in params.json (so not the mesh of another process's fit)."""
    assert {p.name for p in folder.iterdir()} == OUTPUTS
    params = json.loads((folder / "params.json").read_text())
    model = FaceModel.load()
    face = model.evaluate(shape=params["params"]["shape"], exp=params["params"]["exp"])
    np.testing.assert_allclose(read_obj(folder / "mesh.obj")["vertices"], face.vertices, atol=2e-3)
    return params


@pytest.mark.parametrize("existing", [False, True])
def test_sigint_while_writing_leaves_no_partial_output(tmp_path, rng, existing):
    out = tmp_path / "out"
    before = None
    if existing:  # an earlier complete fit is kept untouched
        assert main(["-q", "fit", str(PHOTO), "-o", str(out), *FAST]) == 0
        before = {p.name: p.read_bytes() for p in (out / "face").iterdir()}
    proc = _fit(out, "--seed", "7")
    staged = _wait_for_stage(proc, out)
    time.sleep(float(rng.uniform(0.0, 0.05)))
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert "Traceback" not in stderr, stderr
    if proc.returncode == 0:  # it finished writing before the signal arrived
        assert not staged or _check_complete(out / "face")["config"]["seed"] == 7
    else:
        assert proc.returncode == 130, stderr
        assert "fv-runtime fit: interrupted; the unfinished output was discarded" in stderr
        if existing:
            assert {p.name: p.read_bytes() for p in (out / "face").iterdir()} == before
        else:
            assert not (out / "face").exists()
    assert _stages(out) == [], "SIGINT left a staging folder"
    assert [n for n in os.listdir(out) if n.startswith(".")] == []


def test_sigkill_while_writing_leaves_only_a_hidden_stage_that_the_next_run_removes(tmp_path, rng, caplog):
    out = tmp_path / "out"
    proc = _fit(out)
    staged = _wait_for_stage(proc, out)
    time.sleep(float(rng.uniform(0.0, 0.05)))
    proc.kill()
    proc.communicate(timeout=60)
    if not staged or proc.returncode == 0:
        pytest.skip("the fit ended before it could be killed")  # never seen: the write takes ~0.3 s
    assert proc.returncode == -signal.SIGKILL
    left = _stages(out)
    assert not (out / "face").exists()
    if left:  # killed before the rename: the stage is hidden, so never taken for an output ...
        assert left[0].startswith(f".face.tmp-{proc.pid}-")
        assert [p for p in out.iterdir() if not p.name.startswith(".")] == []
        with pytest.raises(Exception, match="holds no images"):
            expand_inputs([out])
    # ... and the next fit of the same output removes it (its process is gone) and writes a complete one
    caplog.set_level("INFO", logger="fv_runtime")
    assert main(["fit", str(PHOTO), "-o", str(out), *FAST]) == 0
    assert _stages(out) == [] and sorted(os.listdir(out)) == ["face"]
    _check_complete(out / "face")
    if left:
        assert f"removing {out / left[0]}, the unfinished output of process {proc.pid}" in caplog.text


def test_stage_of_a_running_process_is_not_removed(tmp_path):
    """Only stages of processes that have ended are cleaned up: a concurrent writer's is kept."""
    from fv_runtime.atomic import staged_directory

    other = tmp_path / f".out.tmp-{os.getppid()}-0123456789ab"  # our parent runs
    other.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    gone = tmp_path / f".out.tmp-{int(dead.stdout)}-0123456789ab"  # a process that has ended
    gone.mkdir()
    with staged_directory(tmp_path / "out") as stage:
        (stage / "a.txt").write_text("a")
    assert sorted(os.listdir(tmp_path)) == [other.name, "out"]


def test_two_fits_into_one_folder_end_with_one_complete_fit(tmp_path):
    """Two processes with different settings write ``out/face`` at once: both succeed, and the
    folder holds all the outputs of one of them, never a mix."""
    out = tmp_path / "out"
    procs = {n: _fit(out, "--landmark-iterations", str(n)) for n in (30, 31)}
    results = {n: p.communicate(timeout=120) for n, p in procs.items()}
    for n, p in procs.items():
        assert p.returncode == 0, results[n][1]
        assert "Traceback" not in results[n][1]
    params = _check_complete(out / "face")
    assert params["config"]["landmark_iterations"] in procs
    assert sorted(os.listdir(out)) == ["face"]  # no staging or replaced folder left behind


@pytest.mark.parametrize("existing", [False, True])
def test_replace_that_loses_a_race_replaces_the_winner(tmp_path, monkeypatch, existing):
    """Another writer's complete folder lands at ``final`` between this writer's renames (the
    rename then fails with ENOTEMPTY): this writer replaces it in turn; nothing is mixed or left."""
    from fv_runtime import atomic

    final = tmp_path / "out"
    if existing:
        final.mkdir()
        (final / "a.txt").write_text("oldest")
    real = os.rename
    raced = []

    def rename(src, dst):
        if Path(dst) == final and ".out.tmp-" in Path(src).name and not raced:
            other = tmp_path / "other"  # the other writer's complete folder wins the race
            other.mkdir()
            (other / "a.txt").write_text("theirs")
            real(other, final)
            raced.append(src)
        return real(src, dst)

    monkeypatch.setattr(os, "rename", rename)
    with atomic.staged_directory(final) as stage:
        (stage / "a.txt").write_text("ours")
    assert raced and (final / "a.txt").read_text() == "ours"
    assert sorted(os.listdir(tmp_path)) == ["out"]


def test_replace_whose_old_folder_vanished_meanwhile(tmp_path, monkeypatch):
    """``final`` is moved away by another writer between the check and this writer's rename."""
    from fv_runtime import atomic

    final = tmp_path / "out"
    final.mkdir()
    real = os.rename
    calls = []

    def rename(src, dst):
        calls.append((src, dst))
        if len(calls) == 1:  # another writer took ``final`` away just before
            import shutil

            shutil.rmtree(final)
        return real(src, dst)

    monkeypatch.setattr(os, "rename", rename)
    with atomic.staged_directory(final) as stage:
        (stage / "a.txt").write_text("ours")
    assert (final / "a.txt").read_text() == "ours" and sorted(os.listdir(tmp_path)) == ["out"]
    assert len(calls) == 2  # final -> old (gone: skipped), stage -> final
