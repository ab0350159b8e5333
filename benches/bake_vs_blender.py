"""Whole bake per view against Blender's render of the same views, side by side in one run.

For each mesh: 32 seeded cameras at 128x128 (tests/crosscheck/make_cameras.py). Blender 5.0.1
(bpy, Cycles on the CPU, 1 sample, Depth + Diffuse Color passes to a multilayer EXR) renders them
with tests/crosscheck/blender_render.py; the baker bakes them with `mesh2nerf bake --mesh
--cameras` (all hits, Phong shading, 64 samples with alphas, shard, colour PNG, depth EXR and
camera files per view). Both on 1 and 2 threads. Prints a Markdown table and writes JSON.

With them, on the same views' pixel rays (`mesh2nerf raycast --cameras`), what the closest hit
alone costs per view: native Embree's rtcIntersect1 (benches/embree_native.c, the default,
fastest single-ray mode), our BVH, and our camera kernel (`--kernel camera`, the bake's own way
of finding a view's hits: each triangle projected and tested against the pixels it covers; its
closest hits are checked to be the BVH's to the bit). A bake at 20x Blender has Blender's time / 20 for all of
its work, and the closest hit is only the first part of that work (the bake finds up to four
hits, shades, decides 64 samples and writes a shard and three files per view), so where
Embree's closest hits alone take longer than Blender / 20, the goal is out of reach for any bake
that casts rays as fast as Embree.

Usage: .venv-blender/bin/python benches/bake_vs_blender.py --bin target/release/mesh2nerf \
           --out docs/bench/data/bake_vs_blender.json
"""
import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "benches"))
import raycast_compare as rc  # noqa: E402
MESHES = {
    "kenney-sedan": "../shared/meshes/kenney-car-kit/obj/sedan.obj",
    "milk-truck-glb": "../shared/meshes/khronos-CesiumMilkTruck/glTF-Binary/CesiumMilkTruck.glb",
    "cat-statue": "../shared/meshes/polyhaven-concrete_cat_statue/concrete_cat_statue_1k.obj",
    "sheen-chair": "../shared/meshes/khronos-SheenChair/glTF/SheenChair.gltf",
    "stanford-bunny": "../shared/meshes/common-3d-test-models/stanford-bunny.obj",
}
N_VIEWS = 32
SIZE = 128
# tests/crosscheck/make_cameras.py's arguments for the views (benches/raycast_ab.py's "bake" set
# traces the same views' pixel rays).
CAMERA_ARGS = ["--n", str(N_VIEWS), "--radius", "2.7", "--size", str(SIZE), "--fov", "50", "--seed", "11"]


def run(cmd, **kw):
    p = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if p.returncode != 0:
        sys.exit(f"{' '.join(map(str, cmd))} failed:\n{p.stdout}\n{p.stderr}")
    return p


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=str(REPO / "target/release/mesh2nerf"))
    ap.add_argument("--out", default=str(REPO / "docs/bench/data/bake_vs_blender.json"))
    args = ap.parse_args()
    py = sys.executable
    rc.build_harness()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, rel in MESHES.items():
            mesh = (REPO / rel).resolve()
            cams = tmp / f"{name}.json"
            run([py, REPO / "tests/crosscheck/make_cameras.py", "--out", cams, *CAMERA_ARGS])
            work = tmp / f"closest-{name}"
            for threads in (1, 2):
                # The bake's rays on the bake's triangles (normalised as `bake` does), written out
                # with the triangles for the native harness.
                closest = rc.run_json([args.bin, "raycast", "--mesh", mesh, "--cameras", cams, "--normalise",
                                       "unit-cube", "--write-mesh", "--out", work, "--threads", threads, "--repeat", 5])
                t_bvh = np.load(work / "t.npy")
                camera = rc.run_json([args.bin, "raycast", "--mesh", mesh, "--cameras", cams, "--normalise",
                                      "unit-cube", "--kernel", "camera", "--out", work / "camera", "--threads",
                                      threads, "--repeat", 5])
                if np.load(work / "camera" / "t.npy").tobytes() != t_bvh.tobytes():
                    sys.exit(f"{name}: the camera kernel's closest hits are not the BVH's")
                native = rc.run_native(work, work / "rays.npy", work / "native.npy", threads, 5, "single")
                agree = rc.agreement(t_bvh, native["t"])["hit_agreement"]
                if agree < 0.999:
                    sys.exit(f"{name}: ours and native Embree agree on only {agree:.4%} of the hits")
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
                    "budget_20x_s_per_view": blender_view / 20,
                    "native_closest_s_per_view": native["trace_s"] / N_VIEWS,
                    "ours_closest_s_per_view": closest["trace_s"] / N_VIEWS,
                    "ours_camera_closest_s_per_view": camera["trace_s"] / N_VIEWS,
                    "closest_hit_agreement": agree,
                })
                r = rows[-1]
                print(f"{name} x{threads}: blender {1e3 * blender_view:.1f} ms/view, ours {1e3 * r['ours_wall_s_per_view']:.2f} "
                      f"(steady {1e3 * steady:.2f}, tracing {1e3 * r['ours_trace_s_per_view']:.2f}) -> "
                      f"{r['speedup_wall']:.1f}x ({r['speedup_steady']:.1f}x steady); 20x budget "
                      f"{1e3 * r['budget_20x_s_per_view']:.2f} ms, closest hits alone: native Embree "
                      f"{1e3 * r['native_closest_s_per_view']:.2f}, ours {1e3 * r['ours_closest_s_per_view']:.2f} "
                      f"(camera kernel {1e3 * r['ours_camera_closest_s_per_view']:.2f})",
                      file=sys.stderr)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "rows": rows}, indent=1) + "\n")
    print("| mesh | triangles | threads | Blender ms/view | ours ms/view (whole bake) | ours ms/view (steady) | of which tracing | speed-up (whole) | speed-up (steady) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['mesh']} | {r['triangles']} | {r['threads']} | {1e3 * r['blender_s_per_view']:.1f} | "
              f"{1e3 * r['ours_wall_s_per_view']:.2f} | {1e3 * r['ours_steady_s_per_view']:.2f} | "
              f"{1e3 * r['ours_trace_s_per_view']:.2f} | {r['speedup_wall']:.1f}x | {r['speedup_steady']:.1f}x |")
    print()
    print("| mesh | threads | 20x budget: Blender / 20, ms | closest hits alone, native Embree ms/view | ours (BVH) ms/view "
          "| ours camera kernel ms/view | BVH / Embree, speed | camera kernel / Embree, speed | Embree / budget |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        native = r["native_closest_s_per_view"]
        print(f"| {r['mesh']} | {r['threads']} | {1e3 * r['budget_20x_s_per_view']:.2f} | "
              f"{1e3 * native:.2f} | {1e3 * r['ours_closest_s_per_view']:.2f} | "
              f"{1e3 * r['ours_camera_closest_s_per_view']:.2f} | {native / r['ours_closest_s_per_view']:.2f} | "
              f"{native / r['ours_camera_closest_s_per_view']:.2f} | {native / r['budget_20x_s_per_view']:.2f} |")


if __name__ == "__main__":
    main()
