#!/usr/bin/env bash
# Create (or update) the project's virtual environment in .venv and install bevsplit into it.
# torch is pinned to 2.13.0, the CPU build; see README "Set-up". Then ZeroMQ with the draft API
# (the nodes' default data plane, zmq+udp://): scripts/build-zmq-draft.sh builds libzmq and pyzmq,
# or reuses the build cached under /opt/zmq-draft. If it cannot be built here, one line says so
# and the nodes fall back to plain udp:// (saying so at start). BEVSPLIT_NO_ZMQ_DRAFT=1 skips it.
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
if [ -z "${BEVSPLIT_NO_ZMQ_DRAFT:-}" ]; then
  ZLOG=$(mktemp /tmp/bevsplit-zmq-draft.XXXXXX.log)
  if bash scripts/build-zmq-draft.sh .venv >"$ZLOG" 2>&1; then
    rm -f "$ZLOG"
  else
    echo "setup: draft ZeroMQ could not be built (log: $ZLOG); the nodes fall back to plain udp://"
  fi
fi
