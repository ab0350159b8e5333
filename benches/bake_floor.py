"""The bake of a view against its floor (issue 26): what no bake of the same output can beat.

Per mesh, image size and thread count, measured in one run, rounds interleaved, best of each:

- the floor of a view = native Embree's closest hit for every pixel of the view
  (benches/embree_native.c, rtcIntersect1, the harness of bench-raycast) + writing the view's
  output bytes (every file the steady work wrote, the surface samples excepted, over the
  views) into the page cache with
  `dd if=/dev/zero bs=1M` (its own reported time);
- ours = `mesh2nerf bake` of the same cameras (a manifest with a camera list: K = 4 hits, Phong,
  32 + 32 samples and alphas, format-3 shards, and the depth renderer's PNG, EXR and camera files
  per view), per view: the steady work (`timings.trace_s + write_s`: hits, shading, samples,
  encoding, checksums, writes) and the whole process's wall time over the views (start, mesh
  loading and the camera kernel's setup included);
- the same bake with `layouts: []` (shards only, no PNG and EXR), the faster setting for users
  who read only the shards;
- the parts of the steady work from scene.json (`timings.parts`): the camera kernel's hits and
  the shading with samples (CPU seconds, shown per thread), the per-view files and the shards
  (wall seconds), each against the floor.

Goal: steady work ≤ 1.3 × floor at 128² and 512², on the 12 Kenney cars and the Stanford bunny,
1 and 2 threads. The floor takes each of its two parts' best round; ours the round with the best
steady time, every part from that round. Prints Markdown tables and writes JSON.

Usage: .venv/bin/python benches/bake_floor.py --bin target/release/mesh2nerf \
           --json docs/bench/data/bake_floor.json [--meshes DIR] [--rounds 3] [--quick]
"""
import argparse
import json
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "benches"))
import raycast_compare as rc  # noqa: E402

KENNEY = ["ambulance", "firetruck", "garbage-truck", "hatchback-sports", "race-future", "race", "sedan", "suv", "taxi",
          "tractor", "truck", "van"]
# (image size, views): about 0.5 M rays per bake at 128², 2 M at 512².
SIZES = [(128, 32), (512, 8)]
GOAL = 1.3


