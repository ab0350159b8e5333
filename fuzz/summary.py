"""fuzz/out/summary.json from each target's AFL statistics and findings: python3 summary.py TARGET...
(run from fuzz/; fuzz/run.sh calls it)."""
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
