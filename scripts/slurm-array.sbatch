#!/bin/bash
# One shard of a `dmc sample` job per task of a Slurm job array (docs/cluster.md):
#
#   sbatch scripts/slurm-array.sbatch                     # 4 tasks -> shards/shard-{0..3}.safetensors
#   dmc merge -o samples.safetensors shards/              # once every task is done
#
# `--shard auto` reads the task's index and the array's size from SLURM_ARRAY_TASK_ID and
# SLURM_ARRAY_TASK_COUNT. A task that is preempted, requeued or lost with its node and run again
# continues from its last finished chunk; a task whose shard is complete exits at once. Set
# DMC_ARGS to the request (identical in every task), DMC to the binary, DMC_OUT to the shard
# directory (on a file system every node sees); options given to sbatch override the ones below.
#SBATCH --job-name=dmc-sample
#SBATCH --array=0-3
#SBATCH --cpus-per-task=4
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=dmc-%A_%a.log
set -euo pipefail
DMC=${DMC:-dmc}
DMC_OUT=${DMC_OUT:-shards}
DMC_ARGS=${DMC_ARGS:---mode all -n 250000 --sampler dpm++2m --steps 50}
mkdir -p "$DMC_OUT"
# DMC_ARGS is split into words on purpose: it holds several flags.
# shellcheck disable=SC2086
exec "$DMC" sample $DMC_ARGS --shard auto --threads "${SLURM_CPUS_PER_TASK:-1}" \
    -o "$DMC_OUT/shard-$SLURM_ARRAY_TASK_ID.safetensors"
