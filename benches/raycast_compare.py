"""Ray casting, same mesh and same rays, one run: `mesh2nerf raycast` against native Embree
(benches/embree_native.c on Debian's libembree-dev) and against Embree through embreex.

Usage: .venv/bin/python benches/raycast_compare.py --out docs/bench/data/raycast.json

Meshes: the shared Kenney sedan and the Stanford bunny after one midpoint subdivision
(69,451 -> 277,804 triangles, written to target/bench/bunny_sub1.obj). Ray sets per mesh:
  camera      64 views on a Fibonacci sphere around the bounding-box centre at 2.5 x the
              half-diagonal, looking at the centre, 128 x 128 pinhole, fov 50 deg, pixel centres,
              unit directions, in view order then row-major (1,048,576 rays);
  incoherent  1,048,576 rays, origins uniform in the box of half-size 1.5 x the half-diagonal
              around the centre, directions uniform on the sphere (seeded numpy RNG).
For each mesh x ray set x threads in {1, 2}, in 3 interleaved rounds (--rounds; each system's
fastest round kept): ours (--repeat 3), native Embree (rtcIntersect1,
rtcIntersect4/8/16 on packets of consecutive rays, rtcIntersect1M on streams of 256, and rtcIntersect1
on a RTC_SCENE_FLAG_ROBUST scene, whose watertight test is the one ours makes; repeat 3) and
embreex (one scene.run, best of 3; its thread count cannot be set, so its CPU time over wall time
is reported), then hit agreement between all of them.
Ours is also run once per BVH preset, 1 thread, on the camera rays, and, in the same rounds, its
camera kernel (the bake's hit finder: `--cameras` with the same cameras as a camera list,
`--kernel camera`), whose rays and closest hits are checked to be the same to the bit.
Writes every measurement to --out as JSON and prints Markdown tables with the ratios.
"""
import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
BIN = ROOT / "target/release/mesh2nerf"
BENCH = ROOT / "target/bench"
HARNESS_SRC = ROOT / "benches/embree_native.c"
HARNESS = BENCH / "embree_native"
SEDAN = ROOT / "../shared/meshes/kenney-car-kit/obj/sedan.obj"
BUNNY = ROOT / "../shared/meshes/common-3d-test-models/stanford-bunny.obj"
PRESETS = ["fastest-build", "very-fast-build", "fast-build", "medium-build", "slow-build", "very-slow-build"]
AGREEMENT_MIN = 0.9999
# rtcIntersect1 per ray; rtcIntersect4/8/16 on packets of consecutive rays; rtcIntersect1M streams;
# rtcIntersect1 on a robust scene (watertight triangle test, conservative box test: ours's guarantees).
NATIVE_MODES = ["single", "packet4", "packet8", "packet16", "stream", "single-robust"]


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# Setup


def build_harness(out: Path = HARNESS, march: str = "native") -> None:
    """Compiles benches/embree_native.c into `out` for `march` (unless `out` is newer)."""
    if out.exists() and out.stat().st_mtime >= HARNESS_SRC.stat().st_mtime:
        return
    BENCH.mkdir(parents=True, exist_ok=True)
    if Path("/usr/include/embree4/rtcore.h").exists() and not Path("/usr/include/embree3/rtcore.h").exists():
        sys.exit("only Embree 4 headers found; embree_native.c is written for Embree 3 (Debian bookworm)")
    cmd = ["cc", "-O3", f"-march={march}", "-o", str(out), str(HARNESS_SRC), "-lembree3", "-lpthread", "-lm"]
    log("building " + " ".join(cmd))
    subprocess.run(cmd, check=True)


def load_obj_plain(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Positions and triangles of an OBJ with `v` and triangle `f` lines (indices 1-based, maybe
    v/vt/vn); polygons are fan-triangulated."""
    verts, faces = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            idx = [int(tok.split("/")[0]) for tok in line.split()[1:]]
            idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
            for k in range(1, len(idx) - 1):
                faces.append([idx[0], idx[k], idx[k + 1]])
    return np.array(verts, np.float64), np.array(faces, np.int64)


def midpoint_subdivide(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One midpoint (1-to-4) subdivision; each undirected edge gets one midpoint vertex, shared by
    the triangles on both sides, so no cracks appear."""
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # [3F, 2]: e01, e12, e20
    keyed = np.sort(edges, axis=1)
    uniq, inverse = np.unique(keyed, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    mid = 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])
    nf = len(f)
    m01, m12, m20 = (len(v) + inverse[k * nf : (k + 1) * nf] for k in range(3))
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    new_f = np.concatenate(
        [
            np.stack([a, m01, m20], 1),
            np.stack([m01, b, m12], 1),
            np.stack([m20, m12, c], 1),
            np.stack([m01, m12, m20], 1),
        ]
    )
    return np.concatenate([v, mid]), new_f


