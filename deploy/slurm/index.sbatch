#!/usr/bin/env bash
#SBATCH --job-name=mesh2nerf-index
#SBATCH --cpus-per-task=1
# The nightly job's last step, run `afterany` the bake array (so it runs, and reports, when a
# task failed): writes OUT/index.json and OUT/index-report.json, and exits 1 when a scene
# failed or is missing (a task that died before its scenes), so the job shows FAILED.
set -euo pipefail
args=(index --manifest "$MESH2NERF_MANIFEST")
[ -n "${MESH2NERF_OUT:-}" ] && args+=(--out "$MESH2NERF_OUT")
exec "$MESH2NERF_BIN" "${args[@]}"
