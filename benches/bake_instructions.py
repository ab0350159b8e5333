"""Instructions per baked view, and where they go: one or more mesh2nerf binaries baking the same
views under valgrind's cachegrind. Counts do not depend on the machine's load, which on this VM
moves a bake's time by 15-40% between minutes; a change that removes instructions from a
compute-bound phase shows here first, and its time is then checked with benches/bake_ab.py.

Usage: .venv/bin/python benches/bake_instructions.py --bin BIN [--bin OTHER ...] --out FILE.json

Each binary bakes 8 and then 16 views (128², fov 50, radius 2.7, seed 11: the cameras of
benches/bake_ab.py, one shard), one thread, under `valgrind --tool=cachegrind --cache-sim=no`;
the difference of the two runs, over 8, is one view's work in steady state: loading, hashing and
sorting the mesh cancel out. Per mesh and binary it records that count and the functions with
the most of it (cg_diff of the two runs). The output is one JSON file.
"""
import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from raycast_instructions import cachegrind  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MESHES = {
    "kenney-sedan": "../shared/meshes/kenney-car-kit/obj/sedan.obj",
    "sheen-chair": "../shared/meshes/khronos-SheenChair/glTF/SheenChair.gltf",
    "stanford-bunny": "../shared/meshes/common-3d-test-models/stanford-bunny.obj",
}
VIEWS = (8, 16)


def top_functions(a: Path, b: Path, work: Path, n: int = 12) -> list[tuple[str, float]]:
    """The functions with the most instructions in run b minus run a, per view."""
    diff = work / "diff.out"
    subprocess.run(["cg_diff", str(a), str(b)], check=True, stdout=diff.open("w"), stderr=subprocess.DEVNULL)
    text = subprocess.run(["cg_annotate", "--auto=no", "--threshold=0.01", str(diff)], check=True,
                          capture_output=True, text=True).stdout
    per_fn: dict[str, int] = {}
    for line in text.splitlines():
        m = re.match(r"\s*([\d,]+) \(\s*[\d.]+%\)\s+(.*)", line)
        if not m or "PROGRAM TOTALS" in line:
            continue
        name = m.group(2).split(":", 1)[-1].split(" [")[0]
        per_fn[name] = per_fn.get(name, 0) + int(m.group(1).replace(",", ""))
    extra_views = VIEWS[1] - VIEWS[0]
    return [(k, v / extra_views) for k, v in sorted(per_fn.items(), key=lambda kv: -kv[1])[:n]]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", action="append", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    if not shutil.which("valgrind"):
        raise SystemExit("needs valgrind (make bench-instructions installs it)")
    work = Path(tempfile.mkdtemp())
    res = {"views": list(VIEWS), "meshes": {}}
    for name, rel in MESHES.items():
        mesh = (ROOT / rel).resolve()
        res["meshes"][name] = {}
        for binary in args.bin:
            runs, counts = [], []
            for n in VIEWS:
                cams = work / f"cams{n}.json"
                if not cams.exists():
                    subprocess.run([str(ROOT / ".venv/bin/python"), str(ROOT / "tests/crosscheck/make_cameras.py"), "--out",
                                    cams, "--n", str(n), "--radius", "2.7", "--size", "128", "--fov", "50", "--seed", "11"],
                                   check=True, capture_output=True)
                out, cg = work / f"o{n}", work / f"cg{n}.out"
                shutil.rmtree(out, ignore_errors=True)
                counts.append(cachegrind([binary, "bake", "--mesh", mesh, "--cameras", cams, "--out", out, "--threads", "1",
                                          "--quiet"], out=cg, branches=False)["instructions"])
                runs.append(cg)
            per_view = (counts[1] - counts[0]) / (VIEWS[1] - VIEWS[0])
            top = top_functions(runs[0], runs[1], work)
            res["meshes"][name][binary] = {"instructions_per_view": per_view, "top": top}
            print(f"{name} {binary}: {per_view / 1e6:.2f}M instructions per view; "
                  + ", ".join(f"{f.split('::')[-1][:40]} {v / 1e6:.2f}M" for f, v in top[:5]), flush=True)
    Path(args.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