def make_bunny_sub1() -> Path:
    out = BENCH / "bunny_sub1.obj"
    if out.exists() and out.stat().st_mtime >= BUNNY.stat().st_mtime:
        return out
    v, f = load_obj_plain(BUNNY)
    v2, f2 = midpoint_subdivide(v, f)
    # Every edge of the subdivided mesh is shared as often as the original edge it halves.
    lines = ["# Stanford bunny, one midpoint subdivision (benches/raycast_compare.py)"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v2]
    lines += [f"f {i + 1} {j + 1} {k + 1}" for i, j, k in f2]
    BENCH.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".obj.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(out)
    log(f"wrote {out}: {len(v2)} vertices, {len(f2)} triangles (from {len(f)})")
    return out


def check_subdivision_watertight(path: Path) -> dict:
    """Edge-use counts before and after: midpoint subdivision must keep the boundary edges
    (used once) at exactly twice the original count and add no new ones."""
    def boundary_edges(f):
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        _, counts = np.unique(e, axis=0, return_counts=True)
        return int((counts == 1).sum()), int((counts > 2).sum())

    _, f0 = load_obj_plain(BUNNY)
    _, f1 = load_obj_plain(path)
    b0, nm0 = boundary_edges(f0)
    b1, nm1 = boundary_edges(f1)
    return {
        "triangles_before": len(f0),
        "triangles_after": len(f1),
        "boundary_edges_before": b0,
        "boundary_edges_after": b1,
        "nonmanifold_edges_before": nm0,
        "nonmanifold_edges_after": nm1,
        "no_new_cracks": b1 == 2 * b0,
    }


# ---------------------------------------------------------------------------------------------
# Rays


def normalize(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def camera_rays(centre, half_diag, views=64, size=128, fov_deg=50.0) -> np.ndarray:
    i = np.arange(views) + 0.5
    z = 1.0 - 2.0 * i / views
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * np.arange(views)
    on_sphere = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    eyes = centre + 2.5 * half_diag * on_sphere
    tan = np.tan(np.radians(fov_deg) / 2)
    px = (np.arange(size) + 0.5) / size * 2 - 1  # columns, left to right
    py = 1 - (np.arange(size) + 0.5) / size * 2  # rows, top to bottom
    out = np.empty((views, size, size, 6), np.float64)
    for k, eye in enumerate(eyes):
        fwd = normalize(centre - eye)
        up = np.array([0.0, 1.0, 0.0]) if abs(fwd[1]) < 0.99 else np.array([0.0, 0.0, 1.0])
        right = normalize(np.cross(fwd, up))
        up = np.cross(right, fwd)
        d = fwd + tan * (px[None, :, None] * right + py[:, None, None] * up)
        out[k, :, :, :3] = eye
        out[k, :, :, 3:] = normalize(d)
    return out.reshape(-1, 6).astype(np.float32)


def camera_list(centre, half_diag, views=64, size=128, fov_deg=50.0) -> dict:
    """The cameras of `camera_rays` as a camera list (the baker's `--cameras` JSON, OpenCV axes:
    x right, y down, z forward), for `mesh2nerf raycast --cameras`."""
    i = np.arange(views) + 0.5
    z = 1.0 - 2.0 * i / views
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * np.arange(views)
    eyes = centre + 2.5 * half_diag * np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    f = size / 2 / np.tan(np.radians(fov_deg) / 2)
    mats = []
    for eye in eyes:
        fwd = normalize(centre - eye)
        up = np.array([0.0, 1.0, 0.0]) if abs(fwd[1]) < 0.99 else np.array([0.0, 0.0, 1.0])
        right = normalize(np.cross(fwd, up))
        up = np.cross(right, fwd)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, -up, fwd, eye
        mats.append(m.tolist())
    return {"width": size, "height": size, "fx": f, "fy": f, "cx": size / 2, "cy": size / 2,
            "cam2world_opencv": mats}


def incoherent_rays(centre, half_diag, n, seed) -> np.ndarray:
    rng = np.random.default_rng(seed)
    o = centre + rng.uniform(-1.5 * half_diag, 1.5 * half_diag, size=(n, 3))
    d = normalize(rng.standard_normal((n, 3)))
    return np.concatenate([o, d], 1).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Runners


def run_json(cmd: list[str], env: dict | None = None) -> dict:
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env={**os.environ, **(env or {})})
    if p.returncode != 0:
        sys.exit(f"failed ({p.returncode}): {' '.join(map(str, cmd))}\n{p.stderr}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def run_ours(mesh: Path, rays: Path, out: Path, threads: int, repeat: int, bvh="medium-build", write_mesh=False,
             binary: Path = BIN, env: dict | None = None):
    cmd = [binary, "raycast", "--mesh", mesh, "--rays", rays, "--out", out, "--threads", threads,
           "--repeat", repeat, "--bvh", bvh]
    if write_mesh:
        cmd.append("--write-mesh")
    r = run_json(cmd, env)
    r["t"] = np.load(out / "t.npy")
    return r


