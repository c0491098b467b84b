#!/usr/bin/env bash
# Creates a venv (.venv, or $VENV) and installs sb3-ersac with its [dev] extra from the pinned environment,
# requirements/dev.txt (refresh it with `bash scripts/lock.sh`).
#   --latest   ignore the lock: the newest versions pyproject.toml's ranges allow (scripts/test.sh --latest)
# Installs torch==2.13.0 first where no torch is present: a bare "torch" would pull a multi-GB CUDA build,
# while 2.13.0 (CPU) is what this project is tested with.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}
if [ ! -x "$VENV/bin/python" ]; then
  "$PYTHON" -m venv "$VENV"
fi
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  "$VENV/bin/python" -m pip install -q torch==2.13.0
fi
if [ "${1:-}" = "--latest" ]; then
  "$VENV/bin/python" -m pip install -q --upgrade pip
  # torch stays the one installed above: an eager upgrade would replace it with the newest (CUDA) build
  torch_pin=$(mktemp)
  "$VENV/bin/python" -c "import torch; print('torch==' + torch.__version__.split('+')[0])" > "$torch_pin"
  "$VENV/bin/python" -m pip install -q --upgrade --upgrade-strategy eager -c "$torch_pin" -e ".[dev]"
  rm -f "$torch_pin"
else
  "$VENV/bin/python" -m pip install -q -r requirements/dev.txt
  "$VENV/bin/python" -m pip install -q --no-deps -e .
  "$VENV/bin/python" -m pip check
fi
# numba compiles the retrieval kernels once into its disk cache (__pycache__), not in every test or training process
"$VENV/bin/python" -m sb3_ersac.common.warm
