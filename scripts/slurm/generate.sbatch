#!/usr/bin/env bash
# The thesis's 150,000 samples as a SLURM array: task K of M fills the blocks b with b % M == K
# of one store on shared storage (586 blocks of 256 samples at 320x240). Tasks may start in any
# order, fail and be resubmitted: a rerun fills only what is missing, and the finished store is
# the same whatever the split. Afterwards: `clfnet verify $CLFNET_DATA --full`.
#
#   cd /shared/clfnet && sbatch --array=0-31 scripts/slurm/generate.sbatch
#
#SBATCH --job-name=clfnet-generate
#SBATCH --cpus-per-task=16
#SBATCH --mem=16G
#SBATCH --time=02:00:00
#SBATCH --output=runs/slurm/%x-%A_%a.out
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"

DATA=${CLFNET_DATA:-data/default.zarr}
SAMPLES=${CLFNET_SAMPLES:-150000}
: "${SLURM_ARRAY_TASK_ID:?submit this as an array job: sbatch --array=0-31 $0}"
# SLURM_ARRAY_TASK_COUNT counts the tasks of the array as submitted (--array=0-31: 32).
run "$PYTHON" -m clfnet generate --out "$DATA" --samples "$SAMPLES" --seed 0 \
    --shard "$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT" --workers "${SLURM_CPUS_PER_TASK:-1}" --quiet
