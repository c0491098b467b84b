# The checks of scripts/test.sh, before each commit: `.venv/bin/pre-commit install` once (after scripts/setup.sh),
# or `.venv/bin/pre-commit run --all-files`. Local hooks: they use the project's .venv, so the versions are
# the ones the tests run with.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check
        language: system
        types: [python]
      - id: mypy
        name: mypy (sb3_ersac, as configured in pyproject.toml)
        entry: .venv/bin/mypy
        language: system
        pass_filenames: false
        files: ^(sb3_ersac/.*\.py|pyproject\.toml)$
