"""``fv-runtime fit``: outputs per image, JSON summaries, folders, and clear failures that
leave no partial output behind."""

import errno
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import fv_runtime.fit_outputs as fit_outputs
from fv_runtime.atomic import staged_directory
from fv_runtime.cli import main
from fv_runtime.contract import BundleError
from fv_runtime.fitting import Fitter
from fv_runtime.model import FaceModel
from fv_training.models.landmark_embedding import render_view

FAST = ["--landmark-iterations", "30", "--photo-iterations", "3", "--texture-size", "128", "--stages", "base"]
# the default bundle has eyes (eyes.png: their texture, docs/eyes.md)
OUTPUTS = ["eyes.png", "landmarks.json", "mesh.glb", "mesh.mtl", "mesh.obj", "params.json", "preview.png", "texture.png"]
# phases 2 and 3 with the shipped G_detail and G_exp, briefly
DETAILED = [*FAST[:-2], "--detail-iterations", "3", "--exp-iterations", "2"]
DETAIL_OUTPUTS = ["geometry_detail.png", "mesh_detail.glb", "mesh_detail.mtl", "mesh_detail.obj",
                  "mesh_detail_texture.png", "normal_detail.png"]


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """A folder with two rendered faces (one wide), a face-less image and a non-image."""
    root = tmp_path_factory.mktemp("photos")
    m = FaceModel.load()
    for k, (yaw, size) in enumerate(((15, 384), (-10, 320))):
        face = m.evaluate(**m.random_coefficients(np.random.default_rng(k), 0.7))
        img, *_ = render_view(face.vertices, face.colours, m.triangles, yaw, 0, size=size, focal=2.0 * size)
        if k == 1:
            img = np.pad(img, ((0, 0), (100, 60), (0, 0)), mode="edge")  # 480 x 320
        cv2.imwrite(str(root / f"face{k}.png"), img[..., ::-1])
    cv2.imwrite(str(root / "blank.png"), np.full((240, 240, 3), 90, np.uint8))
    (root / "notes.txt").write_text("not an image")
    (root / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is no jpeg")
    return root


def test_fit_writes_every_output(photos, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["-q", "fit", str(photos / "face0.png"), "-o", str(out), "--json", *DETAILED]) == 0
    assert sorted(p.name for p in (out / "face0").iterdir()) == sorted(OUTPUTS + DETAIL_OUTPUTS)
    summary = json.loads(capsys.readouterr().out.strip())
    assert summary["image"] == "face0.png" and summary["output"] == str(out / "face0")
    params = json.loads((out / "face0" / "params.json").read_text())
    assert len(params["params"]["shape"]) == FaceModel.load().dims["shape"]
    assert [s["name"] for s in params["stages"]] == ["fit_landmarks", "fit_photo", "fit_detail", "fit_exp"]
    assert params["detail"]["phases"] == ["fit_detail", "fit_exp"]
    assert params["bundle_sha256"] == summary["bundle_sha256"]
    lms = json.loads((out / "face0" / "landmarks.json").read_text())
    assert np.asarray(lms["mediapipe"]).shape == np.asarray(lms["target"]).shape == np.asarray(lms["fitted"]).shape == (468, 2)
    preview = cv2.imread(str(out / "face0" / "preview.png"))
    assert preview.shape[1] == 2 * preview.shape[0]  # base and detailed rows of four panels
    mtl = (out / "face0" / "mesh.mtl").read_text()
    assert "map_Kd texture.png" in mtl and "mtllib mesh.mtl" in (out / "face0" / "mesh.obj").read_text()[:500]
    # the glTF file, read by an independent reader: the OBJ's mesh in metres, with its texture
    trimesh = pytest.importorskip("trimesh")
    pytest.importorskip("PIL")
    from fv_runtime.meshio import read_obj

    glb = trimesh.load(out / "face0" / "mesh.glb", process=False).geometry["face"]  # then eye_left, eye_right
    obj = read_obj(out / "face0" / "mesh.obj")
    expression = np.zeros_like(obj["vertices"])
    if params["arkit"] is not None:  # the glb's base is the neutral face; its morph targets the ARKit shapes
        m = FaceModel.load()
        exp = np.asarray(params["params"]["exp"], np.float32)
        expression = ((exp * m.bundle.array("exp_std")) @ m.bundle.array("exp_basis").astype(np.float32)).reshape(-1, 3)
        assert len(params["arkit"]) == 52 and all(0 <= w <= 1 for w in params["arkit"].values())
        assert summary["arkit"] == params["arkit"]
    np.testing.assert_allclose(glb.vertices[glb.faces], (obj["vertices"] - expression)[obj["triangles"]] * 0.01,
                               atol=2e-6)
    texture = cv2.imread(str(out / "face0" / "texture.png"))[..., ::-1]
    np.testing.assert_array_equal(np.asarray(glb.visual.material.baseColorTexture.convert("RGB")), texture)
    (detail_glb,) = trimesh.load(out / "face0" / "mesh_detail.glb", process=False).geometry.values()
    detail_obj = read_obj(out / "face0" / "mesh_detail.obj")
    np.testing.assert_allclose(detail_glb.vertices, detail_obj["vertices"] * 0.01, atol=1e-6)  # no seams to split
    assert params["detail"]["meshes"] == ["mesh_detail.obj", "mesh_detail.glb"]


def test_formats_choose_the_mesh_files(photos, tmp_path, caplog):
    for formats, present, absent in (("obj", ["mesh.obj", "mesh.mtl"], ["mesh.glb"]),
                                     ("glb", ["mesh.glb"], ["mesh.obj", "mesh.mtl"])):
        out = tmp_path / formats
        assert main(["-q", "fit", str(photos / "face0.png"), "-o", str(out), "--formats", formats, *FAST]) == 0
        names = {p.name for p in (out / "face0").iterdir()}
        assert set(present) <= names and not set(absent) & names and "texture.png" in names
    assert main(["fit", str(photos / "face0.png"), "-o", str(tmp_path / "bad"), "--formats", "obj,stl", *FAST]) == 1
    assert "--formats" in caplog.text and "stl" in caplog.text
    assert not (tmp_path / "bad").exists()


def test_no_refine_fits_mediapipes_landmarks(photos, tmp_path):
    from fv_runtime.bundle import load_bundle
    from fv_runtime.contract import Names

    has_refiner = Names.LANDMARK_REFINER in load_bundle(None).manifest.graphs
    results = {}
    for flag in ([], ["--no-refine"]):
        out = tmp_path / ("plain" if flag else "default")
        assert main(["-q", "fit", str(photos / "face0.png"), "-o", str(out), *FAST, *flag]) == 0
        params = json.loads((out / "face0" / "params.json").read_text())
        results[bool(flag)] = params, json.loads((out / "face0" / "landmarks.json").read_text())
    assert results[True][0]["config"]["refine_landmarks"] is False
    assert results[False][0]["config"]["refine_landmarks"] is has_refiner
    plain, default = results[True][1], results[False][1]
    assert plain["refined"] is None and plain["target"] == plain["mediapipe"]
    assert default["mediapipe"] == plain["mediapipe"]  # MediaPipe's points are the same either way
    moved = np.abs(np.subtract(default["target"], plain["target"])).max()
    assert (moved > 0.01 and default["refined"] == default["target"]) if has_refiner else moved == 0


def test_a_folder_with_bad_files_fits_the_good_ones_and_fails(photos, tmp_path, caplog):
    out = tmp_path / "out"
    assert main(["fit", str(photos), "-o", str(out), *FAST]) == 1
    assert sorted(p.name for p in out.iterdir()) == ["face0", "face1"]  # nothing for the failures
    text = caplog.text
    assert "blank.png: no face found" in text and "broken.jpg" in text and "not an image" in text
    assert "2 of 4 image(s) failed" in text  # notes.txt is not an image suffix: not listed


def test_all_faces_layout(photos, tmp_path):
    out = tmp_path / "out"
    assert main(["-q", "fit", str(photos / "face1.png"), "-o", str(out), "--all-faces", *FAST]) == 0
    assert [p.name for p in (out / "face1").iterdir()] == ["face1"]
    assert sorted(p.name for p in (out / "face1" / "face1").iterdir()) == OUTPUTS


@pytest.mark.parametrize("args, message", [
    (["fit", "missing.jpg"], "missing.jpg does not exist"),
    (["fit", "x.jpg", "--render-size", "4"], "render-size must be an integer"),
    (["fit", "x.jpg", "--bundle", "/nonexistent"], "bundle directory /nonexistent does not exist"),
])
def test_user_errors_exit_1_without_traceback(args, message, tmp_path):
    cv2.imwrite(str(tmp_path / "x.jpg"), np.full((64, 64, 3), 100, np.uint8))
    proc = subprocess.run([sys.executable, "-m", "fv_runtime", *args, "-o", str(tmp_path / "o")],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 1, proc.stderr
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists()


def test_json_reports_failures_too(photos, tmp_path, capsys):
    assert main(["-q", "fit", str(photos / "blank.png"), str(photos / "face0.png"), "-o", str(tmp_path), "--json",
                 *FAST]) == 1
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert lines[0]["image"].endswith("blank.png") and "no face found" in lines[0]["error"]
    assert lines[1]["image"] == "face0.png" and "error" not in lines[1]


def test_failed_image_keeps_an_earlier_output(photos, tmp_path):
    out = tmp_path / "out"
    (out / "blank").mkdir(parents=True)
    (out / "blank" / "keep.txt").write_text("earlier result")
    assert main(["fit", str(photos / "blank.png"), "-o", str(out), *FAST]) == 1
    assert (out / "blank" / "keep.txt").read_text() == "earlier result"


def _errors(caplog, name):
    return [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR and name in r.getMessage()]


def test_a_photo_whose_outputs_or_fit_fail_does_not_stop_the_others(photos, tmp_path, monkeypatch, caplog, capsys):
    """a: the disk fills up while its outputs are written; b: its fit raises something unforeseen;
    c is fitted and written completely, and nothing of a or b is left."""
    inputs = tmp_path / "in"
    inputs.mkdir()
    for name in "abc":
        shutil.copy(photos / "face0.png", inputs / f"{name}.png")
    real_write, real_fit = fit_outputs.write_fit_outputs, Fitter.fit_image

    def write(out_dir, *args, **kwargs):
        if Path(out_dir).name == "a":
            with staged_directory(out_dir) as stage:
                (stage / "mesh.obj").write_text("half a mesh")
                raise OSError(errno.ENOSPC, "No space left on device", str(stage / "texture.png"))
        return real_write(out_dir, *args, **kwargs)

    def fit_image(self, image, *args, **kwargs):
        if image.name == "b.png":
            raise RuntimeError("an unforeseen failure")
        return real_fit(self, image, *args, **kwargs)

    monkeypatch.setattr(fit_outputs, "write_fit_outputs", write)
    monkeypatch.setattr(Fitter, "fit_image", fit_image)
    out = tmp_path / "out"
    paths = [str(inputs / f"{n}.png") for n in "abc"]
    assert main(["-q", "fit", *paths, "-o", str(out), "--json", *FAST]) == 1

    assert os.listdir(out) == ["c"]  # no folder, partial or hidden, for a and b
    assert sorted(p.name for p in (out / "c").iterdir()) == OUTPUTS
    params = json.loads((out / "c" / "params.json").read_text())
    assert len(params["params"]["shape"]) == FaceModel.load().dims["shape"]
    assert cv2.imread(str(out / "c" / "texture.png")).shape == (128, 128, 3)

    [a_error], [b_error] = _errors(caplog, "a.png"), _errors(caplog, "b.png")
    assert "No space left on device" in a_error and "OSError" not in a_error
    assert "RuntimeError: an unforeseen failure" in b_error
    assert _errors(caplog, "c.png") == [] and "Traceback" not in caplog.text
    assert "2 of 3 image(s) failed" in caplog.text

    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [line["image"] for line in lines] == [paths[0], paths[1], "c.png"]
    assert "No space left on device" in lines[0]["error"] and lines[1]["error"] == "RuntimeError: an unforeseen failure"
    assert lines[2]["output"] == str(out / "c") and "error" not in lines[2]


@pytest.mark.parametrize("verbose", [False, True])
def test_an_unforeseen_failure_logs_its_traceback_only_with_v(photos, tmp_path, monkeypatch, caplog, verbose):
    def fit_image(self, image, *args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(Fitter, "fit_image", fit_image)
    out = tmp_path / "out"
    assert main([*(["-v"] if verbose else []), "fit", str(photos / "face0.png"), "-o", str(out), *FAST]) == 1
    [error] = _errors(caplog, "face0.png")
    assert "RuntimeError: boom" in error and ("(-v logs the traceback)" in error) is not verbose
    traced = [r for r in caplog.records if r.exc_info]
    assert len(traced) == (1 if verbose else 0)
    assert ("Traceback" in caplog.text) is verbose
    assert not out.exists()


@pytest.mark.parametrize("exc", [KeyboardInterrupt(), BundleError("bundle X has no face detection graphs")])
def test_an_interrupt_or_a_bundle_error_stops_the_whole_run(photos, tmp_path, monkeypatch, caplog, exc):
    fitted = []

    def fit_image(self, image, *args, **kwargs):
        fitted.append(image.name)
        raise exc

    monkeypatch.setattr(Fitter, "fit_image", fit_image)
    out = tmp_path / "out"
    argv = ["-q", "fit", str(photos / "face0.png"), str(photos / "face1.png"), "-o", str(out), *FAST]
    if isinstance(exc, KeyboardInterrupt):  # Ctrl-C: status 130 and a message, no traceback
        assert main(argv) == 130
        assert _errors(caplog, "") == ["fv-runtime fit: interrupted; the unfinished output was discarded"]
    else:
        assert main(argv) == 1
        assert _errors(caplog, "") == ["fv-runtime fit: error: bundle X has no face detection graphs"]
    assert fitted == ["face0.png"] and not out.exists()
