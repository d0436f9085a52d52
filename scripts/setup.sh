#!/usr/bin/env bash
# Create .venv in the repository and install the project into it (editable).
# Usage: bash scripts/setup.sh [EXTRAS]   e.g. `bash scripts/setup.sh dev` for the test suite.
# torch==2.13.0 is installed first: a CPU build that lies on this machine's disk; the project's
# own range (torch>=2.3) is then already met, so pip does not fetch a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
extras=${1:-}
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q torch==2.13.0
if [ -n "$extras" ]; then
  .venv/bin/python -m pip install -q -e ".[$extras]"
else
  .venv/bin/python -m pip install -q -e .
fi
