#!/usr/bin/env bash
# The nightly regeneration on a Slurm cluster:
#   1. `mesh2nerf lock --check` on the submitting host: inputs that changed unannounced stop
#      the night before anything is queued;
#   2. a job array of PARTITIONS partitioned bakes into one shared output folder (bake.sbatch);
#   3. the index step `--dependency=afterany` on the whole array (index.sbatch), so failures
#      are reported too.
# With WAIT=1 it then waits for the index job and checks every job's final state (not sbatch's
# exit code: a cancelled dependent job exits 0), printing one line per job; exit 1 unless all
# are COMPLETED.
#
# Settings (environment): MANIFEST (manifests/shared-real.json), OUT (the manifest's own out),
# PARTITIONS (4), BIN (target/release/mesh2nerf, made absolute), DATA_ROOT, LOCK (the lock file
# to check; "none" skips the check), LOGS (OUT/.slurm-logs, or runs/slurm-logs), SBATCH_ARGS
# (extra sbatch options, e.g. "--partition=batch --time=02:00:00"), CPUS (cores per task, 1),
# WAIT (0). Slurm's own variables (SLURM_CONF) pass through.
set -euo pipefail
cd "$(dirname "$0")/../.."
MANIFEST=${MANIFEST:-manifests/shared-real.json}
PARTITIONS=${PARTITIONS:-4}
BIN=$(realpath "${BIN:-target/release/mesh2nerf}")
CPUS=${CPUS:-1}
WAIT=${WAIT:-0}
[ -x "$BIN" ] || { echo "nightly.sh: no mesh2nerf binary at $BIN (make build)" >&2; exit 2; }
case "$PARTITIONS" in ''|*[!0-9]*|0) echo "nightly.sh: PARTITIONS must be a whole number >= 1" >&2; exit 2 ;; esac

if [ "${LOCK:-}" != none ]; then
    lockargs=()
    [ -n "${LOCK:-}" ] && lockargs=(--lock "$LOCK")
    [ -n "${DATA_ROOT:-}" ] && lockargs+=(--data-root "$DATA_ROOT")
    "$BIN" lock --check "${lockargs[@]}"
fi

LOGS=${LOGS:-${OUT:+$OUT/.slurm-logs}}
LOGS=${LOGS:-runs/slurm-logs}
mkdir -p "$LOGS"
export MESH2NERF_BIN="$BIN" MESH2NERF_MANIFEST=$(realpath "$MANIFEST")
export MESH2NERF_OUT=${OUT:+$(realpath -m "$OUT")}
# mesh2nerf reads the data root from MESH2NERF_DATA_ROOT (an empty one is an error).
if [ -n "${DATA_ROOT:-}" ]; then export MESH2NERF_DATA_ROOT=$(realpath "$DATA_ROOT"); fi
# shellcheck disable=SC2086
array=$(sbatch --parsable --array="0-$((PARTITIONS - 1))" --cpus-per-task="$CPUS" \
    --output="$LOGS/bake_%A_%a.log" ${SBATCH_ARGS:-} deploy/slurm/bake.sbatch)
array=${array%%;*}
# shellcheck disable=SC2086
index=$(sbatch --parsable --dependency="afterany:$array" --output="$LOGS/index_%j.log" \
    ${SBATCH_ARGS:-} deploy/slurm/index.sbatch)
index=${index%%;*}
echo "submitted bake array $array (${PARTITIONS} tasks) and index job $index; logs in $LOGS"
[ "$WAIT" = 1 ] || exit 0

# Every task's state, from the controller (no accounting database is assumed).
states() { scontrol show job "$1" 2>/dev/null | grep -o 'JobState=[A-Z_]*' | cut -d= -f2; }
while :; do
    s=$(states "$index")
    case "$s" in COMPLETED|FAILED|CANCELLED|TIMEOUT|NODE_FAIL|OUT_OF_MEMORY|PREEMPTED|BOOT_FAIL|DEADLINE) break ;; esac
    [ -z "$s" ] && { echo "nightly.sh: the controller no longer knows job $index" >&2; exit 1; }
    sleep 1
done
ok=1
i=0
for st in $(states "$array"); do
    echo "bake task $i: $st"
    [ "$st" = COMPLETED ] || ok=0
    i=$((i + 1))
done
[ "$i" = "$PARTITIONS" ] || { echo "nightly.sh: $i task states for $PARTITIONS tasks" >&2; ok=0; }
echo "index job $index: $(states "$index")"
[ "$(states "$index")" = COMPLETED ] || ok=0
cat "$LOGS/index_$index.log"
[ "$ok" = 1 ]
