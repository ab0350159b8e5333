//! Speed against accuracy, measured on the Blender fixtures (tests/fixtures/blender: 7 shared
//! meshes × 8 views at 96²), drawn by the project into docs/speed-accuracy.{png,svg} with the
//! data in docs/bench/data/speed_accuracy.json. Run with `make bench-chart`.
//!
//! - BVH build presets: closest-hit rays/s (1 thread) against the planar-depth error vs Blender.
//! - Sample counts S (stratified only, the paper's inference setting, thickness 0.005): whole-bake
//!   rays/s against the error of the depth the baked alpha field implies (the first opaque
//!   sample), and the share of hit pixels whose shell no sample lands in; bake time per view.

use std::path::{Path, PathBuf};
use std::time::Instant;

use mesh2nerf::bake::{bake_plan_on, BakeOptions, NoProgress};
use mesh2nerf::camera::{pixel_ray, CameraList};
use mesh2nerf::dataset::files::read_exr_channels;
use mesh2nerf::dataset::shard::ShardReader;
use mesh2nerf::dataset::SceneRecord;
use mesh2nerf::eval::chart::{draw, Chart, Figure, Series};
use mesh2nerf::geom::DVec3;
use mesh2nerf::manifest::{resolve, CliOverrides, Manifest, SceneEntry};
use mesh2nerf::mesh::{Mesh, Normalisation};
use mesh2nerf::raycast::{BvhPreset, RayCaster};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

struct Fixture {
    mesh: PathBuf,
    cameras: PathBuf,
    list: CameraList,
    /// Blender's planar depth per view (1e10 = background).
    depth: Vec<Vec<f32>>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

fn cos_forward(list: &CameraList, x: u32, y: u32) -> f64 {
    DVec3::new(
        (x as f64 + 0.5 - list.cx) / list.fx,
        (y as f64 + 0.5 - list.cy) / list.fy,
        1.0,
    )
    .normalize()
    .z
}

fn load_fixtures(repo: &Path) -> Vec<Fixture> {
    let root = repo.join("tests/fixtures/blender");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .expect("fixtures")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    dirs.into_iter()
        .map(|d| {
            let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("meta.json")).unwrap()).unwrap();
            let list: CameraList = serde_json::from_slice(&std::fs::read(d.join("cameras.json")).unwrap()).unwrap();
            let depth = (0..list.cam2world_opencv.len())
                .map(|v| read_exr_channels(&d.join(format!("view_{v:03}.exr"))).unwrap().2["ViewLayer.Depth.Z"].clone())
                .collect();
            Fixture {
                mesh: repo.join(meta["mesh"].as_str().unwrap()),
                cameras: d.join("cameras.json"),
                list,
                depth,
            }
        })
        .collect()
}

/// (Mrays/s, build ms, median planar-depth error) of one preset over all fixtures, 1 thread.
fn preset_run(fixtures: &[Fixture], preset: BvhPreset) -> (f64, f64, f64) {
    let (mut rays, mut secs, mut build, mut errors) = (0usize, 0.0, 0.0, Vec::new());
    for f in fixtures {
        let mut mesh = Mesh::load(&f.mesh).unwrap();
        mesh.normalise(Normalisation::UnitCube).unwrap();
        let t0 = Instant::now();
        let caster = RayCaster::build(&mesh.positions, &mesh.triangles, preset);
        build += t0.elapsed().as_secs_f64();
        let k = f.list.intrinsics();
        let poses = f.list.poses().unwrap();
        let all: Vec<_> = poses
            .iter()
            .flat_map(|p| {
                (0..k.height)
                    .flat_map(move |y| (0..k.width).map(move |x| (x, y)))
                    .map(move |(x, y)| (x, y, pixel_ray(&k, p, x, y)))
            })
            .collect();
        // The batch query, as `mesh2nerf raycast` calls it: runs of eight neighbouring pixels go
        // as packets.
        let batch: Vec<[f32; 6]> = all
            .iter()
            .map(|(_, _, r)| [r.origin.x, r.origin.y, r.origin.z, r.dir.x, r.dir.y, r.dir.z])
            .collect();
        let mut best = f64::INFINITY;
        let mut out = vec![None; batch.len()];
        for _ in 0..5 {
            let t = Instant::now();
            caster.closest_rays(&batch, &mut out);
            best = best.min(t.elapsed().as_secs_f64());
        }
        let hits: Vec<Option<f32>> = out.iter().map(|h| h.map(|h| h.t)).collect();
        rays += all.len();
        secs += best;
        let per_view = (k.width * k.height) as usize;
        for (i, h) in hits.iter().enumerate() {
            let blender = f.depth[i / per_view][i % per_view];
            if let (Some(t), true) = (h, blender < 1e9) {
                let (x, y, _) = all[i];
                errors.push((*t as f64 * cos_forward(&f.list, x, y) - blender as f64).abs());
            }
        }
    }
    (rays as f64 / secs / 1e6, 1e3 * build, median(errors))
}

