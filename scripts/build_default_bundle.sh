#!/usr/bin/env bash
# Rebuild the embedded default bundle from the ICT prior and the MediaPipe models in
# ../shared/data (needs the training extras: `pip install -e .[train]`). Same seed and
# versions -> same sha256s for the base bundle; the landmark refiner (its two steps, about an
# hour on 2 cores; its synthetic data resumes) and the detail model (the last four steps, about
# three hours on 2 cores; each run resumes when rerun) are seeded but their weights are not
# checked for bit-exactness across machines. The shipped generators are G_detail at step 2,250
# and G_exp at step 1,000 of these runs (docs/detail_model.md): DETAIL_STEPS and EXP_STEPS.
set -euo pipefail
cd "$(dirname "$0")/.."
PRIOR=${PRIOR:-../shared/data/ict-facekit-light}
MEDIAPIPE=${MEDIAPIPE:-../shared/data/mediapipe}
SEED=${SEED:-0}
mkdir -p build
fv-train base --prior "$PRIOR" --seed "$SEED" -o build/base_model.npz
fv-train embed build/base_model.npz --mediapipe "$MEDIAPIPE"
BUNDLE=runtime/fv_runtime/data/default_bundle
fv-export base build/base_model.npz -o "$BUNDLE" --seed "$SEED" --mediapipe "$MEDIAPIPE"
fv-export arkit --bundle "$BUNDLE" --prior "$PRIOR"
fv-export iris --bundle "$BUNDLE" --mediapipe "$MEDIAPIPE"
fv-export eyes --bundle "$BUNDLE" --prior "$PRIOR"
fv-train refiner -o build/refiner --prior "$PRIOR" --bundle "$BUNDLE" ${REFINER_OPTIONS:-}
fv-export refiner build/refiner/refiner.pt --bundle "$BUNDLE"
fv-train detail-data -o build/detail_data --prior "$PRIOR" --bundle "$BUNDLE" --resolution 128 --seed "$SEED"
fv-train detail build/detail_data -o build/detail_run --config cpu --iterations "${DETAIL_STEPS:-2250}" --seed "$SEED"
fv-train exp build/detail_data -o build/exp_run --config cpu --iterations "${EXP_STEPS:-1000}" --seed "$SEED"
fv-export detail --bundle "$BUNDLE" --detail build/detail_run/generator.pt --exp build/exp_run/generator.pt
fv-runtime info
