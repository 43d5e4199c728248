#!/usr/bin/env bash
# Replays the shipped dense model's seven training stages (the configs in
# models/ and experiments/dense_stage3/, unchanged but for each stage's
# start, which becomes the replay's own previous stage, and no calibration
# between stages) on 2 threads, then calibrates the last stage as the
# shipped model was. Prints each stage's wall time. The shipped model
# (models/dense) is this replay's stage 7: stages 1-6 as committed in
# ./model, then models/dense.toml from there.
# Usage: experiments/dense_replay/replay.sh OUT_DIR
set -euo pipefail
cd "$(dirname "$0")/../.."
[ $# -eq 1 ] || { echo "usage: experiments/dense_replay/replay.sh OUT_DIR" >&2; exit 2; }
out=$1
[ -e "$out" ] && { echo "replay.sh: $out exists; give a new directory" >&2; exit 1; }
bin=target/release/marsloc
[ -x "$bin" ] || cargo build -q --release -p marsloc
mkdir -p "$out"
out=$(cd "$out" && pwd)
stages=(models/dense_stage1.toml models/dense_stage2.toml experiments/dense_stage3/dense_stage3.toml
        models/dense_stage4.toml models/dense_stage5.toml models/dense_stage6.toml models/dense.toml)
start=$(date +%s)
for i in "${!stages[@]}"; do
  n=$((i + 1))
  cfg=$out/stage$n.toml
  sed -e 's/^calibration_fixes = .*/calibration_fixes = 0/' "${stages[$i]}" > "$cfg"
  [ "$n" -gt 1 ] && sed -i "s|^start = .*|start = { model = \"$out/stage$i/model\" }|" "$cfg"
  s=$(date +%s)
  "$bin" --threads 2 train --quiet --config "$cfg" --output "$out/stage$n" > "$out/stage$n.log" 2>&1
  echo "stage $n: $(( $(date +%s) - s )) s, $(( $(date +%s) - start )) s in all"
done
s=$(date +%s)
"$bin" --threads 2 calibrate --model "$out/stage7/model" --config models/dense.toml
echo "calibration: $(( $(date +%s) - s )) s"
