#!/usr/bin/env bash
# Rebuild the embedded default bundle from the ICT prior and the MediaPipe models in
# ../shared/data (needs the training extras: `pip install -e .[train]`). Same seed and
# versions -> same sha256s.
set -euo pipefail
cd "$(dirname "$0")/.."
PRIOR=${PRIOR:-../shared/data/ict-facekit-light}
MEDIAPIPE=${MEDIAPIPE:-../shared/data/mediapipe}
SEED=${SEED:-0}
mkdir -p build
fv-train base --prior "$PRIOR" --seed "$SEED" -o build/base_model.npz
fv-train embed build/base_model.npz --mediapipe "$MEDIAPIPE"
fv-export base build/base_model.npz -o runtime/fv_runtime/data/default_bundle --seed "$SEED" --mediapipe "$MEDIAPIPE"
fv-runtime info
