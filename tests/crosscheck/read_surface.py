"""Reads a scene's surface samples (`surface.safetensors`) with `safetensors.numpy` alone (no
project code) and checks them: four F32 [M, 3] tensors, the format and content metadata, the data
section's BLAKE3 (the `blake3` package) against the file's metadata and `scene.json`, unit normals,
points inside the scene's cube, and that they lie on the surface the shards' rays hit: the hit
points of the first shard have a surface sample near them (median distance under twice the
median distance between a sample and its nearest neighbour; a sample set of the wrong surface,
or of the mesh before normalisation, is many spacings away).
Prints one JSON line with what it found; exits non-zero on any inconsistency.

Usage: read_surface.py SCENE_DIR
"""
import json
import struct
import sys
from pathlib import Path

import blake3
import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "python"))
from mesh2nerf_shard import load as load_shard  # noqa: E402


def main() -> None:
    scene = sys.argv[1]
    with open(f"{scene}/scene.json") as f:
        record = json.load(f)
    path = f"{scene}/{record['surface']['file']}"
    t = load_file(path)
    with safe_open(path, framework="np") as f:
        meta = f.metadata()
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        f.seek(8 + n)
        checksum = blake3.blake3(f.read()).hexdigest()
    m = record["surface"]["points"]
    bound = record["config"]["bound"]
    checks = {
        "tensors": (sorted(t) == ["albedo", "face_normal", "normal", "point"],),
        "shapes": tuple(v.shape == (m, 3) and v.dtype == np.float32 for v in t.values()),
        "format": (meta["format"] in ("mesh2nerf-shard/2", "mesh2nerf-shard/3"), meta["content"] == "mesh2nerf-surface-samples/1"),
        "checksum": (checksum == meta["data_blake3"] == record["surface"]["data_blake3"],),
        "unit_normals": tuple(bool(np.allclose(np.linalg.norm(t[k], axis=1), 1.0, atol=1e-5))
                              for k in ["face_normal", "normal"]),
        "inside_cube": (bool(np.all(np.abs(t["point"]) <= bound * (1 + 1e-6))),),
        "finite": tuple(bool(np.all(np.isfinite(v))) for v in t.values()),
    }
    shard, _ = load_shard(f"{scene}/{record['shards'][0]['file']}")
    hit = np.isfinite(shard["hit_t"][:, 0])
    hits = shard["origins"][hit] + shard["dirs"][hit] * shard["hit_t"][hit, :1]
    rng = np.random.default_rng(0)
    probe = hits[rng.choice(len(hits), size=min(2000, len(hits)), replace=False)]
    points = t["point"].astype(np.float64)
    nearest = np.full(len(probe), np.inf)
    for i in range(0, len(points), 8192):
        d = np.linalg.norm(probe[:, None, :] - points[None, i:i + 8192, :], axis=2)
        nearest = np.minimum(nearest, d.min(axis=1))
    # The samples' own spacing: the median distance from a sample to its nearest neighbour.
    sub = points[rng.choice(m, size=min(2000, m), replace=False)]
    nn = np.full(len(sub), np.inf)
    for i in range(0, len(points), 8192):
        d = np.linalg.norm(sub[:, None, :] - points[None, i:i + 8192, :], axis=2)
        d[d == 0] = np.inf
        nn = np.minimum(nn, d.min(axis=1))
    spacing = float(np.median(nn))
    checks["on_the_hit_surface"] = (float(np.median(nearest)) < 2 * spacing,)
    failed = [name for name, oks in checks.items() if not all(oks)]
    print(json.dumps({"points": m, "median_hit_to_sample": float(np.median(nearest)),
                      "median_sample_spacing": spacing, "checked": sorted(checks), "failed": failed}))
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
