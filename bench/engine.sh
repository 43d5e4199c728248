#!/usr/bin/env bash
# One Siamese branch (MobileNetV2 + avg pooling, 80 x 80) on 1 CPU thread:
# marsloc's onboard engine beside TensorFlow Lite (XNNPACK) on the same
# simulated local maps, batch 1 (latency) and 256 (throughput), in one run,
# with two inputs: the thesis's symconv and the plain raw elevation. For
# symconv TFLite runs two graphs of the same function (the layer as marsloc
# computes it, and one masked 3 x 3 convolution) and the ratio takes its
# faster one. Each row alternates TFLite and the engine ROUNDS times and
# takes each side's fastest median. Every row runs twice: in f32, and in
# int8 arithmetic (the engine's int8 pointwise layers against TFLite's
# fully int8-quantized graph, XNNPACK's QS8 path). Makes a venv in
# target/bench-venv-tf with TensorFlow from PyPI.
# ARITH (f32, int8 or both, the default) picks the rows' arithmetic.
# Usage: bench/engine.sh [REPEATS] [ROUNDS] [ARITH]
set -euo pipefail
cd "$(dirname "$0")/.."
repeats=${1:-200}
rounds=${2:-1}
ariths=${3:-both}
[ "$ariths" = both ] && ariths="f32 int8"
[[ $repeats =~ ^[1-9][0-9]*$ && $rounds =~ ^[1-9][0-9]*$ && $ariths =~ ^(f32|int8|f32\ int8)$ ]] \
  || { echo "usage: bench/engine.sh [REPEATS] [ROUNDS] [f32|int8|both]" >&2; exit 2; }
venv=target/bench-venv-tf
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q tensorflow-cpu numpy
fi
ours=$(RAYON_NUM_THREADS=1 cargo bench -q -p marsloc-core --bench engine -- "$repeats")
echo "$ours"
input=target/engine-bench-input.f32
for arith in $ariths; do
for kind in symconv plain; do
  graphs=$kind; [ "$kind" = symconv ] && graphs="symconv symconv-conv"
  key=; [ "$arith" = int8 ] && key=:int8
  for alpha in 0.35 1.0; do
    for batch in 1 256; do
      n=$repeats; [ "$batch" = 256 ] && n=$(( repeats / 40 > 3 ? repeats / 40 : 3 ))
      # TFLite and the engine alternate, ROUNDS times, seconds apart: this
      # machine drifts by up to 2x within minutes, and a run slowed by
      # other work only ever reads slower, so each side keeps its fastest
      # round's median.
      best=; mine=
      for _ in $(seq "$rounds"); do
        for graph in $graphs; do
          theirs=$("$venv/bin/python" bench/tflite_branch.py "$alpha" "$graph" "$input" "$n" "$batch" "$arith" | grep '^|')
          echo "$theirs"
          tfl=$(echo "$theirs" | awk -F'|' '{print $6+0}')
          best=$(python3 -c "print(min(float(x) for x in '$best $tfl'.split()))")
        done
        ours_row=$(RAYON_NUM_THREADS=1 ENGINE_BENCH_ONLY="$kind:${alpha%.0}:$batch$key" \
          cargo bench -q -p marsloc-core --bench engine -- "$repeats" | grep '^| marsloc')
        echo "$ours_row"
        t=$(echo "$ours_row" | awk -F'|' '{print $6+0}')
        mine=$(python3 -c "print(min(float(x) for x in '$mine $t'.split()))")
      done
      echo "ratio $arith $kind alpha $alpha batch $batch: marsloc / best TFLite = $(python3 -c "print(f'{$mine/$best:.2f}')")"
    done
  done
done
done
