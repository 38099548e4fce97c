"""The runtime imports neither torch, onnx nor ray, and its CLI works with them blocked."""

import subprocess
import sys

# ray too: only ``fit --ray`` imports it (fv_runtime.batch)
BLOCK = ("import sys; sys.modules['torch'] = None; sys.modules['onnx'] = None; sys.modules['onnxscript'] = None; "
         "sys.modules['ray'] = None\n")


def run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCK + code], capture_output=True, text=True)


def test_import_and_help_without_torch():
    r = run("import fv_runtime, fv_runtime.cli\n"
            "try:\n    fv_runtime.cli.main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n")
    assert r.returncode == 0, r.stderr
    assert "usage: fv-runtime" in r.stdout


def test_info_and_sample_without_torch(tiny_bundle_dir, tmp_path):
    code = (
        "from fv_runtime.cli import main\n"
        f"assert main(['info', '--bundle', {str(tiny_bundle_dir)!r}]) == 0\n"
        f"assert main(['sample', '--bundle', {str(tiny_bundle_dir)!r}, '-o', {str(tmp_path)!r}]) == 0\n"
        "assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
    )
    r = run(code)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "face_000.obj").is_file()


def test_no_runtime_module_imports_torch_or_onnx():
    r = run("import pkgutil, importlib, fv_runtime\n"
            "for m in pkgutil.walk_packages(fv_runtime.__path__, 'fv_runtime.'):\n"
            "    if m.name != 'fv_runtime.__main__':\n"
            "        importlib.import_module(m.name)\n")
    assert r.returncode == 0, r.stderr


def test_fit_without_torch(tmp_path):
    example = __import__("pathlib").Path(__file__).resolve().parents[2] / "examples" / "face.jpg"
    code = (
        "from fv_runtime.cli import main\n"
        f"assert main(['-q', 'fit', {str(example)!r}, '-o', {str(tmp_path)!r}, '--landmark-iterations', '10',"
        " '--photo-iterations', '2', '--detail-iterations', '2', '--exp-iterations', '2', '--texture-size', '64'])"
        " == 0\n"  # every phase runs, a few steps each
        "assert not [m for m in ('torch', 'onnx') if sys.modules.get(m) is not None]\n"
    )
    r = run(code)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "face" / "preview.png").is_file()
