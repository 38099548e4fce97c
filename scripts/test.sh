#!/usr/bin/env bash
# Set up everything the tests need (torch CPU, onnx, the exporter, pytest) and run the suite.
# Extra arguments go to pytest. The suite runs in two processes (pytest-xdist; tests/conftest.py
# says which tests share one): FV_TEST_WORKERS=N for another count, 0 to run it in this process
# (for --pdb, for example).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/venv.sh
make_venv .venv
install_egl
install_gltf_validator .venv/npm
.venv/bin/pip install -q -e ".[test,ray]"
exec .venv/bin/python -m pytest -q -n "${FV_TEST_WORKERS:-2}" --dist loadgroup "$@"
