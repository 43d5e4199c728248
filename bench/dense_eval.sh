#!/usr/bin/env bash
# The dense matcher against census and NCC on every terrain issue 12 names,
# one binary, one run: gale (1 m HiRISE), Mount St Helens at its own 10 m and
# resampled to 30 m (a stand-in for 30 m DEMs), a 1 m Earth lidar DTM (the
# Quebec ground returns, holes filled: dem convert --fill-holes), the 9.4 cm
# Mars-yard DEM (its own rover: 80 cells, 7.5 m), a synthesized tile no model
# trained on (sim terrain --seed 4242), the same tile under stress (noise
# 1 m, mast 1 m, range 30 m, perspective 0.03), a simulated rover log on
# gale (76 poses) and a longer one (10 traverses, 300 poses, all of them
# whatever COUNT is: the short log hid confident wrong fixes that 300
# poses show). 1 thread; `evaluate --count N --seed S`. Each dense model gets its
# own row; census and NCC run once per terrain. Inputs it makes go to
# eval/inputs, reports to eval/dense/<terrain>/<model>.
# Usage: bench/dense_eval.sh COUNT SEED MODEL_DIR [MODEL_DIR...]
# (the README's table: bench/dense_eval.sh 100 7 models/dense)
set -euo pipefail
cd "$(dirname "$0")/.."
usage() { echo "usage: bench/dense_eval.sh COUNT SEED MODEL_DIR [MODEL_DIR...]" >&2; exit 2; }
[ $# -ge 3 ] || usage
count=$1; seed=$2; shift 2
[[ $count =~ ^[1-9][0-9]*$ && $seed =~ ^[0-9]+$ ]] || usage
for m in "$@"; do [ -f "$m/model.toml" ] || { echo "bench/dense_eval.sh: $m: no model.toml there" >&2; exit 1; }; done
. bench/model_label.sh
check_labels "$@"
bin=target/release/marsloc
[ -x "$bin" ] || cargo build -q --release -p marsloc
data=../shared/data
in=eval/inputs
mkdir -p "$in"
[ -f "$in/sth30.tif" ] || "$bin" dem convert "$data/mtsthelens_10m.tif" --resolution 30 -o "$in/sth30.tif" >/dev/null
[ -f "$in/quebec1m.tif" ] || "$bin" dem convert "$data/quebec_lidar_points.ply" --ground-only --fill-holes --resolution 1 -o "$in/quebec1m.tif" >/dev/null 2>&1
[ -f "$in/synth4242.tif" ] || "$bin" sim terrain --size 1024 --seed 4242 -o "$in/synth4242.tif" >/dev/null
[ -d "$in/gale-log" ] || "$bin" sim traverse --dem "$data/gale_hirise_1m.tif" -o "$in/gale-log" >/dev/null
[ -d "$in/gale-log-300" ] || "$bin" sim traverse --dem "$data/gale_hirise_1m.tif" --traverses 10 --seed 1 -o "$in/gale-log-300" >/dev/null
printf 'noise_m = 1.0\nmast_height_m = 1.0\nmax_range_m = 30.0\nperspective_scale = 0.03\n' > "$in/stress.toml"
terrains=(
  "gale|--dem $data/gale_hirise_1m.tif"
  "mtsthelens-10m|--dem $data/mtsthelens_10m.tif"
  "mtsthelens-30m|--dem $in/sth30.tif"
  "quebec-lidar-1m|--dem $in/quebec1m.tif"
  "marsyard-0.094m|--dem $data/marsyard2021_0094m.tif"
  "synth-4242|--dem $in/synth4242.tif"
  "synth-4242-stressed|--dem $in/synth4242.tif --config $in/stress.toml"
  "rover-log|--log $in/gale-log"
  "rover-log-300|--log $in/gale-log-300"
)
echo "| terrain | method | median (cells) | within 2 cells | rejected | accepted > 5 m (3 cells) off | ms per fix |"
echo "|---|---|---|---|---|---|---|"
for t in "${terrains[@]}"; do
  name=${t%%|*}; args=${t#*|}
  first=1
  for model in "$@"; do
    methods=dense; [ $first = 1 ] && methods=dense,census,ncc
    out=eval/dense/$name/$(model_label "$model")
    rm -rf "$out"
    n=$count; [ "$name" = rover-log-300 ] && n=300
    # shellcheck disable=SC2086
    "$bin" --threads 1 evaluate $args --methods $methods --model "$model" \
      --count "$n" --seed "$seed" -o "$out" >/dev/null 2>&1
    awk -F'|' -v t="$name" -v m="$(model_label "$model")" '$2 ~ /^ (dense|census|ncc) $/ {
      meth=$2; gsub(/ /,"",meth); if (meth=="dense") meth="dense (" m ")";
      printf "| %s | %s | %s | %s | %s | %s | %s |\n", t, meth, $7, $8, $9, $10, $11 }' "$out/report.md"
    first=0
  done
done
