#!/usr/bin/env bash
# Runs one fuzz target for SECONDS (default 600), seeded from the readers'
# test files. Needs cargo-fuzz; on stable Rust it sets RUSTC_BOOTSTRAP=1 for
# the sanitizer flags. Usage: fuzz/run.sh geotiff|pds3|ply [SECONDS]
set -euo pipefail
cd "$(dirname "$0")"
target=$1
seconds=${2:-600}
case $target in
  geotiff) pattern='*.tif' ;;
  pds3) pattern='*.IMG' ;;
  ply) pattern='*.ply' ;;
  *) echo "unknown target $target" >&2; exit 2 ;;
esac
mkdir -p "corpus/$target"
find ../crates/marsloc-core/tests/data -name "$pattern" -exec cp {} "corpus/$target/" \;
RUSTC_BOOTSTRAP=1 cargo fuzz run -O "$target" "corpus/$target" -- \
  -max_total_time="$seconds" -max_len=16384 -rss_limit_mb=2048 -timeout=10 -print_final_stats=1
