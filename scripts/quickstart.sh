#!/usr/bin/env bash
# Quickstart: a virtual environment with the runtime's dependencies only (no torch, no onnx),
# then the main job on the embedded default model. Outputs go to out/samples.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/venv.sh
make_venv .venv-runtime
.venv-runtime/bin/pip install -q .
.venv-runtime/bin/fv-runtime info
.venv-runtime/bin/fv-runtime sample -n 4 --seed 0 -o out/samples
echo "wrote $(ls out/samples/*.obj | wc -l) faces to out/samples (open the .obj files in Blender or MeshLab)"