def run_ours_cameras(mesh: Path, cameras: Path, out: Path, threads: int, repeat: int):
    """Ours's camera kernel on the pixel rays of a camera list (`--kernel camera`): each view's
    triangles projected, each tested by the pixels its footprint covers."""
    r = run_json([BIN, "raycast", "--mesh", mesh, "--cameras", cameras, "--kernel", "camera", "--out", out,
                  "--threads", threads, "--repeat", repeat])
    r["t"], r["tri"], r["rays_array"] = np.load(out / "t.npy"), np.load(out / "tri.npy"), np.load(out / "rays.npy")
    return r


def traced_mesh(mesh: Path, work: Path):
    """The exact triangle soup ours traces (after its loader), written to work/mesh for the
    harness: its vertices, faces and bounding box (lo, hi; float64)."""
    work.mkdir(parents=True, exist_ok=True)
    probe_rays = work / "probe_rays.npy"
    np.save(probe_rays, np.zeros((1, 6), np.float32))
    run_ours(mesh, probe_rays, work / "mesh", 1, 1, write_mesh=True)
    vertices = np.load(work / "mesh/vertices.npy").astype(np.float32)
    faces = np.load(work / "mesh/faces.npy").astype(np.int32)
    return vertices, faces, vertices.min(0).astype(np.float64), vertices.max(0).astype(np.float64)


