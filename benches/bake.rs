//! Whole-bake throughput on the shared Kenney cars: 12 cars × 50 SRN-style views at 128²
//! (rays, all hits, Phong shading, 64 samples with alphas, shards and per-view files), on 1 and
//! 2 threads in three alternating rounds, the best of each reported. Prints a Markdown table for
//! BENCHMARKS.md. Run with `make bench-bake`.

use std::path::PathBuf;
use std::time::Instant;

use mesh2nerf::bake::{bake_plan_on, BakeOptions, NoProgress};
use mesh2nerf::dataset::SceneRecord;
use mesh2nerf::manifest::{resolve, CliOverrides, Manifest, SceneEntry};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const CARS: [&str; 12] = [
    "ambulance",
    "firetruck",
    "garbage-truck",
    "hatchback-sports",
    "race-future",
    "race",
    "sedan",
    "suv",
    "taxi",
    "tractor",
    "truck",
    "van",
];

fn main() {
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let meshes = mesh2nerf::fsio::shared_meshes().join("kenney-car-kit/obj");
    assert!(
        meshes.is_dir(),
        "needs the shared meshes: {} (set MESH2NERF_SHARED_MESHES)",
        meshes.display()
    );
    let defaults = serde_json::json!({
        "normalisation": "srn",
        "cameras": {"rig": "random", "n_views": 50, "radius": 2.6, "seed": 0},
        "intrinsics": {"width": 128, "height": 128, "fx": 131.25, "fy": 131.25, "cx": 64, "cy": 64},
        "layouts": ["srn", "depth_renderer"],
        "background": [1, 1, 1],
        "samples": {"n_strat": 32, "n_shell": 32, "thickness": 0.01}
    });
    let manifest = Manifest {
        name: "bench-cars".into(),
        defaults: serde_json::from_value(defaults).expect("valid defaults"),
        scenes: CARS
            .iter()
            .map(|c| SceneEntry {
                name: c.to_string(),
                mesh: meshes.join(format!("{c}.obj")).display().to_string(),
                config: Default::default(),
            })
            .collect(),
        ..Default::default()
    };
    // Rounds alternate the thread counts and each row reports its best round: this VM's first
    // bake after a pause runs slowly (fresh pages, cold file cache), whatever the thread count.
    const ROUNDS: usize = 3;
    let mut runs: Vec<Vec<Run>> = vec![Vec::new(), Vec::new()];
    for _ in 0..ROUNDS {
        for (slot, threads) in [1, 2].into_iter().enumerate() {
            runs[slot].push(bake_once(&manifest, &repo, threads));
        }
    }
    println!("| threads | views | rays | wall s (best; all {ROUNDS} rounds) | views/s | Mrays/s (whole bake) | Mrays/s (tracing+shading+samples) | bytes/ray |");
    println!("|---|---|---|---|---|---|---|---|");
    for (slot, threads) in [1, 2].into_iter().enumerate() {
        let best = runs[slot]
            .iter()
            .min_by(|a, b| a.wall.total_cmp(&b.wall))
            .expect("at least one round");
        let all: Vec<String> = runs[slot].iter().map(|r| format!("{:.2}", r.wall)).collect();
        println!(
            "| {threads} | {} | {} | {:.2}; {} | {:.1} | {:.2} | {:.2} | {:.1} |",
            best.views,
            best.rays,
            best.wall,
            all.join(", "),
            best.views as f64 / best.wall,
            best.rays as f64 / best.wall / 1e6,
            best.rays as f64 / best.trace / 1e6,
            best.bytes as f64 / best.rays as f64
        );
    }
}

/// One whole bake of the cars and what its scene records sum to.
struct Run {
    wall: f64,
    rays: u64,
    views: usize,
    trace: f64,
    bytes: u64,
}

fn bake_once(manifest: &Manifest, repo: &std::path::Path, threads: usize) -> Run {
    let out = tempfile::tempdir().expect("temp dir");
    let cli = CliOverrides {
        out: Some(out.path().to_path_buf()),
        ..Default::default()
    };
    let plan = resolve(manifest, &repo.join("manifests/bench.json"), &cli).expect("plan resolves");
    let start = Instant::now();
    let report = bake_plan_on(
        &plan,
        threads,
        &BakeOptions {
            force: true,
            lock: None,
            hits: Default::default(),
            partition: mesh2nerf::bake::partition::Partition::ALL,
        },
        &NoProgress,
    )
    .expect("bake");
    let wall = start.elapsed().as_secs_f64();
    assert_eq!(report.n_failed(), 0);
    let mut run = Run {
        wall,
        rays: 0,
        views: 0,
        trace: 0.0,
        bytes: 0,
    };
    for c in CARS {
        let rec = SceneRecord::read(&out.path().join(c)).expect("scene record");
        run.rays += rec.counts.rays;
        run.views += rec.counts.views;
        run.trace += rec.timings.trace_s;
        run.bytes += rec.bytes.shards;
    }
    run
}
