#!/usr/bin/env bash
# One Siamese branch (symconv + MobileNetV2 + avg pooling, 80 x 80) on 1 CPU
# thread: marsloc's onboard engine beside TensorFlow Lite (XNNPACK) on the
# same simulated local maps, batch 1 (latency) and 256 (throughput), in one
# run. Makes a venv in target/bench-venv-tf with TensorFlow from PyPI.
# Usage: bench/engine.sh [REPEATS]
set -euo pipefail
cd "$(dirname "$0")/.."
repeats=${1:-200}
venv=target/bench-venv-tf
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q tensorflow-cpu numpy
fi
ours=$(RAYON_NUM_THREADS=1 cargo bench -q -p marsloc-core --bench engine -- "$repeats")
echo "$ours"
input=target/engine-bench-input.f32
for alpha in 0.35 1.0; do
  for batch in 1 256; do
    n=$repeats; [ "$batch" = 256 ] && n=$(( repeats / 40 > 3 ? repeats / 40 : 3 ))
    theirs=$("$venv/bin/python" bench/tflite_branch.py "$alpha" "$input" "$n" "$batch" | grep '^|')
    echo "$theirs"
    mine=$(echo "$ours" | awk -F'|' -v a="$alpha" -v b="$batch" '$3+0==a+0 && $4+0==b+0 {print $5+0}')
    tfl=$(echo "$theirs" | awk -F'|' '{print $5+0}')
    echo "ratio alpha $alpha batch $batch: marsloc / TFLite = $(python3 -c "print(f'{$mine/$tfl:.2f}')")"
  done
done
