"""Whole bake per view against Blender's render of the same views, side by side in one run.

For each mesh: 32 seeded cameras at 128x128 (tests/crosscheck/make_cameras.py). Blender 5.0.1
(bpy, Cycles on the CPU, 1 sample, Depth + Diffuse Color passes to a multilayer EXR) renders them
with tests/crosscheck/blender_render.py; the baker bakes them with `mesh2nerf bake --mesh
--cameras` (all hits, Phong shading, 64 samples with alphas, shard, colour PNG, depth EXR and
camera files per view). Both on 1 and 2 threads. Prints a Markdown table and writes JSON.

Usage: .venv-blender/bin/python benches/bake_vs_blender.py --bin target/release/mesh2nerf \
           --out docs/bench-data/bake_vs_blender.json
"""
import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
MESHES = {
    "kenney-sedan": "../shared/meshes/kenney-car-kit/obj/sedan.obj",
    "milk-truck-glb": "../shared/meshes/khronos-CesiumMilkTruck/glTF-Binary/CesiumMilkTruck.glb",
    "cat-statue": "../shared/meshes/polyhaven-concrete_cat_statue/concrete_cat_statue_1k.obj",
    "sheen-chair": "../shared/meshes/khronos-SheenChair/glTF/SheenChair.gltf",
    "stanford-bunny": "../shared/meshes/common-3d-test-models/stanford-bunny.obj",
}
N_VIEWS = 32
SIZE = 128


def run(cmd, **kw):
    p = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if p.returncode != 0:
        sys.exit(f"{' '.join(map(str, cmd))} failed:\n{p.stdout}\n{p.stderr}")
    return p


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=str(REPO / "target/release/mesh2nerf"))
    ap.add_argument("--out", default=str(REPO / "docs/bench-data/bake_vs_blender.json"))
    args = ap.parse_args()
    py = sys.executable
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, rel in MESHES.items():
            mesh = (REPO / rel).resolve()
            cams = tmp / f"{name}.json"
            run([py, REPO / "tests/crosscheck/make_cameras.py", "--out", cams, "--n", str(N_VIEWS),
                 "--radius", "2.7", "--size", str(SIZE), "--fov", "50", "--seed", "11"])
            for threads in (1, 2):
                bdir = tmp / f"blender-{name}-{threads}"
                run([py, REPO / "tests/crosscheck/blender_render.py", "--mesh", mesh, "--cameras", cams,
                     "--out", bdir, "--threads", str(threads)])
                meta = json.loads((bdir / "meta.json").read_text())
                blender_view = meta["timing"]["render_s_mean_after_first"] if "timing" in meta else meta["render_s_mean_after_first"]
                odir = tmp / f"ours-{name}-{threads}"
                t0 = time.perf_counter()
                run([args.bin, "bake", "--mesh", mesh, "--cameras", cams, "--out", odir,
                     "--threads", str(threads), "--quiet"])
                wall = time.perf_counter() - t0
                scene = next(p for p in odir.iterdir() if p.is_dir())
                rec = json.loads((scene / "scene.json").read_text())
                steady = (rec["timings"]["trace_s"] + rec["timings"]["write_s"]) / N_VIEWS
                rows.append({
                    "mesh": name, "triangles": rec["mesh_stats"]["triangles"], "threads": threads,
                    "views": N_VIEWS, "size": SIZE,
                    "blender_s_per_view": blender_view,
                    "ours_wall_s_per_view": wall / N_VIEWS,
                    "ours_steady_s_per_view": steady,
                    "ours_trace_s_per_view": rec["timings"]["trace_s"] / N_VIEWS,
                    "speedup_wall": blender_view / (wall / N_VIEWS),
                    "speedup_steady": blender_view / steady,
                })
                r = rows[-1]
                print(f"{name} x{threads}: blender {1e3 * blender_view:.1f} ms/view, ours {1e3 * r['ours_wall_s_per_view']:.2f} "
                      f"(steady {1e3 * steady:.2f}, tracing {1e3 * r['ours_trace_s_per_view']:.2f}) -> "
                      f"{r['speedup_wall']:.1f}x ({r['speedup_steady']:.1f}x steady)", file=sys.stderr)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "rows": rows}, indent=1) + "\n")
    print("| mesh | triangles | threads | Blender ms/view | ours ms/view (whole bake) | ours ms/view (steady) | of which tracing | speed-up (whole) | speed-up (steady) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['mesh']} | {r['triangles']} | {r['threads']} | {1e3 * r['blender_s_per_view']:.1f} | "
              f"{1e3 * r['ours_wall_s_per_view']:.2f} | {1e3 * r['ours_steady_s_per_view']:.2f} | "
              f"{1e3 * r['ours_trace_s_per_view']:.2f} | {r['speedup_wall']:.1f}x | {r['speedup_steady']:.1f}x |")


if __name__ == "__main__":
    main()
