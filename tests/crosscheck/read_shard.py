"""Reads a mesh2nerf shard with `safetensors.numpy` and the numpy reader users get
(python/mesh2nerf_shard.py; no Rust code) and checks it is self-consistent: shapes, dtypes,
metadata, the data section's BLAKE3 checksum (the `blake3` package, independent of the Rust
crate), unit directions, and that the bit-packed `sample_alpha` equals
|sample_t - hit_t[:, 0]| < thickness / 2 recomputed here. With a second shard of format 2 (the
same scene baked with `shard_format: 2`), also that the format-3 rays the reader recomputes are
those tensors to the bit, and every other tensor is the same.
Prints one JSON line with what it found; exits non-zero on any inconsistency.

Usage: read_shard.py SHARD.safetensors [FORMAT2_SHARD.safetensors]
"""
import json
import struct
import sys

from pathlib import Path

import blake3
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "python"))
from mesh2nerf_shard import load as load_shard  # noqa: E402


def ascending_then_inf(hit_t: np.ndarray) -> bool:
    """Each row: finite distances strictly ascending, then +inf padding only."""
    finite = np.isfinite(hit_t)
    padded_after = np.all(finite[:, :-1] | ~finite[:, 1:])
    d = np.diff(hit_t, axis=1)
    both = finite[:, :-1] & finite[:, 1:]
    return bool(padded_after and np.all(d[both] > 0) and np.all(np.isposinf(hit_t[~finite])))


def data_blake3(path: str) -> str:
    """BLAKE3 of everything after the safetensors header (the 8-byte length and the JSON)."""
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        f.seek(8 + n)
        return blake3.blake3(f.read()).hexdigest()


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Same shape, dtype and bytes (so -0.0 against 0.0, or a NaN, would show)."""
    raw = lambda x: np.ascontiguousarray(x).view(np.uint8)  # noqa: E731
    return a.shape == b.shape and a.dtype == b.dtype and bool(np.array_equal(raw(a), raw(b)))


def main() -> None:
    path = sys.argv[1]
    tensors, meta = load_shard(path)
    r = tensors["hit_t"].shape[0]
    schedule = json.loads(meta["schedule"])
    s = schedule["n_strat"] + schedule["n_shell"]
    k = tensors["hit_t"].shape[1]
    checks = {
        "origins": (tensors["origins"].shape == (r, 3), tensors["origins"].dtype == np.float32),
        "dirs": (tensors["dirs"].shape == (r, 3), tensors["dirs"].dtype == np.float32),
        "pixel": (tensors["pixel"].shape == (r, 3), tensors["pixel"].dtype == np.uint32),
        "hit_t": (tensors["hit_t"].dtype == np.float32,),
        "sample_alpha": (tensors["sample_alpha"].shape == (r, (s + 7) // 8), tensors["sample_alpha"].dtype == np.uint8),
        "unit_dirs": (bool(np.allclose(np.linalg.norm(tensors["dirs"], axis=1), 1.0, atol=1e-5)),),
        "ascending_hits": (ascending_then_inf(tensors["hit_t"]),),
        "format": (meta["format"] in ("mesh2nerf-shard/2", "mesh2nerf-shard/3"),),
        "checksum": (data_blake3(path) == meta.get("data_blake3"),),
    }
    if meta["format"] == "mesh2nerf-shard/3":
        views = json.loads(meta["views"])
        cams = tensors["view_cam2world"]
        checks["cameras"] = (cams.shape == (views["count"], 4, 4), cams.dtype == np.float64)
    if len(sys.argv) > 2:
        old, old_meta = load_shard(sys.argv[2])
        checks["format2_reference"] = (old_meta["format"] == "mesh2nerf-shard/2",)
        for name in sorted(set(old) | set(tensors)):
            if name != "view_cam2world":
                checks[f"same_{name}"] = (name in old and name in tensors and same_bits(old[name], tensors[name]),)
    alpha = np.unpackbits(tensors["sample_alpha"], axis=1, bitorder="little")[:, :s].astype(bool)
    result = {"rays": int(r), "samples": int(s), "max_hits": int(k), "alpha_fraction": float(alpha.mean())}
    if "sample_t" in tensors:
        t = tensors["sample_t"]
        h = float(schedule["thickness"]) / 2
        expected = np.abs(t - tensors["hit_t"][:, :1]) < h
        checks["alpha_recomputed"] = (bool(np.array_equal(expected, alpha)),)
        checks["sample_t_sorted"] = (bool(np.all(np.diff(t, axis=1) >= 0)),)
    failed = [name for name, oks in checks.items() if not all(oks)]
    result["checked"] = sorted(checks)
    result["failed"] = failed
    print(json.dumps(result))
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
