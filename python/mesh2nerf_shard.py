"""Reads mesh2nerf shards (formats 1 to 3) with numpy and safetensors alone.

    from mesh2nerf_shard import load
    t, meta = load("out/default/car_000/shards/shard_0000.safetensors")
    t["origins"], t["dirs"], t["pixel"], t["hit_t"], t["hit_rgb"], t["sample_alpha"]

Format 3 stores each view's camera once (`view_cam2world`, F64 [V, 4, 4]) and lists its rays as
every pixel of each view in turn (y * width + x); `ray_geometry` recomputes each ray's pixel,
origin and direction the way the baker made them (`PixelRays::ray` in src/camera.rs), in the
same float64 operations in the same order, so they are the bits format 2 stored (`make test`
checks this against the Rust reader). Formats 1 and 2 store `origins`, `dirs` and `pixel` per ray;
`load` returns them as stored. docs/shard-format.md describes every tensor.
"""
import json

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file


def ray_geometry(cam2world: np.ndarray, intrinsics: dict, first_view: int):
    """Pixel (view, x, y) as uint32 [R, 3], origin and unit direction as float32 [R, 3] of every
    ray of views with world-from-camera matrices `cam2world` (float64 [V, 4, 4], rows; OpenCV
    axes): direction = normalise(R @ [(x + 0.5 - cx) / fx, (y + 0.5 - cy) / fy, 1])."""
    w, h = int(intrinsics["width"]), int(intrinsics["height"])
    fx, fy, cx, cy = (float(intrinsics[k]) for k in ("fx", "fy", "cx", "cy"))
    u = ((np.arange(w, dtype=np.float64) + 0.5) - cx) / fx  # [W]
    v = ((np.arange(h, dtype=np.float64) + 0.5) - cy) / fy  # [H]
    rot = cam2world[:, None, None, :3, :3]  # [V, 1, 1, 3 rows, 3 columns]
    # Column 0 times u plus column 1 times v, then column 2 (times 1): glam's order.
    d = (rot[..., 0] * u[None, None, :, None] + rot[..., 1] * v[None, :, None, None]) + rot[..., 2]
    # glam's normalize: multiply by 1 / sqrt((x*x + y*y) + z*z), in float64, then round to f32.
    length = np.sqrt((d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2])
    dirs = (d * (1.0 / length)[..., None]).astype(np.float32).reshape(-1, 3)
    n_views = cam2world.shape[0]
    origins = np.repeat(cam2world[:, :3, 3].astype(np.float32), w * h, axis=0)
    view = np.repeat(np.arange(first_view, first_view + n_views, dtype=np.uint32), w * h)
    ys, xs = np.divmod(np.arange(w * h, dtype=np.uint32), np.uint32(w))
    pixel = np.stack([view, np.tile(xs, n_views), np.tile(ys, n_views)], axis=1)
    return pixel, origins, dirs


def load(path: str):
    """All tensors of the shard at `path` (with `origins`, `dirs` and `pixel` recomputed for
    format 3) and its metadata (strings, as safetensors stores them)."""
    tensors = load_file(path)
    with safe_open(path, framework="np") as f:
        meta = f.metadata()
    if "view_cam2world" in tensors:  # format 3's rays (a format-3 surface file has none)
        views = json.loads(meta["views"])
        pixel, origins, dirs = ray_geometry(tensors["view_cam2world"], json.loads(meta["intrinsics"]), views["first"])
        if pixel.shape[0] != tensors["hit_t"].shape[0]:
            raise ValueError(f"{path}: {tensors['hit_t'].shape[0]} rays, but the cameras give {pixel.shape[0]}")
        tensors.update(pixel=pixel, origins=origins, dirs=dirs)
    return tensors, meta
