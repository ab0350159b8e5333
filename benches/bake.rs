//! Whole-bake throughput on the shared Kenney cars: 12 cars × 50 SRN-style views at 128²
//! (rays, all hits, Phong shading, 64 samples with alphas, shards and per-view files), on 1 and
//! 2 threads. Prints a Markdown table for BENCHMARKS.md. Run with `make bench-bake`.

use std::path::PathBuf;
use std::time::Instant;

use mesh2nerf::bake::{bake_plan_on, BakeOptions, NoProgress, SceneRecord};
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
    let meshes = repo.join("../shared/meshes/kenney-car-kit/obj");
    assert!(meshes.is_dir(), "needs ../shared/meshes");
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
    println!("| threads | views | rays | wall s | views/s | Mrays/s (whole bake) | Mrays/s (tracing+shading+samples) | bytes/ray |");
    println!("|---|---|---|---|---|---|---|---|");
    for threads in [1, 2] {
        let out = tempfile::tempdir().expect("temp dir");
        let cli = CliOverrides {
            out: Some(out.path().to_path_buf()),
            data_root: None,
        };
        let plan = resolve(&manifest, &repo.join("manifests/bench.json"), &cli).expect("plan resolves");
        let start = Instant::now();
        let report = bake_plan_on(
            &plan,
            threads,
            &BakeOptions {
                force: true,
                lock: None,
                hits: Default::default(),
            },
            &NoProgress,
        )
        .expect("bake");
        let wall = start.elapsed().as_secs_f64();
        assert_eq!(report.n_failed(), 0);
        let (mut rays, mut views, mut trace, mut bytes) = (0u64, 0usize, 0.0, 0u64);
        for c in CARS {
            let rec: SceneRecord =
                serde_json::from_slice(&std::fs::read(out.path().join(c).join("scene.json")).expect("scene.json"))
                    .expect("record");
            rays += rec.counts.rays;
            views += rec.counts.views;
            trace += rec.timings.trace_s;
            bytes += rec.bytes.shards;
        }
        println!(
            "| {threads} | {views} | {rays} | {wall:.2} | {:.1} | {:.2} | {:.2} | {:.1} |",
            views as f64 / wall,
            rays as f64 / wall / 1e6,
            rays as f64 / trace / 1e6,
            bytes as f64 / rays as f64
        );
    }
}
