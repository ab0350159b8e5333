"""Where each supervision fails (issue 28): mesh and image supervision at equal training time
over training views, image sizes and test rigs, on real meshes, several seeds.

From one base cell (64x64, 48 views on a sphere at the mesh's radius r), one axis varies at a
time: views (12, 24, 48, 100) at 64x64 and image sizes (32, 64, 128) at 48 views. Every run is
evaluated on its own held-out views and, with `mesh2nerf eval --other-rig`, on three test rigs
of 8 views that it never saw: closer (0.75 r), the issue's (0.89 r, 2.4 for r = 2.7) and farther
(1.3 r). The rig chart is the base cell's runs on all four.

Runs: `mesh` (today's default mesh supervision), `image` (image supervision) and, with
`--rays-only`, `mesh-rays` (mesh supervision with the per-ray losses only: surface_points 0,
surface_grid false, the sampling before issue 28, and the paper's in where it draws).

Writes DATA (one row per run and test rig), DATA's `_figure_*.json` and the charts
CHART-views / CHART-sizes / CHART-rigs / CHART-per-mesh (.png, .svg) with `mesh2nerf chart`. Finished runs are
kept under WORK and skipped when the sweep runs again (it can be stopped and resumed); while a
file WORK/pause exists, no new run starts (runs are timed: keep the machine otherwise idle).
Standard library only.

    python3 benches/sparse_rays.py --bin target/release/mesh2nerf --seconds 60 \
        --mesh sedan=../shared/meshes/kenney-car-kit/obj/sedan.obj:abo:2.7 ...
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time

ap = argparse.ArgumentParser()
ap.add_argument("--bin", required=True)
ap.add_argument("--mesh", action="append", required=True,
                help="NAME[@SEEDS]=PATH:LIGHT:RADIUS (light abo|polyhaven; SEEDS, say 0 or 0,1, overrides --seeds)")
ap.add_argument("--seconds", type=float, default=60.0, help="training time of every run")
ap.add_argument("--seeds", default="0,1")
ap.add_argument("--views", default="12,24,48,100")
ap.add_argument("--sizes", default="32,64,128")
ap.add_argument("--rays-only", default="", help="NAME,...: meshes that also train mesh supervision without the surface points")
ap.add_argument("--rays-only-seeds", default="0", help="seeds of the mesh-rays runs")
ap.add_argument("--work", default="runs/sparse-rays")
ap.add_argument("--data", default="docs/bench/data/sparse_rays.json")
ap.add_argument("--chart", default="docs/sparse-rays")
ap.add_argument("--charts-only", action="store_true", help="redraw from DATA without training")
ap.add_argument("--prior", action="append", default=[],
                help="DATA file of an earlier sweep (say, another day's, whose WORK is gone): its runs count "
                     "as finished and are not trained again")
ap.add_argument("--cached-only", action="store_true",
                help="collect the finished runs under WORK (training none) and write DATA and the charts")
a = ap.parse_args()

BASE_SIZE, BASE_VIEWS = 64, 48
# Meshes drawn as lines of their own in the per-mesh chart (the cars are points).
OTHER_MESHES = ("cat-statue",)
RIGS = {"closer": 0.75, "issue": 2.4 / 2.7, "farther": 1.3}
RUNS = {
    "mesh": {"supervision": "mesh"},
    "image": {"supervision": "image"},
    "mesh-rays": {"supervision": "mesh", "surface_points": 0, "surface_grid": False},
}


def seed_list(text):
    return [int(s) for s in text.split(",")]


def meshes():
    """(name, path, light, radius, seeds) per --mesh."""
    out = []
    for spec in a.mesh:
        name, rest = spec.split("=", 1)
        name, _, seeds = name.partition("@")
        path, light, radius = rest.rsplit(":", 2)
        out.append((name, os.path.abspath(path), light, float(radius), seed_list(seeds or a.seeds)))
    return out


def scene_manifest(name, mesh, light, size, views, radius, folder):
    """Writes the manifest of one scene (white background, Phong with the mesh's light) into
    WORK/manifests; returns (manifest, scene folder)."""
    manifest = {
        "name": folder,
        "out": f"../bake/{folder}",
        "defaults": {
            "shading": {"model": "phong", "preset": light},
            "background": [1, 1, 1],
            "intrinsics": {"width": size, "height": size, "fov_deg": 60},
            "cameras": {"rig": "sphere", "n_views": views, "radius": radius},
        },
        "scenes": [{"name": name, "mesh": mesh}],
    }
    d = os.path.join(a.work, "manifests")
    os.makedirs(d, exist_ok=True)
    path = os.path.join(d, f"{folder}-{name}.json")
    with open(path, "w") as f:
        json.dump(manifest, f, indent=1)
    return path, os.path.join(a.work, "bake", folder, name)


def bake(manifest, scene):
    """Bakes a scene unless it is there (its inputs checked against WORK/datasets.lock)."""
    if not os.path.exists(os.path.join(scene, "scene.json")):
        subprocess.run([a.bin, "bake", "--manifest", manifest, "--quiet"], check=True)
    return scene


def evaluate(run_dir, scene, other_rig):
    cmd = [a.bin, "eval", "--checkpoint", run_dir, "--scene", scene] + (["--other-rig"] if other_rig else [])
    return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)


def prior_rows():
    """The rows of the --prior files, by (mesh, cell, run, seed); a run found in several files
    (a later file holds an earlier one's rows) counts once, from the first file naming it."""
    out, seen = {}, set()
    for path in a.prior:
        with open(path) as f:
            rows = json.load(f)
        fresh = {}
        for r in rows:
            key = (r["mesh"], r["cell"], r["run"], r["seed"])
            if key in seen:
                continue
            r.setdefault("measured", path)
            fresh.setdefault(key, []).append(r)
        seen.update(fresh)
        for key, rs in fresh.items():
            out[key] = rs
    return out


PRIOR = prior_rows()


def train(name, bake_scene, run, seed, cell):
    """One run and its evaluations, cached in its folder's result.json (or found in a --prior
    file). BAKE_SCENE bakes the training scene and its test rigs only when a run must train."""
    if (name, cell, run, seed) in PRIOR:
        return PRIOR[(name, cell, run, seed)]
    run_dir = os.path.join(a.work, "runs", cell, name, f"{run}_seed{seed}")
    result = os.path.join(run_dir, "result.json")
    if os.path.exists(result):
        with open(result) as f:
            return json.load(f)
    if a.cached_only:
        return []
    # Equal time means an otherwise idle machine: while WORK/pause exists (say, during a build),
    # the sweep waits before its next run.
    while os.path.exists(os.path.join(a.work, "pause")):
        time.sleep(5)
    scene, rigs = bake_scene()
    config = dict(RUNS[run], seed=seed, steps=10**7, eval_views=None)
    os.makedirs(run_dir, exist_ok=True)
    cfg = os.path.join(run_dir, "config.json")
    with open(cfg, "w") as f:
        json.dump(config, f)
    t = time.time()
    subprocess.run([a.bin, "train-scene", "--scene", scene, "--config", cfg, "--seconds", str(a.seconds),
                    "--out", run_dir, "--force", "--quiet"], check=True)
    wall = time.time() - t
    with open(os.path.join(run_dir, "report.json")) as f:
        report = json.load(f)
    rows = []
    own = report["eval"]
    for rig, rig_scene in [("own", None)] + list(rigs.items()):
        e = own if rig_scene is None else evaluate(run_dir, rig_scene, True)
        rows.append({
            "mesh": name, "cell": cell, "run": run, "seed": seed, "rig": rig,
            "psnr": e["psnr"], "ssim": e["ssim"], "iou": e["geometry"]["silhouette_iou"],
            "steps": report["steps"], "train_seconds": report["train_seconds"], "wall_seconds": wall,
            "model_bytes": report["model_bytes"], "measured": time.strftime("%Y-%m-%d", time.gmtime()),
        })
    # Only the scalars are kept: the checkpoints are large and rebuilt by rerunning.
    with open(result, "w") as f:
        json.dump(rows, f, indent=1)
    for r in rows:
        print(json.dumps(r), flush=True)
    return rows


def sweep():
    rows = []
    ro_seeds = seed_list(a.rays_only_seeds)
    rays_only = set(filter(None, a.rays_only.split(",")))
    cells = [(BASE_SIZE, int(v)) for v in a.views.split(",")]
    cells += [(int(s), BASE_VIEWS) for s in a.sizes.split(",") if (int(s), BASE_VIEWS) not in cells]
    # Every scene's manifest first, then one lock that pins their inputs as they are now (the
    # bakes check against it, as a user's would against theirs).
    plan = []
    for name, mesh, light, radius, seeds in meshes():
        for size, views in cells:
            cell = f"{size}px_{views}v"
            scene = scene_manifest(name, mesh, light, size, views, radius, cell)
            rigs = {rig: scene_manifest(name, mesh, light, size, 8, radius * f, f"rig-{rig}-{size}px")
                    for rig, f in RIGS.items()}
            plan.append((name, seeds, cell, scene, rigs))
    if not a.cached_only:
        lock = os.path.join(a.work, "datasets.lock")
        subprocess.run([a.bin, "lock", "--update", "--lock", lock, "--manifests", os.path.join(a.work, "manifests")],
                       check=True, capture_output=True)
    for name, seeds, cell, scene, rigs in plan:

        def bake_scene(scene=scene, rigs=rigs):
            return bake(*scene), {rig: bake(*m) for rig, m in rigs.items()}

        for run in RUNS:
            if run == "mesh-rays" and name not in rays_only:
                continue
            for seed in (ro_seeds if run == "mesh-rays" else seeds):
                rows += train(name, bake_scene, run, seed, cell)
                with open(a.data, "w") as f:
                    json.dump(rows, f, indent=1)
    return rows


def mean(rows, key):
    """The mean over meshes of each mesh's mean over its seeds (meshes weigh the same whatever
    their number of seeds)."""
    per_mesh = {}
    for r in rows:
        per_mesh.setdefault(r["mesh"], []).append(r[key])
    return statistics.fmean(statistics.fmean(v) for v in per_mesh.values())


def pick(rows, **keys):
    """The rows whose fields equal KEYS."""
    return [r for r in rows if all(r[k] == v for k, v in keys.items())]


def gap(rows, metric, **keys):
    """Mesh minus image supervision in METRIC (each a mean by `mean`) over the rows matching KEYS;
    None where either has no row."""
    sel = {run: pick(rows, run=run, **keys) for run in ("mesh", "image")}
    return mean(sel["mesh"], metric) - mean(sel["image"], metric) if sel["mesh"] and sel["image"] else None


def charts(rows):
    runs = list(dict.fromkeys(r["run"] for r in rows))
    names = list(dict.fromkeys(r["mesh"] for r in rows))
    caption = (f"python3 benches/sparse_rays.py --seconds {a.seconds:g} (equal training time per run; "
               f"{len(names)} meshes; mean over meshes of each mesh's seed mean)")

    def draw(stem, title, panels):
        fig = {"title": title, "caption": caption, "panels": panels}
        path = a.data.replace(".json", f"_figure_{stem.replace('-', '_')}.json")
        with open(path, "w") as f:
            json.dump(fig, f, indent=1)
        subprocess.run([a.bin, "chart", "--figure", path, "--out", f"{a.chart}-{stem}"], check=True)

    def figure(stem, title, x_label, xs, select, log_x=False):
        panels = []
        for metric, label in [("psnr", "PSNR (dB)"), ("iou", "silhouette IoU")]:
            for rig, rig_label in [("own", "own held-out views"), ("issue", "other rig (0.89 r)")]:
                series = []
                for run in runs:
                    pts = []
                    for x in xs:
                        sel = [r for r in rows if r["run"] == run and select(r, x, rig)]
                        if sel:
                            pts.append([x, mean(sel, metric)])
                    series.append({"name": run, "points": pts})
                panels.append({"title": f"{label}, {rig_label}", "x_label": x_label, "y_label": label,
                               "log_x": log_x, "series": series})
        draw(stem, title, panels)

    views = sorted({int(r["cell"].split("_")[1][:-1]) for r in rows if r["cell"].startswith(f"{BASE_SIZE}px_")})
    figure("views", f"Both supervisions against training views ({BASE_SIZE}x{BASE_SIZE})", "training views (of which 1 in 10 held out)",
           views, lambda r, x, rig: r["cell"] == f"{BASE_SIZE}px_{x}v" and r["rig"] == rig, log_x=True)
    sizes = sorted({int(r["cell"].split("px")[0]) for r in rows if r["cell"].endswith(f"_{BASE_VIEWS}v")})
    figure("sizes", f"Both supervisions against image size ({BASE_VIEWS} views)", "image side (pixels)",
           sizes, lambda r, x, rig: r["cell"] == f"{x}px_{BASE_VIEWS}v" and r["rig"] == rig, log_x=True)
    # Per mesh (the means above can hide a mesh where one supervision loses): mesh minus image
    # supervision on the rig, each car a point, the statue (or any mesh not named like a
    # Kenney car) a line of its own, and the line where both are equal.
    kenney = [n for n in names if n not in OTHER_MESHES]
    panels = []
    for metric, label in [("psnr", "PSNR (dB)"), ("iou", "silhouette IoU")]:
        for axis, xs, cell_of, x_label in [
                ("image side", sizes, lambda x: f"{x}px_{BASE_VIEWS}v", "image side (pixels)"),
                ("training views", views, lambda x: f"{BASE_SIZE}px_{x}v", "training views")]:

            def gap_at(name, x):
                return gap(rows, metric, mesh=name, rig="issue", cell=cell_of(x))

            cars = [[x, g] for x in xs for name in kenney if (g := gap_at(name, x)) is not None]
            series = [{"name": f"each Kenney car ({len(kenney)})", "points": cars, "points_only": True}]
            for name in names:
                if name in OTHER_MESHES:
                    series.append({"name": name, "points": [[x, g] for x in xs if (g := gap_at(name, x)) is not None]})
            series.append({"name": "equal", "points": [[xs[0], 0.0], [xs[-1], 0.0]]})
            panels.append({"title": f"mesh − image, {label}, other rig, by {axis}", "x_label": x_label,
                           "y_label": f"mesh − image {label}", "log_x": True, "series": series})
    draw("per-mesh", "Mesh minus image supervision per mesh (above 0: mesh supervision ahead)", panels)
    # The rig chart: the base cell on every rig, x = the rig's radius over the training radius.
    factor = {"own": 1.0, **RIGS}
    base = [r for r in rows if r["cell"] == f"{BASE_SIZE}px_{BASE_VIEWS}v"]
    panels = []
    for metric, label in [("psnr", "PSNR (dB)"), ("iou", "silhouette IoU")]:
        series = []
        for run in runs:
            pts = [[factor[rig], mean([r for r in base if r["run"] == run and r["rig"] == rig], metric)]
                   for rig in sorted(factor, key=factor.get) if any(r["run"] == run and r["rig"] == rig for r in base)]
            series.append({"name": run, "points": pts})
        panels.append({"title": f"{label} on test rigs ({BASE_SIZE}x{BASE_SIZE}, {BASE_VIEWS} views; 1.0 = own held-out)",
                       "x_label": "test rig radius / training radius", "y_label": label, "series": series})
    draw("rigs", "Both supervisions on cameras they never saw", panels)


def table(rows):
    """The markdown table for BENCHMARKS.md: per cell and rig, mean PSNR / IoU of each run."""
    runs = list(dict.fromkeys(r["run"] for r in rows))
    keys = list(dict.fromkeys((r["cell"], r["rig"]) for r in rows))
    names = list(dict.fromkeys(r["mesh"] for r in rows))
    out = ["| cell | test views | " + " | ".join(f"{r} PSNR / IoU" for r in runs)
           + " | mesh − image (dB) | meshes where mesh ≥ image: PSNR, IoU |",
           "|---" * (4 + len(runs)) + "|"]
    for cell, rig in keys:
        vals = {}
        for run in runs:
            sel = [r for r in rows if (r["cell"], r["rig"], r["run"]) == (cell, rig, run)]
            vals[run] = (mean(sel, "psnr"), mean(sel, "iou")) if sel else None
        cells = [f"{v[0]:.2f} / {v[1]:.3f}" if v else "–" for v in vals.values()]
        mean_gap = f"{vals['mesh'][0] - vals['image'][0]:+.2f}" if vals.get("mesh") and vals.get("image") else "–"
        # Per mesh (its seeds' mean): does mesh supervision hold in every mesh, not only on average?
        wins = [0, 0]
        both = 0
        for name in names:
            g_psnr = gap(rows, "psnr", cell=cell, rig=rig, mesh=name)
            if g_psnr is not None:
                both += 1
                wins[0] += g_psnr >= 0
                wins[1] += gap(rows, "iou", cell=cell, rig=rig, mesh=name) >= 0
        count = f"{wins[0]}/{both}, {wins[1]}/{both}" if both else "–"
        out.append(f"| {cell} | {rig} | " + " | ".join(cells) + f" | {mean_gap} | {count} |")
    return "\n".join(out)


if a.charts_only:
    with open(a.data) as f:
        rows = json.load(f)
else:
    rows = sweep()
charts(rows)
print(table(rows))
sys.stdout.flush()
