"""Compares the baker against the Blender fixtures (tests/fixtures/blender/<name>/).

    python compare_blender.py --fixtures tests/fixtures/blender --bin target/release/mesh2nerf
        [--only NAME ...] [--keep DIR]

For every fixture folder (cameras.json, meta.json, view_###.exr) it bakes the same mesh with the
same cameras (`bake --mesh M --cameras C --shading unlit --texture-sampling pixel-centers`) and
prints one JSON line:
- hit/miss agreement over all pixels (Blender hit: Depth < 1e9; baker hit: finite ray distance);
- planar depth |Δ| (median, p99, max) over pixels both hit; the baker's ray distance t becomes
  planar depth t·d_z with d = normalise((u+0.5-cx)/fx, (v+0.5-cy)/fy, 1);
- Diffuse Color vs the baker's unlit colour (clamped to [0, 1], 16-bit PNG): mean and p99 of
  |Δ| over the channels of pixels both hit;
- the normalisation of both sides, and a few of the worst pixels (view, u, v) for each measure.

Run it with the Python of the Blender venv (.venv-blender): it reads EXR and PNG files with the
OpenImageIO module that the bpy wheel bundles (or the `OpenEXR` / `imageio` packages if
installed), and numpy.
"""
import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
BACKGROUND_DEPTH = 1e9  # Blender writes 1e10 for pixels that hit nothing.


def _oiio():
    try:
        import OpenImageIO  # noqa: F401
        return OpenImageIO
    except ImportError:
        pass
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        sys.exit("needs OpenImageIO: run with the Python of the bpy venv (.venv-blender)")
    base = Path(list(spec.submodule_search_locations)[0])
    hits = glob.glob(str(base / "*" / "python" / "lib" / "python3*" / "site-packages" / "OpenImageIO"))
    if not hits:
        sys.exit(f"no OpenImageIO module inside {base}")
    sys.path.append(str(Path(hits[0]).parent))
    import OpenImageIO

    return OpenImageIO


oiio = _oiio()


