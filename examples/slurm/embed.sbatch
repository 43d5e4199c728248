#!/bin/bash
# The dense matcher's descriptor cache of a full-size orbital DTM, built by
# a Slurm job array: each array task computes its share of the rows of
# 64-cell tiles into $OUT.part-I-of-N (marsloc reads SLURM_ARRAY_TASK_ID,
# SLURM_ARRAY_TASK_MIN and SLURM_ARRAY_TASK_COUNT itself); a dependent job
# joins the parts into the file one unsharded run writes, byte for byte.
#
#   jid=$(sbatch --parsable examples/slurm/embed.sbatch)
#   sbatch --dependency=afterok:$jid --wrap "marsloc embed --merge -o caches/dtm.desc"
#
# DEM, MODEL, OUT and PRECISION may be set in the environment sbatch passes
# on. $OUT's directory must be on a file system every node sees. Every task
# must run the same command: the merge refuses parts of different builds.
# On one 2-core machine a 6,000 x 20,000-cell DTM takes a few minutes, so
# the array pays off for libraries of DTMs or wider models.
#SBATCH --job-name=marsloc-embed
#SBATCH --array=0-3
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=01:00:00
#SBATCH --output=marsloc-embed-%A_%a.log

set -euo pipefail
DEM=${DEM:-dtm.tif}
MODEL=${MODEL:-models/dense}
OUT=${OUT:-caches/dtm.desc}
PRECISION=${PRECISION:-i8}

mkdir -p "$(dirname "$OUT")"
marsloc --threads "${SLURM_CPUS_PER_TASK:-1}" embed \
  --dem "$DEM" --model "$MODEL" --precision "$PRECISION" -o "$OUT"