def bake_view_rays(mesh: Path, cameras: Path, work: Path) -> tuple[Path, Path]:
    """The "bake" set: `mesh` normalised as `bake` does (unit cube), written as a plain OBJ that
    any build of `raycast` traces as it is (older ones have no --normalise), and the pixel rays
    of `cameras` in that frame. Returns the OBJ and the rays file."""
    norm = work / "normalised"
    run_json([BIN, "raycast", "--mesh", mesh, "--cameras", cameras, "--normalise", "unit-cube", "--write-mesh",
              "--out", norm, "--threads", 2])
    v, f = np.load(norm / "vertices.npy"), np.load(norm / "faces.npy")
    obj = work / "normalised.obj"
    lines = [f"# {mesh.name}, normalised to the unit cube by mesh2nerf raycast (benches/raycast_compare.py)"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
    lines += [f"f {i + 1} {j + 1} {k + 1}" for i, j, k in f]
    obj.write_text("\n".join(lines) + "\n")
    # %.9g gives every float32 back exactly: the OBJ is the normalised triangles to the bit.
    back, _, _, _ = traced_mesh(obj, work)
    if not np.array_equal(back.view(np.uint32), v.astype(np.float32).view(np.uint32)):
        sys.exit(f"{obj}: the OBJ does not give back the normalised vertices")
    return obj, norm / "rays.npy"


def bake_view_sets(root: Path) -> list[tuple[str, Path, Path, Path]]:
    """The "bake" ray sets: for each mesh of benches/bake_vs_blender.py, the pixel rays of its
    32 views at 128² (its cameras), on the mesh normalised as the bake does. Returns (name, OBJ
    of the normalised triangles, work folder with mesh/ for the harness, rays file) per mesh."""
    import bake_vs_blender as bvb  # it imports this module: here, not at the top

    cams = root / "bake-cameras.json"
    cams.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run([sys.executable, str(ROOT / "tests/crosscheck/make_cameras.py"), "--out", str(cams),
                    *bvb.CAMERA_ARGS], check=True)
    out = []
    for name, rel in bvb.MESHES.items():
        work = root / f"bake-{name}"
        mesh, rays = bake_view_rays((ROOT / rel).resolve(), cams, work)
        out.append((name, mesh, work, rays))
    return out


def run_native(mesh_dir: Path, rays: Path, out_t: Path, threads: int, repeat: int, mode: str):
    """`mode` is a harness mode, or one with "-robust" appended (RTC_SCENE_FLAG_ROBUST)."""
    base, robust = (mode[: -len("-robust")], True) if mode.endswith("-robust") else (mode, False)
    r = run_json([HARNESS, mesh_dir / "vertices.npy", mesh_dir / "faces.npy", rays, threads, repeat, out_t, base,
                  "robust" if robust else "none"])
    if robust:
        r["mode"] += "-robust"
    r["t"] = np.load(out_t)
    return r


class Embreex:
    def __init__(self, vertices, faces):
        from embreex import rtcore_scene as rtcs
        from embreex.mesh_construction import TriangleMesh

        self.scene = rtcs.EmbreeScene()
        TriangleMesh(self.scene, vertices, faces)
        # The scene is committed (the BVH built) by the first run: time it on one ray.
        o = np.zeros((1, 3), np.float32)
        d = np.array([[0, 0, 1]], np.float32)
        w, c = time.perf_counter(), time.process_time()
        self.scene.run(o, d, output=1)
        self.build_s = time.perf_counter() - w
        self.build_cpu_s = time.process_time() - c

    def trace(self, rays: np.ndarray, repeat: int) -> dict:
        o = np.ascontiguousarray(rays[:, :3])
        d = np.ascontiguousarray(rays[:, 3:])
        best, best_cpu, res = np.inf, np.nan, None
        for _ in range(repeat):
            w, c = time.perf_counter(), time.process_time()
            res = self.scene.run(o, d, output=1)
            wall, cpu = time.perf_counter() - w, time.process_time() - c
            if wall < best:
                best, best_cpu = wall, cpu
        t = np.where(res["geomID"] >= 0, res["tfar"], np.inf).astype(np.float32)
        return {
            "rays": len(rays), "hits": int(np.isfinite(t).sum()), "trace_s": best,
            "rays_per_s": len(rays) / best, "cpu_s": best_cpu, "cpu_over_wall": best_cpu / best,
            "build_s": self.build_s, "build_cpu_s": self.build_cpu_s, "t": t,
        }


def agreement(a: np.ndarray, b: np.ndarray) -> dict:
    ha, hb = np.isfinite(a), np.isfinite(b)
    both = ha & hb
    dt = np.abs(a[both] - b[both])
    rel = dt / np.maximum(np.abs(b[both]), 1e-30)
    return {
        "hit_agreement": float((ha == hb).mean()),
        "only_first": int((ha & ~hb).sum()),
        "only_second": int((~ha & hb).sum()),
        "median_abs_dt": float(np.median(dt)) if dt.size else 0.0,
        "max_rel_dt": float(rel.max()) if rel.size else 0.0,
        "rel_dt_over_1e-3": int((rel > 1e-3).sum()),
        # Where only one of the two hit: how far away that hit was (small = next to the origin).
        "max_t_only_first": float(a[ha & ~hb].max()) if (ha & ~hb).any() else None,
        "max_t_only_second": float(b[~ha & hb].max()) if (~ha & hb).any() else None,
        # Where they hit different surfaces: the nearer of the two distances.
        "max_near_t_rel_dt_over_1e-3": float(np.minimum(a[both], b[both])[rel > 1e-3].max())
        if (rel > 1e-3).any() else None,
    }


def busy_cpu_s() -> float:
    """Non-idle CPU seconds of the whole machine so far (/proc/stat)."""
    f = [int(x) for x in open("/proc/stat").readline().split()[1:]]
    return (sum(f[:8]) - f[3] - f[4]) / os.sysconf("SC_CLK_TCK")


def own_cpu_s() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


class Quiet:
    """The machine is shared: before each measurement wait (bounded) until other processes leave
    the CPUs idle for a second, record how many cores they kept busy while it ran, and measure
    again (up to `retries` times, within the wait budget) when that was more than `noisy_cores`."""

    def __init__(self, max_wait_each: float, max_wait_total: float, threshold_cores=0.1, noisy_cores=0.1,
                 retries=2):
        self.max_each, self.left = max_wait_each, max_wait_total
        self.threshold, self.noisy, self.retries = threshold_cores, noisy_cores, retries
        self.waited_total, self.remeasured = 0.0, 0

    @staticmethod
    def other_cores(window=0.5) -> float:
        b, o, w = busy_cpu_s(), own_cpu_s(), time.perf_counter()
        time.sleep(window)
        return max(0.0, (busy_cpu_s() - b) - (own_cpu_s() - o)) / (time.perf_counter() - w)

    def wait(self) -> float:
        if self.max_each <= 0:
            return 0.0
        start, calm = time.perf_counter(), 0
        while calm < 2:  # two calm half-second windows in a row
            calm = calm + 1 if self.other_cores() <= self.threshold else 0
            waited = time.perf_counter() - start
            if waited > self.max_each or waited - 1.0 > self.left:
                break
        waited = time.perf_counter() - start
        extra = max(0.0, waited - 1.0)  # beyond the one-second check itself
        self.left -= extra
        self.waited_total += extra
        return waited

    def run(self, fn, *args, **kw) -> dict:
        best = None
        for attempt in range(self.retries + 1):
            waited = self.wait()
            b, o, w = busy_cpu_s(), own_cpu_s(), time.perf_counter()
            r = fn(*args, **kw)
            wall = time.perf_counter() - w
            other = max(0.0, (busy_cpu_s() - b) - (own_cpu_s() - o))
            # Average cores other processes kept busy meanwhile (/proc/stat counts 10 ms ticks).
            r["other_cpu_cores"] = min(other / wall, float(os.cpu_count() or 1))
            r["waited_for_quiet_s"] = waited
            r["attempt"] = attempt + 1
            if best is None or r["other_cpu_cores"] < best["other_cpu_cores"]:
                best = r
            if r["other_cpu_cores"] <= self.noisy or self.max_each <= 0 or self.left <= wall:
                break
            self.left -= wall  # measuring again comes out of the same budget
            self.remeasured += 1
        return best


def system_info() -> dict:
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True).stdout.strip()
    except OSError:
        commit = "?"
    import embreex

    ver = getattr(embreex, "__version__", None)
    if ver is None:
        from importlib.metadata import version

        ver = version("embreex")
    return {
        "cpu": cpu, "cores": os.cpu_count(), "kernel": platform.release(), "python": platform.python_version(),
        "numpy": np.__version__, "embreex": ver, "git_commit": commit, "loadavg_start": os.getloadavg(),
    }


