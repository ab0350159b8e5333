"""Independent check of the baker's Phong colours: re-implements PyTorch3D's Phong shading
(REFERENCE §4: pytorch3d/renderer/lighting.py diffuse/specular, mesh/shading.py phong_shading,
TexturesUV with align_corners=True and border padding) in numpy, on hits that Embree finds for
the baker's own rays, and compares with the shard's hit_rgb. Prints one JSON line.

Usage: phong_check.py MESH.obj SHARD.safetensors
The mesh must be a single-texture OBJ with UVs in [0, 1] (spot, the Kenney cars); the shard must
be baked with unit_cube normalisation, area-weighted normals, align_corners sampling, f32 colours.
"""
import json
import sys
from pathlib import Path

import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "python"))
from mesh2nerf_shard import load as load_shard  # noqa: E402


def load_obj(path: Path):
    """Positions, faces (fan-triangulated), per-corner UV indices, the map_Kd texture path."""
    v, vt, faces, face_uv = [], [], [], []
    mtllib = None
    for line in path.read_text().splitlines():
        p = line.split()
        if not p:
            continue
        if p[0] == "v":
            v.append([float(x) for x in p[1:4]])
        elif p[0] == "vt":
            vt.append([float(x) for x in p[1:3]])
        elif p[0] == "mtllib":
            mtllib = path.parent / p[1]
        elif p[0] == "f":
            idx = [c.split("/") for c in p[1:]]
            pos = [int(c[0]) - 1 for c in idx]
            uv = [int(c[1]) - 1 if len(c) > 1 and c[1] else -1 for c in idx]
            for k in range(1, len(pos) - 1):
                faces.append([pos[0], pos[k], pos[k + 1]])
                face_uv.append([uv[0], uv[k], uv[k + 1]])
    texture = None
    kd = np.ones(3)
    for line in mtllib.read_text().splitlines():
        p = line.split()
        if p and p[0] == "map_Kd":
            texture = mtllib.parent / p[-1]
        if p and p[0] == "Kd":
            kd = np.array([float(x) for x in p[1:4]])
    return np.array(v, np.float64), np.array(faces), np.array(face_uv), np.array(vt, np.float64), texture, kd


def main() -> None:
    mesh_path, shard_path = Path(sys.argv[1]), sys.argv[2]
    v, f, fuv, vt, tex_path, kd = load_obj(mesh_path)
    # unit_cube normalisation: bbox centre to the origin, largest half-extent to 1.
    lo, hi = v.min(0), v.max(0)
    v = (v - (lo + hi) / 2) * (2.0 / (hi - lo).max())
    # Area-weighted vertex normals: sum of unnormalised face normals, then normalised.
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-6)
    tex = np.asarray(Image.open(tex_path).convert("RGB"), np.float64) / 255.0

    t, meta = load_shard(shard_path)
    light = json.loads(meta["shading"])
    assert light["model"] == "phong", light
    o, d = t["origins"].astype(np.float32), t["dirs"].astype(np.float32)

    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, v.astype(np.float32), f.astype(np.int32))
    res = scene.run(o, d, output=1)
    hit = (res["geomID"] >= 0) & np.isfinite(t["hit_t"][:, 0])
    tri = res["primID"][hit]
    b1, b2 = res["u"][hit].astype(np.float64), res["v"][hit].astype(np.float64)
    b0 = 1 - b1 - b2
    w = np.stack([b0, b1, b2], 1)[:, :, None]
    p = (v[f[tri]] * w).sum(1)
    n = (vn[f[tri]] * w).sum(1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-6)
    uv = (vt[fuv[tri]] * w).sum(1)
    # TexturesUV: grid_sample(align_corners=True, padding border), v flipped.
    hgt, wid = tex.shape[:2]
    x = np.clip(uv[:, 0], 0, 1) * (wid - 1)
    y = (1 - np.clip(uv[:, 1], 0, 1)) * (hgt - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, wid - 1), np.minimum(y0 + 1, hgt - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    texel = (tex[y0, x0] * (1 - fx) * (1 - fy) + tex[y0, x1] * fx * (1 - fy) + tex[y1, x0] * (1 - fx) * fy + tex[y1, x1] * fx * fy) * kd
    # lighting.py: diffuse = color * relu(n·L); specular = color * (relu(V·R) * [n·L > 0])^shininess.
    L = np.array(light["position"]) - p
    L /= np.linalg.norm(L, axis=1, keepdims=True)
    V = o[hit].astype(np.float64) - p
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    cos = (n * L).sum(1)
    R = -L + 2 * cos[:, None] * n
    spec = np.maximum((V * R).sum(1), 0) * (cos > 0)
    color = (np.array(light["ambient"]) + np.array(light["diffuse"]) * np.maximum(cos, 0)[:, None]) * texel
    color += np.array(light["specular"]) * (spec ** light["shininess"])[:, None]
    ours = t["hit_rgb"][hit].astype(np.float64)
    err = np.abs(ours - color)
    print(json.dumps({
        "hits": int(hit.sum()),
        "max_abs": float(err.max()),
        "p99_abs": float(np.quantile(err, 0.99)),
        "mean_abs": float(err.mean()),
        "max_color": float(color.max()),
    }))


if __name__ == "__main__":
    main()
