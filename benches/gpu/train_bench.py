"""Training on a GPU against the CPU (issue 27): the NGP step and the generator's iteration.

Usage: python3 benches/gpu/train_bench.py --bin BIN --out DIR [--quick] [--devices cpu,wgpu]

BIN is a full build (default features: burn's CPU and wgpu backends; `cuda` with
`--features gpu-cuda`). Standard library only, nothing outside the repository: the scenes are
procedural cars of the varied family (`mesh2nerf generate --family varied`), baked here as the
generator's car set is (SRN normalisation, 50 random views at 2.6, 128 x 128).

  ngp        `train-scene --supervision mesh` on one car for the same wall-clock cap on each
             device (its default model and samples), and on the GPUs once more with the hash
             grid's plain twin: steps/s, rays/s and the held-out PSNR the cap bought. instant-ngp's published anchor is 33.18 dB in 5 minutes on
             NeRF-synthetic, a dataset this script cannot fetch: the numbers here are this
             car's.
  generator  `train-cars --supervision mesh` at the paper's shapes (manifests/generator/paper.json:
             triplanes 6 x 128^2, the 122 M-parameter U-Net; SSDNeRF's 16 scenes x 4096 rays
             and 15 extra code passes an iteration) on the GPU devices, and at the 2-core plan's
             shapes (manifests/generator/cars.json) on every device. Seconds per iteration over
             iterations 3-5 of a 5-iteration run, from its curve's training time (each
             iteration scores one view, outside that time): the kernels' compile is left out.

--quick: a smoke test for a test bed such as lavapipe: 20 s caps, and the generator at tiny
shapes (triplanes 2 x 8^2, a U-Net of base 8) instead of the plan's and the paper's.
Writes DIR/train.json and prints Markdown tables.
"""
import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def run(cmd):
    t = time.perf_counter()
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({p.returncode}):\n{p.stderr[-3000:]}")
    return time.perf_counter() - t


def write_json(path, value):
    path.write_text(json.dumps(value, indent=1))
    return path


def bake_manifest(path, names, data, out):
    """A bake manifest of the car set's settings over `names` (cars under `data`)."""
    scenes = []
    for n in names:
        mesh = next(p for p in (data / "cars").glob(f"{n}.*") if p.suffix in (".obj", ".glb"))
        scenes.append({"name": n, "mesh": str(mesh)})
    return write_json(path, {
        "name": path.stem,
        "out": str(out),
        "defaults": {
            "normalisation": "srn",
            "cameras": {"rig": "random", "n_views": 50, "radius": 2.6, "seed": 0},
            "intrinsics": {"width": 128, "height": 128, "fx": 131.25, "fy": 131.25, "cx": 64, "cy": 64},
            "layouts": ["srn", "depth_renderer"],
            "background": [1, 1, 1],
            "samples": {"n_strat": 32, "n_shell": 32, "thickness": 0.01},
        },
        "scenes": scenes,
    })


def ngp(bin_, scene, device, seconds, work, encoding="fused"):
    """`encoding` "plain": the hash grid's plain burn twin instead of the fused kernel (on a GPU
    the plain twin's gradient is burn's serial select_assign; the fused one CubeCL's)."""
    out = work / f"ngp-{device}-{encoding}"
    shutil.rmtree(out, ignore_errors=True)
    extra = []
    if encoding != "fused":
        extra = ["--config", write_json(work / f"ngp-{encoding}.json", {"encoding": encoding})]
    wall = run([bin_, "train-scene", "--scene", scene, "--supervision", "mesh", "--seconds", seconds,
                "--out", out, "--device", device, "--quiet", *extra])
    r = json.loads((out / "report.json").read_text())
    latest = (out / "checkpoints/latest").read_text().strip()
    config = json.loads((out / "checkpoints" / latest / "state.json").read_text())["config"]
    steps, t = r["steps"], r["train_seconds"]
    return {
        "device": device,
        "encoding": encoding,
        "seconds_cap": seconds,
        "steps": steps,
        "train_seconds": t,
        "wall_seconds": wall,
        "steps_per_s": steps / t,
        "rays_per_s": steps * config["batch_rays"] / t,
        "psnr": r["eval"]["psnr"],
        "ssim": r["eval"]["ssim"],
    }


def generator_manifest(path, model, training, splits, eval_samples=None):
    cars = json.loads((ROOT / "manifests/generator/cars.json").read_text())
    cars["description"] = "train_bench.py: one supervision's iteration timed"
    cars["splits"] = {k: str(v) for k, v in splits.items()}
    if model is not None:
        cars["model"]["triplane"] = model["triplane"]
        cars["model"]["unet"] = model["unet"]
    cars["training"].update(training)
    cars["training"].update({"seconds": 1e9, "checkpoint_every": 1000000, "eval_every": 1,
                             "eval_scenes": 1, "eval_views": 1, "codes": "memory"})
    if eval_samples:
        cars["train"]["eval_samples"] = eval_samples
    return write_json(path, cars)


