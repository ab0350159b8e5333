#!/usr/bin/env python3
"""Scenes per hour of the nightly bake on the one-node Slurm cluster against one process.

The same manifest (the shared real meshes by default), the same 2 cores in every mode:
one process (`bake --threads 2`) into a local folder and into an S3 server on loopback
(moto from the tests' venv; --no-s3 to skip), and the nightly job (deploy/slurm/nightly.sh: a job array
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
p.add_argument("--no-s3", action="store_true")
p.add_argument("--s3-manifest", default="manifests/default.json",
               help="the S3 comparison's manifest (moto keeps every object in memory: keep it small)")
p.add_argument("--python", default=".venv/bin/python")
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
    if out.startswith("s3://"):
        local = os.path.join(a.out, "s3-index.json")
        sh([a.python, "tests/crosscheck/s3_tool.py", env["AWS_ENDPOINT"], "get", "bench",
            out[len("s3://bench/"):] + "/index.json", local])
        idx = json.load(open(local))
    else:
        idx = json.load(open(os.path.join(out, "index.json")))
    global last_index
    last_index = idx
    return {s["name"]: (s["generation"], [sh["data_blake3"] for sh in s["shards"]]) for s in idx["scenes"]}


modes = [("process", 1, 2, a.manifest), ("array", 1, 2, a.manifest), ("array", 2, 1, a.manifest),
         ("array", 4, 1, a.manifest)]
if not a.no_s3:
    modes += [("process", 1, 2, a.s3_manifest), ("s3", 1, 2, a.s3_manifest)]
moto = None
if not a.no_s3:
    import socket
    sock = socket.socket(); sock.bind(("127.0.0.1", 0)); port = sock.getsockname()[1]; sock.close()
    moto = subprocess.Popen([os.path.join(os.path.dirname(a.python), "moto_server"), "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"http://127.0.0.1:{port}"
    for _ in range(300):
        try:
            socket.create_connection(("127.0.0.1", port)).close(); break
        except OSError:
            time.sleep(0.1)
    env.update(AWS_ENDPOINT=endpoint, AWS_ALLOW_HTTP="true", AWS_ACCESS_KEY_ID="test", AWS_SECRET_ACCESS_KEY="test",
               AWS_DEFAULT_REGION="us-east-1")
    sh([a.python, "tests/crosscheck/s3_tool.py", endpoint, "mkbucket", "bench"])
runs = []
sh(["deploy/slurm/start-localhost.sh"])
try:
    # One untimed bake warms the page cache with the meshes for every mode alike.
    warm = os.path.join(a.out, "warm")
    shutil.rmtree(warm, ignore_errors=True)
    sh([binary, "bake", "--manifest", a.manifest, "--out", warm, "--quiet"])
    shutil.rmtree(warm)
    reference = {}
    for r in range(a.repeats):
        for kind, tasks, cpus, manifest in modes:
            tag = os.path.basename(manifest).removesuffix(".json")
            out = os.path.join(a.out, f"{kind}-{tasks}x{cpus}-{tag}") if kind != "s3" else f"s3://bench/round{r}"
            if kind != "s3":
                shutil.rmtree(out, ignore_errors=True)
            t = time.time()
            if kind in ("process", "s3"):
                sh([binary, "bake", "--manifest", manifest, "--out", out, "--quiet", "--threads", str(cpus)])
                sh([binary, "index", "--manifest", manifest, "--out", out])
            else:
                e = dict(MANIFEST=manifest, OUT=out, PARTITIONS=str(tasks), CPUS=str(cpus), WAIT="1",
                         LOCK="none", BIN=binary, LOGS=os.path.join(a.out, "logs"))
                r2 = subprocess.run(["deploy/slurm/nightly.sh"], env={**env, **e}, capture_output=True, text=True)
                if r2.returncode != 0:
                    sys.exit(f"nightly.sh failed:\n{r2.stdout}\n{r2.stderr}")
            secs = time.time() - t
            got = index_of(out)
            reference.setdefault(manifest, got)
            assert got == reference[manifest], f"{kind} {tasks}x{cpus}: the index differs from the first run's"
            n = len(got)
            runs.append({"round": r, "manifest": manifest, "files": sum(x["files"] for x in last_index["scenes"]), "mode": kind, "tasks": tasks, "cpus_per_task": cpus, "scenes": n,
                         "seconds": secs, "scenes_per_hour": n / secs * 3600,
                         "bytes": last_index["totals"]["bytes"], "rays": last_index["totals"]["rays"]})
            print(f"round {r} {tag:12} {kind:7} {tasks} x {cpus} cores: {secs:6.1f} s, {n / secs * 3600:7.0f} scenes/h", flush=True)
            if kind != "s3":
                shutil.rmtree(out)
finally:
    if moto:
        moto.kill()
    subprocess.run(["deploy/slurm/stop-localhost.sh", "--purge"], env=env)

best = {}
for x in runs:
    k = (x["manifest"], x["mode"], x["tasks"], x["cpus_per_task"])
    best[k] = min(best.get(k, 1e99), x["seconds"])
print("\n| manifest | mode | tasks × cores | scenes | best s | scenes/h | vs one local process |")
print("|---|---|---|---|---|---|---|")
for (manifest, kind, tasks, cpus), s in best.items():
    base = best[(manifest, "process", 1, 2)]
    n = len(reference[manifest])
    print(f"| {manifest} | {kind} | {tasks} × {cpus} | {n} | {s:.1f} | {n / s * 3600:.0f} | {base / s:.2f}× |")
if a.json:
    os.makedirs(os.path.dirname(a.json), exist_ok=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    json.dump({"commit": commit, "date": time.strftime("%Y-%m-%d"), "machine": platform.processor() or platform.machine(),
               "cores": os.cpu_count(), "runs": runs}, open(a.json, "w"), indent=1)
