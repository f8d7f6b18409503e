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
# nuScenes frame source and NDS (optional at run time; the tests use them). BEVSPLIT_NO_NUSCENES=1 skips.
if [ -z "${BEVSPLIT_NO_NUSCENES:-}" ]; then
  .venv/bin/python -c "import nuscenes" 2>/dev/null || bash scripts/install-nuscenes.sh .venv >/dev/null
fi