def generator(bin_, manifest, device, work, name):
    """Seconds per iteration over iterations 3 to 5 of one run (the history's training time,
    which leaves the evaluations out): the first two compile the kernels."""
    out = work / f"gen-{name}-{device}"
    shutil.rmtree(out, ignore_errors=True)
    wall = run([bin_, "train-cars", "--manifest", manifest, "--supervision", "mesh", "--iterations", 5,
                "--out", out, "--device", device, "--quiet"])
    r = json.loads((out / "mesh/report.json").read_text())
    t = {h["iteration"]: h["train_seconds"] for h in r["history"]}
    shutil.rmtree(out, ignore_errors=True)
    return {"shapes": name, "device": device, "train_seconds": t, "wall_seconds": wall,
            "seconds_per_iteration": (t[5] - t[2]) / 3}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--devices", default="cpu,wgpu", help="comma-separated: cpu, wgpu, cuda")
    a = ap.parse_args()
    out = Path(a.out)
    work = out / "train-work"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    devices = a.devices.split(",")
    gpus = [d for d in devices if d != "cpu"]
    n_train = 4 if a.quick else 16
    data = work / "data"
    run([a.bin, "generate", "--out", data, "--family", "varied", "--n-cars", n_train + 2, "--seed", 24])
    names = [f"car_{i:03}" for i in range(n_train + 2)]
    splits = {
        "train": bake_manifest(work / "train.json", names[:n_train], data, work / "out/train"),
        "val": bake_manifest(work / "val.json", names[n_train:n_train + 1], data, work / "out/val"),
        "test": bake_manifest(work / "test.json", names[n_train + 1:], data, work / "out/test"),
    }
    for m in splits.values():
        run([a.bin, "bake", "--manifest", m])
    scene = work / "out/train" / names[0]
    seconds = 20 if a.quick else 60
    result = {"quick": a.quick, "ngp": [], "generator": []}
    for d in devices:
        # On the GPUs also the plain twin, which is what the GPU ran before its fused kernels.
        for encoding in ["fused"] + (["plain"] if d != "cpu" else []):
            log(f"ngp on {d}, {encoding} hash grid ({seconds} s)")
            result["ngp"].append(ngp(a.bin, scene, d, seconds, work, encoding))
    if a.quick:
        # A smoke test (lavapipe runs the plan's U-Net at minutes an iteration): tiny shapes,
        # one scene and view scored at the end.
        tiny = {"triplane": {"channels": 2, "resolution": 8},
                "unet": {"side": 8, "in_channels": 6, "base": 8, "widths": [1, 2], "res_blocks": 1,
                         "attention_sides": [4], "heads": 2, "groups": 4, "dropout": 0.0, "timesteps": 1000}}
        small = {"scenes_per_iteration": 2, "rays_per_scene": 64}
        shapes = [("tiny", generator_manifest(work / "gen-tiny.json", tiny, small, splits, 16), devices)]
    else:
        shapes = [("plan", generator_manifest(work / "gen-plan.json", None, {}, splits), devices)]
        paper = json.loads((ROOT / "manifests/generator/paper.json").read_text())
        ssdnerf = {"scenes_per_iteration": 16, "rays_per_scene": 4096, "inner_passes": [[0, 15]],
                   "prior_passes": [[0, 0]], "unet_lr": 1e-4, "prior_weight": 1.0}
        shapes.append(("paper", generator_manifest(work / "gen-paper.json", paper, ssdnerf, splits), gpus))
    for name, manifest, on in shapes:
        for d in on:
            log(f"generator at the {name} shapes on {d}")
            result["generator"].append(generator(a.bin, manifest, d, work, name))
    write_json(out / "train.json", result)
    print("| NGP step | steps/s | rays/s | held-out PSNR after the cap |")
    print("|---|---:|---:|---:|")
    for r in result["ngp"]:
        print(f"| {r['device']}, {r['encoding']} hash grid, {r['seconds_cap']} s | {r['steps_per_s']:.2f} | "
              f"{r['rays_per_s']:,.0f} | "
              f"{r['psnr']:.2f} dB |")
    print()
    print("| generator iteration | device | s/iteration |")
    print("|---|---|---:|")
    for r in result["generator"]:
        print(f"| {r['shapes']} | {r['device']} | {r['seconds_per_iteration']:.3f} |")


if __name__ == "__main__":
    main()
