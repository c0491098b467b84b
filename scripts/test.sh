#!/usr/bin/env bash
# Set up, then lint (ruff), type-check (mypy) and run the whole test suite (pass -m "not slow" to skip the
# learning runs).
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh || exit 1
.venv/bin/ruff check sb3_ersac tests examples benchmarks setup.py _sb3_ersac_zoo_hook.py || exit 1
.venv/bin/mypy || exit 1  # sb3_ersac/, configured in pyproject.toml
.venv/bin/python -m pytest "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests"
fi
exit "$rc"
