"""``fv-runtime fit --ray``: batch fitting on a real local Ray instance (2 CPUs, started once for
the module): a photo without a face recorded in failures.json while the others complete, resuming
after an interrupted run, lists of paths, and clear errors."""

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ray = pytest.importorskip("ray")

from fv_runtime.batch import FAILURES_JSON, batch_inputs, read_path_list  # noqa: E402
from fv_runtime.cli import main  # noqa: E402
from fv_runtime.image_io import ImageError  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "face.jpg"
FAST = ["--stages", "base", "--landmark-iterations", "15", "--photo-iterations", "2", "--texture-size", "64",
        "--formats", "obj"]
OUTPUTS = {"landmarks.json", "mesh.mtl", "mesh.obj", "params.json", "preview.png", "texture.png"}  # at least


def _complete(folder: Path) -> bool:
    """``folder`` holds fit's outputs (those of --formats obj at least), nothing hidden, no glTF."""
    names = set(os.listdir(folder))
    return OUTPUTS <= names and "mesh.glb" not in names and not any(n.startswith(".") for n in names)


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    """One local Ray instance of 2 CPUs for the module; ``fit --ray`` uses the connection it finds."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """The example face, a mirrored and smaller copy, an image with no face, and a list of the three."""
    root = tmp_path_factory.mktemp("batch_photos")
    img = cv2.imread(str(EXAMPLE))
    cv2.imwrite(str(root / "a.jpg"), img)
    cv2.imwrite(str(root / "b.png"), cv2.resize(img[:, ::-1], None, fx=0.7, fy=0.7, interpolation=cv2.INTER_AREA))
    cv2.imwrite(str(root / "blank.png"), np.full((200, 240, 3), 90, np.uint8))
    (root / "list.txt").write_text("# photos\na.jpg\n\nb.png\nblank.png\n")
    return root


def _mtimes(folder: Path) -> dict:
    return {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}


def test_faceless_photo_is_recorded_the_others_complete_and_a_rerun_resumes(photos, tmp_path, caplog, capsys):
    out = tmp_path / "out"
    with caplog.at_level(logging.INFO, logger="fv_runtime"):
        assert main(["fit", str(photos / "list.txt"), "-o", str(out), "--json", *FAST, "--ray"]) == 1
    assert sorted(os.listdir(out)) == ["a", "b", FAILURES_JSON]  # nothing half-written or hidden
    for stem, name in (("a", "a.jpg"), ("b", "b.png")):
        assert _complete(out / stem)
        params = json.loads((out / stem / "params.json").read_text())
        assert params["image"] == name and params["config"]["landmark_iterations"] == 15
        assert params["landmark_error_px"] < 10
    lines = (out / FAILURES_JSON).read_text().splitlines()
    assert lines[0] == "[" and lines[-1] == "]" and len(lines) == 3  # one entry a line
    [failure] = json.loads((out / FAILURES_JSON).read_text())
    assert failure["image"] == str(photos / "blank.png") and "no face found in blank.png" in failure["error"]
    printed = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert sorted(p["image"] for p in printed) == sorted(["a.jpg", "b.png", str(photos / "blank.png")])
    assert {p["output"] for p in printed if "output" in p} == {str(out / "a"), str(out / "b")}
    assert any("faces/s" in r.getMessage() for r in caplog.records)

    # interrupted: b's folder is gone (a staging folder never becomes b); a is complete
    import shutil

    shutil.rmtree(out / "b")
    stage = out / ".b.0123456789ab"  # what a killed actor leaves: a hidden, partial staging folder
    stage.mkdir()
    (stage / "mesh.obj").write_text("half a mesh")
    before = _mtimes(out / "a")
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="fv_runtime"):
        assert main(["-q", "fit", str(photos / "a.jpg"), str(photos / "b.png"), "-o", str(out), *FAST, "--ray"]) == 0
    assert _mtimes(out / "a") == before  # skipped, not fitted again
    assert _complete(out / "b")
    assert (stage / "mesh.obj").read_text() == "half a mesh"  # never taken for b, and left alone
    assert not (out / FAILURES_JSON).exists()  # none failed this time: the stale list is gone

    # other options: a is not complete for them and is fitted again
    assert main(["-q", "fit", str(photos / "a.jpg"), "-o", str(out), *FAST, "--landmark-iterations", "16",
                 "--ray"]) == 0
    assert _mtimes(out / "a") != before
    assert json.loads((out / "a" / "params.json").read_text())["config"]["landmark_iterations"] == 16


def test_a_damaged_folder_is_fitted_again(photos, tmp_path):
    out = tmp_path / "out"
    assert main(["-q", "fit", str(photos / "a.jpg"), "-o", str(out), *FAST, "--ray"]) == 0
    (out / "a" / "params.json").write_text("{ not json")
    assert main(["-q", "fit", str(photos / "a.jpg"), "-o", str(out), *FAST, "--ray"]) == 0
    assert json.loads((out / "a" / "params.json").read_text())["image"] == "a.jpg"


def test_path_lists(tmp_path, photos):
    (tmp_path / "sub").mkdir()
    csv_file = tmp_path / "sub" / "photos.csv"
    csv_file.write_text(f"id,image\n1,{photos / 'a.jpg'}\n2,../b.png\n")
    (tmp_path / "b.png").write_bytes((photos / "b.png").read_bytes())
    assert read_path_list(csv_file) == [photos / "a.jpg", tmp_path / "sub" / ".." / "b.png"]
    plain = tmp_path / "plain.csv"
    plain.write_text(f"{photos / 'a.jpg'},x\n")
    assert read_path_list(plain) == [photos / "a.jpg"]
    # folders, lists and files together, each photo once, absolute
    got = batch_inputs([str(photos / "list.txt"), str(photos / "a.jpg"), str(csv_file)])
    assert [p.name for p in got] == ["a.jpg", "b.png", "blank.png", "b.png"] and all(p.is_absolute() for p in got)
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    with pytest.raises(ImageError, match="names no images"):
        read_path_list(empty)
    (tmp_path / "missing.txt").write_text("nowhere.jpg\n")
    with pytest.raises(ImageError, match="does not exist"):
        batch_inputs([str(tmp_path / "missing.txt")])


def test_clear_errors(photos, tmp_path, caplog, monkeypatch):
    out = tmp_path / "out"
    # --ray before the images takes the first one as the address
    assert main(["-q", "fit", "--ray", str(photos / "a.jpg"), str(photos / "b.png"), "-o", str(out)]) == 1
    assert "put --ray after the inputs" in caplog.text
    assert main(["-q", "fit", str(photos / "a.jpg"), "-o", str(out), "--actors", "0", "--ray"]) == 1
    assert "--actors must be at least 1" in caplog.text
    assert main(["-q", "fit", str(photos / "a.jpg"), "-o", str(out), "--same-person", "--ray"]) == 1
    assert "does not go with --ray" in caplog.text
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    assert main(["-q", "fit", str(photos / "a.jpg"), "-o", str(out), "--ray"]) == 1
    assert "pip install fv[ray]" in caplog.text
    assert not out.exists()


def test_command_line_starts_its_own_local_instance(photos, tmp_path):
    """The installed command, in a process of its own: it starts (and ends) a local instance."""
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "fv_runtime", "-q", "fit", str(photos / "a.jpg"), "-o", str(out), *FAST,
                        "--ray", "--ray-cpus", "1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert _complete(out / "a")