# ---------------------------------------------------------------------------------------------


def fmt_rate(x: float) -> str:
    return f"{x / 1e6:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "docs/bench/data/raycast.json")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=3,
                    help="interleaved rounds of ours and native Embree per row; each keeps its fastest")
    ap.add_argument("--views", type=int, default=64)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--incoherent", type=int, default=64 * 128 * 128)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--seed", type=int, default=20240611)
    ap.add_argument("--no-presets", action="store_true")
    ap.add_argument("--wait-quiet", type=float, default=20.0,
                    help="before each measurement wait up to this many seconds for other processes to go "
                         "idle (0: never wait)")
    ap.add_argument("--wait-quiet-total", type=float, default=150.0,
                    help="cap on all those waits (measurements run while others were busy are redone "
                         "while this lasts)")
    args = ap.parse_args()
    threads_list = [int(x) for x in args.threads.split(",")]
    t_start, busy0, own0 = time.perf_counter(), busy_cpu_s(), own_cpu_s()

    if not BIN.exists():
        sys.exit(f"{BIN} is missing: run `make build` first")
    build_harness()
    system = system_info()
    quiet = Quiet(args.wait_quiet, args.wait_quiet_total)

    meshes = [("kenney-sedan", SEDAN.resolve()), ("bunny-sub1", make_bunny_sub1())]
    bunny_check = check_subdivision_watertight(BENCH / "bunny_sub1.obj")
    log(f"bunny subdivision: {bunny_check}")

    measurements, agreements, mesh_info = [], [], []
    embree_version = None
    for mesh_name, mesh_path in meshes:
        work = BENCH / "raycast" / mesh_name
        vertices, faces, lo, hi = traced_mesh(mesh_path, work)
        centre, half_diag = (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)
        mesh_info.append({"mesh": mesh_name, "path": str(mesh_path), "triangles": int(len(faces)),
                          "vertices": int(len(vertices)), "bbox_min": lo.tolist(), "bbox_max": hi.tolist()})
        log(f"== {mesh_name}: {len(faces)} triangles, half-diagonal {half_diag:.4g}")
        quiet.wait()
        ex = Embreex(vertices, faces)

        ray_sets = {
            "camera": camera_rays(centre, half_diag, args.views, args.size),
            "incoherent": incoherent_rays(centre, half_diag, args.incoherent, args.seed),
        }
        cameras_path = work / "cameras.json"
        cameras_path.write_text(json.dumps(camera_list(centre, half_diag, args.views, args.size)))
        first = True
        for set_name, rays in ray_sets.items():
            d = work / set_name
            d.mkdir(exist_ok=True)
            rays_path = d / "rays.npy"
            np.save(rays_path, rays)
            base = {"mesh": mesh_name, "triangles": int(len(faces)), "ray_set": set_name, "rays": int(len(rays))}

            e = quiet.run(ex.trace, rays, args.repeat)
            t_ex = e.pop("t")
            measurements.append({**base, "system": "embreex", "mode": "scene.run(output=1)",
                                 "threads": "not settable", **e})
            log(f"  {set_name:10} embreex        {fmt_rate(e['rays_per_s'])} Mrays/s "
                f"(cpu/wall {e['cpu_over_wall']:.2f})")
            for n in threads_list:
                # Rounds of ours and every native mode, interleaved, each system's fastest round
                # kept: this VM's speed drifts by 20% and more between minutes, and a slow spell
                # then slows every system alike instead of one.
                best_o, best_cam, best_nat, natives = None, None, {}, {}
                for rnd in range(args.rounds):
                    o = quiet.run(run_ours, mesh_path, rays_path, d / f"ours-t{n}", n, args.repeat,
                                  write_mesh=first)
                    if first:
                        same = (np.array_equal(np.load(d / f"ours-t{n}/vertices.npy"), vertices)
                                and np.array_equal(np.load(d / f"ours-t{n}/faces.npy"), faces))
                        if not same:
                            sys.exit("the mesh written by --write-mesh changed between runs")
                        first = False
                    t_ours = o.pop("t")
                    if best_o is None or o["rays_per_s"] > best_o["rays_per_s"]:
                        best_o = {**o, "rounds": args.rounds}
                    log(f"  {set_name:10} ours      t={n}  {fmt_rate(o['rays_per_s'])} Mrays/s (round {rnd + 1})")
                    if set_name == "camera":
                        c = quiet.run(run_ours_cameras, mesh_path, cameras_path, d / f"ours-camera-kernel-t{n}", n,
                                      args.repeat)
                        # The camera list's pixel rays must be these rays, and the kernel's hits
                        # the BVH's, to the bit.
                        if not np.array_equal(c.pop("rays_array").view(np.uint32), rays.view(np.uint32)):
                            sys.exit(f"{mesh_name}: the camera list's pixel rays differ from camera_rays()")
                        t_cam, tri_cam = c.pop("t"), c.pop("tri")
                        tri_bvh = np.load(d / f"ours-t{n}/tri.npy")
                        if not (np.array_equal(t_cam.view(np.uint32), t_ours.view(np.uint32))
                                and np.array_equal(tri_cam, tri_bvh)):
                            sys.exit(f"{mesh_name}: the camera kernel's closest hits differ from the BVH's")
                        if best_cam is None or c["rays_per_s"] > best_cam["rays_per_s"]:
                            best_cam = {**c, "rounds": args.rounds}
                        log(f"  {set_name:10} ours cam  t={n}  {fmt_rate(c['rays_per_s'])} Mrays/s (round {rnd + 1})")
                    for mode in NATIVE_MODES:
                        r = quiet.run(run_native, work / "mesh", rays_path, d / f"native-{mode}-t{n}.npy", n,
                                      args.repeat, mode)
                        embree_version = r["embree_version"]
                        natives[r["mode"]] = r.pop("t")
                        if r["mode"] not in best_nat or r["rays_per_s"] > best_nat[r["mode"]]["rays_per_s"]:
                            best_nat[r["mode"]] = {**r, "rounds": args.rounds}
                        log(f"  {set_name:10} native    t={n}  {fmt_rate(r['rays_per_s'])} Mrays/s ({r['mode']})")
                measurements.append({**base, "system": "ours", "mode": best_o["bvh"], **best_o})
                if best_cam is not None:
                    measurements.append({**base, "system": "ours-camera-kernel", "mode": "camera", **best_cam})
                measurements += [{**base, "system": "embree-native", **r} for r in best_nat.values()]
                pairs = [("ours", t_ours, "embreex", t_ex), ("ours", t_ours, "native-single", natives["single"]),
                         ("ours", t_ours, "native-single-robust", natives["single-robust"]),
                         ("native-single", natives["single"], "embreex", t_ex)]
                pairs += [(f"native-{m}", t, "native-single", natives["single"]) for m, t in natives.items()
                          if m != "single"]
                for a_name, a, b_name, b in pairs:
                    ag = agreement(a, b)
                    agreements.append({"mesh": mesh_name, "ray_set": set_name, "threads": n,
                                       "first": a_name, "second": b_name, **ag,
                                       "ok": ag["hit_agreement"] >= AGREEMENT_MIN})
        if not args.no_presets:
            rays_path = work / "camera/rays.npy"
            best = {}
            for _ in range(args.rounds):  # interleaved, as above
                for preset in PRESETS:
                    o = quiet.run(run_ours, mesh_path, rays_path, work / f"camera/preset-{preset}", 1, args.repeat,
                                  bvh=preset)
                    o.pop("t")
                    if preset not in best or o["rays_per_s"] > best[preset]["rays_per_s"]:
                        best[preset] = o
                    log(f"  preset {preset:16} t=1  {fmt_rate(o['rays_per_s'])} Mrays/s, build {o['build_s']:.3f} s")
            for preset in PRESETS:
                o = best[preset]
                measurements.append({"mesh": mesh_name, "triangles": int(len(faces)), "ray_set": "camera",
                                     "rays": o["rays"], "system": "ours-preset", "mode": o["bvh"], **o})
        del ex

    system["loadavg_end"] = os.getloadavg()
    system["embree_native"] = embree_version
    system["driver_seconds"] = time.perf_counter() - t_start
    # CPU time the rest of the machine used meanwhile: should be near 0 for clean numbers.
    other = max(0.0, (busy_cpu_s() - busy0) - (own_cpu_s() - own0))
    system["other_processes_cpu_s"] = other
    system["other_processes_cpu_share"] = other / (system["driver_seconds"] * (os.cpu_count() or 1))
    system["waited_for_quiet_s"] = quiet.waited_total
    system["remeasured"] = quiet.remeasured
    noisy = [m for m in measurements if m.get("other_cpu_cores", 0) > 0.1]

    # ----- tables
    def find(mesh, rs, sysname, threads=None, mode=None):
        for m in measurements:
            if (m["mesh"], m["ray_set"], m["system"]) == (mesh, rs, sysname) and \
               (threads is None or m["threads"] == threads) and (mode is None or m["mode"] == mode):
                return m
        return None

    def best_packet(mesh, rs, n):
        cands = [m for m in measurements if (m["mesh"], m["ray_set"], m["system"]) == (mesh, rs, "embree-native")
                 and m["threads"] == n and not m["mode"].startswith("single")]
        return max(cands, key=lambda m: m["rays_per_s"])

    lines = [
        f"Ray casting, Mrays/s (best of {args.rounds} interleaved rounds of {args.repeat} passes); {system['cpu']}, {system['cores']} cores; "
        f"native Embree {embree_version}, embreex {system['embreex']} (Embree 4, serial scene.run)",
        "",
        "| mesh | triangles | rays | threads | ours | native single | native single robust | "
        "native best packet/stream | embreex | ours/native single | ours/native single robust | "
        "ours/native best packet | ours/embreex | build s: ours / native / embreex |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for mi in mesh_info:
        for rs in ["camera", "incoherent"]:
            for n in threads_list:
                o = find(mi["mesh"], rs, "ours", n)
                s = find(mi["mesh"], rs, "embree-native", n, "single")
                sr = find(mi["mesh"], rs, "embree-native", n, "single-robust")
                p = best_packet(mi["mesh"], rs, n)
                e = find(mi["mesh"], rs, "embreex")
                lines.append(
                    f"| {mi['mesh']} | {mi['triangles']:,} | {rs} | {n} | {fmt_rate(o['rays_per_s'])} | "
                    f"{fmt_rate(s['rays_per_s'])} | {fmt_rate(sr['rays_per_s'])} | "
                    f"{fmt_rate(p['rays_per_s'])} ({p['mode']}) | "
                    f"{fmt_rate(e['rays_per_s'])} | {o['rays_per_s'] / s['rays_per_s']:.2f} | "
                    f"{o['rays_per_s'] / sr['rays_per_s']:.2f} | "
                    f"{o['rays_per_s'] / p['rays_per_s']:.2f} | {o['rays_per_s'] / e['rays_per_s']:.2f} | "
                    f"{o['build_s']:.3f} / {s['build_s']:.3f} / {e['build_s']:.3f} |"
                )
    lines += ["", "Camera rays, ours's BVH against ours's camera kernel (`--kernel camera`, the bake's hit "
              "finder; the same closest hits to the bit, checked), Mrays/s:", "",
              "| mesh | threads | ours BVH | ours camera kernel | camera kernel / BVH | camera kernel / native single |",
              "|---|---:|---:|---:|---:|---:|"]
    for mi in mesh_info:
        for n in threads_list:
            o = find(mi["mesh"], "camera", "ours", n)
            c = find(mi["mesh"], "camera", "ours-camera-kernel", n)
            s = find(mi["mesh"], "camera", "embree-native", n, "single")
            lines.append(f"| {mi['mesh']} | {n} | {fmt_rate(o['rays_per_s'])} | {fmt_rate(c['rays_per_s'])} | "
                         f"{c['rays_per_s'] / o['rays_per_s']:.2f} | {c['rays_per_s'] / s['rays_per_s']:.2f} |")
    lines += ["", "Native Embree by mode, Mrays/s:", "",
              "| mesh | rays | threads | " + " | ".join(NATIVE_MODES) + " |",
              "|---|---|---:|" + "---:|" * len(NATIVE_MODES)]
    for mi in mesh_info:
        for rs in ["camera", "incoherent"]:
            for n in threads_list:
                cells = [fmt_rate(find(mi["mesh"], rs, "embree-native", n, m)["rays_per_s"]) for m in NATIVE_MODES]
                lines.append(f"| {mi['mesh']} | {rs} | {n} | " + " | ".join(cells) + " |")
    e_cpu = [m["cpu_over_wall"] for m in measurements if m["system"] == "embreex"]
    lines.append("")
    lines.append(f"embreex: CPU time / wall time of scene.run {min(e_cpu):.2f}-{max(e_cpu):.2f} "
                 f"(1.0 = one thread); its build uses its own TBB default.")
    lines.append(f"Other processes used {100 * system['other_processes_cpu_share']:.1f}% of the machine's CPU "
                 f"during the {system['driver_seconds']:.0f} s run (load average at start "
                 f"{system['loadavg_start'][0]:.2f}; {quiet.waited_total:.0f} s spent waiting for quiet, {quiet.remeasured} measurements "
                 f"redone); "
                 f"{len(noisy)} of {len(measurements)} measurements ran while others kept > 0.1 core busy"
                 + (" (listed in the JSON, other_cpu_cores)" if noisy else "") + ".")
    if not args.no_presets:
        lines += ["", "BVH presets, ours, 1 thread, camera rays:", "",
                  "| mesh | preset | Mrays/s | build (s) | vs medium |", "|---|---|---:|---:|---:|"]
        for mi in mesh_info:
            med = find(mi["mesh"], "camera", "ours-preset", mode="medium_build")
            for m in measurements:
                if m["system"] == "ours-preset" and m["mesh"] == mi["mesh"]:
                    lines.append(f"| {mi['mesh']} | {m['mode']} | {fmt_rate(m['rays_per_s'])} | "
                                 f"{m['build_s']:.3f} | {m['rays_per_s'] / med['rays_per_s']:.2f} |")
    bad = [a for a in agreements if not a["ok"]]
    worst = min(agreements, key=lambda a: a["hit_agreement"])
    lines += ["", f"Hit agreement (a hit vs a miss), {args.threads.split(',')[0]} thread rows: worst {worst['hit_agreement']:.6f} ({worst['first']} vs {worst['second']}, "
              f"{worst['mesh']} {worst['ray_set']}, {worst['only_first'] + worst['only_second']} rays); "
              f"{len(bad)} of {len(agreements)} pairs below {AGREEMENT_MIN}."]
    for a in agreements:
        if a["only_first"] + a["only_second"] + a["rel_dt_over_1e-3"] == 0 or not a["ok"] \
                or a["threads"] != threads_list[0]:  # results do not depend on the thread count
            continue
        notes = []
        if a["only_first"]:
            notes.append(f"only {a['first']} hit {a['only_first']} (farthest at t={a['max_t_only_first']:.3g})")
        if a["only_second"]:
            notes.append(f"only {a['second']} hit {a['only_second']} (farthest at t={a['max_t_only_second']:.3g})")
        if a["rel_dt_over_1e-3"]:
            notes.append(f"{a['rel_dt_over_1e-3']} hit different surfaces (nearer t at most "
                         f"{a['max_near_t_rel_dt_over_1e-3']:.3g})")
        lines.append(f"  {a['mesh']} {a['ray_set']} t={a['threads']} {a['first']} vs {a['second']}: "
                     + "; ".join(notes))
    for a in bad:
        lines.append(f"  DISAGREEMENT {a['mesh']} {a['ray_set']} t={a['threads']} {a['first']} vs {a['second']}: "
                     f"{a['hit_agreement']:.6f} (only {a['first']}: {a['only_first']}, "
                     f"only {a['second']}: {a['only_second']})")
    table = "\n".join(lines)

    result = {
        "command": "make bench-raycast  (.venv/bin/python benches/raycast_compare.py --out "
                   f"{os.path.relpath(args.out, ROOT) if args.out.is_absolute() else args.out})",
        "settings": {"repeat": args.repeat, "rounds": args.rounds, "views": args.views, "size": args.size, "fov_deg": 50.0,
                     "camera_distance": "2.5 x half-diagonal", "incoherent": args.incoherent,
                     "incoherent_box": "1.5 x half-diagonal around the centre", "seed": args.seed,
                     "threads": threads_list, "agreement_min": AGREEMENT_MIN},
        "system": system,
        "meshes": mesh_info,
        "bunny_subdivision": bunny_check,
        "measurements": measurements,
        "agreement": agreements,
        "table_markdown": table,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1, default=float) + "\n")
    print(table)
    log(f"wrote {args.out} ({system['driver_seconds']:.0f} s)")


if __name__ == "__main__":
    main()
