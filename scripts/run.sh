#!/usr/bin/env bash
# Set up the environment and run the main job on its embedded defaults: `bevsplit demo` (cloud,
# link shaper and vehicle on 127.0.0.1 for 60 s), writing runs/demo/. Extra arguments go to the demo.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/bevsplit demo --out "${OUT:-runs/demo}" "$@"
