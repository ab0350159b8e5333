"""Reads a mesh2nerf shard with `safetensors.numpy` alone (no project code) and checks it is
self-consistent: shapes, dtypes, metadata, the data section's BLAKE3 checksum (the `blake3`
package, independent of the Rust crate), unit directions, and that the bit-packed
`sample_alpha` equals |sample_t - hit_t[:, 0]| < thickness / 2 recomputed here.
Prints one JSON line with what it found; exits non-zero on any inconsistency.

Usage: read_shard.py SHARD.safetensors
"""
import json
import struct
import sys

import blake3
import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file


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


def main() -> None:
    path = sys.argv[1]
    tensors = load_file(path)
    with safe_open(path, framework="np") as f:
        meta = f.metadata()
    r = tensors["origins"].shape[0]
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
        "format": (meta["format"] == "mesh2nerf-shard/2",),
        "checksum": (data_blake3(path) == meta.get("data_blake3"),),
    }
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
