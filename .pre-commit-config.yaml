# pre-commit install   (then every `git commit` runs these on the changed files)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.14.10  # any ruff-pre-commit tag; the project pins ruff through the `test` extra
    hooks:
      - id: ruff-check
      - id: ruff-format
  - repo: local
    hooks:
      - id: mypy
        name: mypy (strict, the project's config)
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
