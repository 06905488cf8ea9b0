#!/bin/bash
# Table I (`navistar benchmark`) as a Slurm job array: array task i runs cell i of the sweep (ORCA in a
# setting, or one method trained in one setting with one seed, then evaluated) and merges every finished
# cell into the one table, so the table is whole when the last task ends. On the login node:
#
#   bash deploy/slurm/benchmark.sbatch OUT --train navistar sarl --seeds 0 1 2 --minutes 60
#
# plans the sweep (OUT/sweep.json; OUT/cells.txt, line i+1 names cell i) and submits this script as
# `sbatch --array=0-(N-1)` itself. Or plan by hand and submit: `navistar benchmark --out OUT --plan ...`,
# then `sbatch --array=0-$((N-1)) deploy/slurm/benchmark.sbatch OUT`.
#
# OUT must be on a filesystem every node sees: each cell writes its folder OUT/cells/NAME/ there (its log
# cell.log, its training run run/, result.json when done, failed.json with the reason when not) and the
# table OUT/table1.{csv,md,png}. A cell with a result is skipped: submitting the same array again reruns
# exactly the cells that failed, were killed (preempted, out of time) or never ran. Do not change the
# sweep's options while its array runs: index i names cell i of OUT/sweep.json as it is then.
# Environment:
#   NAVISTAR      the navistar command (default: navistar on PATH, e.g. the project's .venv/bin/navistar)
#   MAX_PARALLEL  at most this many cells at once (sbatch --array=...%MAX_PARALLEL; default: no limit)
# Each task is one cell: a local cluster (the learner and the actors) on the task's CPUs.
#SBATCH --job-name=navistar-benchmark
#SBATCH --nodes=1
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=4
#SBATCH --time=02:00:00
set -euo pipefail

NAVISTAR=${NAVISTAR:-navistar}
if (( $# < 1 )) || [[ $1 == -* ]]; then
  echo "benchmark.sbatch: error: usage: benchmark.sbatch OUT [navistar benchmark options]" >&2
  exit 2
fi
OUT=$1
shift

if [[ -z ${SLURM_ARRAY_TASK_ID:-} ]]; then
  # Not an array task: plan the sweep, then submit one array task per cell.
  "$NAVISTAR" benchmark --out "$OUT" --plan "$@"
  N=$(wc -l < "$OUT/cells.txt")
  mkdir -p "$OUT/slurm"
  exec sbatch --array="0-$(( N - 1 ))${MAX_PARALLEL:+%$MAX_PARALLEL}" --output="$OUT/slurm/%A_%a.out" \
    "$0" "$OUT"
fi

if (( $# > 0 )); then
  echo "benchmark.sbatch: error: an array task reads the sweep's options from $OUT/sweep.json; got: $*" >&2
  exit 2
fi
echo "benchmark.sbatch: array job ${SLURM_ARRAY_JOB_ID:-?} task $SLURM_ARRAY_TASK_ID on $(hostname): cell" \
  "$(sed -n "$(( SLURM_ARRAY_TASK_ID + 1 ))p" "$OUT/cells.txt")"
srun --ntasks=1 "$NAVISTAR" benchmark --out "$OUT" --cell-index "$SLURM_ARRAY_TASK_ID" --no-progress
