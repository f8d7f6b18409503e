#!/usr/bin/env bash
# Install nuscenes-devkit (the nuScenes frame source and NDS) into a virtual environment.
#
# nuscenes-devkit 1.2.0 declares numpy<2 (nutonomy/nuscenes-devkit#1117; lifting it is #1200), which
# would move numpy 2 down to 1.26. Its code runs on numpy 2 (our NDS and frame-source tests pass
# there), so the devkit is installed without its own requirement list and its requirements are
# named here instead, numpy left as it is. `pip check` reports the numpy pin; that is expected.
set -euo pipefail
VENV=${1:-.venv}
quiet() { grep -vE "^WARNING: Location .* is ignored|dependency resolver does not currently|requires numpy<2" || true; }
"$VENV/bin/python" -m pip install -q --no-deps "nuscenes-devkit==1.2.0" 2>&1 | quiet
"$VENV/bin/python" -m pip install -q "pyquaternion>=0.9.5" "shapely~=2.0.3" "pycocotools>=2.0.1" \
  descartes fire cachetools tqdm parameterized "opencv-python-headless>=4.5" termcolor \
  "scikit-learn>=1.3" scipy 2>&1 | quiet
"$VENV/bin/python" -c "import nuscenes.eval.detection.evaluate" && echo "nuscenes-devkit installed"
