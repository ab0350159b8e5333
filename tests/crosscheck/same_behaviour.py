"""Shows that two builds of mesh2nerf behave the same (a refactoring's proof).

    python3 same_behaviour.py record BIN DIR     # bake, train, checkpoint with one build
    python3 same_behaviour.py compare BEFORE AFTER BIN_AFTER
                                                  # compare two records; resume and evaluate
                                                  # BEFORE's checkpoints with BIN_AFTER

`record` bakes manifests/default.json and manifests/shared-real.json into DIR/bake/, then fits
car_000 for 30 steps from the mesh and from its images (checkpoints at steps 20 and 30) into
DIR/runs/. `compare` checks that every baked file has the same sha256 (scene.json without its
timings), that both supervisions' reports give the same PSNR, SSIM and loss digits, that BEFORE's
final checkpoints evaluate to their own report's numbers under BIN_AFTER, and that BEFORE's
step-20 checkpoints, resumed under BIN_AFTER, finish as BEFORE's uninterrupted runs did. Run from
the repository root; prints one line per check and exits 1 on any difference.
"""

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

CONFIG = {"steps": 30, "checkpoint_every": 20, "eval_views": 2}


def run(cmd):
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"failed: {' '.join(map(str, cmd))}\n{p.stderr}")
    return p


def record(bin_, out):
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    for m in ["default", "shared-real"]:
        run([bin_, "bake", "--manifest", f"manifests/{m}.json", "--out", out / "bake" / m, "--force", "--quiet"])
    cfg = out / "config.json"
    cfg.parent.mkdir(parents=True, exist_ok=True)
    cfg.write_text(json.dumps(CONFIG))
    for sup in ["mesh", "image"]:
        run([bin_, "train-scene", "--scene", out / "bake/default/car_000", "--supervision", sup,
             "--config", cfg, "--out", out / "runs" / sup, "--quiet"])
        e = run([bin_, "eval", "--checkpoint", out / "runs" / sup, "--scene", out / "bake/default/car_000"])
        (out / "runs" / sup / "eval.json").write_text(e.stdout)
    print(f"recorded {out} with {bin_}")


def tree_hashes(root):
    hashes = {}
    for p in sorted(Path(root).rglob("*")):
        if not p.is_file() or ".mesh2nerf-locks" in p.parts:
            continue
        data = p.read_bytes()
        if p.name == "scene.json":
            v = json.loads(data)
            v.pop("timings", None)
            v.get("bytes", {}).pop("scene_total", None)
            data = json.dumps(v, sort_keys=True).encode()
        hashes[str(p.relative_to(root))] = hashlib.sha256(data).hexdigest()
    return hashes


def digits(report):
    e = report["eval"]
    return {"psnr": e["psnr"], "ssim": e["ssim"], "ssim_gaussian": e["ssim_gaussian"],
            "loss": report["final_loss"]["total"], "steps": report["steps"]}


def compare(before, after, bin_after):
    before, after = Path(before), Path(after)
    ok = True

    def check(name, same, detail=""):
        nonlocal ok
        ok &= same
        print(f"{'same' if same else 'DIFFERENT'}: {name}{(' ' + detail) if detail else ''}")

    for m in ["default", "shared-real"]:
        a, b = tree_hashes(before / "bake" / m), tree_hashes(after / "bake" / m)
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        check(f"bake {m}: {len(a)} files", not diff, f"differ: {diff[:10]}" if diff else "")
    for sup in ["mesh", "image"]:
        ra = json.loads((before / "runs" / sup / "report.json").read_text())
        rb = json.loads((after / "runs" / sup / "report.json").read_text())
        check(f"{sup} 30 steps {digits(ra)}", digits(ra) == digits(rb), f"after: {digits(rb)}")
        # BEFORE's final checkpoint, evaluated by the new build: what the old build's `eval` said.
        e_new = json.loads(run([bin_after, "eval", "--checkpoint", before / "runs" / sup,
                                "--scene", before / "bake/default/car_000"]).stdout)
        e_old = json.loads((before / "runs" / sup / "eval.json").read_text())
        check(f"{sup}: BEFORE's checkpoint evaluated by the new build (psnr {e_old['psnr']})",
              e_new == e_old, f"new build: {e_new}")
        # BEFORE's step-20 checkpoint, resumed to 30 by the new build.
        resumed = after / "resumed" / sup
        if resumed.exists():
            shutil.rmtree(resumed)
        shutil.copytree(before / "runs" / sup, resumed)
        ck = resumed / "checkpoints"
        shutil.rmtree(ck / "step_00000030")
        (ck / "latest").write_text("step_00000020")
        (resumed / "report.json").unlink()
        run([bin_after, "train-scene", "--scene", before / "bake/default/car_000", "--supervision", sup,
             "--config", before / "config.json", "--out", resumed, "--resume", "--quiet"])
        rr = json.loads((resumed / "report.json").read_text())
        check(f"{sup}: BEFORE's step-20 checkpoint resumed by the new build", digits(rr) == digits(ra),
              f"resumed: {digits(rr)}")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "record":
        record(sys.argv[2], sys.argv[3])
    elif len(sys.argv) == 5 and sys.argv[1] == "compare":
        compare(sys.argv[2], sys.argv[3], sys.argv[4])
    else:
        sys.exit(__doc__)
