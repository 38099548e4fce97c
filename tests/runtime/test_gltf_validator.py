"""The Khronos glTF validator (npm ``gltf-validator``, run by node) finds no error and no warning in
the ``mesh.glb`` and ``mesh_detail.glb`` that ``fv-runtime fit`` writes. ``scripts/test.sh``
installs it into ``.venv/npm`` where npm is available; elsewhere ``FV_GLTF_VALIDATOR`` may name the
folder holding ``node_modules/gltf-validator``; without either the test is skipped."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from fv_runtime.cli import main

REPO = Path(__file__).resolve().parents[2]
VALIDATE = """
const fs = require('fs');
const validator = require('gltf-validator');
Promise.all(process.argv.slice(1).map(p => validator.validateBytes(new Uint8Array(fs.readFileSync(p)))))
  .then(reports => console.log(JSON.stringify(reports.map(r => r.issues))))
  .catch(e => { console.error(String(e)); process.exit(2); });
"""


def validator_root() -> Path | None:
    for root in (os.environ.get("FV_GLTF_VALIDATOR"), REPO / ".venv" / "npm"):
        if root and (Path(root) / "node_modules" / "gltf-validator").is_dir():
            return Path(root)
    return None


def test_fit_writes_glb_files_the_khronos_validator_accepts(tmp_path):
    root, node = validator_root(), shutil.which("node")
    if root is None or node is None:
        pytest.skip("the Khronos glTF validator (npm gltf-validator) or node is not installed")
    options = ["--landmark-iterations", "5", "--photo-iterations", "2", "--detail-iterations", "2",
               "--exp-iterations", "2", "--formats", "glb"]
    assert main(["fit", str(REPO / "examples" / "face.jpg"), "-o", str(tmp_path), *options]) == 0
    files = [tmp_path / "face" / "mesh.glb", tmp_path / "face" / "mesh_detail.glb"]
    done = subprocess.run([node, "-e", VALIDATE, *map(str, files)], cwd=root, capture_output=True, text=True,
                          timeout=120, env={**os.environ, "NODE_PATH": str(root / "node_modules")})
    assert done.returncode == 0, done.stderr
    for path, issues in zip(files, json.loads(done.stdout)):
        assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, (path.name, issues["messages"][:10])
