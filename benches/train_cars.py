"""`make train-cars` (issue 24): bake the car set, train the generator with both supervisions at
equal time, reconstruct every test car from SSDNeRF's conditioning views by every method, score
the reconstructions on the other views, and write the table, the charts and the samples.

Steps, each skipped where its output is already there (the whole job can be stopped and run
again; `train-cars --resume` continues a killed run bit for bit):

1. `mesh2nerf bake` of the manifest's three splits (incremental);
2. `mesh2nerf train-cars --resume` into OUT/mesh and OUT/image;
3. per supervision, car and setting: `reconstruct` into OUT/recon/SUP/CAR/METHOD_K, then
   `eval --srn` into its score.json (the manifest's `evaluation` says which settings);
4. OUT/report.json: per supervision, method and number of views the mean PSNR and SSIM, per car;
   mesh minus image per car with a bootstrap 95% interval of the mean; the done-when margins
   (guided against mean, fit and nearest at 1 view; 4 views against 1) as measured;
   and each generator's `prior-check`;
5. the charts (CHART-curve: held-out PSNR of training cars against training time;
   CHART-views: PSNR against conditioning views), and `sample` turntables of each generator.

Standard library only (and `cars_eval.py` beside it).

    python3 benches/train_cars.py --bin target/release/mesh2nerf --manifest manifests/generator/cars.json
"""
import argparse
import concurrent.futures as cf
import json
import os
import random
import statistics
import subprocess
import sys
import time

import cars_eval

ap = argparse.ArgumentParser()
ap.add_argument("--bin", required=True)
ap.add_argument("--manifest", default="manifests/generator/cars.json")
ap.add_argument("--out", default="runs/train-cars")
ap.add_argument("--split", default="test", choices=["test", "val"],
                help="whose cars are reconstructed: test for the table, val for tuning")
ap.add_argument("--supervisions", default="mesh,image")
ap.add_argument("--seconds", type=float, help="each supervision's training cap (the manifest's otherwise)")
ap.add_argument("--iterations", type=int, help="an iteration cap besides")
ap.add_argument("--cars", type=int, help="the first N cars of the split only (a quick look)")
ap.add_argument("--chart", default=None, help="chart stem (default OUT/train-cars)")
ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                help="reconstructions at a time, one thread each (default: one per core)")
a = ap.parse_args()

manifest = json.load(open(a.manifest))
ev = cars_eval.evaluation(manifest)
sups = a.supervisions.split(",")
here = os.path.dirname(os.path.abspath(a.manifest))
split_manifests = {k: os.path.join(here, v) for k, v in manifest["splits"].items()}
chart = a.chart or os.path.join(a.out, "train-cars")
os.makedirs(a.out, exist_ok=True)


def sh(args, **kw):
    t = time.time()
    r = subprocess.run([str(x) for x in args], capture_output=True, text=True, **kw)
    if r.returncode != 0:
        sys.exit(f"{' '.join(map(str, args))} failed:\n{r.stderr}")
    return r.stdout, time.time() - t


# 1. The bakes.
for split in ("train", "val", "test"):
    out, secs = sh([a.bin, "bake", "--manifest", split_manifests[split]])
    print(f"bake {split}: {secs:.1f} s")

# 2. Both generators at equal time.
for sup in sups:
    args = [a.bin, "train-cars", "--manifest", a.manifest, "--out", a.out, "--supervision", sup, "--resume", "--quiet"]
    if a.seconds is not None:
        args += ["--seconds", a.seconds]
    if a.iterations is not None:
        args += ["--iterations", a.iterations]
    out, secs = sh(args)
    print(out.strip())

# 3. Reconstructions and scores.
split = json.load(open(split_manifests[a.split]))
split_out = os.path.normpath(os.path.join(os.path.dirname(split_manifests[a.split]), split["out"]))
cars = [s["name"] for s in split["scenes"]][: a.cars]
settings = [("guided", k) for k in ev["views"]] + [(m, k) for m in ev["baselines"] for k in ev["baseline_views"]]
# Reconstructions run a.jobs at a time, each process on one thread: a reconstruction's small
# batches leave the second core mostly idle, and two at once did 1.57 times the work of one
# on two threads (docs/bench/log/2026-12-25.md#parallel-reconstructions). A process's result
# does not depend on its thread count (tests/stage_two/train_cars.rs checks a reconstruction
# at 1 and 2 threads).
recon_env = dict(os.environ)
if a.jobs > 1:
    recon_env.setdefault("RAYON_NUM_THREADS", "1")