/// Bakes every fixture with S stratified samples (no shell samples); returns (whole-bake Mrays/s,
/// ms per view, median error of the field's depth, share of hit pixels with no opaque sample).
fn samples_run(repo: &Path, fixtures: &[Fixture], s: u32) -> (f64, f64, f64, f64) {
    let mut timing = (0u64, 0.0f64, 0usize);
    let (mut errors, mut missed, mut hit_pixels) = (Vec::new(), 0usize, 0usize);
    for store in [false, true] {
        let out = tempfile::tempdir().unwrap();
        for (i, f) in fixtures.iter().enumerate() {
            let defaults = serde_json::json!({
                "cameras": {"rig": "list", "file": f.cameras.display().to_string()},
                "shading": {"model": "unlit"},
                "samples": {"n_strat": s, "n_shell": 0, "thickness": 0.005, "store_sample_t": store},
                "layouts": ["depth_renderer"],
            });
            let m = Manifest {
                name: format!("s{i}"),
                defaults: serde_json::from_value(defaults).unwrap(),
                scenes: vec![SceneEntry {
                    name: format!("f{i}"),
                    mesh: f.mesh.display().to_string(),
                    config: Default::default(),
                }],
                ..Default::default()
            };
            let cli = CliOverrides {
                out: Some(out.path().to_path_buf()),
                ..Default::default()
            };
            let plan = resolve(&m, &repo.join("manifests/speed.json"), &cli).unwrap();
            let report = bake_plan_on(
                &plan,
                1,
                &BakeOptions {
                    force: true,
                    lock: None,
                    hits: Default::default(),
                    partition: mesh2nerf::bake::partition::Partition::ALL,
                },
                &NoProgress,
            )
            .unwrap();
            assert_eq!(report.n_failed(), 0);
            let dir = out.path().join(format!("f{i}"));
            let rec = SceneRecord::read(&dir).unwrap();
            if !store {
                timing.0 += rec.counts.rays;
                timing.1 += rec.timings.trace_s + rec.timings.write_s;
                timing.2 += rec.counts.views;
                continue;
            }
            for shard in &rec.shards {
                let mut r = ShardReader::open(&dir.join(&shard.file)).unwrap();
                let t = r.read_f32("sample_t").unwrap();
                let alpha = r.read_raw("sample_alpha").unwrap();
                let mut rays = mesh2nerf::dataset::shard::RayBatch::default();
                r.read_geometry(0, r.n_rows(), &mut rays).unwrap();
                let pixel: Vec<u32> = rays.pixel.concat();
                let (n, bytes) = (s as usize, (s as usize).div_ceil(8));
                for ray in 0..pixel.len() / 3 {
                    let (v, x, y) = (pixel[3 * ray] as usize, pixel[3 * ray + 1], pixel[3 * ray + 2]);
                    let blender = f.depth[v][(y * f.list.width + x) as usize];
                    if blender >= 1e9 {
                        continue;
                    }
                    hit_pixels += 1;
                    let first = (0..n).find(|&j| alpha[ray * bytes + j / 8] >> (j % 8) & 1 == 1);
                    match first {
                        Some(j) => {
                            errors.push((t[ray * n + j] as f64 * cos_forward(&f.list, x, y) - blender as f64).abs())
                        }
                        None => missed += 1,
                    }
                }
            }
        }
    }
    let ms_per_view = 1e3 * timing.1 / timing.2 as f64;
    (
        timing.0 as f64 / timing.1 / 1e6,
        ms_per_view,
        median(errors),
        missed as f64 / hit_pixels as f64,
    )
}

