#!/usr/bin/env bash
# The static checks CI runs before the tests, on sb3_incrl/ and envs/ (settings in pyproject.toml):
# ruff's lint and its format check, then mypy (through scripts/typecheck.py, which lays envs/ out
# as sb3_incrl.envs). Needs the dev extra. Usage: bash scripts/check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/ruff check sb3_incrl envs
.venv/bin/ruff format --check sb3_incrl envs
.venv/bin/python scripts/typecheck.py
