#!/bin/bash
# A hyperparameter search (`marsloc tune`) split over a Slurm job array:
# each array task trains its contiguous share of the grid's runs into
# $OUT/runs/NNN-rR (marsloc reads SLURM_ARRAY_TASK_ID, SLURM_ARRAY_TASK_MIN
# and SLURM_ARRAY_TASK_COUNT itself); a dependent job writes results.csv,
# results.md and the box plots once every run has finished. A task that
# was killed resumes its runs when it is resubmitted.
#
#   jid=$(sbatch --parsable examples/slurm/tune.sbatch)
#   sbatch --dependency=afterok:$jid --wrap "marsloc tune --merge --grid grid.toml -o tune/search"
#
# GRID and OUT may be set in the environment sbatch passes on. $OUT must be
# on a file system every node sees, and every task must run the same grid.
# Training is bit-reproducible for one config, seed and thread count, so
# keep --cpus-per-task the same across tasks.
#SBATCH --job-name=marsloc-tune
#SBATCH --array=0-7
#SBATCH --cpus-per-task=2
#SBATCH --mem=8G
#SBATCH --time=12:00:00
#SBATCH --output=marsloc-tune-%A_%a.log

set -euo pipefail
GRID=${GRID:-grid.toml}
OUT=${OUT:-tune/search}

marsloc --threads "${SLURM_CPUS_PER_TASK:-1}" tune --grid "$GRID" -o "$OUT"
