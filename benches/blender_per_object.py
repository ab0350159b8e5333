"""Objects per hour the way users make NeRF supervision today, against `mesh2nerf bake` (issue 26).

The depth renderer's procedure: one Blender process per object, started from the shell, Cycles
on the CPU, 1 sample, Blender's default settings otherwise, a colour PNG and a depth EXR (with
the camera files) for 50 Fibonacci views at 128² (benches/blender_user_render.py, Blender 5.0.1
as a Python module; and, beside it, with the cross-check oracle's tuned settings,
tests/crosscheck/blender_render.py: persistent data, no bounces, the Diffuse Color pass), then the per-sample
alphas that Mesh2NeRF computes from the depth maps (32 stratified + 32 shell samples a pixel,
|t - depth| < thickness / 2, bit-packed; numpy in a second process, timed apart). Against one
`mesh2nerf bake --mesh --cameras` process per object on the same cameras (process start, mesh
loading, hits, Phong shading, samples and alphas, shards, PNG, EXR and camera files), and one
`mesh2nerf bake --manifest` process for all the objects (how a bake is run). 2 threads each side,
rounds interleaved, best round of each.

Goal: ours ≥ 20 × Blender's objects per hour on the 12 Kenney cars.

Usage: .venv-blender/bin/python benches/blender_per_object.py --bin target/release/mesh2nerf \
           --json docs/bench/data/blender_per_object.json [--rounds 2] [--only N]
       .venv-blender/bin/python benches/blender_per_object.py --alphas DIR   (the alpha step alone)
"""
import argparse
import json
import math
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
KENNEY = ["ambulance", "firetruck", "garbage-truck", "hatchback-sports", "race-future", "race", "sedan", "suv", "taxi",
          "tractor", "truck", "van"]
N_STRAT, N_SHELL, THICKNESS, BOUND = 32, 32, 0.005, 1.0
GOAL = 20.0


def alphas_from_depth(folder: Path) -> dict:
    """Mesh2NeRF's per-sample alphas from a Blender render folder's depth maps (view_###.exr,
    planar depth; 1e10 where nothing was hit): per pixel the ray distance t = depth / cos, samples
    stratified over the ray's span through the cube plus a shell around t, alpha = |s - t| < h.
    Writes alphas.npy (bit-packed, [views * H * W, 8] uint8) into the folder."""
    sys.path.insert(0, str(REPO / "tests/crosscheck"))
    from compare_blender import read_parts  # OpenImageIO from the bpy wheel

    meta = json.loads((folder / "meta.json").read_text())
    cams = json.loads((folder / "cameras.json").read_text())
    w, h = int(cams["width"]), int(cams["height"])
    u = (np.arange(w) + 0.5 - cams["cx"]) / cams["fx"]
    v = (np.arange(h) + 0.5 - cams["cy"]) / cams["fy"]
    cam_dirs = np.stack(np.broadcast_arrays(u[None, :], v[:, None], 1.0), axis=-1).reshape(-1, 3)
    cos = 1.0 / np.linalg.norm(cam_dirs, axis=1)
    rng = np.random.default_rng(0)
    out = []
    for i, name in enumerate(meta["files"]):
        z = read_parts(folder / name)["ViewLayer.Depth.Z"].reshape(-1).astype(np.float64)
        hit = z < 1e9
        t = np.where(hit, z / cos, np.inf)
        m = np.asarray(cams["cam2world_opencv"][i], np.float64)
        origin, dirs = m[:3, 3], (cam_dirs * cos[:, None]) @ m[:3, :3].T
        with np.errstate(divide="ignore", invalid="ignore"):
            a = (-BOUND - origin) / dirs
            b = (BOUND - origin) / dirs
        near = np.nanmax(np.minimum(a, b), axis=1).clip(min=0)
        far = np.nanmin(np.maximum(a, b), axis=1)
        span = np.clip(far - near, 0, None)
        strat = near[:, None] + (np.arange(N_STRAT) + rng.random((len(z), N_STRAT))) * (span / N_STRAT)[:, None]
        hh = THICKNESS / 2
        lo = np.where(hit, t - hh, near)
        width = np.where(hit, 2 * hh, span)
        shell = lo[:, None] + (np.arange(N_SHELL) + rng.random((len(z), N_SHELL))) * (width / N_SHELL)[:, None]
        s = np.sort(np.concatenate([strat, shell], axis=1), axis=1)
        out.append(np.packbits(np.abs(s - t[:, None]) < hh, axis=1, bitorder="little"))
    np.save(folder / "alphas.npy", np.concatenate(out))
    return {"views": len(meta["files"])}


