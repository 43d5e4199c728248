#!/usr/bin/env bash
# Training throughput, marsloc (burn-flex) beside Keras on TensorFlow, same
# model (thesis's chosen configuration), 80 x 80, batch 32, in one run.
# Makes a venv in target/bench-venv-tf with TensorFlow from PyPI.
# Usage: bench/train.sh [STEPS] [THREADS]
set -euo pipefail
cd "$(dirname "$0")/.."
steps=${1:-8}
threads=${2:-2}
venv=target/bench-venv-tf
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q tensorflow-cpu numpy
fi
RAYON_NUM_THREADS=$threads cargo bench -q -p marsloc-nn --bench train_throughput -- "$steps"
"$venv/bin/python" bench/keras_train.py "$steps" "$threads" | grep '^|'
