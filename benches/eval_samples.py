"""Held-out PSNR against samples per ray: evaluates finished runs' checkpoints with
`mesh2nerf eval --samples N` for several N, writes docs/bench/data/eval_samples.json and draws
docs/eval-samples.{png,svg} with `mesh2nerf chart`. Standard library only.

    python3 benches/eval_samples.py --bin target/release/mesh2nerf \
        --scene out/default/car_000 --run mesh=runs/train-default/car_000/mesh \
        --run image=runs/train-default/car_000/image
"""
import argparse
import json
import subprocess
import time

ap = argparse.ArgumentParser()
ap.add_argument("--bin", required=True)
ap.add_argument("--scene", required=True)
ap.add_argument("--run", action="append", required=True, help="NAME=RUN_DIR")
ap.add_argument("--samples", default="50,100,200,400,800,1600")
ap.add_argument("--data", default="docs/bench/data/eval_samples.json")
ap.add_argument("--chart", default="docs/eval-samples")
a = ap.parse_args()

rows = []
for spec in a.run:
    name, run = spec.split("=", 1)
    for n in [int(x) for x in a.samples.split(",")]:
        t = time.time()
        out = subprocess.run([a.bin, "eval", "--checkpoint", run, "--scene", a.scene, "--samples", str(n)],
                             check=True, capture_output=True, text=True).stdout
        r = json.loads(out)
        r.update(run=name, samples=n, seconds=time.time() - t)
        rows.append(r)
        print(json.dumps(r))
with open(a.data, "w") as f:
    json.dump(rows, f, indent=1)
series = []
for name in dict.fromkeys(r["run"] for r in rows):
    pts = [[r["samples"], r["psnr"]] for r in rows if r["run"] == name]
    series.append({"name": name, "points": pts})
evals = [[r["samples"], r["samples_per_pixel"]] for r in rows if r["run"] == rows[0]["run"]]
fig = {
    "title": "Held-out PSNR against samples per ray (uniform inside the cube, empty space skipped)",
    "caption": "python3 benches/eval_samples.py (mesh2nerf eval --samples N on the make train-scene checkpoints)",
    "panels": [
        {"title": "PSNR (dB) vs samples per ray", "x_label": "samples per ray", "y_label": "PSNR (dB)",
         "log_x": True, "series": series},
        {"title": "field evaluations per pixel after skipping", "x_label": "samples per ray",
         "y_label": "evaluated samples per pixel", "log_x": True, "log_y": True,
         "series": [{"name": rows[0]["run"], "points": evals}]},
    ],
}
with open(a.data.replace(".json", "_figure.json"), "w") as f:
    json.dump(fig, f, indent=1)
subprocess.run([a.bin, "chart", "--figure", a.data.replace(".json", "_figure.json"), "--out", a.chart], check=True)
