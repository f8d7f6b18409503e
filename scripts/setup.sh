#!/usr/bin/env bash
# Create (or update) the project's virtual environment in .venv and install bevsplit into it.
# torch is pinned to 2.13.0, the CPU build; see README "Set-up".
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q -e ".[dev]" 2>&1 | { grep -vE "^WARNING: Location .* is ignored" || true; }