fn main() {
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let fixtures = load_fixtures(&repo);
    assert!(!fixtures.is_empty(), "no fixtures under tests/fixtures/blender");
    let mut data = serde_json::json!({"presets": [], "samples": []});
    let mut preset_series = Series {
        name: "BVH preset (closest hit)".into(),
        points: vec![],
        labels: vec![],
        points_only: true,
    };
    let mut build_series = Series {
        name: "BVH preset".into(),
        points: vec![],
        labels: vec![],
        points_only: true,
    };
    eprintln!("| preset | Mrays/s (1 thread) | build ms (7 meshes) | median planar |Δ| vs Blender |");
    for p in BvhPreset::ALL {
        let (mrays, build_ms, err) = preset_run(&fixtures, p);
        eprintln!("| {} | {mrays:.2} | {build_ms:.1} | {err:.2e} |", p.name());
        data["presets"].as_array_mut().unwrap().push(
            serde_json::json!({"preset": p.name(), "mrays_per_s": mrays, "build_ms": build_ms, "depth_error": err}),
        );
        preset_series.points.push([err, mrays]);
        preset_series.labels.push(p.name().into());
        build_series.points.push([build_ms, mrays]);
        build_series.labels.push(p.name().into());
    }
    let mut field = Series {
        name: "stratified samples S".into(),
        points: vec![],
        labels: vec![],
        points_only: false,
    };
    let mut missing = Series {
        name: "% of hit pixels no sample marks opaque".into(),
        points: vec![],
        labels: vec![],
        points_only: false,
    };
    let mut time = Series {
        name: "bake ms per 96² view (1 thread)".into(),
        points: vec![],
        labels: vec![],
        points_only: false,
    };
    eprintln!("| S | whole-bake Mrays/s | ms/view | median field-depth |Δ| | hit pixels missed |");
    for s in [16u32, 32, 64, 128, 256, 512, 800] {
        let (mrays, ms, err, miss) = samples_run(&repo, &fixtures, s);
        eprintln!("| {s} | {mrays:.2} | {ms:.2} | {err:.2e} | {:.2}% |", 100.0 * miss);
        data["samples"].as_array_mut().unwrap().push(serde_json::json!({"samples": s, "mrays_per_s": mrays, "ms_per_view": ms, "field_depth_error": err, "missed": miss}));
        field.points.push([100.0 * miss.max(1e-4), mrays]);
        field.labels.push(format!("S={s}"));
        let _ = err;
        missing.points.push([s as f64, 100.0 * miss.max(1e-4)]);
        time.points.push([s as f64, ms]);
    }
    let caption = "Measured by `make bench-chart` on the 7 Blender fixtures (8 views of 96² each), one thread; depth errors are planar, against Blender 5.0.1.";
    let fig = Figure {
        title: "mesh2nerf bake: speed against accuracy".into(),
        caption: Some(caption.into()),
        panels: vec![
            Chart {
                title: "BVH presets: same watertight test, same error".into(),
                x_label: "median |Δ depth| vs Blender".into(),
                y_label: "Mrays/s".into(),
                log_x: false,
                log_y: false,
                series: vec![preset_series],
            },
            Chart {
                title: "BVH presets: build time against speed".into(),
                x_label: "build ms (7 meshes)".into(),
                y_label: "Mrays/s".into(),
                log_x: true,
                log_y: false,
                series: vec![build_series],
            },
            Chart {
                title: "Samples (thickness 0.005): speed against shell misses".into(),
                x_label: "% of hit pixels whose shell no sample lands in".into(),
                y_label: "whole-bake Mrays/s".into(),
                log_x: true,
                log_y: false,
                series: vec![field],
            },
            Chart {
                title: "Samples: cost and shell misses".into(),
                x_label: "samples per ray".into(),
                y_label: "ms per view  /  % missed".into(),
                log_x: true,
                log_y: true,
                series: vec![time, missing],
            },
        ],
    };
    std::fs::create_dir_all(repo.join("docs/bench/data")).unwrap();
    std::fs::write(
        repo.join("docs/bench/data/speed_accuracy.json"),
        serde_json::to_string_pretty(&data).unwrap() + "\n",
    )
    .unwrap();
    std::fs::write(
        repo.join("docs/bench/data/speed_accuracy.figure.json"),
        serde_json::to_string_pretty(&fig).unwrap() + "\n",
    )
    .unwrap();
    let (svg, png) = draw(&fig, &repo.join("docs/speed-accuracy")).unwrap();
    eprintln!("wrote {} and {}", svg.display(), png.display());
}
