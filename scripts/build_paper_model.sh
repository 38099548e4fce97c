#!/usr/bin/env bash
# The paper's way to the base model (issue 4): synthesize the hybrid dataset, register it,
# build the paper's base model and its "w/o coarse" ablation, and fit both to the detailed test
# scans. Every step is resumable: rerun the script after an interruption and it goes on where it
# stopped. Needs the training extras (`pip install -e .[train]`) and ../shared/data.
#
#   DATA=data N_COARSE=2000 N_DETAILED_REG=2310 WORKERS=2 scripts/build_paper_model.sh
#
# N_DETAILED_REG: how many detailed scans to register (names sort identity-major, so 2310 =
# the 110 train identities x 21 expressions; the test scans are fitted, not registered).
set -euo pipefail
cd "$(dirname "$0")/.."
PRIOR=${PRIOR:-../shared/data/ict-facekit-light}
DATA=${DATA:-data}
N_COARSE=${N_COARSE:-2000}
N_DETAILED_REG=${N_DETAILED_REG:-2310}
WORKERS=${WORKERS:-2}
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1  # small solves; processes, not threads
mkdir -p "$DATA" build
fv-train synth coarse -o "$DATA/coarse" --prior "$PRIOR" --n "$N_COARSE"
fv-train synth detailed -o "$DATA/detailed" --prior "$PRIOR"
fv-train register "$DATA/coarse" -o "$DATA/reg_coarse" --workers "$WORKERS"
fv-train register "$DATA/detailed" -o "$DATA/reg_detailed" --workers "$WORKERS" --limit "$N_DETAILED_REG"
fv-train base --prior "$PRIOR" --from-registered "$DATA/reg_coarse" "$DATA/reg_detailed" -o build/base_paper.npz
fv-train base --prior "$PRIOR" --from-registered "$DATA/reg_coarse" "$DATA/reg_detailed" --ablation \
    -o build/base_paper_wo_coarse.npz
python benchmarks/scan_fit.py --detailed "$DATA/detailed" --ict "$PRIOR" --jobs "$WORKERS" \
    --model "ours=build/base_paper.npz" --model "ours w/o coarse=build/base_paper_wo_coarse.npz" \
    ${DEFAULT_MODEL:+--model "first default=$DEFAULT_MODEL"} --out build/scan_fit.json