def reconstruct_and_score(sup, stamp, car, method, k):
    gen = os.path.join(a.out, sup)
    srn = os.path.join(split_out, car)
    rdir = os.path.join(a.out, "recon", a.split, sup, car, f"{method}_{k}")
    score = os.path.join(rdir, "score.json")
    if not os.path.exists(score) or json.load(open(score)).get("stamp") != stamp:
        views = cars_eval.conditioning(k)
        out, rsecs = sh([a.bin, "reconstruct", "--generator", gen, "--srn", srn,
                         "--views", ",".join(map(str, views)), "--out", rdir, "--method", method]
                        + cars_eval.reconstruct_args(ev, method, k), env=recon_env)
        out, esecs = sh([a.bin, "eval", "--checkpoint", rdir, "--srn", srn] + cars_eval.eval_args(ev, views),
                        env=recon_env)
        s = json.loads(out)
        s.update({"reconstruct_seconds": rsecs, "eval_seconds": esecs, "stamp": stamp})
        tmp = score + ".tmp"
        with open(tmp, "w") as f:
            json.dump(s, f)
        os.replace(tmp, score)
    s = json.load(open(score))
    print(f"{sup} {car} {method} {k}: {s['psnr']:.2f} dB, SSIM {s['ssim']:.4f}", flush=True)
    return {"supervision": sup, "car": car, "method": method, "views": k,
            "psnr": s["psnr"], "ssim": s["ssim"], "scored_views": s["views"],
            "reconstruct_seconds": s["reconstruct_seconds"]}


jobs = []
for sup in sups:
    trained = json.load(open(os.path.join(a.out, sup, "report.json")))
    # A cached score counts only for this generator and these settings.
    stamp = {"checkpoint": trained["checkpoint"], "iterations": trained["iterations"], "evaluation": ev}
    jobs += [(sup, stamp, car, method, k) for car in cars for method, k in settings]
t_recon = time.time()
with cf.ThreadPoolExecutor(max(1, a.jobs)) as pool:
    futures = [pool.submit(reconstruct_and_score, *j) for j in jobs]
    try:
        rows = [f.result() for f in futures]
    except BaseException:
        pool.shutdown(cancel_futures=True)
        raise
print(f"reconstructions: {len(jobs)} in {time.time() - t_recon:.0f} s, {a.jobs} at a time")


# 4. The report.
def bootstrap(diffs, n=2000, seed=0):
    rng = random.Random(seed)
    means = sorted(statistics.fmean(rng.choice(diffs) for _ in diffs) for _ in range(n))
    return [means[int(0.025 * n)], means[int(0.975 * n) - 1]]


def cell(sup, method, k):
    return {r["car"]: r for r in rows if r["supervision"] == sup and r["method"] == method and r["views"] == k}


table = []
for sup in sups:
    for method, k in settings:
        c = cell(sup, method, k)
        if c:
            table.append({"supervision": sup, "method": method, "views": k, "cars": len(c),
                          "psnr": statistics.fmean(r["psnr"] for r in c.values()),
                          "ssim": statistics.fmean(r["ssim"] for r in c.values()),
                          "reconstruct_seconds": statistics.fmean(r["reconstruct_seconds"] for r in c.values())})
paired = []
if "mesh" in sups and "image" in sups:
    for k in ev["views"]:
        m, i = cell("mesh", "guided", k), cell("image", "guided", k)
        common = sorted(set(m) & set(i))
        if common:
            d = [m[c]["psnr"] - i[c]["psnr"] for c in common]
            paired.append({"views": k, "cars": len(d), "mesh_minus_image_psnr": statistics.fmean(d),
                           "ci95": bootstrap(d), "per_car": dict(zip(common, d))})
margins = {}
for sup in sups:
    g1 = cell(sup, "guided", 1)
    mg = {}
    for base, need in (("mean", 1.5), ("fit", 1.0), ("nearest", 0.5)):
        b = cell(sup, base, 1)
        common = sorted(set(g1) & set(b))
        if common:
            mg[f"guided_minus_{base}_1view"] = {
                "measured": statistics.fmean(g1[c]["psnr"] - b[c]["psnr"] for c in common), "goal": need}
    g4 = cell(sup, "guided", 4)
    common = sorted(set(g1) & set(g4))
    if common:
        mg["4views_minus_1view"] = {"measured": statistics.fmean(g4[c]["psnr"] - g1[c]["psnr"] for c in common),
                                    "goal": 1.0}
    margins[sup] = mg
