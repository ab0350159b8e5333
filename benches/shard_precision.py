"""What each smaller encoding of a shard's per-ray tensors would cost in accuracy (issue 26).

Bakes a few shared meshes in format 3 with full-precision references (`color_dtype: f32`, so
colours and normals are stored as f32, and `store_sample_t`, so every sample's position is
there), reads them with the numpy reader (python/mesh2nerf_shard.py) and measures, against
those references:

- hit_t as F16, and as 16-bit fixed point over the ray's span through the cube [t_near, t_far]:
  the distance error, and the fraction of sample alphas that would flip if the alphas were
  recomputed from the coarser distance (|t - t_hit| < thickness / 2);
- normals as F16 (today's default) and in the octahedral encoding with 2 x 16-bit snorm: the
  angle to the f32 normal;
- colours as F16 (today's default), as 16-bit unorm over [0, 1] (the PNGs' encoding; values
  above 1, specular highlights, clip) and as 8-bit unorm: the absolute error.

Prints a Markdown table and writes JSON. Usage:
  .venv/bin/python benches/shard_precision.py --bin target/release/mesh2nerf \
      --json docs/bench/data/shard_precision.json
"""
import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "python"))
from mesh2nerf_shard import load  # noqa: E402

MESHES = {
    "kenney-sedan": ("kenney-car-kit/obj/sedan.obj", "abo", 2.7),
    "kenney-suv": ("kenney-car-kit/obj/suv.obj", "abo", 2.7),
    "cat-statue": ("polyhaven-concrete_cat_statue/concrete_cat_statue_1k.obj", "polyhaven", 2.0),
    "stanford-bunny": ("common-3d-test-models/stanford-bunny.obj", "abo", 2.7),
}


def bake(bin_path: str, meshes: Path, out: Path) -> list:
    scenes = [{"name": n, "mesh": str(meshes / rel), "config": {"shading": {"model": "phong", "preset": preset},
                                                                "cameras": {"rig": "sphere", "n_views": 12, "radius": r}}}
              for n, (rel, preset, r) in MESHES.items()]
    manifest = {"name": "precision", "out": str(out), "scenes": scenes,
                "defaults": {"intrinsics": {"width": 128, "height": 128, "fov_deg": 50}, "color_dtype": "f32",
                             "samples": {"store_sample_t": True, "surface": 0}, "layouts": []}}
    path = out.parent / "precision.json"
    path.write_text(json.dumps(manifest))
    subprocess.run([bin_path, "bake", "--manifest", str(path), "--quiet"], check=True)
    return [out / n for n in MESHES]


