#!/usr/bin/env bash
# Set up, then lint (ruff), type-check (mypy), build the docs site (Sphinx) and run the whole test suite
# (pass -m "not slow" to skip the learning runs).
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh || exit 1
.venv/bin/ruff check sb3_ersac tests examples benchmarks setup.py _sb3_ersac_zoo_hook.py docs/conf.py || exit 1
.venv/bin/mypy || exit 1  # sb3_ersac/, configured in pyproject.toml
# the docs site, warnings as errors (-E: every page re-read, so no warning hides in a cached page)
.venv/bin/python -m sphinx -E -W --keep-going -q -b html docs docs/_build/html || exit 1
# two test processes (pytest-xdist), one torch thread each (tests/conftest.py): the suite is sized for 2 cores
.venv/bin/python -m pytest -n 2 "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests"
fi
exit "$rc"
