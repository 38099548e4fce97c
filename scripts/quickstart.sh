#!/usr/bin/env bash
# Quickstart: a virtual environment with the runtime's dependencies only (no torch, no onnx),
# the EGL libraries for offscreen rendering, then the main job on the embedded default model:
# fit the example photo. Outputs go to out/fit/face/ (mesh.obj + mesh.mtl + texture.png, mesh.glb,
# params.json, landmarks.json, preview.png) and out/samples.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/venv.sh
make_venv .venv-runtime
install_egl
.venv-runtime/bin/pip install -q .
.venv-runtime/bin/fv-runtime info
.venv-runtime/bin/fv-runtime fit examples/face.jpg -o out/fit
.venv-runtime/bin/fv-runtime sample -n 4 --seed 0 -o out/samples
echo "fitted examples/face.jpg -> out/fit/face/ (open mesh.obj or mesh.glb in Blender or MeshLab; see preview.png)"
