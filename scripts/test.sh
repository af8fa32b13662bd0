#!/usr/bin/env bash
# Install everything for the tests, then lint, type-check and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --test
echo "== ruff"; .venv/bin/ruff check . && .venv/bin/ruff format --check -q .
echo "== mypy"; .venv/bin/mypy
echo "== docs"; NO_MKDOCS_2_WARNING=1 .venv/bin/mkdocs build --strict -q -d "$(mktemp -d)"
echo "== pytest"; .venv/bin/python -m pytest -q "$@"
