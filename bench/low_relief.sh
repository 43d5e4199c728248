#!/usr/bin/env bash
# Dense, census and NCC on low-relief terrain: synthesized 1024-cell tiles
# (1 m) whose relief is swept down from a cratered plain to nearly flat,
# with half of each tile's area sand-smoothed, few craters and rocks. GA
# SLAM's feature criterion (which census and NCC keep, and the dense
# matcher replaces by its calibrated confidence) rejects most such maps; the
# sweep shows what each method does there and whether dense's acceptance
# stays free of confident wrong fixes; census and NCC then run again
# without the criterion (--min-feature-fraction 0), to show what they would
# do with the maps it rejects. No model trained on these tiles
# (terrain seed 9001, not a training seed). 1 thread; `evaluate --count N
# --seed S`; reports go to eval/low_relief/<relief>.
# Usage: bench/low_relief.sh COUNT SEED MODEL_DIR
set -euo pipefail
cd "$(dirname "$0")/.."
usage() { echo "usage: bench/low_relief.sh COUNT SEED MODEL_DIR" >&2; exit 2; }
[ $# -eq 3 ] || usage
count=$1; seed=$2; model=$3
[[ $count =~ ^[1-9][0-9]*$ && $seed =~ ^[0-9]+$ ]] || usage
[ -f "$model/model.toml" ] || { echo "bench/low_relief.sh: $model: no model.toml there" >&2; exit 1; }
bin=target/release/marsloc
[ -x "$bin" ] || cargo build -q --release -p marsloc
in=eval/inputs/low_relief
mkdir -p "$in"
echo "| relief std (m) | tile relief | method | median (m) | within 2 m | rejected | accepted > 5 m off |"
echo "|---|---|---|---|---|---|---|"
for relief in 2.0 1.0 0.5 0.3 0.2 0.1; do
  cfg=$in/relief_$relief.toml
  printf 'relief_std_m = %s\ncrater_density_per_km2 = 10.0\nrock_density_per_m2 = 0.0002\nsand_fraction = 0.5\n' "$relief" > "$cfg"
  tif=$in/relief_$relief.tif
  span=$("$bin" sim terrain --size 1024 --seed 9001 --config "$cfg" -o "$tif" 2>&1 | sed -n 's/.*relief \([0-9.]* m\)).*/\1/p')
  out=eval/low_relief/$relief
  rm -rf "$out"
  "$bin" --threads 1 evaluate --dem "$tif" --methods dense,census,ncc --model "$model" \
    --count "$count" --seed "$seed" -o "$out" >/dev/null 2>&1
  # Census and NCC again without the criterion (--min-feature-fraction 0):
  # what they do with the maps it keeps them from trying.
  "$bin" --threads 1 evaluate --dem "$tif" --methods census,ncc --min-feature-fraction 0 \
    --count "$count" --seed "$seed" -o "$out/no-criterion" >/dev/null 2>&1
  for report in "$out/report.md" "$out/no-criterion/report.md"; do
    tag=""; [ "$report" = "$out/no-criterion/report.md" ] && tag=", no feature criterion"
    awk -F'|' -v r="$relief" -v s="$span" -v t="$tag" '$2 ~ /^ (dense|census|ncc) $/ {
      m=$2; gsub(/ /,"",m); printf "| %s | %s | %s%s | %s | %s | %s | %s |\n", r, s, m, t, $3, $5, $9, $10 }' "$report"
  done
done
