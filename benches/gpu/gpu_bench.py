"""The GPU check of issue 27 in one run: the GPU's hits against the CPU's, and their speed.

Usage: python3 benches/gpu/gpu_bench.py --bin BIN --out DIR [--quick] [--threads N]

Standard library only (a GPU machine may have no numpy), and nothing outside the repository: the
meshes are the embedded procedural car (`mesh2nerf generate`) and a bumpy sphere of --sphere-tris
triangles written here. For each mesh:

  raycast   the pixel rays of 16 views on a Fibonacci sphere (W x H, fov 50 deg), closest hits,
            best of 3 passes: the CPU (`raycast`, every core) against the GPU (`raycast --device
            wgpu`, upload and read-back included), and against native Embree
            (benches/embree_native.c) where libembree3 is installed; then hit/miss agreement,
            the share of rays with the same triangle, median and max |dt|;
  bake      the mesh baked at W x H, 16 views, K = 4: `bake --hits bvh` against `bake --device
            wgpu` (wall time of the whole bake, process start included), then the share of the
            shards' per-ray rows that are byte-identical and the hit distances' agreement.

Training on the GPU (the NGP step, the generator's iteration) is benches/gpu/train_bench.py's
(run.sh --train). Writes DIR/gpu.json and prints Markdown tables.
"""
import argparse
import json
import math
import os
import platform
import shutil
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HARNESS_SRC = ROOT / "benches/embree_native.c"


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def run_json(cmd, env=None):
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=env)
    if p.returncode != 0:
        sys.exit(f"{' '.join(map(str, cmd))} failed ({p.returncode}):\n{p.stderr[-4000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def read_npy(path):
    """A little-endian .npy of f4, i4 or i8 as (flat tuple of values, shape)."""
    data = Path(path).read_bytes()
    assert data[:6] == b"\x93NUMPY", path
    hlen = struct.unpack("<H", data[8:10])[0] if data[6] == 1 else struct.unpack("<I", data[8:12])[0]
    start = (10 if data[6] == 1 else 12) + hlen
    header = eval(data[(10 if data[6] == 1 else 12):start].decode("latin1"))  # a Python dict literal
    code = {"<f4": "f", "<i4": "i", "<i8": "q"}[header["descr"]]
    n = math.prod(header["shape"])
    return struct.unpack(f"<{n}{code}", data[start:start + n * struct.calcsize(code)]), header["shape"]


def write_bumpy_sphere(path, n_tris):
    """A sphere with a bumpy radius, about n_tris triangles, as OBJ."""
    rings = max(4, int(math.sqrt(n_tris / 4)))
    segs = 2 * rings
    lines = []
    for i in range(rings + 1):
        th = math.pi * i / rings
        for j in range(segs):
            ph = 2 * math.pi * j / segs
            r = 1.0 + 0.05 * math.sin(7 * th) * math.cos(9 * ph)
            lines.append(f"v {r * math.sin(th) * math.cos(ph):.6f} {r * math.cos(th):.6f} {r * math.sin(th) * math.sin(ph):.6f}")
    for i in range(rings):
        for j in range(segs):
            a = i * segs + j + 1
            b = i * segs + (j + 1) % segs + 1
            c, d = a + segs, b + segs
            lines.append(f"f {a} {c} {b}")
            lines.append(f"f {b} {c} {d}")
    Path(path).write_text("\n".join(lines) + "\n")
    return 2 * rings * segs


def look_at(eye, target=(0.0, 0.0, 0.0)):
    """cam2world (OpenCV: x right, y down, z forward), Y up."""
    f = [t - e for t, e in zip(target, eye)]
    n = math.sqrt(sum(x * x for x in f))
    f = [x / n for x in f]
    up = (0.0, 1.0, 0.0)
    r = [f[1] * up[2] - f[2] * up[1], f[2] * up[0] - f[0] * up[2], f[0] * up[1] - f[1] * up[0]]
    n = math.sqrt(sum(x * x for x in r)) or 1.0
    r = [x / n for x in r]
    d = [f[1] * r[2] - f[2] * r[1], f[2] * r[0] - f[0] * r[2], f[0] * r[1] - f[1] * r[0]]
    return [[r[0], d[0], f[0], eye[0]], [r[1], d[1], f[1], eye[1]], [r[2], d[2], f[2], eye[2]], [0, 0, 0, 1]]


def camera_list(path, size, n_views=16, radius=2.7):
    f = 0.5 * size / math.tan(math.radians(25))
    poses = []
    for i in range(n_views):
        y = 1 - 2 * (i + 0.5) / n_views
        q = math.sqrt(1 - y * y)
        ph = i * math.pi * (3 - math.sqrt(5))
        poses.append(look_at((radius * q * math.cos(ph), radius * y, radius * q * math.sin(ph))))
    Path(path).write_text(json.dumps({"width": size, "height": size, "fx": f, "fy": f, "cx": size / 2,
                                      "cy": size / 2, "cam2world_opencv": poses}))


def agreement(t_a, tri_a, t_b, tri_b):
    n = len(t_a)
    hit_a = [math.isfinite(x) for x in t_a]
    hit_b = [math.isfinite(x) for x in t_b]
    same_hit = sum(a == b for a, b in zip(hit_a, hit_b)) / n
    both = [i for i in range(n) if hit_a[i] and hit_b[i]]
    dts = sorted(abs(t_a[i] - t_b[i]) for i in both) or [0.0]
    same_tri = sum(tri_a[i] == tri_b[i] for i in both) / max(1, len(both)) if tri_b is not None else None
    return {"rays": n, "hits": len(both), "hit_agreement": same_hit, "same_triangle": same_tri,
            "median_abs_dt": dts[len(dts) // 2], "max_abs_dt": dts[-1]}


def safetensors_tensors(path):
    """{name: (rows, bytes)} of a shard's per-ray tensors, by the safetensors layout."""
    data = Path(path).read_bytes()
    hlen = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8:8 + hlen])
    base = 8 + hlen
    out = {}
    for name, info in header.items():
        if name == "__metadata__" or name.startswith("view_"):
            continue
        b, e = info["data_offsets"]
        out[name] = (info["shape"][0], data[base + b:base + e])
    return out


def compare_bakes(a, b):
    """Rows of the two bakes' shards that differ in any per-ray tensor, and the first hits."""
    rows = differ = 0
    t_a, t_b = [], []
    for shard in sorted((a / "shards").glob("shard_*.safetensors")):
        ta, tb = safetensors_tensors(shard), safetensors_tensors(b / "shards" / shard.name)
        n = next(iter(ta.values()))[0]
        rows += n
        flags = bytearray(n)
        for name, (_, blob) in ta.items():
            other = tb[name][1]
            if blob == other:
                continue
            size = len(blob) // max(1, n)
            for i in range(n):
                if blob[i * size:(i + 1) * size] != other[i * size:(i + 1) * size]:
                    flags[i] = 1
        differ += sum(flags)
        k = len(ta["hit_t"][1]) // (4 * max(1, n))
        for src, dst in ((ta, t_a), (tb, t_b)):
            dst.extend(struct.unpack(f"<{n * k}f", src["hit_t"][1])[::k])
    zeros = [0] * len(t_a)
    return {"rows": rows, "rows_identical": 1 - differ / max(1, rows), **agreement(t_a, zeros, t_b, zeros)}


def build_harness(out):
    if not any(Path(p).exists() for p in ["/usr/include/embree3/rtcore.h", "/usr/local/include/embree3/rtcore.h"]):
        return "no Embree 3 headers (libembree-dev)"
    p = subprocess.run(["cc", "-O3", "-march=native", "-o", str(out), str(HARNESS_SRC), "-lembree3", "-lpthread", "-lm"],
                       capture_output=True, text=True)
    return None if p.returncode == 0 else f"cc failed: {p.stderr[-300:]}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bin", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--quick", action="store_true", help="64 x 64 views and a 20k-triangle sphere (a smoke test)")
    ap.add_argument("--sphere-tris", type=int, default=None)
    a = ap.parse_args()
    size = 64 if a.quick else 512
    sphere_tris = a.sphere_tris or (20_000 if a.quick else 2_000_000)
    work = a.out / "work"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    report = {"machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                          "threads": a.threads, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())},
              "size": size, "raycast": [], "bake": [],
              "training": "benches/gpu/train_bench.py (run.sh --train): train.json"}
    try:
        report["machine"]["gpu"] = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total",
                                                   "--format=csv,noheader"], capture_output=True, text=True).stdout.strip()
    except FileNotFoundError:
        report["machine"]["gpu"] = None
    subprocess.run([a.bin, "generate", "--out", work / "data", "--n-cars", "1"], check=True, capture_output=True)
    car = sorted((work / "data" / "cars").rglob("*.obj"))[0]
    sphere = work / "sphere.obj"
    n_sphere = write_bumpy_sphere(sphere, sphere_tris)
    meshes = [("procedural car", car), (f"bumpy sphere ({n_sphere} triangles)", sphere)]
    cams = work / "cameras.json"
    camera_list(cams, size)
    harness = work / "embree_native"
    no_embree = build_harness(harness)
    report["embree"] = no_embree or "native Embree 3 (benches/embree_native.c, rtcIntersect1)"
    for name, mesh in meshes:
        d = work / mesh.stem
        cpu = run_json([a.bin, "raycast", "--mesh", mesh, "--cameras", cams, "--out", d / "cpu", "--normalise",
                        "unit-cube", "--repeat", 3, "--threads", a.threads, "--write-mesh"])
        gpu = run_json([a.bin, "raycast", "--mesh", mesh, "--rays", d / "cpu/rays.npy", "--out", d / "gpu",
                        "--normalise", "unit-cube", "--repeat", 3, "--device", "wgpu"])
        report["machine"]["adapter"] = gpu["adapter"]
        t_c, _ = read_npy(d / "cpu/t.npy")
        tri_c, _ = read_npy(d / "cpu/tri.npy")
        t_g, _ = read_npy(d / "gpu/t.npy")
        tri_g, _ = read_npy(d / "gpu/tri.npy")
        row = {"mesh": name, "triangles": cpu["triangles"], "rays": cpu["rays"], "cpu_rays_per_s": cpu["rays_per_s"],
               "gpu_rays_per_s": gpu["rays_per_s"], "gpu_upload_s": gpu["upload_s"],
               "agreement": agreement(t_c, tri_c, t_g, tri_g)}
        if not no_embree:
            e = run_json([harness, d / "cpu/vertices.npy", d / "cpu/faces.npy", d / "cpu/rays.npy", a.threads, 3,
                          d / "embree_t.npy", "single", "none"])
            row["embree_rays_per_s"] = e["rays_per_s"]
        report["raycast"].append(row)
        log(json.dumps(row))
        # The bake, CPU against GPU.
        manifest = d / "bake.json"
        manifest.write_text(json.dumps({"name": "gpu", "out": "out", "defaults": {
            "cameras": {"rig": "sphere", "n_views": 16, "radius": 2.7},
            "intrinsics": {"width": size, "height": size, "fov_deg": 50}},
            "scenes": [{"name": mesh.stem, "mesh": str(mesh)}]}))
        walls = {}
        for label, extra in (("cpu", ["--hits", "bvh"]), ("gpu", ["--device", "wgpu"])):
            t0 = time.perf_counter()
            subprocess.run([a.bin, "bake", "--manifest", manifest, "--out", d / f"bake_{label}", "--quiet", "--threads",
                            str(a.threads), *extra], check=True)
            walls[label] = time.perf_counter() - t0
        cmp = compare_bakes(d / "bake_cpu" / mesh.stem, d / "bake_gpu" / mesh.stem)
        brow = {"mesh": name, "views": 16, "cpu_s": walls["cpu"], "gpu_s": walls["gpu"], "agreement": cmp}
        report["bake"].append(brow)
        log(json.dumps(brow))
    shutil.rmtree(work, ignore_errors=True)
    (a.out / "gpu.json").write_text(json.dumps(report, indent=1))
    print(f"GPU: {report['machine'].get('adapter')}; CPU: {report['machine']['cpu']}, {a.threads} threads; "
          f"{size} x {size}, 16 views; Embree: {report['embree']}\n")
    print("| mesh | rays | CPU Mrays/s | GPU Mrays/s | GPU / CPU | Embree Mrays/s | hit agreement | same triangle | median, max \\|dt\\| |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in report["raycast"]:
        g = r["agreement"]
        emb = f"{r['embree_rays_per_s'] / 1e6:.2f}" if "embree_rays_per_s" in r else "-"
        print(f"| {r['mesh']} | {r['rays']} | {r['cpu_rays_per_s'] / 1e6:.2f} | {r['gpu_rays_per_s'] / 1e6:.2f} | "
              f"{r['gpu_rays_per_s'] / r['cpu_rays_per_s']:.2f} | {emb} | {g['hit_agreement']:.6f} | {g['same_triangle']:.6f} | "
              f"{g['median_abs_dt']:.1e}, {g['max_abs_dt']:.1e} |")
    print("\n| mesh | bake CPU s | bake GPU s | CPU / GPU | rows identical | hit agreement |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in report["bake"]:
        g = r["agreement"]
        print(f"| {r['mesh']} | {r['cpu_s']:.2f} | {r['gpu_s']:.2f} | {r['cpu_s'] / r['gpu_s']:.2f} | "
              f"{g['rows_identical']:.6f} | {g['hit_agreement']:.6f} |")
    bad = [r["mesh"] for r in report["raycast"] if r["agreement"]["hit_agreement"] < 0.9999
           or r["agreement"]["median_abs_dt"] > 1e-6]
    bad += [r["mesh"] + " (bake)" for r in report["bake"] if r["agreement"]["hit_agreement"] < 0.9999]
    if bad:
        sys.exit(f"the GPU disagrees with the CPU beyond the bar (99.99% hit/miss, median |dt| 1e-6): {bad}")


if __name__ == "__main__":
    main()
