#!/usr/bin/env bash
# Pair-generation throughput: marsloc (1 and 2 threads) beside the Python
# reimplementation of the thesis's generator and the Python package's
# PairGenerator (1 and 2 threads), on the same DEM, in one run.
# Makes a venv in target/bench-venv with numpy, OpenCV, numba, opensimplex
# and tifffile from PyPI. Usage: bench/pairs.sh [PAIRS]
set -euo pipefail
cd "$(dirname "$0")/.."
count=${1:-20000}
venv=target/bench-venv
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q numpy opencv-python-headless numba opensimplex tifffile
fi
dem=${MARSLOC_SHARED_DATA:-../shared/data}/gale_hirise_1m.tif
cargo bench -q -p marsloc-core --bench pairs -- "$count"
# The same generator from Python (the package built into the bench venv).
"$venv/bin/pip" install -q ./python
"$venv/bin/python" bench/pairs_python.py "$dem" "$count"
"$venv/bin/python" bench/thesis_generator.py "$dem" 1000
