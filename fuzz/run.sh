#!/usr/bin/env bash
# Runs each fuzz target for SECONDS under AFL++ (afl.rs's afl-fuzz), FUZZ_JOBS at a time, from
# the seeds in fuzz/out/seeds/<target> (fuzz/seeds.py), and writes fuzz/out/summary.json: per
# target its executions, run time, corpus size and the crashes and hangs found.
#   fuzz/run.sh SECONDS TARGET...
# AFL's limits: 1024 MB of memory a run (a texture or accessor that claims 10^9 elements must be
# refused before it allocates) and 2 s a run (a hang).
set -euo pipefail
cd "$(dirname "$0")"
seconds=$1
shift
jobs=${FUZZ_JOBS:-2}
# The training manifest's target lives in the `learn` build (burn), built into target-learn/.
bin_for() { if [ "$1" = train_manifest ]; then echo target-learn/release/fuzz; else echo target/release/fuzz; fi; }
export AFL_SKIP_CPUFREQ=1 AFL_NO_UI=1 AFL_I_DONT_CARE_ABOUT_MISSING_CRASHES=1 AFL_NO_AFFINITY=1
# This campaign's scratch folders (the targets' files) under one base, removed however it ends.
base=/tmp
[ -d /dev/shm ] && base=/dev/shm
MESH2NERF_FUZZ_SCRATCH=$(mktemp -d "$base/mesh2nerf-fuzz-run.XXXXXX")
export MESH2NERF_FUZZ_SCRATCH
trap 'rm -rf "$MESH2NERF_FUZZ_SCRATCH"' EXIT
run_one() {
  local t=$1
  mkdir -p out/"$t"
  # -V: stop after the time; an existing output folder resumes its queue (-i -).
  local input=out/seeds/"$t"
  [ -f out/"$t"/default/fuzzer_stats ] && input=-
  cargo afl fuzz -V "$seconds" -m 1024 -t 2000 -i "$input" -o out/"$t" -- "$(bin_for "$t")" "$t" > out/"$t"/afl.log 2>&1 ||
    { echo "afl-fuzz $t failed:"; tail -20 out/"$t"/afl.log; return 1; }
  echo "$t done"
}
export -f run_one bin_for
export seconds
printf '%s\n' "$@" | xargs -P "$jobs" -I{} bash -c 'run_one {}'
python3 summary.py "$@"
