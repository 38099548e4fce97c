"""The fv-runtime command line: info, sample, and clear errors without tracebacks."""

import json
import subprocess
import sys

import numpy as np
import pytest

from fv_runtime import FaceModel
from fv_runtime.cli import main
from fv_runtime.meshio import read_obj


def test_info_text_and_json(tiny_bundle_dir, capsys):
    assert main(["info", "--bundle", str(tiny_bundle_dir)]) == 0
    out = capsys.readouterr().out
    assert "n_shape 6" in out and "base_forward" in out and "LICENSE.test.txt" in out
    assert main(["info", "--bundle", str(tiny_bundle_dir), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["dims"]["n_tex"] == 5
    assert info["graphs"]["base_forward"]["role"] == "forward"
    assert info["total_bytes"] > sum(a["bytes"] for a in info["arrays"].values())


def test_sample_writes_objs_that_match_the_model(tiny_bundle_dir, tmp_path):
    out = tmp_path / "out"
    assert main(["sample", "--bundle", str(tiny_bundle_dir), "-n", "3", "--seed", "5", "-o", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "face_000.json", "face_000.obj", "face_001.json", "face_001.obj", "face_002.json", "face_002.obj", "sample.json"]
    model = FaceModel.load(tiny_bundle_dir)
    coeffs = json.loads((out / "face_001.json").read_text())
    face = model.evaluate(**{k: np.array(v) for k, v in coeffs.items()})
    mesh = read_obj(out / "face_001.obj")
    np.testing.assert_allclose(mesh["vertices"], face.vertices, atol=1e-5)
    np.testing.assert_allclose(mesh["colours"], np.clip(face.colours, 0, 1), atol=1e-5)
    np.testing.assert_array_equal(mesh["triangles"], model.triangles)
    summary = json.loads((out / "sample.json").read_text())
    assert summary["config"]["seed"] == 5 and summary["bundle_sha256"] == model.bundle.sha256
    # the same seed gives the same faces; face i does not depend on the count
    again = tmp_path / "again"
    assert main(["sample", "--bundle", str(tiny_bundle_dir), "-n", "2", "--seed", "5", "-o", str(again)]) == 0
    assert (again / "face_001.obj").read_text() == (out / "face_001.obj").read_text()


def test_neutral_samples_have_zero_expression(tiny_bundle_dir, tmp_path):
    assert main(["sample", "--bundle", str(tiny_bundle_dir), "--neutral", "-o", str(tmp_path)]) == 0
    assert not any(json.loads((tmp_path / "face_000.json").read_text())["exp"])


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "fv_runtime", *args], capture_output=True, text=True)


@pytest.mark.parametrize(
    "args, message",
    [
        (["info", "--bundle", "/nonexistent/bundle"], "bundle directory /nonexistent/bundle does not exist"),
        (["sample", "-n", "0", "-o", "OUT"], "count must be between 1 and 10000"),
        (["sample", "--scale", "nan", "-o", "OUT"], "scale must be a number"),
        (["sample", "--seed", "-3", "-o", "OUT"], "seed must be a non-negative integer"),
    ],
)
def test_user_errors_exit_1_with_a_message_and_no_traceback(args, message, tmp_path):
    args = [str(tmp_path / "o") if a == "OUT" else a for a in args]
    r = run_cli(*args)
    assert r.returncode == 1
    assert message in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_output_path_that_is_a_file(tiny_bundle_dir, tmp_path):
    (tmp_path / "file").write_text("x")
    r = run_cli("sample", "--bundle", str(tiny_bundle_dir), "-o", str(tmp_path / "file"))
    assert r.returncode == 1 and "error" in r.stderr and "Traceback" not in r.stderr


def test_damaged_bundle_is_reported(bundle_copy):
    (bundle_copy / "arrays" / "uv.npy").unlink()
    r = run_cli("info", "--bundle", str(bundle_copy))
    assert r.returncode == 1 and "lacks file(s) its manifest lists: arrays/uv.npy" in r.stderr


def test_usage_error_exits_2():
    r = run_cli("sample")
    assert r.returncode == 2 and "-o/--out" in r.stderr


def test_info_into_a_closed_pipe_is_not_an_error():
    proc = subprocess.run(f"set -o pipefail; {sys.executable} -m fv_runtime info | true", shell=True,
                          capture_output=True, text=True, executable="/bin/bash")
    assert proc.returncode == 0, proc.stderr
    assert "Broken pipe" not in proc.stderr and "Traceback" not in proc.stderr
