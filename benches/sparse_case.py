"""The check of `make sparse-rays` (issue 28): after `mesh2nerf train-scene --manifest
manifests/train/sparse-rays.json` has fitted the sedan from sparse rays (64x64, 48 views) with
both supervisions for the same time, evaluates each run on the other rig's 8 views
(`mesh2nerf eval --other-rig`), writes the numbers to DATA and exits 1 unless mesh supervision
reaches MIN_PSNR there and beats image supervision in PSNR and silhouette IoU.
Standard library only.

    python3 benches/sparse_case.py --bin target/release/mesh2nerf
"""
import argparse
import json
import platform
import subprocess
import sys
import time

ap = argparse.ArgumentParser()
ap.add_argument("--bin", required=True)
ap.add_argument("--runs", default="runs/sparse-rays-case/sedan-48v")
ap.add_argument("--rig", default="out/sparse-rays/sedan-rig")
ap.add_argument("--min-psnr", type=float, default=25.0)
ap.add_argument("--data", default="docs/bench/data/sparse_case.json")
a = ap.parse_args()

rows = {}
for run in ["mesh", "image"]:
    with open(f"{a.runs}/{run}/report.json") as f:
        report = json.load(f)
    e = json.loads(subprocess.run([a.bin, "eval", "--checkpoint", f"{a.runs}/{run}", "--scene", a.rig, "--other-rig"],
                                  check=True, capture_output=True, text=True).stdout)
    rows[run] = {
        "steps": report["steps"], "train_seconds": report["train_seconds"],
        "own_psnr": report["eval"]["psnr"], "own_iou": report["eval"]["geometry"]["silhouette_iou"],
        "rig_psnr": e["psnr"], "rig_ssim": e["ssim"], "rig_iou": e["geometry"]["silhouette_iou"],
    }
    print(f"{run:6} {rows[run]['steps']:5} steps in {rows[run]['train_seconds']:.0f} s: own held-out "
          f"{rows[run]['own_psnr']:.2f} dB (IoU {rows[run]['own_iou']:.3f}), other rig {e['psnr']:.2f} dB, "
          f"SSIM {e['ssim']:.3f}, IoU {rows[run]['rig_iou']:.3f}")
commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
with open(a.data, "w") as f:
    json.dump({"commit": commit, "date": time.strftime("%Y-%m-%d"), "machine": platform.processor() or platform.machine(),
               "runs": rows}, f, indent=1)
m, i = rows["mesh"], rows["image"]
failures = []
if m["rig_psnr"] < a.min_psnr:
    failures.append(f"mesh supervision's {m['rig_psnr']:.2f} dB on the other rig is below {a.min_psnr}")
if m["rig_psnr"] <= i["rig_psnr"]:
    failures.append(f"mesh supervision ({m['rig_psnr']:.2f} dB) does not beat image supervision ({i['rig_psnr']:.2f} dB)")
if m["rig_iou"] < i["rig_iou"]:
    failures.append(f"mesh supervision's silhouette IoU {m['rig_iou']:.3f} is below image supervision's {i['rig_iou']:.3f}")
for f in failures:
    print("FAIL:", f, file=sys.stderr)
sys.exit(1 if failures else 0)
