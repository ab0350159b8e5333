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
bin=target/release/fuzz
export AFL_SKIP_CPUFREQ=1 AFL_NO_UI=1 AFL_I_DONT_CARE_ABOUT_MISSING_CRASHES=1 AFL_NO_AFFINITY=1
run_one() {
  local t=$1
  mkdir -p out/"$t"
  # -V: stop after the time; an existing output folder resumes its queue (-i -).
  local input=out/seeds/"$t"
  [ -f out/"$t"/default/fuzzer_stats ] && input=-
  cargo afl fuzz -V "$seconds" -m 1024 -t 2000 -i "$input" -o out/"$t" -- "$bin" "$t" > out/"$t"/afl.log 2>&1 ||
    { echo "afl-fuzz $t failed:"; tail -20 out/"$t"/afl.log; return 1; }
  echo "$t done"
}
export -f run_one
export seconds bin
printf '%s\n' "$@" | xargs -P "$jobs" -I{} bash -c 'run_one {}'
rm -rf /dev/shm/mesh2nerf-fuzz-* 2>/dev/null || true
python3 - "$@" <<'PY'
import json, sys
from pathlib import Path
rows = []
for t in sys.argv[1:]:
    d = Path("out") / t / "default"
    stats = dict(l.split(":", 1) for l in (d / "fuzzer_stats").read_text().splitlines() if ":" in l)
    stats = {k.strip(): v.strip() for k, v in stats.items()}
    found = {k: sorted(p.name for p in (d / k).iterdir() if p.name != "README.txt") for k in ("crashes", "hangs")}
    rows.append({"target": t, "execs": int(stats["execs_done"]), "seconds": int(stats["run_time"]),
                 "execs_per_s": float(stats["execs_per_sec"]), "corpus": int(stats["corpus_count"]),
                 "edges_found": stats.get("edges_found"), "bitmap_cvg": stats.get("bitmap_cvg"),
                 "crashes": found["crashes"], "hangs": found["hangs"]})
    print(f"{t}: {rows[-1]['execs']} execs in {rows[-1]['seconds']} s, corpus {rows[-1]['corpus']}, "
          f"{len(found['crashes'])} crashes, {len(found['hangs'])} hangs")
Path("out/summary.json").write_text(json.dumps(rows, indent=1) + "\n")
PY
