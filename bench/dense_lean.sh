#!/usr/bin/env bash
# Does a matcher place its fix off along the terrain's lean? One
# synthesized tile (sim terrain --seed 4242, which no model trained on)
# level and leaned by 0.3 m/m east, north and north-east (TerrainConfig's
# lean_east / lean_north), 100 clean local maps each (no noise, no warp, no
# occlusion, so what is left is the matcher's own), evaluated with dense
# (each model given) and census. Prints the median error and the
# systematic offset (median of fix minus truth over accepted fixes) per
# method. Inputs go to eval/inputs, reports to eval/lean/<tile>/<model>.
# Usage: bench/dense_lean.sh SEED MODEL_DIR [MODEL_DIR...]
set -euo pipefail
cd "$(dirname "$0")/.."
usage() { echo "usage: bench/dense_lean.sh SEED MODEL_DIR [MODEL_DIR...]" >&2; exit 2; }
[ $# -ge 2 ] || usage
seed=$1; shift
[[ $seed =~ ^[0-9]+$ ]] || usage
for m in "$@"; do [ -f "$m/model.toml" ] || { echo "bench/dense_lean.sh: $m: no model.toml there" >&2; exit 1; }; done
. bench/model_label.sh
check_labels "$@"
bin=target/release/marsloc
[ -x "$bin" ] || cargo build -q --release -p marsloc
in=eval/inputs
mkdir -p "$in"
printf 'occlusion = false\nnoise_m = 0.0\nperspective_scale = 0.0\n' > "$in/clean.toml"
tiles=("level|0|0" "east|0.3|0" "north|0|0.3" "north-east|0.21|0.21")
echo "| tile | method | median (cells) | offset east (m) | offset north (m) |"
echo "|---|---|---|---|---|"
for t in "${tiles[@]}"; do
  IFS='|' read -r name e n <<< "$t"
  tif=$in/synth4242-lean-$name.tif
  if [ ! -f "$tif" ]; then
    printf 'lean_east = %s\nlean_north = %s\n' "$e" "$n" > "$in/lean-$name.toml"
    "$bin" sim terrain --size 1024 --seed 4242 --config "$in/lean-$name.toml" -o "$tif" >/dev/null 2>&1
  fi
  first=1
  for model in "$@"; do
    methods=dense; [ $first = 1 ] && methods=dense,census
    out=eval/lean/$name/$(model_label "$model")
    rm -rf "$out"
    "$bin" --threads 1 evaluate --dem "$tif" --config "$in/clean.toml" --methods $methods \
      --model "$model" --count 100 --seed "$seed" -o "$out" >/dev/null 2>&1
    jq -r --arg t "$name" --arg m "$(model_label "$model")" 'def r: . * 100 | round / 100 | if . == 0 then 0 else . end;
      .summary[] | "| \($t) | \(if .method == "dense" then "dense (\($m))" else .method end) | \(.median_cells | r) | \(.offset_east_m | r) | \(.offset_north_m | r) |"' "$out/report.json"
    first=0
  done
done
