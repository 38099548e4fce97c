"""``fv-runtime`` on a sample of the fuzz tests' bad inputs (damaged photos, damaged bundles):
it exits 1 with a message naming the problem, logs no traceback and writes no output.

In-process through :func:`fv_runtime.cli.main` (no traceback means: ``main`` returned, and no
log record carries an exception), and once as a real process (no ``Traceback`` on stderr).
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from image_seeds import seed_files
from fv_runtime.cli import main
from fv_runtime.contract import MANIFEST_NAME

PHOTO = Path(__file__).parents[2] / "examples" / "face.jpg"
FAST = ["--stages", "base", "--landmark-iterations", "5", "--photo-iterations", "0", "--texture-size", "64",
        "--impl", "numpy"]


def _no_traceback(caplog) -> None:
    assert [r.getMessage() for r in caplog.records if r.exc_info] == []
    assert "Traceback" not in caplog.text


@pytest.fixture(scope="module")
def bad_photos(tmp_path_factory) -> dict[str, str]:
    """Damaged photos -> a part of the message each must get."""
    root = tmp_path_factory.mktemp("bad_photos")
    seeds = {name: data for name, data, _ in seed_files()}
    files = {
        "truncated.jpg": (seeds["colour.jpg"][:300], "is not an image OpenCV can read"),
        "flipped.png": (seeds["colour.png"][:12] + b"JHDR" + seeds["colour.png"][16:], "is not an image OpenCV can read"),
        "one_pixel.png": (seeds["one_pixel.png"], "image too small, 1 x 1 pixels"),
        "bomb.tif": (seeds["bomb.tif"], "huge image, 30000 x 30000"),
        "empty.webp": (b"", "the file is empty"),
        "png_named.jpg": (seeds["colour.png"], "no face"),  # read by its content: random pixels, no face
    }
    out = {}
    for name, (data, message) in files.items():
        (root / name).write_bytes(data)
        out[str(root / name)] = message
    return out


def test_fit_of_damaged_photos(bad_photos, tmp_path, caplog):
    caplog.set_level("INFO", logger="fv_runtime")
    out = tmp_path / "out"
    assert main(["fit", *bad_photos, "-o", str(out), *FAST]) == 1
    for path, message in bad_photos.items():
        [line] = [r.getMessage() for r in caplog.records if r.levelname == "ERROR" and path in r.getMessage()]
        assert line.startswith(f"fv-runtime fit: {path}") and message.lower() in line.lower(), line
        assert line.count(path) == 1, line  # named once
    assert f"{len(bad_photos)} of {len(bad_photos)} image(s) failed" in caplog.text
    _no_traceback(caplog)
    assert not out.exists() or os.listdir(out) == []


def _resha(root: Path, name: str) -> None:
    m = json.loads((root / MANIFEST_NAME).read_text())
    m["files"][name] = hashlib.sha256((root / name).read_bytes()).hexdigest()
    (root / MANIFEST_NAME).write_text(json.dumps(m))


def _not_json(root):
    (root / MANIFEST_NAME).write_text("{ not json")


def _symlink_loop(root):
    (root / "arrays" / "uv.npy").unlink()
    os.symlink("uv.npy", root / "arrays" / "uv.npy")


def _escaping_name(root):
    m = json.loads((root / MANIFEST_NAME).read_text())
    m["arrays"]["uv"]["file"] = "../uv.npy"
    (root / MANIFEST_NAME).write_text(json.dumps(m))


def _truncated_onnx(root):
    path = root / "base_forward.onnx"
    path.write_bytes(path.read_bytes()[:200])
    _resha(root, "base_forward.onnx")


def _wrong_dtype(root):
    import numpy as np

    np.save(root / "arrays" / "uv.npy", np.zeros((40, 2), np.float64))
    _resha(root, "arrays/uv.npy")


def _unknown_role(root):
    m = json.loads((root / MANIFEST_NAME).read_text())
    m["graphs"]["base_forward"]["role"] = "train"
    (root / MANIFEST_NAME).write_text(json.dumps(m))


DAMAGES = {
    "not JSON": (_not_json, "manifest.json is not valid JSON"),
    "symlink loop": (_symlink_loop, "is a symbolic link in a loop"),
    "escaping name": (_escaping_name, "escapes the bundle directory"),
    "truncated ONNX": (_truncated_onnx, "graph base_forward (base_forward.onnx) cannot be loaded"),
    "wrong dtype": (_wrong_dtype, "holds float64[40, 2], the manifest says float32[40, 2]"),
    "unknown role": (_unknown_role, "role 'train' is not one of"),
}


@pytest.mark.parametrize("damage", DAMAGES)
@pytest.mark.parametrize("command", ["info", "fit"])
def test_damaged_bundle(bundle_copy, tmp_path, caplog, damage, command):
    make, message = DAMAGES[damage]
    make(bundle_copy)
    out = tmp_path / "out"
    args = ["info", "--bundle", str(bundle_copy)] if command == "info" else \
        ["fit", str(PHOTO), "--bundle", str(bundle_copy), "-o", str(out), *FAST]
    if command == "fit" and damage == "truncated ONNX":
        pytest.skip("fit refuses the tiny bundle (no detector) before it loads base_forward; info loads it")
    assert main(args) == 1
    [line] = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert line.startswith(f"fv-runtime {command}: error: ") and message in line, line
    _no_traceback(caplog)
    assert not out.exists()


def test_a_real_process_prints_no_traceback(bundle_copy, bad_photos, tmp_path):
    _symlink_loop(bundle_copy)
    for args in (["info", "--bundle", str(bundle_copy)], ["fit", next(iter(bad_photos)), "-o", str(tmp_path / "o")]):
        r = subprocess.run([sys.executable, "-m", "fv_runtime", *args], capture_output=True, text=True, timeout=120)
        assert r.returncode == 1 and f"fv-runtime {args[0]}: " in r.stderr and "Traceback" not in r.stderr, r.stderr
