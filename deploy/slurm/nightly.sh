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
# Settings (environment; paths relative to where it is run): MANIFEST
# (manifests/shared-real.json), OUT (a folder or s3://bucket/prefix; the manifest's own out by
# default), PARTITIONS (4), BIN (target/release/mesh2nerf), DATA_ROOT, LOCK (the lock file to
# check every manifest's inputs against, datasets.lock by default; "none" skips the check),
# LOGS (OUT/.slurm-logs for a folder, runs/slurm-logs otherwise), SBATCH_ARGS
# (extra sbatch options, e.g. "--partition=batch --time=02:00:00"), CPUS (cores per task, 1),
# WAIT (0). Slurm's own variables (SLURM_CONF) pass through.
set -euo pipefail
# Paths given relative to where the script is run from; then run from the repository.
abs() { case "$1" in s3://*) printf '%s' "$1" ;; *) realpath -m "$1" ;; esac; }
REPO=$(realpath "$(dirname "$0")/../..")
MANIFEST=$(abs "${MANIFEST:-$REPO/manifests/shared-real.json}")
[ -n "${OUT:-}" ] && OUT=$(abs "$OUT")
[ -n "${LOGS:-}" ] && LOGS=$(abs "$LOGS")
[ -n "${LOCK:-}" ] && [ "$LOCK" != none ] && LOCK=$(abs "$LOCK")
[ -n "${DATA_ROOT:-}" ] && DATA_ROOT=$(abs "$DATA_ROOT")
BIN=$(abs "${BIN:-$REPO/target/release/mesh2nerf}")
cd "$REPO"
PARTITIONS=${PARTITIONS:-4}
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

# The tasks' logs: beside a folder output, under runs/ for a bucket or the manifest's own out.
case "${OUT:-}" in
    ''|s3://*) LOGS=${LOGS:-$REPO/runs/slurm-logs} ;;
    *) LOGS=${LOGS:-$OUT/.slurm-logs} ;;
esac
mkdir -p "$LOGS"
export MESH2NERF_BIN="$BIN" MESH2NERF_MANIFEST="$MANIFEST" MESH2NERF_OUT="${OUT:-}"
# mesh2nerf reads the data root from MESH2NERF_DATA_ROOT (an empty one is an error).
if [ -n "${DATA_ROOT:-}" ]; then export MESH2NERF_DATA_ROOT="$DATA_ROOT"; fi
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

# Every task's state, from the controller, remembered as it is seen: the controller forgets a
# finished job after MinJobAge (300 s by default), long before a big array's index step ends.
# No accounting database is assumed.
declare -A task_state
index_state=""
poll() {
    local line id st
    while read -r line; do
        id=$(grep -o 'ArrayTaskId=[0-9]*' <<<"$line" | cut -d= -f2) || true
        st=$(grep -o 'JobState=[A-Z_]*' <<<"$line" | cut -d= -f2) || true
        [ -n "$id" ] && [ -n "$st" ] && task_state[$id]=$st
    done < <(scontrol -o show job "$array" 2>/dev/null || true)
    st=$(scontrol -o show job "$index" 2>/dev/null | grep -o 'JobState=[A-Z_]*' | cut -d= -f2) || true
    [ -n "$st" ] && index_state=$st
    return 0
}
final() { case "$1" in COMPLETED|FAILED|CANCELLED|TIMEOUT|NODE_FAIL|OUT_OF_MEMORY|PREEMPTED|BOOT_FAIL|DEADLINE) return 0 ;; *) return 1 ;; esac; }
unknown=0
while :; do
    poll
    final "$index_state" && break
    if [ -z "$index_state" ]; then
        unknown=$((unknown + 1))
        [ "$unknown" -ge 30 ] && { echo "nightly.sh: the controller does not know job $index" >&2; exit 1; }
    fi
    sleep 1
done
ok=1
for i in $(seq 0 $((PARTITIONS - 1))); do
    st=${task_state[$i]:-UNKNOWN}
    echo "bake task $i: $st"
    [ "$st" = COMPLETED ] || ok=0
done
echo "index job $index: $index_state"
[ "$index_state" = COMPLETED ] || ok=0
cat "$LOGS/index_$index.log" 2>/dev/null || true
[ "$ok" = 1 ]