def read_parts(path: Path) -> dict[str, np.ndarray]:
    """Every channel of every part (subimage) of an image file, as float32 [H, W]."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise RuntimeError(f"{path}: {oiio.geterror()}")
    out = {}
    sub = 0
    while inp.seek_subimage(sub, 0):
        spec = inp.spec()
        a = inp.read_image(sub, 0, 0, spec.nchannels, "float")
        if a is None:
            raise RuntimeError(f"{path}: {inp.geterror()}")
        a = np.asarray(a, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
        for i, name in enumerate(spec.channelnames):
            out[name] = a[..., i]
        sub += 1
    inp.close()
    return out


def quantiles(x: np.ndarray) -> dict:
    if x.size == 0:
        return {"median": None, "p99": None, "max": None}
    return {
        "median": float(np.median(x)),
        "p99": float(np.quantile(x, 0.99)),
        "max": float(x.max()),
    }


def worst(values: np.ndarray, where: np.ndarray, k: int = 3) -> list:
    """The k largest values with their (view, v, u) positions; `where` is a boolean [N, H, W]."""
    idx = np.argwhere(where)
    if len(idx) == 0:
        return []
    order = np.argsort(-values)[:k]
    return [{"view": int(idx[j][0]), "u": int(idx[j][2]), "v": int(idx[j][1]), "abs": float(values[j])}
            for j in order]


def resolve_mesh(given: str, fixture: Path) -> Path:
    for base in (Path.cwd(), REPO, fixture):
        p = (base / given).resolve()
        if p.exists():
            return p
    sys.exit(f"{fixture}: mesh {given} not found (relative to the working directory or {REPO})")


def compare(fixture: Path, binary: Path, work: Path) -> dict:
    meta = json.loads((fixture / "meta.json").read_text())
    cams = json.loads((fixture / "cameras.json").read_text())
    mesh = resolve_mesh(meta["mesh"], fixture)
    out = work / fixture.name
    cmd = [str(binary), "bake", "--mesh", str(mesh), "--cameras", str(fixture / "cameras.json"),
           "--out", str(out), "--shading", "unlit", "--texture-sampling", "pixel-centers", "--quiet",
           "--force"]
    run = subprocess.run(cmd, capture_output=True, text=True)
    if run.returncode != 0:
        return {"fixture": fixture.name, "error": f"bake failed ({run.returncode}): {run.stderr.strip()}"}
    scene_dir = out / mesh.stem
    scene = json.loads((scene_dir / "scene.json").read_text())

    w, h = cams["width"], cams["height"]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d = np.stack([(u - cams["cx"]) / cams["fx"], (v - cams["cy"]) / cams["fy"], np.ones_like(u)], -1)
    dz = 1.0 / np.linalg.norm(d, axis=-1)  # z component of the normalised ray direction

    z_b, t_o, c_b, c_o = [], [], [], []
    for i, name in enumerate(meta["files"]):
        ch = read_parts(fixture / name)
        z_b.append(ch["ViewLayer.Depth.Z"])
        c_b.append(np.stack([ch[f"ViewLayer.Diffuse Color.{c}"] for c in "RGB"], -1))
        t_o.append(read_parts(scene_dir / f"depth_{i:03d}.exr")["Y"])
        png = read_parts(scene_dir / f"color_{i:03d}.png")
        c_o.append(np.stack([png[c] for c in "RGB"], -1))
    z_b, t_o, c_b, c_o = (np.stack(a).astype(np.float64) for a in (z_b, t_o, c_b, c_o))

    hit_b = z_b < BACKGROUND_DEPTH
    hit_o = np.isfinite(t_o)
    both = hit_b & hit_o
    planar_o = np.where(hit_o, t_o, 0.0) * dz[None]
    dd = np.abs(planar_o - z_b)[both]
    dc = np.abs(np.clip(c_b, 0.0, 1.0) - c_o)[both]  # [n, 3]
    dc_px = dc.max(-1)
    only_b = hit_b & ~hit_o
    only_o = hit_o & ~hit_b
    bg_vals = np.unique(z_b[~hit_b]).tolist()[:3]

    res = {
        "fixture": fixture.name,
        "mesh": meta["mesh"],
        "views": len(meta["files"]),
        "pixels": int(hit_b.size),
        "hits_blender": int(hit_b.sum()),
        "hits_baker": int(hit_o.sum()),
        "mask_agreement": float((hit_b == hit_o).mean()),
        "only_blender_hit": int(only_b.sum()),
        "only_baker_hit": int(only_o.sum()),
        "depth_abs": quantiles(dd),
        "color_abs_mean": float(dc.mean()) if dc.size else None,
        "color_abs_p99": float(np.quantile(dc, 0.99)) if dc.size else None,
        "color_abs_max": float(dc.max()) if dc.size else None,
        # Pixels whose largest channel difference exceeds 0.01 (texel-boundary flips, decoders).
        "color_px_over_1e-2": int((dc_px > 1e-2).sum()),
        "color_mean_blender": np.clip(c_b, 0, 1)[both].mean(0).round(5).tolist() if dc.size else None,
        "color_mean_baker": c_o[both].mean(0).round(5).tolist() if dc.size else None,
        "blender_background_depth": bg_vals,
        "normalisation_blender": {"center": meta["normalisation"]["center"],
                                  "scale": meta["normalisation"]["scale"]},
        "normalisation_baker": scene.get("normalisation"),
        "normalisation_center_abs_diff": max(
            abs(a - b) for a, b in zip(meta["normalisation"]["center"], scene["normalisation"]["center"])),
        "normalisation_scale_rel_diff": abs(meta["normalisation"]["scale"] / scene["normalisation"]["scale"] - 1),
        "blender_s_per_view": meta.get("render_s_mean"),
        "worst_depth": worst(dd, both),
        "worst_color": worst(dc_px, both),
        "mask_mismatch": [{"view": int(a), "v": int(b), "u": int(c),
                           "blender_z": float(z_b[a, b, c]) if hit_b[a, b, c] else None,
                           "baker_planar": float(planar_o[a, b, c]) if hit_o[a, b, c] else None}
                          for a, b, c in np.argwhere(hit_b != hit_o)[:5]],
    }
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fixtures", default=str(REPO / "tests/fixtures/blender"))
    ap.add_argument("--bin", default=str(REPO / "target/release/mesh2nerf"))
    ap.add_argument("--only", nargs="*", help="fixture names (default: every folder with meta.json)")
    ap.add_argument("--keep", help="bake into this folder and keep it (default: a temporary one)")
    args = ap.parse_args()
    root = Path(args.fixtures)
    fixtures = sorted(p.parent for p in root.glob("*/meta.json"))
    if args.only:
        fixtures = [f for f in fixtures if f.name in args.only]
    if not fixtures:
        sys.exit(f"no fixtures under {root}")
    binary = Path(args.bin).resolve()
    with tempfile.TemporaryDirectory(prefix="compare_blender_") as tmp:
        work = Path(args.keep) if args.keep else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for f in fixtures:
            print(json.dumps(compare(f, binary, work)), flush=True)


if __name__ == "__main__":
    main()