def cube_span(o: np.ndarray, d: np.ndarray, bound: float):
    """Entry and exit distances of each ray through [-bound, bound]^3 (slab method, float64)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d.astype(np.float64)
        a = (-bound - o) * inv
        b = (bound - o) * inv
    near = np.nanmax(np.minimum(a, b), axis=1).clip(min=0.0)
    far = np.nanmin(np.maximum(a, b), axis=1)
    return near, far


def octahedral(n: np.ndarray) -> np.ndarray:
    """Unit normals through the octahedral map with 16-bit snorm components, and back."""
    n = n.astype(np.float64)
    p = n[:, :2] / np.abs(n).sum(axis=1, keepdims=True)
    neg = n[:, 2] < 0
    sign = np.where(p >= 0, 1.0, -1.0)
    p[neg] = (1 - np.abs(p[neg][:, ::-1])) * sign[neg]
    q = np.round(np.clip(p, -1, 1) * 32767) / 32767  # the two stored snorm16 values
    z = 1 - np.abs(q).sum(axis=1)
    back = np.concatenate([q, z[:, None]], axis=1)
    t = np.clip(-z, 0, None)[:, None]
    back[:, :2] -= np.where(back[:, :2] >= 0, t, -t)
    return back / np.linalg.norm(back, axis=1, keepdims=True)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(axis=1), -1, 1)))


def stats(err: np.ndarray) -> dict:
    return {"max": float(err.max()), "p99": float(np.percentile(err, 99)), "mean": float(err.mean())}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=str(REPO / "target/release/mesh2nerf"))
    ap.add_argument("--meshes", default=str(REPO / "../shared/meshes"))
    ap.add_argument("--json", default=str(REPO / "docs/bench/data/shard_precision.json"))
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for scene in bake(args.bin, Path(args.meshes).resolve(), Path(tmp) / "out"):
            rec = json.loads((scene / "scene.json").read_text())
            h = rec["config"]["schedule"]["thickness"] / 2
            bound = rec["config"]["bound"]
            parts = [load(str(scene / s["file"]))[0] for s in rec["shards"]]
            t = {k: np.concatenate([p[k] for p in parts]) for k in ("origins", "dirs", "hit_t", "hit_rgb", "hit_normal",
                                                                     "sample_t", "sample_alpha")}
            hit = np.isfinite(t["hit_t"][:, 0])
            t_hit = t["hit_t"][:, 0].astype(np.float64)
            s = t["sample_t"].shape[1]
            alpha = np.unpackbits(t["sample_alpha"], axis=1, bitorder="little")[:, :s].astype(bool)
            samples = t["sample_t"].astype(np.float64)

            def flips(coarse: np.ndarray) -> float:
                """Fraction of the hit rays' sample alphas that change with the first hit at `coarse`."""
                recomputed = np.abs(samples[hit] - coarse[hit, None]) < h
                return float((recomputed != alpha[hit]).mean())

            t16 = t["hit_t"][:, 0].astype(np.float16).astype(np.float64)
            near, far = cube_span(t["origins"], t["dirs"], bound)
            span = np.where(far > near, far - near, 1.0)
            q = np.round((t_hit - near) / span * 65535).clip(0, 65535)
            tfix = near + q / 65535 * span
            n = t["hit_normal"][hit]
            rgb = t["hit_rgb"].astype(np.float64)
            row = {
                "scene": scene.name, "rays": int(len(t_hit)), "hit_rays": int(hit.sum()), "thickness": 2 * h,
                "alpha_self_check": flips(t_hit),
                "hit_t_f16": {**stats(np.abs(t16 - t_hit)[hit]), "alpha_flips": flips(t16)},
                "hit_t_fixed16": {**stats(np.abs(tfix - t_hit)[hit]), "alpha_flips": flips(tfix)},
                "normal_f16_deg": stats(angle_deg(n.astype(np.float16).astype(np.float64), n.astype(np.float64))),
                "normal_oct16_deg": stats(angle_deg(octahedral(n), n.astype(np.float64))),
                "rgb_f16": stats(np.abs(rgb.astype(np.float16).astype(np.float64) - rgb).ravel()),
                # Over the values in [0, 1]; those above clip (their share beside).
                "rgb_unorm16": {**stats(np.abs(np.round(rgb.clip(0, 1) * 65535) / 65535 - rgb)[rgb <= 1]),
                                "above_1": float((rgb > 1).mean())},
                "rgb_unorm8": stats(np.abs(np.round(rgb.clip(0, 1) * 255) / 255 - rgb)[rgb <= 1]),
            }
            if row["alpha_self_check"] != 0.0:
                sys.exit(f"{scene.name}: the stored alphas are not |sample_t - hit_t| < h ({row['alpha_self_check']})")
            rows.append(row)
            print(json.dumps(row), file=sys.stderr)
    layouts = {
        "format 2 (f16 colours and normals)": 72, "format 3 (today)": 36,
        "format 3, hit_t as fixed16": 28, "format 3, fixed16 hit_t, octahedral normals": 26,
        "format 3, fixed16 hit_t, octahedral normals, 8-bit colours": 23,
    }
    Path(args.json).write_text(json.dumps({"rows": rows, "bytes_per_ray_at_k4_s64": layouts}, indent=1) + "\n")
    print("| scene | hit_t F16: max error, alpha flips | hit_t fixed16: max error, alpha flips | normal F16 max ° "
          "| normal octahedral 2x16 max ° | colour F16 max | colour unorm16 max in [0, 1] (share > 1, clipped) | colour unorm8 max in [0, 1] |")
    print("|---|---|---|---:|---:|---:|---|---:|")
    for r in rows:
        a, b = r["hit_t_f16"], r["hit_t_fixed16"]
        print(f"| {r['scene']} | {a['max']:.1e}, {a['alpha_flips']:.2e} | {b['max']:.1e}, {b['alpha_flips']:.2e} | "
              f"{r['normal_f16_deg']['max']:.3f} | {r['normal_oct16_deg']['max']:.4f} | {r['rgb_f16']['max']:.1e} | "
              f"{r['rgb_unorm16']['max']:.1e} ({r['rgb_unorm16']['above_1']:.1%}) | {r['rgb_unorm8']['max']:.1e} |")


if __name__ == "__main__":
    main()
