"""Puts views side by side for the docs: one column per source (a baked scene's color_###.png, or
a `mesh2nerf render` folder's render_###.png), one row per view, each image scaled up by an
integer factor (nearest neighbour, so pixels stay pixels) and labelled. The PNGs are 16-bit
linear; they are shown as the bake writes them (no tone map). Needs numpy and pillow (the tests'
venv).

    .venv/bin/python benches/side_by_side.py --views 0,3,6 --scale 4 --out docs/x.png \
        --column "baked (ground truth)=out/s/rig" --column "mesh=renders/mesh" ...
"""
import argparse
import os

import numpy as np
from PIL import Image, ImageDraw

ap = argparse.ArgumentParser()
ap.add_argument("--column", action="append", required=True, help="LABEL=FOLDER")
ap.add_argument("--views", default="0,1,2")
ap.add_argument("--scale", type=int, default=4)
ap.add_argument("--out", required=True)
a = ap.parse_args()


def load(folder, view):
    for name in [f"color_{view:03}.png", f"render_{view:03}.png"]:
        p = os.path.join(folder, name)
        if os.path.exists(p):
            img = np.asarray(Image.open(p))
            img = (img.astype(np.float64) / (65535.0 if img.dtype == np.uint16 else 255.0) * 255.0).round()
            return img.astype(np.uint8)[..., :3]
    raise SystemExit(f"{folder} has no view {view}")


columns = [c.split("=", 1) for c in a.column]
views = [int(v) for v in a.views.split(",")]
tiles = [[load(folder, v) for _, folder in columns] for v in views]
h, w = tiles[0][0].shape[:2]
h, w = h * a.scale, w * a.scale
label_h, gap = 18, 4
canvas = Image.new("RGB", (len(columns) * (w + gap) - gap, label_h + len(views) * (h + gap) - gap), (255, 255, 255))
draw = ImageDraw.Draw(canvas)
for c, (label, _) in enumerate(columns):
    draw.text((c * (w + gap) + 2, 2), label, fill=(0, 0, 0))
for r, row in enumerate(tiles):
    for c, img in enumerate(row):
        big = Image.fromarray(img).resize((w, h), Image.NEAREST)
        canvas.paste(big, (c * (w + gap), label_h + r * (h + gap)))
os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
canvas.save(a.out)
print(a.out)
