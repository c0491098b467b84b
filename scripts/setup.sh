#!/usr/bin/env bash
# Creates .venv (if missing) and installs sb3-ersac with its test and rl-zoo3 extras.
# Installs torch==2.13.0 first where no torch is present: a bare "torch" would pull a
# multi-GB CUDA build, while 2.13.0 (CPU) is what this project is tested with.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  .venv/bin/python -m pip install -q torch==2.13.0
fi
.venv/bin/python -m pip install -q -e ".[dev]"
