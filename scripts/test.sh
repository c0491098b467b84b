#!/usr/bin/env bash
# Set up, then lint and check the formatting (ruff), type-check (mypy), build the docs site (Sphinx)
# and run the whole test suite.
# Extra arguments go to pytest (-m "not slow" skips the learning runs).
#   --latest (first argument)   the same checks in .venv-latest, against the newest versions pyproject.toml's
#                               ranges allow instead of the lock: finds drift before users do
set -uo pipefail
cd "$(dirname "$0")/.."
VENV=.venv
setup_args=()
if [ "${1:-}" = "--latest" ]; then
  shift
  VENV=.venv-latest
  setup_args=(--latest)
fi
export VENV
bash scripts/setup.sh "${setup_args[@]}" || exit 1
lint_paths=(sb3_ersac tests examples benchmarks setup.py _sb3_ersac_zoo_hook.py docs/conf.py)
"$VENV/bin/ruff" check "${lint_paths[@]}" || exit 1
"$VENV/bin/ruff" format --check "${lint_paths[@]}" || exit 1
"$VENV/bin/mypy" || exit 1  # sb3_ersac/, configured in pyproject.toml
# the docs site, warnings as errors (-E: every page re-read, so no warning hides in a cached page)
"$VENV/bin/python" -m sphinx -E -W --keep-going -q -b html docs docs/_build/html || exit 1
# two test processes (pytest-xdist), one torch thread each (tests/conftest.py): the suite is sized for 2 cores
"$VENV/bin/python" -m pytest -n 2 "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests"
fi
exit "$rc"
