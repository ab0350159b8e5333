//! Rendering the ground-truth field a baked shard defines (binary alpha in the shell, the hit's
//! colour) with the paper's 800 uniform inference samples reproduces the baked colours: exactly
//! where a sample lands in the shell, with the share of rays whose 0.005 shell every sample
//! misses measured and bounded.

use crate::common::*;
use mesh2nerf::dataset::shard::ShardReader;
use mesh2nerf::geom::{Aabb, Ray, Vec3};
use mesh2nerf::render::{composite, Composite, OccupancyGrid};
use mesh2nerf::supervision::{alpha, AlphaMode};

/// The ground-truth field a mesh defines along one baked ray: binary alpha in the shell around
/// the ray's hits (the supervision's own definition), the first hit's shaded colour everywhere.
struct MeshField<'a> {
    hit_t: &'a [f32],
    hit_rgb: [f32; 3],
    half_thickness: f32,
    mode: AlphaMode,
}

impl MeshField<'_> {
    /// Composites the field at samples `t` over `background`.
    fn render(&self, t: &[f32], background: [f32; 3]) -> Composite {
        let a: Vec<f32> = t
            .iter()
            .map(|&ti| alpha(ti, self.hit_t, self.half_thickness, self.mode) as u8 as f32)
            .collect();
        composite(t, &a, &vec![self.hit_rgb; t.len()], background)
    }
}

/// `n` samples at the centres of n equal steps of [t_near, t_far] (evaluation's uniform
/// sampling; the paper uses 800 inside the cube).
fn uniform(t_near: f32, t_far: f32, n: usize) -> Vec<f32> {
    let step = (t_far - t_near).max(0.0) / n.max(1) as f32;
    (0..n).map(|i| t_near + (i as f32 + 0.5) * step).collect()
}

fn render_uniform(field: &MeshField, _ray: &Ray, t0: f32, t1: f32, n: usize, bg: [f32; 3]) -> Composite {
    field.render(&uniform(t0, t1, n), bg)
}

/// [`render_uniform`] over the samples in occupied cells only (the others have α = 0), and how
/// many it kept.
fn render_uniform_skipping(
    field: &MeshField,
    grid: &OccupancyGrid,
    ray: &Ray,
    t0: f32,
    t1: f32,
    n: usize,
    bg: [f32; 3],
) -> (Composite, usize) {
    let t: Vec<f32> = uniform(t0, t1, n)
        .into_iter()
        .filter(|&t| grid.occupied(ray.at(t)))
        .collect();
    (field.render(&t, bg), t.len())
}

#[test]
fn the_analytic_field_renders_the_baked_colours() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    assert!(run(&["generate", "--out", data.to_str().unwrap()]).status.success());
    let defaults = r#"{"cameras": {"rig": "sphere", "n_views": 4, "radius": 2.7}, "intrinsics": {"width": 64, "height": 64, "fov_deg": 50},
                       "color_dtype": "f32", "background": [1, 1, 1]}"#;
    let m = write_manifest(dir.path(), "m", &[("car", &data.join("cars/car_000.obj"))], defaults);
    bake_ok(&m, None, &[]);
    let mut r = ShardReader::open(&dir.path().join("out/car/shards/shard_0000.safetensors")).unwrap();
    let mut rays = mesh2nerf::dataset::shard::RayBatch::default();
    r.read_geometry(0, r.n_rows(), &mut rays).unwrap();
    let (o, d): (Vec<f32>, Vec<f32>) = (rays.origins.concat(), rays.dirs.concat());
    let (hit_t, rgb) = (r.read_f32("hit_t").unwrap(), r.read_f32("hit_rgb").unwrap());
    let k = r.info("hit_t").unwrap().shape[1];
    let cube = Aabb::cube(1.0);
    // Ray i, its span through the cube, and the ground-truth field along it.
    let ray_and_field = |i: usize| {
        let ray = Ray {
            origin: Vec3::new(o[3 * i], o[3 * i + 1], o[3 * i + 2]),
            dir: Vec3::new(d[3 * i], d[3 * i + 1], d[3 * i + 2]),
        };
        let (t0, t1) = cube.intersect(&ray).unwrap_or((0.0, 0.0));
        let field = MeshField {
            hit_t: &hit_t[k * i..k * i + k],
            hit_rgb: [rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]],
            half_thickness: 0.0025,
            mode: AlphaMode::FirstHit,
        };
        (ray, t0, t1, field)
    };
    let (mut hits, mut missed, mut exact) = (0usize, 0usize, 0usize);
    for i in 0..o.len() / 3 {
        let (ray, t0, t1, field) = ray_and_field(i);
        let c = render_uniform(&field, &ray, t0, t1, 800, [1.0; 3]);
        if hit_t[k * i].is_finite() {
            hits += 1;
            if c.opacity == 0.0 {
                missed += 1;
                assert_eq!(c.color, [1.0; 3]);
            } else {
                assert_eq!(
                    c.color, field.hit_rgb,
                    "ray {i}: an opaque sample shows the hit colour exactly"
                );
                assert!(
                    (c.depth - hit_t[k * i]).abs() < 0.0025,
                    "ray {i}: depth {} vs hit {}",
                    c.depth,
                    hit_t[k * i]
                );
                exact += 1;
            }
        } else {
            assert_eq!((c.color, c.opacity), ([1.0; 3], 0.0), "ray {i} misses: background");
        }
    }
    // Empty-space skipping with an occupancy grid built from the shard's own hits: identical
    // images, a fraction of the samples evaluated.
    let mut grid = OccupancyGrid::empty(128, 1.0);
    for i in 0..o.len() / 3 {
        for j in 0..k {
            let t = hit_t[k * i + j];
            if t.is_finite() {
                grid.mark(
                    Vec3::new(o[3 * i], o[3 * i + 1], o[3 * i + 2])
                        + Vec3::new(d[3 * i], d[3 * i + 1], d[3 * i + 2]) * t,
                    0.0025,
                );
            }
        }
    }
    let (mut evaluated, mut total) = (0usize, 0usize);
    for i in 0..o.len() / 3 {
        let (ray, t0, t1, field) = ray_and_field(i);
        let full = render_uniform(&field, &ray, t0, t1, 800, [1.0; 3]);
        let (skipped, n) = render_uniform_skipping(&field, &grid, &ray, t0, t1, 800, [1.0; 3]);
        assert_eq!(skipped.color, full.color, "ray {i}");
        assert_eq!(skipped.opacity, full.opacity, "ray {i}");
        evaluated += n;
        total += if t1 > t0 { 800 } else { 0 };
    }
    eprintln!(
        "occupancy 128³ from hits: {:.2}% of cells occupied, {evaluated} of {total} samples evaluated ({:.1}% saved), {} bytes",
        100.0 * grid.fraction_occupied(),
        100.0 * (1.0 - evaluated as f64 / total as f64),
        grid.n_bytes()
    );
    assert!(
        evaluated * 10 < total,
        "skipping empty space should save over 90% of the samples"
    );
    let share = missed as f64 / hits as f64;
    eprintln!(
        "{hits} hit rays: {exact} rendered exactly, {missed} ({:.2}%) with the shell between samples",
        100.0 * share
    );
    assert!(
        hits > 2000 && share < 0.01,
        "{missed} of {hits} shells missed by 800 samples"
    );
}
