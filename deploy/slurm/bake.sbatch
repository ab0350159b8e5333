#!/usr/bin/env bash
#SBATCH --job-name=mesh2nerf-bake
#SBATCH --cpus-per-task=1
# One task of the nightly job array: bakes the partition that its array index names
# (`--partition auto` reads SLURM_ARRAY_TASK_ID and its companions and refuses arrays whose
# tasks do not number 0..N-1). Submitted by deploy/slurm/nightly.sh, which sets:
#   MESH2NERF_BIN, MESH2NERF_MANIFEST, MESH2NERF_OUT (may be empty: the manifest's own out);
#   MESH2NERF_DATA_ROOT, where set, is read by mesh2nerf itself.
# A scene that fails is recorded for the index step and makes this task exit 1; the others bake.
set -euo pipefail
args=(bake --manifest "$MESH2NERF_MANIFEST" --partition auto --threads "${SLURM_CPUS_PER_TASK:-1}")
[ -n "${MESH2NERF_OUT:-}" ] && args+=(--out "$MESH2NERF_OUT")
echo "task ${SLURM_ARRAY_TASK_ID:-?} of job ${SLURM_ARRAY_JOB_ID:-?} on $(hostname -s): ${args[*]}"
exec "$MESH2NERF_BIN" "${args[@]}"
