#!/usr/bin/env python3
"""Scenes per hour of the nightly bake on the one-node Slurm cluster against one process.

The same manifest (the shared real meshes by default), the same 2 cores in every mode:
one process (`bake --threads 2`), and the nightly job (deploy/slurm/nightly.sh: a job array
of `bake --partition auto` and the afterany index step) with 1 task of 2 cores, 2 tasks of 1
core and 4 tasks of 1 core (two at a time). Each mode bakes into a fresh folder, timed from
start (or submission) to the index job's end; the modes alternate over --repeats rounds, and
every array output is checked against the single process's index (same scenes, same
generations, same shard checksums). Writes a JSON of the runs and prints the table.

    python3 benches/cluster_bake.py --bin target/release/mesh2nerf --out runs/cluster-bake \
        --json docs/bench/data/DATE-MACHINE/cluster_bake.json
"""
import argparse, json, os, platform, shutil, subprocess, sys, time

p = argparse.ArgumentParser()
p.add_argument("--bin", default="target/release/mesh2nerf")
p.add_argument("--manifest", default="manifests/shared-real.json")
p.add_argument("--out", default="runs/cluster-bake")
p.add_argument("--repeats", type=int, default=2)
p.add_argument("--json")
a = p.parse_args()
repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
os.chdir(repo)
binary = os.path.abspath(a.bin)
env = dict(os.environ, SLURM_LOCAL_DIR="/tmp/mesh2nerf-slurm-bench")
env["SLURM_CONF"] = env["SLURM_LOCAL_DIR"] + "/slurm.conf"


def sh(args, **kw):
    r = subprocess.run(args, env=env, capture_output=True, text=True, **kw)
    if r.returncode != 0:
        sys.exit(f"{' '.join(args)} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
    return r.stdout


def index_of(out):
    idx = json.load(open(os.path.join(out, "index.json")))
    return {s["name"]: (s["generation"], [sh["data_blake3"] for sh in s["shards"]]) for s in idx["scenes"]}


modes = [("process", 1, 2), ("array", 1, 2), ("array", 2, 1), ("array", 4, 1)]
runs = []
sh(["deploy/slurm/start-localhost.sh"])
try:
    # One untimed bake warms the page cache with the meshes for every mode alike.
    warm = os.path.join(a.out, "warm")
    shutil.rmtree(warm, ignore_errors=True)
    sh([binary, "bake", "--manifest", a.manifest, "--out", warm, "--quiet"])
    shutil.rmtree(warm)
    reference = None
    for r in range(a.repeats):
        for kind, tasks, cpus in modes:
            out = os.path.join(a.out, f"{kind}-{tasks}x{cpus}")
            shutil.rmtree(out, ignore_errors=True)
            t = time.time()
            if kind == "process":
                sh([binary, "bake", "--manifest", a.manifest, "--out", out, "--quiet", "--threads", str(cpus)])
                sh([binary, "index", "--manifest", a.manifest, "--out", out])
            else:
                e = dict(MANIFEST=a.manifest, OUT=out, PARTITIONS=str(tasks), CPUS=str(cpus), WAIT="1",
                         LOCK="none", BIN=binary, LOGS=os.path.join(a.out, "logs"))
                r2 = subprocess.run(["deploy/slurm/nightly.sh"], env={**env, **e}, capture_output=True, text=True)
                if r2.returncode != 0:
                    sys.exit(f"nightly.sh failed:\n{r2.stdout}\n{r2.stderr}")
            secs = time.time() - t
            got = index_of(out)
            if reference is None:
                reference = got
            assert got == reference, f"{kind} {tasks}x{cpus}: the index differs from the first run's"
            n = len(got)
            runs.append({"round": r, "mode": kind, "tasks": tasks, "cpus_per_task": cpus, "scenes": n,
                         "seconds": secs, "scenes_per_hour": n / secs * 3600})
            print(f"round {r} {kind:7} {tasks} x {cpus} cores: {secs:6.1f} s, {n / secs * 3600:7.0f} scenes/h", flush=True)
            shutil.rmtree(out)
finally:
    subprocess.run(["deploy/slurm/stop-localhost.sh", "--purge"], env=env)

best = {}
for x in runs:
    k = (x["mode"], x["tasks"], x["cpus_per_task"])
    best[k] = min(best.get(k, 1e99), x["seconds"])
base = best[("process", 1, 2)]
print("\n| mode | tasks × cores | scenes | best s | scenes/h | vs one process |")
print("|---|---|---|---|---|---|")
for (kind, tasks, cpus), s in best.items():
    print(f"| {kind} | {tasks} × {cpus} | {len(reference)} | {s:.1f} | {len(reference) / s * 3600:.0f} | {base / s:.2f}× |")
if a.json:
    os.makedirs(os.path.dirname(a.json), exist_ok=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    json.dump({"commit": commit, "date": time.strftime("%Y-%m-%d"), "machine": platform.processor() or platform.machine(),
               "cores": os.cpu_count(), "manifest": a.manifest, "runs": runs}, open(a.json, "w"), indent=1)