def timed(cmd: list) -> float:
    t0 = time.perf_counter()
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"failed: {' '.join(map(str, cmd))}\n{p.stdout}\n{p.stderr}")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=str(REPO / "target/release/mesh2nerf"))
    ap.add_argument("--meshes", default=str(REPO / "../shared/meshes"))
    ap.add_argument("--json", default=str(REPO / "docs/bench/data/blender_per_object.json"))
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--only", type=int, default=0, help="the first N cars only (trial runs)")
    ap.add_argument("--alphas", help="compute the alphas of one Blender render folder and exit")
    args = ap.parse_args()
    if args.alphas:
        print(json.dumps(alphas_from_depth(Path(args.alphas))))
        return
    py = sys.executable
    cars = KENNEY[: args.only] if args.only else KENNEY
    meshes = {c: Path(args.meshes).resolve() / f"kenney-car-kit/obj/{c}.obj" for c in cars}
    with tempfile.TemporaryDirectory() as tmp:  # outside the repository: no lock applies
        tmp = Path(tmp)
        # 50 Fibonacci views at 128², fov 50°, radius 2.7: the bake's own sphere rig, whose camera
        # list (cameras.json) both sides then use.
        manifest = {"name": "cams", "out": str(tmp / "rig"), "scenes": [{"name": "c", "mesh": str(meshes[cars[0]])}],
                    "defaults": {"cameras": {"rig": "sphere", "n_views": 50, "radius": 2.7},
                                 "intrinsics": {"width": 128, "height": 128, "fov_deg": 50}, "layouts": []}}
        (tmp / "rig.json").write_text(json.dumps(manifest))
        timed([args.bin, "bake", "--manifest", tmp / "rig.json", "--quiet"])
        cams = tmp / "cameras.json"
        cams.write_text((tmp / "rig/c/cameras.json").read_text())
        all_manifest = {"name": "all", "out": str(tmp / "all"), "scenes": [{"name": c, "mesh": str(m)} for c, m in meshes.items()],
                        "defaults": {"cameras": {"rig": "list", "file": str(cams)}}}
        (tmp / "all.json").write_text(json.dumps(all_manifest))
        best: dict = {}
        for r in range(args.rounds):
            for car, mesh in meshes.items():
                bdir = tmp / f"blender-{car}"
                sample = {
                    "blender_s": timed([py, REPO / "benches/blender_user_render.py", "--mesh", mesh, "--cameras", cams,
                                        "--out", bdir, "--threads", 2]),
                    "blender_tuned_s": timed([py, REPO / "tests/crosscheck/blender_render.py", "--mesh", mesh, "--cameras",
                                              cams, "--out", tmp / f"tuned-{car}", "--threads", 2]),
                }
                (bdir / "cameras.json").write_text(cams.read_text())
                sample["alphas_s"] = timed([py, __file__, "--alphas", bdir])
                sample["ours_s"] = timed([args.bin, "bake", "--mesh", mesh, "--cameras", cams, "--out", tmp / f"ours-{car}",
                                          "--threads", 2, "--force", "--quiet"])
                for k, v in sample.items():
                    best.setdefault(car, {})[k] = min(best.get(car, {}).get(k, math.inf), v)
                print(f"round {r} {car}: Blender {sample['blender_s']:.2f} s (tuned {sample['blender_tuned_s']:.2f} s; "
                      f"+ alphas {sample['alphas_s']:.2f} s), "
                      f"ours {sample['ours_s']:.3f} s", file=sys.stderr)
            t_all = timed([args.bin, "bake", "--manifest", tmp / "all.json", "--threads", 2, "--force", "--quiet"])
            best["_manifest_s"] = min(best.get("_manifest_s", math.inf), t_all)
            print(f"round {r}: one manifest bake of {len(meshes)} cars {t_all:.2f} s", file=sys.stderr)
        ours_bytes = sum(p.stat().st_size for p in (tmp / "all").rglob("*") if p.is_file()) / len(meshes)
    rows = [{"car": c, **best[c]} for c in cars]
    total = {k: sum(r[k] for r in rows) for k in ("blender_s", "blender_tuned_s", "alphas_s", "ours_s")}
    per_h = lambda s: 3600 * len(rows) / s  # noqa: E731
    summary = {
        "objects": len(rows), "views": 50, "size": 128, "threads": 2,
        "blender_objects_per_h": per_h(total["blender_s"]),
        "blender_with_alphas_objects_per_h": per_h(total["blender_s"] + total["alphas_s"]),
        "blender_tuned_objects_per_h": per_h(total["blender_tuned_s"]),
        "blender_tuned_with_alphas_objects_per_h": per_h(total["blender_tuned_s"] + total["alphas_s"]),
        "ours_per_process_objects_per_h": per_h(total["ours_s"]),
        "ours_one_manifest_objects_per_h": per_h(best["_manifest_s"]),
        "ours_bytes_per_object": ours_bytes,
    }
    summary["ratio_per_process"] = summary["ours_per_process_objects_per_h"] / summary["blender_objects_per_h"]
    summary["ratio_per_process_with_alphas"] = (summary["ours_per_process_objects_per_h"]
                                                / summary["blender_with_alphas_objects_per_h"])
    summary["ratio_one_manifest_with_alphas"] = (summary["ours_one_manifest_objects_per_h"]
                                                 / summary["blender_with_alphas_objects_per_h"])
    summary["ratio_tuned_per_process"] = summary["ours_per_process_objects_per_h"] / summary["blender_tuned_objects_per_h"]
    summary["ratio_tuned_per_process_with_alphas"] = (summary["ours_per_process_objects_per_h"]
                                                      / summary["blender_tuned_with_alphas_objects_per_h"])
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "goal": GOAL, "rows": rows,
                               "summary": summary}, indent=1) + "\n")
    print("| car | Blender, defaults, s | Blender, oracle's tuned settings, s | + alphas (numpy) s | ours per process s "
          "| ratio, defaults (with alphas) | ratio, tuned (with alphas) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        b, bt, a, o = r["blender_s"], r["blender_tuned_s"], r["alphas_s"], r["ours_s"]
        print(f"| {r['car']} | {b:.2f} | {bt:.2f} | {a:.2f} | {o:.3f} | {b / o:.1f}× ({(b + a) / o:.1f}×) | "
              f"{bt / o:.1f}× ({(bt + a) / o:.1f}×) |")
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
