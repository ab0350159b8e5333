//! Diagnostic: how far a fitted model's density reaches in front of the mesh's surface.
//!
//!     cargo run --release --example halo_probe -- out/default/car_000 RUN_DIR...
//!
//! For every hit pixel of the held-out views 5, 15, 25, 35, 45 of the baked scene (its depth
//! maps) and each run's latest checkpoint, it prints the α that one inference step
//! (δ = 0.0045) gives at distances s in front of the hit along its ray: median and p10 over the
//! pixels. `mesh2nerf eval` reports the rest of the picture (silhouette IoU, the opaque share of
//! the ring, the depth error). A diagnostic for BENCHMARKS.md's "The density halo": it unwraps
//! instead of reporting errors.
use std::path::Path;

use mesh2nerf::camera::PixelRays;
use mesh2nerf::dataset::files::read_depth_exr;
use mesh2nerf::dataset::Scene;
use mesh2nerf::field::{DeviceChoice, TensorField};
use mesh2nerf::render::BatchField;
use mesh2nerf::train::checkpoint::load_checkpoint;

const OFFSETS: [f32; 8] = [0.0, 0.0025, 0.005, 0.01, 0.02, 0.03, 0.05, 0.08];

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let scene = Scene::open(Path::new(&args[1])).unwrap();
    let device = DeviceChoice::Cpu.inference();
    let k = scene.intrinsics();
    let poses = &scene.poses;
    // The probe points: OFFSETS.len() per hit pixel, in front of the hit along its ray.
    let (mut points, mut dirs) = (Vec::new(), Vec::new());
    for v in [5usize, 15, 25, 35, 45] {
        let (w, h, depth) = read_depth_exr(&scene.depth_path(v)).unwrap();
        let px = PixelRays::new(&k, &poses[v]);
        for y in 0..h {
            for x in 0..w {
                let t = depth[(y * w + x) as usize];
                if t.is_finite() {
                    let ray = px.ray(x, y);
                    for s in OFFSETS {
                        points.push(ray.at(t - s).to_array());
                        dirs.push(ray.dir.to_array());
                    }
                }
            }
        }
    }
    for run in &args[2..] {
        let ck = load_checkpoint(Path::new(run), &device).unwrap();
        let field = TensorField { field: &ck.model };
        let (sigma, _) = field.density_and_color(&points, &dirs);
        let mut line = format!("{run}\n  α(δ = 0.0045) at t_hit − s, median [p10]:");
        for (j, s) in OFFSETS.iter().enumerate() {
            let mut a: Vec<f32> = sigma
                .iter()
                .skip(j)
                .step_by(OFFSETS.len())
                .map(|sg| 1.0 - (-sg * 0.0045).exp())
                .collect();
            a.sort_by(f32::total_cmp);
            let q = |f: f64| a[((a.len() - 1) as f64 * f) as usize];
            line += &format!(" s={s}: {:.3} [{:.3}]", q(0.5), q(0.1));
        }
        println!("{line}");
    }
}
