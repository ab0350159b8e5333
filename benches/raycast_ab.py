"""Interleaved A/B of `mesh2nerf raycast` builds or settings, with native Embree's single rays in
the same rounds, on the ray sets of benches/raycast_compare.py ("camera", "incoherent": the
sedan and the subdivided bunny) and on "bake": the pixel rays of bench-blender's 32 views at 128²
(benches/bake_vs_blender.py's cameras and meshes, normalised to the unit cube as the bake does),
where 30-39% of the rays hit against 17-22% in "camera".

Usage:
  .venv/bin/python benches/raycast_ab.py --variant old=OLD_BIN --variant new=target/release/mesh2nerf \\
      [--variant nothp=target/release/mesh2nerf:MIMALLOC_ALLOW_THP=0] [--rounds 8] [--threads 1,2] \\
      [--sets camera,incoherent,bake] [--native single,single-robust] --out docs/bench/data/SOMETHING.json

A variant is NAME=BINARY, optionally followed by :VAR=VALUE,... for its environment. Every round
runs each variant once (3 passes, the fastest kept), in an order that alternates between rounds,
then native Embree's rtcIntersect1 (and any other --native modes: single-robust is its watertight
mode, the guarantee ours gives). The machine's speed drifts between minutes, so a slow spell
then slows every variant alike. Prints the best and the median of each variant and their ratios
to the first variant and to native Embree. Before timing, it checks that every variant writes the
same t and triangle bits on each ray set.

This is the A/B behind the "what changed" tables of BENCHMARKS.md's ray-casting section. Run it
on a quiet machine, since a build in the background moves every number.
"""
import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import raycast_compare as rc  # noqa: E402

SETS = ("camera", "incoherent", "bake")


def parse_variant(text: str) -> tuple[str, str, dict]:
    name, rest = text.split("=", 1)
    binary, _, env = rest.partition(":")
    extra = dict(kv.split("=", 1) for kv in env.split(",") if kv)
    return name, binary, extra


def run(binary: str, env: dict, mesh: Path, rays: Path, out: Path, threads: int) -> float:
    return rc.run_ours(mesh, rays, out, threads, 3, binary=binary, env=env)["rays_per_s"] / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", action="append", required=True, help="NAME=BINARY[:VAR=VALUE,...]")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--sets", default="camera")
    ap.add_argument("--native", default="single",
                    help="native Embree modes timed in each round, comma-separated: single, single-robust "
                         "(RTC_SCENE_FLAG_ROBUST, the watertight guarantee ours gives), packet8, ...")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    variants = [parse_variant(v) for v in args.variant]
    rc.build_harness()
    results = []
    sets = args.sets.split(",")
    native_modes = args.native.split(",")
    harness_modes = sorted({m.removesuffix("-robust") for m in rc.NATIVE_MODES})
    if unknown := [m for m in native_modes if m.removesuffix("-robust") not in harness_modes]:
        sys.exit(f"--native: unknown modes {unknown}; the harness's modes are {', '.join(harness_modes)}, "
                 "each optionally with -robust")
    if unknown := [s for s in sets if s not in SETS]:
        sys.exit(f"--sets: unknown ray sets {unknown}; the sets are {', '.join(SETS)}")
    cases = []  # (mesh name, mesh file, work folder, ray set, rays file)
    for mesh_name, mesh in [("kenney-sedan", rc.SEDAN.resolve()), ("bunny-sub1", rc.make_bunny_sub1())]:
        work = rc.BENCH / "raycast_ab" / mesh_name
        _, _, lo, hi = rc.traced_mesh(mesh, work)
        centre, half_diag = (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)
        for set_name in [s for s in sets if s in ("camera", "incoherent")]:
            rays = work / f"{set_name}.npy"
            np.save(rays, rc.camera_rays(centre, half_diag) if set_name == "camera"
                    else rc.incoherent_rays(centre, half_diag, 64 * 128 * 128, 20240611))
            cases.append((mesh_name, mesh, work, set_name, rays))
    if "bake" in sets:
        for mesh_name, mesh, work, rays in rc.bake_view_sets(rc.BENCH / "raycast_ab"):
            cases.append((mesh_name, mesh, work, "bake", rays))
    for mesh_name, mesh, work, set_name, rays in cases:
        outs = []
        for name, binary, env in variants:
            run(binary, env, mesh, rays, work / f"out-{name}", 2)
            outs.append([np.load(work / f"out-{name}/{f}").view(np.uint8) for f in ["t.npy", "tri.npy"]])
        if any(not all(np.array_equal(a, b) for a, b in zip(outs[0], o)) for o in outs[1:]):
            sys.exit(f"{mesh_name} {set_name}: the variants' hits differ")
        hit_fraction = float(np.isfinite(np.load(work / f"out-{variants[0][0]}/t.npy")).mean())
        for threads in [int(t) for t in args.threads.split(",")]:
            rates = {name: [] for name, _, _ in variants} | {f"native-{m}": [] for m in native_modes}
            for rnd in range(args.rounds):
                for name, binary, env in (variants if rnd % 2 == 0 else variants[::-1]):
                    rates[name].append(run(binary, env, mesh, rays, work / f"out-{name}", threads))
                for m in native_modes:
                    native = rc.run_native(work / "mesh", rays, work / "native.npy", threads, 3, m)
                    rates[f"native-{m}"].append(native["rays_per_s"] / 1e6)
            best = {k: max(v) for k, v in rates.items()}
            median = {k: statistics.median(v) for k, v in rates.items()}
            first = variants[0][0]
            line = [f"{mesh_name} {set_name} ({hit_fraction:.0%} hit) t={threads}:"]
            for k in rates:
                line.append(f"{k} {best[k]:.2f} / {median[k]:.2f}")
            for name, _, _ in variants[1:]:
                line.append(f"{name}/{first} {best[name] / best[first]:.3f} / {median[name] / median[first]:.3f}")
            for name, _, _ in variants:
                for m in native_modes:
                    label = "native" if m == "single" else f"native-{m}"
                    line.append(f"{name}/{label} {best[name] / best[f'native-{m}']:.2f}")
            print("  ".join(line), flush=True)
            results.append({"mesh": mesh_name, "ray_set": set_name, "threads": threads, "hit_fraction": hit_fraction,
                            "mrays_per_s": rates, "best": best, "median": median})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "command": "benches/raycast_ab.py " + " ".join(f"--variant {v}" for v in args.variant)
                   + f" --rounds {args.rounds} --threads {args.threads} --sets {args.sets} --native {args.native}",
        "variants": [{"name": n, "binary": b, "env": e} for n, b, e in variants],
        "system": rc.system_info(), "results": results}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
