#!/usr/bin/env bash
# An Optuna sweep with one worker per GPU: every task of the array is one `clfnet sweep` worker on
# the same PostgreSQL study, logging to one tracking server. Workers take distinct trials; the
# study stops at the sweep file's budget; a killed task's trial is failed after the grace period
# and run again by a surviving worker; a resubmitted array resumes the study.
#
#   export CLFNET_OPTUNA_URL=postgresql://clfnet:PASSWORD@dbhost/optuna
#   export MLFLOW_TRACKING_URI=http://trackhost:5001
#   sbatch --array=0-7 scripts/slurm/sweep.sbatch
#
#SBATCH --job-name=clfnet-sweep
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=4
#SBATCH --mem=32G
#SBATCH --time=12:00:00
#SBATCH --output=runs/slurm/%x-%A_%a.out
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"

: "${CLFNET_OPTUNA_URL:?export the database of the study, e.g. postgresql://clfnet:PASSWORD@dbhost/optuna}"
: "${MLFLOW_TRACKING_URI:?export the tracking server every task reaches (make server prints it)}"
SWEEP=${CLFNET_SWEEP:-sweeps/default.yaml}
run "$PYTHON" -m clfnet sweep --config "$SWEEP" --storage "$CLFNET_OPTUNA_URL" --workers 1 \
    --set overrides.data.num_workers="${SLURM_CPUS_PER_TASK:-4}"
