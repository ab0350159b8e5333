#!/usr/bin/env bash
# Stops what start-localhost.sh started (by the PIDs it recorded); --purge also removes
# $SLURM_LOCAL_DIR.
set -uo pipefail
DIR=${SLURM_LOCAL_DIR:-/tmp/mesh2nerf-slurm}
for d in slurmd slurmctld munged; do
    f="$DIR/run/$d.pid"
    [ -s "$f" ] || continue
    pid=$(cat "$f")
    if kill -0 "$pid" 2>/dev/null; then
        kill "$pid"
        for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
        kill -0 "$pid" 2>/dev/null && kill -9 "$pid"
    fi
    rm -f "$f"
done
[ "${1:-}" = "--purge" ] && rm -rf "$DIR"
exit 0
