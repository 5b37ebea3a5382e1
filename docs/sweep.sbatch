#!/bin/bash
# A sweep on a Slurm cluster, one run per task of a job array (docs/cluster.md).
#
# From the repository's top directory, on a login node:
#     ENVS="HalfCheetah-v4 Hopper-v4" SEEDS=0-4 bash docs/sweep.sbatch
# submits one array per env, sized by the sweep's own dry run (K runs: --array=0-(K-1)) and
# timed by the env's measured speed (MINUTES below). Slurm then runs this same file once per
# task, with SLURM_ARRAY_TASK_ID set: task I runs the I-th run of the queue,
#     $PYTHON -m geppo_lab.sweep --envs ENV --algos ... --seeds ... --root ROOT --jobs 1 --index I -- FLAGS
# Submit the same command again to continue: finished runs are skipped, stopped ones resume.
#
# The settings, as environment variables (defaults after :-):
#     PYTHON   the venv's Python, not a bare python: .venv/bin/python
#     ENVS     the envs (required), one array each
#     ALGOS    geppo ppo ppo-adapt
#     SEEDS    0-4 (seeds and ranges, as the sweep takes them)
#     ROOT     runs/sweep: one root for every array, on a file system the nodes share
#     FLAGS    geppo.py's flags for every run (a variant: FLAGS="--weights uniform-2b-1" ALGOS=geppo and
#              its own ROOT)
#     MINUTES  each task's time limit in minutes (default: three times the env's minutes below, at least 15)
#SBATCH --job-name=geppo-sweep
#SBATCH --cpus-per-task=1
#SBATCH --mem=2G
#SBATCH --signal=B:INT@300
# (--signal: the sweep asks its run to checkpoint 5 minutes before the time limit)
set -euo pipefail
PYTHON=${PYTHON:-.venv/bin/python}
ALGOS=${ALGOS:-geppo ppo ppo-adapt}
SEEDS=${SEEDS:-0-4}
ROOT=${ROOT:-runs/sweep}
FLAGS=${FLAGS:-}
: "${ENVS:?give ENVS, e.g. ENVS=\"HalfCheetah-v4 Hopper-v4\"}"

if [ -n "${SLURM_ARRAY_TASK_ID:-}" ]; then      # a task of the array: its one run
    # shellcheck disable=SC2086                 # ENVS, ALGOS, SEEDS and FLAGS are lists of words
    exec "$PYTHON" -m geppo_lab.sweep --envs $ENVS --algos $ALGOS --seeds $SEEDS --root "$ROOT" --jobs 1 \
        --index "$SLURM_ARRAY_TASK_ID" -- $FLAGS
fi

# Minutes for 1,000,000 steps of GePPO (the slowest of the three) on an idle core: the median of
# the shipped runs' progress.csv time column (results/runs, ten seeds); a busy node takes up to
# about three times as long, which the default limit allows. Longer runs (--total-steps): give MINUTES.
minutes_of() {
    case "$1" in
        HalfCheetah-*) echo 5 ;;  Hopper-*) echo 6 ;;  Walker2d-*) echo 6 ;;  Swimmer-*) echo 5 ;;
        Ant-*) echo 10 ;;  Humanoid-*) echo 14 ;;  *) echo 20 ;;
    esac
}
for env in $ENVS; do
    # shellcheck disable=SC2086
    k=$("$PYTHON" -m geppo_lab.sweep --envs "$env" --algos $ALGOS --seeds $SEEDS --root "$ROOT" --dry-run \
        -- $FLAGS | sed -n '1s/ runs (for a job array.*//p')
    limit=${MINUTES:-$(( 3 * $(minutes_of "$env") > 15 ? 3 * $(minutes_of "$env") : 15 ))}
    sbatch --array="0-$((k - 1))" --time="$limit" --export="ALL,ENVS=$env" "$0"
done
