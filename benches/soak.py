"""Soak test of the bake (issue 26): kill -9 at random moments, and a full disk.

1. A clean bake of the manifest (default: manifests/shared-real.json, the shared real meshes) is
   the reference.
2. N times: a bake into one output folder (odd rounds `--force` over the finished folder, even
   rounds from an empty one) is killed with SIGKILL at a random moment of its run; a rerun
   (no --force) must then end with exit 0 and a folder equal to the reference: every file
   byte-identical (scene.json without its timings), nothing else left (no staging folder, no
   temporary file, no failure record).
3. The same bake into a small tmpfs (a quarter of the reference's bytes): it must exit 1, say
   that the disk is full and name a scene; every scene folder it leaves must be complete (equal
   to the reference) and nothing partial may remain. After the tmpfs is enlarged, a rerun must
   end equal to the reference. Needs root (mount); skipped with a message otherwise.

Writes one JSON record of every round. Usage:
  .venv/bin/python benches/soak.py --bin target/release/mesh2nerf --rounds 20 \
      --json docs/bench/data/soak.json
"""
import argparse
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def tree(root: Path) -> dict:
    """Every file under root (relative path -> sha256); scene.json without its timings."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_dir():
            continue
        rel = str(p.relative_to(root))
        if p.name == "scene.json":
            rec = json.loads(p.read_text())
            rec.pop("timings", None)
            data = json.dumps(rec, sort_keys=True).encode()
        else:
            data = p.read_bytes()
        out[rel] = hashlib.sha256(data).hexdigest()
    return out


def diff(ref: dict, got: dict) -> list:
    missing = sorted(set(ref) - set(got))
    extra = sorted(set(got) - set(ref))
    changed = sorted(k for k in set(ref) & set(got) if ref[k] != got[k])
    return [f"missing {k}" for k in missing[:5]] + [f"extra {k}" for k in extra[:5]] + \
        [f"changed {k}" for k in changed[:5]]


def bake(args, out: Path, force: bool, **kw) -> subprocess.Popen:
    cmd = [args.bin, "bake", "--manifest", args.manifest, "--out", str(out), "--threads", "2", "--quiet"]
    if force:
        cmd.append("--force")
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=str(REPO / "target/release/mesh2nerf"))
    ap.add_argument("--manifest", default=str(REPO / "manifests/shared-real.json"))
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=str(REPO / "docs/bench/data/soak.json"))
    args = ap.parse_args()
    rng = random.Random(args.seed)
    rounds, failures = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        p = bake(args, tmp / "ref", False)
        _, err = p.communicate()
        if p.returncode != 0:
            sys.exit(f"the reference bake failed:\n{err}")
        full_s = time.perf_counter() - t0
        ref = tree(tmp / "ref")
        ref_bytes = sum(q.stat().st_size for q in (tmp / "ref").rglob("*") if q.is_file())
        print(f"reference: {len(ref)} files, {ref_bytes / 1e6:.0f} MB in {full_s:.1f} s", file=sys.stderr)
        out = tmp / "soak"
        for i in range(args.rounds):
            force = i % 2 == 1 and out.exists()
            if not force:
                shutil.rmtree(out, ignore_errors=True)
            at = rng.uniform(0.02, 0.98) * full_s
            p = bake(args, out, force)
            try:
                p.wait(timeout=at)
                killed = False
            except subprocess.TimeoutExpired:
                p.send_signal(signal.SIGKILL)
                p.wait()
                killed = True
            t1 = time.perf_counter()
            r = bake(args, out, False)
            _, err = r.communicate()
            problems = diff(ref, tree(out)) if r.returncode == 0 else [f"rerun exit {r.returncode}: {err[-500:]}"]
            rounds.append({"round": i, "force": force, "kill_at_s": round(at, 3), "killed": killed,
                           "rerun_s": round(time.perf_counter() - t1, 2), "problems": problems})
            print(json.dumps(rounds[-1]), file=sys.stderr)
            failures += problems
        disk = {"skipped": "needs root to mount a tmpfs"}
        if os.geteuid() == 0:
            mnt = tmp / "small"
            mnt.mkdir()
            size = max(1 << 20, ref_bytes // 4)
            subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)], check=True)
            try:
                p = bake(args, mnt / "out", False)
                _, err = p.communicate()
                left = tree(mnt / "out") if (mnt / "out").exists() else {}
                # A failed scene's record (.mesh2nerf-failed/) is what the index reads; anything else
                # that is not the reference's is partial output.
                partial = [k for k in left if (k not in ref or left[k] != ref[k])
                           and not k.startswith(".mesh2nerf-failed/")]
                scenes = sorted({k.split("/")[0] for k in left if not k.startswith(".")})
                complete = [s for s in scenes if all(k in left for k in ref if k.startswith(s + "/"))]
                disk = {"tmpfs_bytes": size, "exit": p.returncode, "says_full": "No space left on device" in err,
                        "names_a_scene": "failed " in err, "stderr_first_failure": next(
                            (ln for ln in err.splitlines() if "failed " in ln), "")[:300],
                        "scenes_left": len(scenes), "scenes_complete": len(complete),
                        "partial_files": partial[:5]}
                subprocess.run(["mount", "-o", f"remount,size={2 * ref_bytes + (64 << 20)}", str(mnt)], check=True)
                r = bake(args, mnt / "out", False)
                _, err2 = r.communicate()
                disk["rerun_exit"] = r.returncode
                disk["rerun_problems"] = diff(ref, tree(mnt / "out")) if r.returncode == 0 else [err2[-300:]]
            finally:
                subprocess.run(["umount", str(mnt)], check=False)
            print(json.dumps(disk), file=sys.stderr)
            ok = (disk["exit"] == 1 and disk["says_full"] and disk["names_a_scene"] and not disk["partial_files"]
                  and disk["scenes_left"] == disk["scenes_complete"] and disk["rerun_exit"] == 0
                  and not disk["rerun_problems"])
            if not ok:
                failures.append("full disk: " + json.dumps(disk))
    result = {"manifest": os.path.relpath(args.manifest, REPO), "reference_files": len(ref),
              "reference_bytes": ref_bytes, "reference_s": round(full_s, 2), "rounds": rounds, "full_disk": disk,
              "failures": failures}
    Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    killed = sum(r["killed"] for r in rounds)
    print(f"{len(rounds)} rounds ({killed} killed mid-bake), {len(failures)} problems; full disk: "
          f"{'ok' if not any(f.startswith('full disk') for f in failures) else 'FAILED'}")
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
