//! Diagnostic: how far a fitted model's density reaches in front of the mesh's surface.
//!
//!     cargo run --release --example halo_probe -- out/default/car_000 RUN_DIR...
//!
//! For the held-out views 5, 15, 25, 35, 45 of the baked scene and each run's latest
//! checkpoint it prints: the rendered depth minus the baked hit distance on hit pixels
//! (p10 / median / p90); the fraction of miss pixels rendered opaque one pixel outside the
//! silhouette, two pixels outside it, and farther; and the α one inference step (δ = 0.0045)
//! gives at distances s in front of each hit along its ray (median and p10). A diagnostic for
//! BENCHMARKS.md's "The density halo": it unwraps instead of reporting errors.
use std::path::Path;

use burn::tensor::Device;
use mesh2nerf::bake::outputs::read_depth_exr;
use mesh2nerf::camera::PixelRays;
use mesh2nerf::render::{render_rays, BatchField, UniformSampling};
use mesh2nerf::train::fit::{load_checkpoint, NgpField, Scene};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let scene = Scene::open(Path::new(&args[1])).unwrap();
    let device = Device::flex();
    let k = scene.cameras.intrinsics();
    let poses = scene.cameras.poses().unwrap();
    let offsets = [0.0f32, 0.0025, 0.005, 0.01, 0.02, 0.03, 0.05, 0.08];
    for run in &args[2..] {
        let ck = load_checkpoint(Path::new(run), &device).unwrap();
        let field = NgpField {
            model: &ck.model,
            device: device.clone(),
        };
        let sampling = UniformSampling {
            n_samples: 800,
            bound: scene.bound,
            background: scene.background,
            chunk_samples: 1 << 18,
        };
        let (mut dd, mut ring, mut ring2, mut far) = (Vec::new(), [0usize; 2], [0usize; 2], [0usize; 2]);
        let mut prof: Vec<Vec<f32>> = vec![Vec::new(); offsets.len()];
        for v in [5usize, 15, 25, 35, 45] {
            let (w, h, gt) = read_depth_exr(&scene.dir.join(format!("depth_{v:03}.exr"))).unwrap();
            let px = PixelRays::new(&k, &poses[v]);
            let rays: Vec<_> = (0..h)
                .flat_map(|y| (0..w).map(move |x| (x, y)))
                .map(|(x, y)| px.ray(x, y))
                .collect();
            let (c, _) = render_rays(&field, Some(&ck.occupancy), &rays, &sampling);
            let hit = |x: i64, y: i64| {
                x >= 0
                    && y >= 0
                    && x < w as i64
                    && y < h as i64
                    && gt[(y as usize) * w as usize + x as usize].is_finite()
            };
            let mut pts = Vec::new();
            let mut dirs = Vec::new();
            for y in 0..h as i64 {
                for x in 0..w as i64 {
                    let i = (y as usize) * w as usize + x as usize;
                    if hit(x, y) {
                        if c[i].depth.is_finite() {
                            dd.push(c[i].depth - gt[i]);
                        }
                        for &s in &offsets {
                            let p = rays[i].at(gt[i] - s);
                            pts.push(p.to_array());
                            dirs.push(rays[i].dir.to_array());
                        }
                        continue;
                    }
                    let n1 = [(1, 0), (-1, 0), (0, 1), (0, -1)]
                        .iter()
                        .any(|(a, b)| hit(x + a, y + b));
                    let n2 = (-2..=2).any(|a| (-2..=2).any(|b| hit(x + a, y + b)));
                    let o = (c[i].opacity > 0.5) as usize;
                    let bucket = if n1 {
                        &mut ring
                    } else if n2 {
                        &mut ring2
                    } else {
                        &mut far
                    };
                    bucket[0] += o;
                    bucket[1] += 1;
                }
            }
            let (sig, _) = field.density_and_color(&pts, &dirs);
            for (j, s) in sig.iter().enumerate() {
                prof[j % offsets.len()].push(1.0 - (-s * 0.0045).exp());
            }
        }
        dd.sort_by(f32::total_cmp);
        let q = |v: &Vec<f32>, f: f64| v[((v.len() - 1) as f64 * f) as usize];
        println!("{run}");
        println!(
            "  depth error on hit pixels: p10 {:.4} median {:.4} p90 {:.4}",
            q(&dd, 0.1),
            q(&dd, 0.5),
            q(&dd, 0.9)
        );
        println!(
            "  opaque (>0.5) miss pixels: ring1 {}/{} ({:.2}), ring2 {}/{} ({:.2}), far {}/{} ({:.4})",
            ring[0],
            ring[1],
            ring[0] as f64 / ring[1] as f64,
            ring2[0],
            ring2[1],
            ring2[0] as f64 / ring2[1] as f64,
            far[0],
            far[1],
            far[0] as f64 / far[1] as f64
        );
        let mut line = String::from("  alpha(δ=0.0045) at t_hit − s, median [p10]:");
        for (j, s) in offsets.iter().enumerate() {
            let mut v = prof[j].clone();
            v.sort_by(f32::total_cmp);
            line += &format!(" s={s}: {:.3} [{:.3}]", q(&v, 0.5), q(&v, 0.1));
        }
        println!("{line}");
    }
}
