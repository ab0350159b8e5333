"""Where a fitted model's error sits: renders held-out views of finished runs with
`mesh2nerf render` and splits each view's squared error by the baked silhouette into the object
pixels, the one-pixel ring just outside the silhouette (background pixels with an object pixel
among their 4 neighbours) and the rest of the background. Writes a JSON summary.

    .venv/bin/python benches/ring_error.py --bin target/release/mesh2nerf \
        --scene out/default/car_000 --views 5,15,25,35,45 \
        --run auto=runs/train-sizes/car_000/mesh-auto --out docs/bench/data/ring_error.json

The mask is "the baked colour differs from the scene's background", which is exact for the
baker's one-ray-per-pixel images unless a shaded pixel equals the background colour exactly.
Pillow reads the 16-bit renders at 8 bits (it keeps the high byte), an error below 1/255 per
channel: at most 1.5e-5 in a region's MSE, small next to the background MSEs this reports
(4e-4 and up) and negligible next to the ring's.
Needs numpy and Pillow (the test virtual environment has both).
"""
import argparse
import json
import subprocess
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

ap = argparse.ArgumentParser()
ap.add_argument("--bin", required=True)
ap.add_argument("--scene", required=True)
ap.add_argument("--views", default="5,15,25,35,45")
ap.add_argument("--run", action="append", required=True, help="NAME=RUN_DIR")
ap.add_argument("--samples", type=int, default=800)
ap.add_argument("--out", required=True)
a = ap.parse_args()

scene = Path(a.scene)
record = json.loads((scene / "scene.json").read_text())
background = np.array(record["config"]["background"], dtype=np.float64)
cams = json.loads((scene / "cameras.json").read_text())
views = [int(v) for v in a.views.split(",")]


def regions(gt):
    obj = np.abs(gt - background).max(axis=-1) > 0.5 / 255
    near = np.zeros_like(obj)
    near[1:, :] |= obj[:-1, :]
    near[:-1, :] |= obj[1:, :]
    near[:, 1:] |= obj[:, :-1]
    near[:, :-1] |= obj[:, 1:]
    ring = near & ~obj
    return {"object": obj, "ring": ring, "background": ~obj & ~ring}


rows = []
with tempfile.TemporaryDirectory() as tmp:
    subset = dict(cams)
    subset["cam2world_opencv"] = [cams["cam2world_opencv"][v] for v in views]
    cam_file = Path(tmp) / "cameras.json"
    cam_file.write_text(json.dumps(subset))
    for spec in a.run:
        name, run = spec.split("=", 1)
        out = Path(tmp) / name
        subprocess.run([a.bin, "render", "--checkpoint", run, "--cameras", str(cam_file), "--out", str(out),
                        "--samples", str(a.samples)], check=True, capture_output=True)
        rendered = sorted(out.glob("*.png"))
        if len(rendered) != len(views):
            raise SystemExit(f"{run}: rendered {len(rendered)} images for {len(views)} views")
        sums = {k: 0.0 for k in ("object", "ring", "background")}
        counts = {k: 0 for k in sums}
        for v, path in zip(views, rendered):
            gt = np.asarray(Image.open(scene / f"color_{v:03}.png").convert("RGB"), dtype=np.float64) / 255
            pred = np.asarray(Image.open(path).convert("RGB"), dtype=np.float64) / 255
            err = ((pred - gt) ** 2).mean(axis=-1)
            for k, m in regions(gt).items():
                sums[k] += float(err[m].sum())
                counts[k] += int(m.sum())
        total = sum(sums.values())
        row = {"run": name, "views": views, "total_squared_error": total}
        for k in sums:
            row[k] = {"pixels": counts[k], "mse": sums[k] / max(counts[k], 1), "share_of_error": sums[k] / total}
        rows.append(row)
        print(json.dumps(row))
Path(a.out).parent.mkdir(parents=True, exist_ok=True)
Path(a.out).write_text(json.dumps({"scene": record["scene"], "samples": a.samples, "runs": rows}, indent=1) + "\n")
