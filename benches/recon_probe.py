"""Reconstruction settings probed on a split's cars with one trained generator (issue 24's
tuning on the validation cars): every (label, method, extra reconstruct arguments) of a JSON
list, 1 view unless the entry says. Each reconstruction gets what `make train-cars` gives it
from the manifest's `evaluation` (benches/cars_eval.py), the entry's arguments replacing the
same flags, and is scored as `make train-cars` scores it. Jobs run `--jobs` at a time, each
process on `RAYON_NUM_THREADS` threads (`--threads`), so that a machine whose reconstructions
leave a core idle can be filled.

    python3 benches/recon_probe.py --bin target/release/mesh2nerf --generator RUN/mesh \
        --cars out/generator-cars/val --out /tmp/probe --settings '[["guided", "guided", []]]'

Prints one line per car and setting, then each setting's mean PSNR and SSIM and its difference
from the first setting's; writes OUT/probe.json. Standard library only (and `cars_eval.py`).
"""
import argparse
import concurrent.futures as cf
import json
import os
import statistics
import subprocess
import sys
import time

import cars_eval

ap = argparse.ArgumentParser()
ap.add_argument("--bin", required=True)
ap.add_argument("--generator", required=True)
ap.add_argument("--cars", required=True, help="a baked split's folder (SRN layout per car)")
ap.add_argument("--out", required=True)
ap.add_argument("--settings", required=True,
                help='JSON: [[label, method, [extra args...], views (optional, 1)], ...]')
ap.add_argument("--n-cars", type=int)
ap.add_argument("--jobs", type=int, default=1)
ap.add_argument("--threads", type=int, help="RAYON_NUM_THREADS per job (default: rayon's)")
ap.add_argument("--reuse", action="store_true",
                help="score reconstruction folders already there instead of making them again")
ap.add_argument("--manifest", default="manifests/generator/cars.json",
                help="the generator manifest whose `evaluation` every reconstruction starts from")
a = ap.parse_args()

settings = json.loads(a.settings)
ev = cars_eval.evaluation(json.load(open(a.manifest)))
cars = sorted(d for d in os.listdir(a.cars)
              if not d.startswith(".") and os.path.isfile(os.path.join(a.cars, d, "intrinsics.txt")))[: a.n_cars]
env = dict(os.environ)
if a.threads:
    env["RAYON_NUM_THREADS"] = str(a.threads)


def run(args):
    r = subprocess.run([str(x) for x in args], capture_output=True, text=True, env=env)
    if r.returncode != 0:
        sys.exit(f"{' '.join(map(str, args))} failed:\n{r.stderr}")
    return r.stdout


def job(car, setting):
    label, method, extra = setting[0], setting[1], setting[2]
    k = setting[3] if len(setting) > 3 else 1
    views = cars_eval.conditioning(k)
    rdir = os.path.join(a.out, label, car)
    srn = os.path.join(a.cars, car)
    # A flag in the setting's arguments replaces the same flag of the manifest's.
    base = cars_eval.reconstruct_args(ev, method, k)
    mine = set(x for x in extra if str(x).startswith("--"))
    kept = [x for i in range(0, len(base), 2) if base[i] not in mine for x in base[i:i + 2]]
    args = [a.bin, "reconstruct", "--generator", a.generator, "--srn", srn, "--views",
            ",".join(map(str, views)), "--out", rdir, "--method", method] + kept + extra
    # A score is reused only for the same reconstruction arguments and the same scoring.
    scoring = cars_eval.eval_args(ev, views)
    stamp = {"args": [str(x) for x in args], "scoring": [str(x) for x in scoring]}
    cached = os.path.join(a.out, label, f"{car}.score.json")
    if os.path.exists(cached):
        r = json.load(open(cached))
        if r.get("stamp") == stamp:
            return r
    done = os.path.join(rdir, "reconstruction.json")
    if a.reuse and os.path.exists(done):
        secs = json.load(open(done))["seconds"]
    else:
        t = time.time()
        run(args)
        secs = time.time() - t
    s = json.loads(run([a.bin, "eval", "--checkpoint", rdir, "--srn", srn] + scoring))
    r = {"label": label, "car": car, "psnr": s["psnr"], "ssim": s["ssim"], "seconds": secs, "stamp": stamp}
    with open(cached + ".tmp", "w") as f:
        json.dump(r, f)
    os.replace(cached + ".tmp", cached)
    return r


t0 = time.time()
rows = []
with cf.ThreadPoolExecutor(a.jobs) as pool:
    futs = [pool.submit(job, c, s) for s in settings for c in cars]
    for f in cf.as_completed(futs):
        r = f.result()
        rows.append(r)
        print(f"{r['label']} {r['car']}: {r['psnr']:.2f} dB, SSIM {r['ssim']:.4f}, {r['seconds']:.1f} s", flush=True)
wall = time.time() - t0
summary = {}
first = settings[0][0]
for s in settings:
    mine = {r["car"]: r for r in rows if r["label"] == s[0]}
    d = [mine[c]["psnr"] - next(r for r in rows if r["label"] == first and r["car"] == c)["psnr"] for c in cars]
    summary[s[0]] = {"psnr": statistics.mean(r["psnr"] for r in mine.values()),
                     "ssim": statistics.mean(r["ssim"] for r in mine.values()),
                     "minus_first": statistics.mean(d), "ahead_of_first": sum(x > 0 for x in d),
                     "reconstruct_seconds": statistics.mean(r["seconds"] for r in mine.values())}
    print(f"{s[0]}: {summary[s[0]]['psnr']:.2f} dB / {summary[s[0]]['ssim']:.4f}, "
          f"{summary[s[0]]['minus_first']:+.2f} against {first} ({summary[s[0]]['ahead_of_first']}/{len(cars)} ahead), "
          f"{summary[s[0]]['reconstruct_seconds']:.1f} s", flush=True)
print(f"wall {wall:.0f} s, {a.jobs} jobs, threads {a.threads or 'default'}")
os.makedirs(a.out, exist_ok=True)
with open(os.path.join(a.out, "probe.json"), "w") as f:
    json.dump({"generator": a.generator, "cars": cars, "evaluation": ev, "settings": settings, "jobs": a.jobs,
               "threads": a.threads, "wall_seconds": wall, "rows": rows, "summary": summary}, f, indent=1)
