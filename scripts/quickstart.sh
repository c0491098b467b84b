#!/usr/bin/env bash
# Set up, then train ERSAC on InvertedPendulum-v5 and print its evaluation reward.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/python examples/train_ersac.py "$@"
