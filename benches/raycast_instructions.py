"""Instructions and (simulated) branch mispredictions per ray: `mesh2nerf raycast` against native
Embree's single rays, default and robust scenes, on the same rays (valgrind's cachegrind). This
VM exposes no hardware counters, and its speed drifts by 20-40% between minutes, so counts that
do not depend on the machine's load say where a gap in rays/s comes from.

Usage: .venv/bin/python benches/raycast_instructions.py --out docs/bench/data/raycast_instructions.json

Ray sets, from the camera rays of benches/raycast_compare.py (64 views x 128^2 around the mesh),
split by whether the ray hits (by our raycast): the first --hit rays that hit and the first
--miss rays that miss, in their original order. Meshes: the Kenney sedan and bunny-sub1. And
("bake", --bake-hit and --bake-miss rays) the same split of the pixel rays of bench-blender's
32 views of its five meshes, normalised as the bake does, where 30-39% of the rays hit.

Each system runs under `valgrind --tool=cachegrind --cache-sim=no --branch-sim=yes` twice, with
--repeat 1 and --repeat 2 (ours) or REPEAT 1 and 2 (the harness), one thread; the difference of
the two runs is one pass over the rays, so loading, building and writing cancel out. Per ray:
that difference over the number of rays. Both sides count everything a pass does: the query,
the per-ray loop around it and storing the results.

Valgrind does not run AVX-512, so the harness is built for x86-64-v3 and Embree is told to use
its AVX2 kernels (EMBREE_NATIVE_CONFIG=isa=avx2); natively Embree picks its AVX-512 build here.
So that the counts stand for what the speed benchmark runs, the native harness is also timed
with and without isa=avx2 on the hit rays (interleaved rounds, best of each).
"""
import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import raycast_compare as rc  # noqa: E402

HARNESS_V3 = rc.BENCH / "embree_native_v3"
WORK = rc.BENCH / "instructions"


def ray_sets(name: str, mesh: Path, work: Path, n_hit: int, n_miss: int, rays: Path | None = None,
             kind: str = "camera") -> tuple[Path, dict[str, Path]]:
    """The mesh as the harness reads it, and the hit and miss subsets of `rays` (by default
    raycast_compare's camera rays around the mesh, written to work/camera.npy)."""
    _, _, lo, hi = rc.traced_mesh(mesh, work)
    if rays is None:
        rays = work / "camera.npy"
        np.save(rays, rc.camera_rays((lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)))
    all_rays = np.load(rays)
    t = rc.run_ours(mesh, rays, work / f"{kind}_out", 1, 1)["t"]
    hit = np.isfinite(t)
    sets = {}
    for label, mask, n in [("hit", hit, n_hit), ("miss", ~hit, n_miss)]:
        subset = all_rays[mask][:n]
        if len(subset) < n:
            sys.exit(f"{name}: only {len(subset)} {kind} rays {label}, asked for {n}")
        sets[f"{kind}, {label}"] = work / f"{kind}_{label}.npy"
        np.save(sets[f"{kind}, {label}"], np.ascontiguousarray(subset))
    return work / "mesh", sets


def cachegrind(cmd: list, env: dict | None = None, out: Path | None = None, branches: bool = True) -> dict:
    """Instructions and (with `branches`) conditional/indirect branch mispredictions of one run;
    the per-line counts go to `out` when given (for cg_diff / cg_annotate), else nowhere."""
    out = out or Path(os.devnull)
    p = subprocess.run(["valgrind", "--tool=cachegrind", "--cache-sim=no", f"--branch-sim={'yes' if branches else 'no'}",
                        f"--cachegrind-out-file={out}"] + [str(c) for c in cmd],
                       capture_output=True, text=True, env={**os.environ, **(env or {})})
    if p.returncode != 0:
        sys.exit(f"failed ({p.returncode}): {' '.join(map(str, cmd))}\n{p.stderr[-3000:]}")
    num = lambda s: int(s.replace(",", ""))
    ir = re.search(r"I\s+refs:\s+([\d,]+)", p.stderr)
    mis = re.search(r"Mispredicts:\s+([\d,]+)\s+\(\s*([\d,]+) cond \+\s*([\d,]+) ind", p.stderr)
    if not ir or (branches and not mis):
        sys.exit(f"no cachegrind summary from {' '.join(map(str, cmd))}:\n{p.stderr[-3000:]}")
    res = {"instructions": num(ir.group(1))}
    if branches:
        res["mispredicts"] = num(mis.group(1))
    return res


