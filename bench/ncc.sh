#!/usr/bin/env bash
# GA SLAM's NCC full grid (100 x 100 candidates, 80 x 80 template, 1 thread):
# marsloc beside OpenCV's matchTemplate on the same arrays, in one run.
# Uses the venv of bench/pairs.sh (target/bench-venv).
set -euo pipefail
cd "$(dirname "$0")/.."
venv=target/bench-venv
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q numpy opencv-python-headless numba opensimplex tifffile
fi
dump=$(mktemp -d)
MARSLOC_NCC_DUMP=$dump cargo bench -q -p marsloc-core --bench matching
"$venv/bin/python" bench/ncc_opencv.py "$dump"
rm -rf "$dump"
