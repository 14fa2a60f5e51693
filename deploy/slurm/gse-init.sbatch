#!/usr/bin/env bash
# A sharded `gse init` on SLURM: a job array runs the shards (SLURM_ARRAY_TASK_ID,
# minus SLURM_ARRAY_TASK_MIN, is the shard index; SLURM_ARRAY_TASK_COUNT is checked
# against N), then a dependent job joins and verifies.
#
#   sbatch deploy/slurm/gse-init.sbatch MODEL OUT [N]
#
# What must be shared: MODEL and the folder of OUT, on storage every node mounts at
# the same path. Nothing else.
#SBATCH --job-name=gse-init-submit
#SBATCH --ntasks=1
#SBATCH --time=00:05:00
set -euo pipefail
model=${1:?usage: sbatch gse-init.sbatch MODEL OUT [N]}
out=${2:?usage: sbatch gse-init.sbatch MODEL OUT [N]}
n=${3:-4}
parts="$out.parts"
mkdir -p "$parts"
shards=$(sbatch --parsable --job-name=gse-init --array=0-$((n - 1)) \
  --cpus-per-task=8 --mem=4G --time=12:00:00 \
  --wrap "gse --no-progress init '$model' --out '$parts/part-\$SLURM_ARRAY_TASK_ID' --part env/$n --force")
sbatch --job-name=gse-join --dependency=afterok:"$shards" --cpus-per-task=2 --mem=2G --time=02:00:00 \
  --wrap "gse --no-progress join '$parts'/part-* --out '$out' && gse verify '$out' --original '$model'"
echo "submitted shards $shards (array 0-$((n - 1))) and the join after them"
