"""Peak memory of the bake against the size of its input (issue 26).

- A generated mesh of about 10 million triangles (a latitude-longitude sphere, written as a GLB:
  f32 positions, u32 indices), baked for one 512² view and for 8 views at 128².
- One 2048² view (4.2 M rays) of the shared Kenney sedan.
- For scale: the sedan's 50 views at 128².

Each bake is `mesh2nerf bake --mesh --cameras` under `/usr/bin/time -f %M` (peak resident set,
the whole process). Writes JSON with peak RSS, the input's bytes, triangles, rays and the
ratios. Usage:
  .venv/bin/python benches/memory_bound.py --bin target/release/mesh2nerf \
      --json docs/bench/data/memory_bound.json
"""
import argparse
import json
import math
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def sphere_glb(path: Path, n: int) -> int:
    """A UV sphere of n x n vertices (2 (n - 1)^2 triangles) as a GLB; returns the triangles."""
    theta = np.linspace(0.0, math.pi, n, dtype=np.float64)
    phi = np.linspace(0.0, 2 * math.pi, n, dtype=np.float64)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    pos = np.stack(np.broadcast_arrays(st * np.cos(phi), ct, st * np.sin(phi)), axis=-1).reshape(-1, 3)
    pos = (0.8 * pos).astype(np.float32)
    i = np.arange(n - 1, dtype=np.uint32)
    a = (i[:, None] * n + i[None, :]).reshape(-1)
    quads = np.stack([a, a + n, a + 1, a + 1, a + n, a + n + 1], axis=1).reshape(-1, 3).astype(np.uint32)
    pb, ib = pos.tobytes(), quads.tobytes()
    doc = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "buffers": [{"byteLength": len(pb) + len(ib)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(pb)},
                        {"buffer": 0, "byteOffset": len(pb), "byteLength": len(ib)}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(pos), "type": "VEC3",
                       "min": pos.min(axis=0).tolist(), "max": pos.max(axis=0).tolist()},
                      {"bufferView": 1, "componentType": 5125, "count": quads.size, "type": "SCALAR"}],
    }
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = pb + ib
    with path.open("wb") as f:
        f.write(struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(js) + 8 + len(body)))
        f.write(struct.pack("<I4s", len(js), b"JSON") + js)
        f.write(struct.pack("<I4s", len(body), b"BIN\0"))
        f.write(body)
    return len(quads)


def cameras(path: Path, size: int, n: int) -> None:
    subprocess.run([sys.executable, REPO / "tests/crosscheck/make_cameras.py", "--out", path, "--n", str(n),
                    "--radius", "2.7", "--size", str(size), "--fov", "50", "--seed", "11"], check=True)


def peak(args, mesh: Path, cams: Path, out: Path) -> dict:
    p = subprocess.run(["/usr/bin/time", "-f", "%M %e", args.bin, "bake", "--mesh", mesh, "--cameras", cams, "--out",
                        out, "--threads", "2", "--quiet"], capture_output=True, text=True)
    if p.returncode != 0:
        return {"error": p.stderr.strip()[-800:]}
    kb, secs = p.stderr.strip().splitlines()[-1].split()
    rec = json.loads(next(out.glob("*/scene.json")).read_text())
    return {"peak_rss_bytes": int(kb) * 1024, "seconds": float(secs), "rays": rec["counts"]["rays"],
            "triangles": rec["mesh_stats"]["triangles"], "output_bytes": rec["bytes"]["scene_total"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=str(REPO / "target/release/mesh2nerf"))
    ap.add_argument("--meshes", default=str(REPO / "../shared/meshes"))
    ap.add_argument("--json", default=str(REPO / "docs/bench/data/memory_bound.json"))
    ap.add_argument("--n", type=int, default=2237, help="sphere vertices per side (2237: 9.99 M triangles)")
    args = ap.parse_args()
    sedan = Path(args.meshes).resolve() / "kenney-car-kit/obj/sedan.obj"
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        big = tmp / "sphere.glb"
        tris = sphere_glb(big, args.n)
        for size, views in ((512, 1), (128, 8), (2048, 1), (128, 50)):
            cameras(tmp / f"c{size}-{views}.json", size, views)
        cases = [("sphere-10M", big, 512, 1), ("sphere-10M", big, 128, 8), ("kenney-sedan", sedan, 2048, 1),
                 ("kenney-sedan", sedan, 128, 50)]
        for name, mesh, size, views in cases:
            r = peak(args, mesh, tmp / f"c{size}-{views}.json", tmp / f"out-{name}-{size}-{views}")
            input_bytes = mesh.stat().st_size + (sum(p.stat().st_size for p in mesh.parent.glob("Textures/*"))
                                                 if mesh == sedan else 0)
            row = {"mesh": name, "size": size, "views": views, "input_bytes": input_bytes, **r}
            if "peak_rss_bytes" in r:
                row["rss_over_input"] = r["peak_rss_bytes"] / input_bytes
                row["rss_bytes_per_triangle"] = r["peak_rss_bytes"] / r["triangles"]
                row["rss_bytes_per_ray"] = r["peak_rss_bytes"] / r["rays"]
            rows.append(row)
            print(json.dumps(row), file=sys.stderr)
    Path(args.json).write_text(json.dumps({"sphere_triangles": tris, "rows": rows}, indent=1) + "\n")
    print("| mesh | input MB | view | peak RSS MB | RSS / input | bytes / triangle | bytes / ray | s |")
    print("|---|---:|---|---:|---:|---:|---:|---:|")
    for r in rows:
        if "error" in r:
            print(f"| {r['mesh']} | {r['input_bytes'] / 1e6:.1f} | {r['views']} x {r['size']}² | error: {r['error'][:120]} |")
            continue
        print(f"| {r['mesh']} | {r['input_bytes'] / 1e6:.1f} | {r['views']} x {r['size']}² | "
              f"{r['peak_rss_bytes'] / 1e6:.0f} | {r['rss_over_input']:.2f} | {r['rss_bytes_per_triangle']:.0f} | "
              f"{r['rss_bytes_per_ray']:.0f} | {r['seconds']:.1f} |")


if __name__ == "__main__":
    main()
