#!/bin/bash
# A Monte Carlo evaluation split over a Slurm job array: each array task
# localizes its share of the cases and writes
# $OUT/evaluation-part-I-of-N.json (marsloc reads SLURM_ARRAY_TASK_ID,
# SLURM_ARRAY_TASK_MIN and SLURM_ARRAY_TASK_COUNT itself); a dependent job
# merges the parts into the report one unsharded run writes.
#
#   sbatch examples/slurm/evaluate.sbatch
#   sbatch --dependency=afterok:JOBID --wrap "marsloc evaluate --merge -o $OUT"
#
# or both at once:
#   jid=$(sbatch --parsable examples/slurm/evaluate.sbatch)
#   sbatch --dependency=afterok:$jid --wrap "marsloc evaluate --merge -o eval/gale-sharded"
#
# DEM, OUT, METHODS and COUNT may be set in the environment sbatch passes
# on (e.g. `COUNT=40 sbatch --array=0-3 ...`). $OUT must be on a file
# system every node sees. Every task must run the
# same command (DEM, methods, model, count, seed): the merge refuses parts
# of different evaluations.
#SBATCH --job-name=marsloc-evaluate
#SBATCH --array=0-7
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=01:00:00
#SBATCH --output=marsloc-evaluate-%A_%a.log

set -euo pipefail
DEM=${DEM:-../shared/data/gale_hirise_1m.tif}
OUT=${OUT:-eval/gale-sharded}
METHODS=${METHODS:-dense,census,ncc}
COUNT=${COUNT:-1000}

marsloc --threads "${SLURM_CPUS_PER_TASK:-1}" evaluate \
  --dem "$DEM" --methods "$METHODS" --count "$COUNT" --seed 7 -o "$OUT"
