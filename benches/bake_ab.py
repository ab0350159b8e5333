"""Two mesh2nerf binaries baking the same views, alternating, --threads threads (1 unless given):
the trace phase and the steady per-view time of each (best of --rounds, and the median), and
the process's wall time and load phase, for a change that should make the bake faster. The
order within a round alternates (old first, then new first), so a slow spell of this machine
falls on both.

Usage: .venv/bin/python benches/bake_ab.py --old OLD_BIN --new NEW_BIN --out FILE.json [--threads N]
           [--mesh NAME=PATH ...]
(build the old binary from the commit before the change and copy it away first). --mesh, repeated,
replaces the default meshes (paths relative to the repository, like the defaults).
"""
import argparse
import json
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MESHES = {
    "kenney-sedan": "../shared/meshes/kenney-car-kit/obj/sedan.obj",
    "sheen-chair": "../shared/meshes/khronos-SheenChair/glTF/SheenChair.gltf",
    "stanford-bunny": "../shared/meshes/common-3d-test-models/stanford-bunny.obj",
}
VIEWS = 32


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--old", required=True)
    ap.add_argument("--new", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--mesh", action="append", default=[], help="NAME=PATH (repeatable; default: the three below)")
    args = ap.parse_args()
    meshes = dict(m.split("=", 1) for m in args.mesh) if args.mesh else MESHES
    tmp = Path(tempfile.mkdtemp())
    res = {}
    for name, rel in meshes.items():
        mesh = (ROOT / rel).resolve()
        cams = tmp / f"{name}.json"
        subprocess.run([str(ROOT / ".venv/bin/python"), str(ROOT / "tests/crosscheck/make_cameras.py"), "--out", cams,
                        "--n", str(VIEWS), "--radius", "2.7", "--size", "128", "--fov", "50", "--seed", "11"],
                       check=True, capture_output=True)
        best, runs, wall, load = {}, {"old": [], "new": []}, {"old": [], "new": []}, {"old": [], "new": []}
        pair = (("old", args.old), ("new", args.new))
        for rnd in range(args.rounds):
            for label, binary in pair if rnd % 2 == 0 else pair[::-1]:
                out = tmp / f"{name}-{label}-{rnd}"
                t0 = time.perf_counter()
                subprocess.run([binary, "bake", "--mesh", mesh, "--cameras", cams, "--out", out, "--threads", str(args.threads),
                                "--quiet"], check=True, capture_output=True)
                wall[label].append(time.perf_counter() - t0)
                scene = next(p for p in out.iterdir() if p.is_dir())
                t = json.loads((scene / "scene.json").read_text())["timings"]
                load[label].append(t["load_s"])
                one = (t["trace_s"] / VIEWS, t["write_s"] / VIEWS)
                runs[label].append(one)
                best[label] = min(best.get(label, (9e9, 9e9)), one)
                shutil.rmtree(out)
        med = {k: statistics.median(sum(r) for r in v) for k, v in runs.items()}
        res[name] = {k: {"trace_s_per_view": v[0], "write_s_per_view": v[1], "steady_s_per_view_median": med[k],
                         "runs": runs[k], "wall_s": wall[k], "load_s": load[k]} for k, v in best.items()}
        o, n = best["old"], best["new"]
        print(f"{name}: tracing ms/view old {1e3 * o[0]:.2f} new {1e3 * n[0]:.2f} ({o[0] / n[0]:.2f}x); steady old "
              f"{1e3 * sum(o):.2f} new {1e3 * sum(n):.2f} ({sum(o) / sum(n):.2f}x); median steady old "
              f"{1e3 * med['old']:.2f} new {1e3 * med['new']:.2f} ({med['old'] / med['new']:.2f}x); whole process ms "
              f"best/median old {1e3 * min(wall['old']):.0f}/{1e3 * statistics.median(wall['old']):.0f} new "
              f"{1e3 * min(wall['new']):.0f}/{1e3 * statistics.median(wall['new']):.0f}; load ms old "
              f"{1e3 * min(load['old']):.0f}/{1e3 * statistics.median(load['old']):.0f} new "
              f"{1e3 * min(load['new']):.0f}/{1e3 * statistics.median(load['new']):.0f}", flush=True)
    Path(args.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
