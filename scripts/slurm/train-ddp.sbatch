#!/usr/bin/env bash
# configs/default.yaml with Lightning DDP: one process per GPU, on every GPU of every node of the
# allocation. Lightning reads SLURM's variables (rank, world size, master address) itself; the
# run logs to the shared tracking server and resumes from its last checkpoint when resubmitted.
#
#   export MLFLOW_TRACKING_URI=http://trackhost:5001   # make server, on a machine every node reaches
#   sbatch --nodes=2 scripts/slurm/train-ddp.sbatch
#
#SBATCH --job-name=clfnet-train
#SBATCH --nodes=1
#SBATCH --gpus-per-node=4
#SBATCH --ntasks-per-node=4
#SBATCH --cpus-per-task=4
#SBATCH --mem=64G
#SBATCH --time=24:00:00
#SBATCH --output=runs/slurm/%x-%j.out
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"

: "${MLFLOW_TRACKING_URI:?export the tracking server every node reaches (make server prints it)}"
CONFIG=${CLFNET_CONFIG:-configs/default.yaml}
run srun "$PYTHON" -m clfnet fit --config "$CONFIG" \
    --set trainer.strategy=ddp \
    --set trainer.devices="${SLURM_NTASKS_PER_NODE:-1}" \
    --set trainer.num_nodes="${SLURM_NNODES:-1}" \
    --set data.num_workers="${SLURM_CPUS_PER_TASK:-4}" \
    --set trainer.progress_bar=false
