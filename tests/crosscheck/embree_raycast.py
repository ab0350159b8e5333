"""Embree oracle for `mesh2nerf raycast`: traces the same rays against the same triangle soup
with Embree (through embreex) and prints agreement statistics as one JSON line.

Usage: embree_raycast.py DIR
DIR holds rays.npy (f32 [N,6]) and what `mesh2nerf raycast --write-mesh --out DIR` wrote:
vertices.npy, faces.npy, t.npy, tri.npy, bary.npy.
"""
import json
import sys
import time
from pathlib import Path

import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh


def main() -> None:
    d = Path(sys.argv[1])
    vertices = np.load(d / "vertices.npy").astype(np.float32)
    faces = np.load(d / "faces.npy").astype(np.int32)
    rays = np.load(d / "rays.npy").astype(np.float32)
    t_ours = np.load(d / "t.npy")
    tri_ours = np.load(d / "tri.npy")
    bary_ours = np.load(d / "bary.npy")

    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, vertices, faces)
    origins = np.ascontiguousarray(rays[:, :3])
    dirs = np.ascontiguousarray(rays[:, 3:])
    start = time.perf_counter()
    res = scene.run(origins, dirs, output=1)
    seconds = time.perf_counter() - start

    hit_e = res["geomID"] >= 0
    hit_o = np.isfinite(t_ours)
    both = hit_e & hit_o
    dt = np.abs(res["tfar"][both] - t_ours[both])
    same_tri = res["primID"][both] == tri_ours[both]
    # Barycentrics are comparable only where both picked the same triangle.
    db = np.abs(np.stack([res["u"], res["v"]], 1)[both][same_tri] - bary_ours[both][same_tri])
    out = {
        "rays": int(len(rays)),
        "hits_ours": int(hit_o.sum()),
        "hits_embree": int(hit_e.sum()),
        "hit_agreement": float((hit_e == hit_o).mean()),
        "median_abs_dt": float(np.median(dt)) if dt.size else 0.0,
        "p99_abs_dt": float(np.quantile(dt, 0.99)) if dt.size else 0.0,
        "max_abs_dt": float(dt.max()) if dt.size else 0.0,
        "same_triangle": float(same_tri.mean()) if same_tri.size else 1.0,
        "max_abs_dbary": float(db.max()) if db.size else 0.0,
        "p99_abs_dbary": float(np.quantile(db, 0.99)) if db.size else 0.0,
        "embree_seconds": seconds,
        "embree_rays_per_s": len(rays) / seconds,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
