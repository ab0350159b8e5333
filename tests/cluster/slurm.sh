#!/usr/bin/env bash
# The nightly job on a real one-node Slurm cluster (started here, stopped on exit; loopback
# only): a 4-task array of `bake --partition auto` and the afterany index job, on a small
# project. Checks the jobs' final states (not sbatch's exit codes), that the output equals a
# single-process bake (every file's SHA-256; scene.json without its timings), that each scene
# was baked exactly once, and that the index lists every scene. A cluster that does not start
# fails the test.
set -euo pipefail
cd "$(dirname "$0")/../.."
BIN=$(realpath "${BIN:-target/release/mesh2nerf}")
export SLURM_LOCAL_DIR=${SLURM_LOCAL_DIR:-/tmp/mesh2nerf-slurm-test}
T=$(mktemp -d /tmp/mesh2nerf-slurm-XXXXXX)
cleanup() { deploy/slurm/stop-localhost.sh --purge; rm -rf "$T"; }
trap cleanup EXIT
t0=$(date +%s)
deploy/slurm/start-localhost.sh
export SLURM_CONF=$SLURM_LOCAL_DIR/slurm.conf

# The project: the embedded dataset's seven meshes, small views.
"$BIN" generate --out "$T/meshes" >/dev/null 2>&1
mkdir -p "$T/manifests"
cat >"$T/manifests/m.json" <<JSON
{"name": "slurm-test", "out": "../out",
 "defaults": {"cameras": {"rig": "sphere", "n_views": 4, "radius": 2.7},
              "intrinsics": {"width": 48, "height": 32, "fov_deg": 50}},
 "scenes": [
  {"name": "car_000", "mesh": "../meshes/cars/car_000.obj"},
  {"name": "car_001", "mesh": "../meshes/cars/car_001.glb"},
  {"name": "car_002", "mesh": "../meshes/cars/car_002.obj"},
  {"name": "car_003", "mesh": "../meshes/cars/car_003.glb"},
  {"name": "checker_cube", "mesh": "../meshes/primitives/checker_cube.obj"},
  {"name": "uv_sphere", "mesh": "../meshes/primitives/uv_sphere.glb"},
  {"name": "plain_torus", "mesh": "../meshes/primitives/plain_torus.obj"}]}
JSON
"$BIN" bake --manifest "$T/manifests/m.json" --out "$T/whole" --quiet

MANIFEST=$T/manifests/m.json OUT=$T/out PARTITIONS=4 LOCK=none WAIT=1 LOGS=$T/logs BIN=$BIN \
    deploy/slurm/nightly.sh | tee "$T/nightly.log"
grep -c '^bake task .*: COMPLETED$' "$T/nightly.log" | grep -qx 4 || { echo "not every bake task COMPLETED" >&2; exit 1; }
grep -q '^index job .*: COMPLETED$' "$T/nightly.log" || { echo "the index job did not complete" >&2; exit 1; }

python3 - "$T" <<'PY'
import collections, hashlib, json, os, re, sys
t = sys.argv[1]
def tree(root):
    out = {}
    for d, dirs, files in os.walk(root):
        dirs[:] = [x for x in dirs if not x.startswith(".")]
        for f in files:
            if f.startswith(".") or f.startswith("index"):
                continue
            p = os.path.join(d, f)
            rel = os.path.relpath(p, root)
            data = open(p, "rb").read()
            if f == "scene.json":
                v = json.loads(data)
                v.pop("timings"); v["bytes"].pop("scene_total")
                data = json.dumps(v, sort_keys=True).encode()
            out[rel] = hashlib.sha256(data).hexdigest()
    return out
a, b = tree(os.path.join(t, "whole")), tree(os.path.join(t, "out"))
assert a.keys() == b.keys(), sorted(set(a) ^ set(b))
diff = [k for k in a if a[k] != b[k]]
assert not diff, diff
baked = collections.Counter()
for f in os.listdir(os.path.join(t, "logs")):
    if f.startswith("bake_"):
        for line in open(os.path.join(t, "logs", f)):
            m = re.match(r"baked (\S+):", line)
            if m:
                baked[m.group(1)] += 1
scenes = sorted({k.split("/")[0] for k in a})
assert sorted(baked) == scenes and set(baked.values()) == {1}, baked
idx = json.load(open(os.path.join(t, "out", "index.json")))
assert [s["name"] for s in idx["scenes"]] == scenes, idx["scenes"]
print(f"slurm: {len(scenes)} scenes, {len(a)} files equal a single-process bake; each scene baked once")
PY
# A failing scene: its task FAILED, the others COMPLETED, the index job runs after all
# (afterany), reports the scene with its reason and ends FAILED; nightly.sh exits 1.
printf 'v 0 0 0\nf 1 2 3\n' >"$T/meshes/broken.obj"
python3 - "$T/manifests/m.json" "$T/manifests/broken.json" <<'PY'
import json, sys
m = json.load(open(sys.argv[1]))
m["scenes"].append({"name": "broken", "mesh": "../meshes/broken.obj"})
json.dump(m, open(sys.argv[2], "w"))
PY
bad=$(python3 -c 'import hashlib; print(int.from_bytes(hashlib.sha256(b"broken").digest()[:8], "big") % 4)')
if MANIFEST=$T/manifests/broken.json OUT=$T/out2 PARTITIONS=4 LOCK=none WAIT=1 LOGS=$T/logs2 BIN=$BIN \
    deploy/slurm/nightly.sh >"$T/nightly2.log" 2>&1; then
    cat "$T/nightly2.log"; echo "nightly.sh passed with a broken scene" >&2; exit 1
fi
cat "$T/nightly2.log"
for i in 0 1 2 3; do
    want=COMPLETED; [ "$i" = "$bad" ] && want=FAILED
    grep -qx "bake task $i: $want" "$T/nightly2.log" || { echo "task $i is not $want" >&2; exit 1; }
done
grep -q '^index job .*: FAILED$' "$T/nightly2.log" || { echo "the index job did not end FAILED" >&2; exit 1; }
python3 - "$T/out2/index-report.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
assert list(r["failed"]) == ["broken"] and "broken.obj" in r["failed"]["broken"], r
assert len(r["added"]) == 7 and r["missing"] == [], r
print("slurm: the broken scene's task FAILED, the index ran after it and names it")
PY
echo "tests/cluster/slurm.sh passed in $(( $(date +%s) - t0 )) s"