def per_ray(run, n: int) -> dict:
    """One pass over the rays: the run with two passes minus the run with one."""
    one, two = run(1), run(2)
    return {k: (two[k] - one[k]) / n for k in one}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=rc.ROOT / "docs/bench/data/raycast_instructions.json")
    ap.add_argument("--hit", type=int, default=32768, help="camera rays that hit, per mesh")
    ap.add_argument("--miss", type=int, default=100000, help="camera rays that miss, per mesh")
    ap.add_argument("--rounds", type=int, default=5, help="rounds of the timed ISA check")
    ap.add_argument("--bake-hit", type=int, default=16384, help="bake-view rays that hit, per mesh")
    ap.add_argument("--bake-miss", type=int, default=16384, help="bake-view rays that miss, per mesh")
    ap.add_argument("--sets", default="camera,bake",
                    help="camera: the sedan's and bunny-sub1's camera rays; bake: the pixel rays of "
                         "bench-blender's views of its five meshes (raycast_compare.bake_view_sets)")
    args = ap.parse_args()
    sets_asked = args.sets.split(",")
    if unknown := [x for x in sets_asked if x not in ("camera", "bake")]:
        sys.exit(f"--sets: unknown ray sets {unknown}; the sets are camera, bake")
    if not shutil.which("valgrind"):
        sys.exit("valgrind not found (Debian: apt-get install valgrind)")
    rc.build_harness()
    rc.build_harness(HARNESS_V3, "x86-64-v3")
    rows, isa_rows = [], []
    cases = []  # (name, mesh, work, {label: rays}, harness mesh folder, whether to run the ISA check)
    if "camera" in sets_asked:
        for name, mesh in [("kenney-sedan", rc.SEDAN.resolve()), ("bunny-sub1", rc.make_bunny_sub1())]:
            mesh_dir, sets = ray_sets(name, mesh, WORK / name, args.hit, args.miss)
            cases.append((name, mesh, WORK / name, sets, mesh_dir, True))
    if "bake" in sets_asked:
        for name, mesh, work, rays in rc.bake_view_sets(WORK / "bake"):
            mesh_dir, sets = ray_sets(name, mesh, work, args.bake_hit, args.bake_miss, rays, "bake")
            cases.append((name, mesh, work, sets, mesh_dir, False))
    for name, mesh, work, sets, mesh_dir, isa_check in cases:
        for label, rays in sets.items():
            n = len(np.load(rays, mmap_mode="r"))
            row = {"mesh": name, "rays": label, "n": n}
            rc.log(f"{name} {label}: ours")
            row["ours"] = per_ray(lambda r: cachegrind(
                [rc.BIN, "raycast", "--mesh", mesh, "--rays", rays, "--out", work / "cg_out",
                 "--threads", 1, "--repeat", r]), n)
            for flags in ["none", "robust"]:
                rc.log(f"{name} {label}: native Embree, scene flags {flags}")
                row[f"native_{flags}"] = per_ray(lambda r: cachegrind(
                    [HARNESS_V3, mesh_dir / "vertices.npy", mesh_dir / "faces.npy", rays, 1, r,
                     work / "cg_t.npy", "single", flags], {"EMBREE_NATIVE_CONFIG": "isa=avx2"}), n)
            rows.append(row)
        if not isa_check:
            continue
        # Is Embree's AVX2 kernel, which valgrind can run, as fast as the AVX-512 one it picks?
        best = {"default": 0.0, "isa=avx2": 0.0}
        for _ in range(args.rounds):
            for isa in best:
                env = {**os.environ, "EMBREE_NATIVE_CONFIG": "" if isa == "default" else isa}
                p = subprocess.run([str(c) for c in [rc.HARNESS, mesh_dir / "vertices.npy", mesh_dir / "faces.npy",
                                                     sets["camera, hit"], 1, 20, work / "t.npy", "single"]],
                                   capture_output=True, text=True, env=env, check=True)
                best[isa] = max(best[isa], json.loads(p.stdout.strip().splitlines()[-1])["rays_per_s"])
        isa_rows.append({"mesh": name, "rays": "camera, hit", "mrays_per_s": {k: v / 1e6 for k, v in best.items()}})

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"system": rc.system_info(), "per_ray": rows, "native_isa": isa_rows,
                                    "args": {k: str(v) for k, v in vars(args).items()}}, indent=1) + "\n")
    print("| mesh | rays | n | ours: instructions / mispredicts | native default | native robust "
          "| ours / native default | ours / native robust |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        o, d, b = r["ours"], r["native_none"], r["native_robust"]
        cell = lambda x: f"{x['instructions']:.0f} / {x['mispredicts']:.2f}"
        print(f"| {r['mesh']} | {r['rays']} | {r['n']:,} | {cell(o)} | {cell(d)} | {cell(b)} "
              f"| {o['instructions'] / d['instructions']:.2f} | {o['instructions'] / b['instructions']:.2f} |")
    print()
    print("| mesh | rays | native single, its default ISA (Mrays/s) | with isa=avx2 | ratio |")
    print("|---|---|---:|---:|---:|")
    for r in isa_rows:
        m = r["mrays_per_s"]
        print(f"| {r['mesh']} | {r['rays']} | {m['default']:.2f} | {m['isa=avx2']:.2f} "
              f"| {m['isa=avx2'] / m['default']:.2f} |")


if __name__ == "__main__":
    main()