def dd_seconds(path: Path, n_bytes: int) -> float:
    """dd's own time for writing n_bytes (rounded up to MiB) of zeros into a fresh file."""
    path.unlink(missing_ok=True)
    mib = max(1, -(-n_bytes // (1 << 20)))
    p = subprocess.run(["dd", "if=/dev/zero", f"of={path}", "bs=1M", f"count={mib}"], capture_output=True, text=True,
                       check=True)
    m = re.search(r"copied, ([0-9.e+-]+) s", p.stderr)
    path.unlink()
    return float(m.group(1)) * n_bytes / (mib << 20)


def bake(bin_path: str, mesh: Path, cams: Path, out: Path, threads: int, layouts: list | None) -> dict:
    """One forced bake of `mesh` from camera list `cams`; its record, wall time and bytes."""
    config = {"cameras": {"rig": "list", "file": str(cams)}}
    if layouts is not None:
        config["layouts"] = layouts
    manifest = out.with_suffix(".json")
    manifest.write_text(json.dumps({"name": "floor", "out": str(out), "defaults": config,
                                    "scenes": [{"name": "m", "mesh": str(mesh)}]}))
    t0 = time.perf_counter()
    subprocess.run([bin_path, "bake", "--manifest", str(manifest), "--threads", str(threads), "--force", "--quiet"],
                   check=True)
    wall = time.perf_counter() - t0
    rec = json.loads((out / "m/scene.json").read_text())
    # What the steady work writes: every file but the surface samples (written in `surface_s`).
    written = sum(p.stat().st_size for p in (out / "m").rglob("*") if p.is_file() and p.name != "surface.safetensors")
    return {"rec": rec, "wall_s": wall, "bytes": written}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=str(REPO / "target/release/mesh2nerf"))
    ap.add_argument("--meshes", default=str(REPO / "../shared/meshes"))
    ap.add_argument("--json", default=str(REPO / "docs/bench/data/bake_floor.json"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="two cars and the bunny only")
    args = ap.parse_args()
    root = Path(args.meshes).resolve()
    meshes = {f"kenney-{n}": root / f"kenney-car-kit/obj/{n}.obj" for n in KENNEY}
    meshes["stanford-bunny"] = root / "common-3d-test-models/stanford-bunny.obj"
    if args.quick:
        meshes = {k: v for k, v in meshes.items() if k in ("kenney-sedan", "kenney-suv", "stanford-bunny")}
    rc.build_harness()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:  # outside the repository: no lock applies
        tmp = Path(tmp)
        for size, views in SIZES:
            cams = tmp / f"cams-{size}.json"
            subprocess.run([sys.executable, REPO / "tests/crosscheck/make_cameras.py", "--out", cams, "--n", str(views),
                            "--radius", "2.7", "--size", str(size), "--fov", "50", "--seed", "11"], check=True)
            for name, mesh in meshes.items():
                work = tmp / f"rays-{name}-{size}"
                # The bake's pixel rays on the bake's (normalised) triangles, for the native harness.
                rc.run_json([args.bin, "raycast", "--mesh", mesh, "--cameras", cams, "--normalise", "unit-cube",
                             "--write-mesh", "--out", work, "--threads", 1, "--repeat", 1])
                for threads in (1, 2):
                    # The floor's parts: each one's best round. Ours: the round with the best steady
                    # time, all of its parts from that round (and the same for the shards-only bake).
                    best, ours, ours_shards = {}, None, None
                    for _ in range(args.rounds):
                        native = rc.run_native(work, work / "rays.npy", work / "native.npy", threads, 3, "single")
                        full = bake(args.bin, mesh, cams, tmp / "full", threads, None)
                        shards = bake(args.bin, mesh, cams, tmp / "shards", threads, [])
                        write = dd_seconds(tmp / "dd.bin", full["bytes"])
                        write_shards = dd_seconds(tmp / "dd.bin", shards["bytes"])
                        t = full["rec"]["timings"]
                        ts = shards["rec"]["timings"]
                        floor = {"native_closest_s": native["trace_s"], "dd_write_s": write,
                                 "dd_write_shards_s": write_shards}
                        for k, v in floor.items():
                            best[k] = min(best.get(k, float("inf")), v)
                        mine = {"steady_s": t["trace_s"] + t["write_s"], "wall_s": full["wall_s"],
                                "trace_s": t["trace_s"], "write_s": t["write_s"],
                                **{f"part_{k}": v for k, v in t["parts"].items()}}
                        if ours is None or mine["steady_s"] < ours["steady_s"]:
                            ours = mine
                        mine = {"shards_only_steady_s": ts["trace_s"] + ts["write_s"], "shards_only_wall_s": shards["wall_s"]}
                        if ours_shards is None or mine["shards_only_steady_s"] < ours_shards["shards_only_steady_s"]:
                            ours_shards = mine
                    best.update(ours)
                    best.update(ours_shards)
                    row = {"mesh": name, "size": size, "views": views, "threads": threads,
                           "triangles": full["rec"]["mesh_stats"]["triangles"], "bytes": full["bytes"],
                           "bytes_shards_only": shards["bytes"], "bytes_per_ray": full["rec"]["bytes"]["per_ray"],
                           **{k: v / views for k, v in best.items()}}
                    row["floor_s"] = row["native_closest_s"] + row["dd_write_s"]
                    row["floor_shards_only_s"] = row["native_closest_s"] + row["dd_write_shards_s"]
                    row["steady_over_floor"] = row["steady_s"] / row["floor_s"]
                    row["wall_over_floor"] = row["wall_s"] / row["floor_s"]
                    row["shards_only_over_floor"] = row["shards_only_steady_s"] / row["floor_shards_only_s"]
                    rows.append(row)
                    print(f"{name} {size}² x{threads}: floor {1e3 * row['floor_s']:.2f} ms/view (Embree "
                          f"{1e3 * row['native_closest_s']:.2f} + dd {1e3 * row['dd_write_s']:.2f}), ours "
                          f"{1e3 * row['steady_s']:.2f} steady ({row['steady_over_floor']:.2f}x), "
                          f"{1e3 * row['wall_s']:.2f} whole ({row['wall_over_floor']:.2f}x); shards only "
                          f"{row['shards_only_over_floor']:.2f}x", file=sys.stderr)
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "goal": GOAL, "rows": rows},
                              indent=1) + "\n")
    print("| mesh | size | threads | floor ms/view (Embree + dd) | ours steady | ÷ floor | ours whole | ÷ floor | "
          "shards only ÷ its floor | hits (CPU/threads) | shading+samples (CPU/threads) | view files | shards |")
    print("|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        f, th = r["floor_s"], r["threads"]
        print(f"| {r['mesh']} | {r['size']} | {th} | {1e3 * f:.2f} ({1e3 * r['native_closest_s']:.2f} + "
              f"{1e3 * r['dd_write_s']:.2f}) | {1e3 * r['steady_s']:.2f} | {r['steady_over_floor']:.2f} | "
              f"{1e3 * r['wall_s']:.2f} | {r['wall_over_floor']:.2f} | {r['shards_only_over_floor']:.2f} | "
              f"{r['part_hits_cpu_s'] / th / f:.2f} | {r['part_shade_samples_cpu_s'] / th / f:.2f} | "
              f"{r['part_view_files_s'] / f:.2f} | {r['part_shards_s'] / f:.2f} |")


if __name__ == "__main__":
    main()
