#!/usr/bin/env bash
# Set up the environment and run the main job on its embedded defaults.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/bevsplit evaluate --out "${OUT:-out/evaluation}" "$@"