reports = {}
for sup in sups:
    p = os.path.join(a.out, sup, "report.json")
    if os.path.exists(p):
        reports[sup] = json.load(open(p))
# Whether each prior learned: one-step denoising of the training codes against their mean,
# and DDIM draws against the training codes (`prior-check`, no rendering).
checks = {}
for sup in reports:
    out, _ = sh([a.bin, "prior-check", "--generator", os.path.join(a.out, sup)])
    checks[sup] = json.loads(out)
report = {"split": a.split, "cars": cars, "evaluation": ev, "table": table, "paired": paired,
          "margins": margins, "rows": rows, "prior_check": checks,
          "training": {s: {k: r[k] for k in ("iterations", "train_seconds", "seconds_per_iteration", "final_eval")}
                       for s, r in reports.items()}}
tmp = os.path.join(a.out, "report.json.tmp")
with open(tmp, "w") as f:
    json.dump(report, f, indent=1)
os.replace(tmp, os.path.join(a.out, "report.json"))


# 5. Charts and samples.
def draw(stem, fig):
    path = f"{chart}-{stem}.figure.json"
    with open(path, "w") as f:
        json.dump(fig, f, indent=1)
    sh([a.bin, "chart", "--figure", path, "--out", f"{chart}-{stem}"])


caption = f"python3 benches/train_cars.py --manifest {a.manifest} ({len(cars)} {a.split} cars)"
draw("curve", {"title": "Held-out PSNR of training cars against training time", "caption": caption, "panels": [{
    "title": "held-out views of training cars (auto-decoded codes)", "x_label": "training seconds",
    "y_label": "PSNR (dB)",
    "series": [{"name": s, "points": [[h["train_seconds"], h["psnr"]] for h in r["history"]]}
               for s, r in reports.items()]}]})
series = []
for sup in sups:
    series.append({"name": f"{sup} guided",
                   "points": [[t["views"], t["psnr"]] for t in table if t["supervision"] == sup and t["method"] == "guided"]})
    for base in ev["baselines"]:
        pts = [[t["views"], t["psnr"]] for t in table if t["supervision"] == sup and t["method"] == base]
        if pts:
            series.append({"name": f"{sup} {base}", "points": pts, "points_only": True})
draw("views", {"title": f"Reconstruction PSNR against conditioning views ({a.split} cars)", "caption": caption,
               "panels": [{"title": "mean over cars, 8-bit", "x_label": "conditioning views", "y_label": "PSNR (dB)",
                           "series": series}]})
for sup in sups:
    sdir = os.path.join(a.out, "samples", sup)
    done = os.path.join(sdir, "samples.json")
    gen_ck = json.load(open(os.path.join(a.out, sup, "report.json")))["checkpoint"]
    if ev["unconditional"] > 0 and (not os.path.exists(done) or json.load(open(done))["generator"] != gen_ck):
        out, _ = sh([a.bin, "sample", "--generator", os.path.join(a.out, sup), "--n", ev["unconditional"],
                     "--out", sdir])
        print(out.strip())

print(f"| supervision | method | views | cars | PSNR | SSIM |\n|---|---|---|---|---|---|")
for t in table:
    print(f"| {t['supervision']} | {t['method']} | {t['views']} | {t['cars']} | {t['psnr']:.2f} | {t['ssim']:.4f} |")
for p in paired:
    print(f"mesh - image, {p['views']} view(s): {p['mesh_minus_image_psnr']:+.2f} dB "
          f"(95% bootstrap interval {p['ci95'][0]:+.2f} to {p['ci95'][1]:+.2f}, {p['cars']} cars)")
for sup, mg in margins.items():
    for name, m in mg.items():
        print(f"{sup}: {name} {m['measured']:+.2f} dB (goal {m['goal']:+.1f})")
for sup, c in checks.items():
    ratios = ", ".join(f"t={r['t']}: {r['ratio']:.2f}" for r in c["denoising"])
    d = c["draws"]
    print(f"{sup} prior: one-step error / mean code's {ratios}; draws {statistics.fmean(d['nearest_mse']):.4f} "
          f"from the nearest training code (spread {d['train_spread']:.4f})")
