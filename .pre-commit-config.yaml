# `pre-commit install` once in a checkout (pre-commit comes with the test extra); then each commit
# runs what `make lint` runs. The hooks are the project's own tools in .venv (no download).
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff
        entry: .venv/bin/ruff check
        language: system
        types: [python]
        files: ^(evsim|mechanisms|studies|tests|benchmarks)/
      - id: mypy
        name: mypy
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
