//! The samples of a training step and their ground truth: mesh supervision draws fresh
//! stratified, shell and front-band samples along each ray (over the whole cube, or only where
//! the mesh's occupancy grid marks something), with the alpha the mesh gives each; image
//! supervision stratifies over the space a learned grid marks occupied. Every draw is a
//! function of (seed, scene, view, pixel, sample).

use crate::field::{sh4, SH_COEFFS};
use crate::geom::{Aabb, Ray, Vec3};
use crate::render::OccupancyGrid;
use crate::rng::Stream;
use crate::supervision::{alpha, draw_samples, draw_shell, Schedule};
use crate::train::stream::RayBatch;

/// Tensors of one step's samples, [B, S] layout.
pub(crate) struct StepInputs {
    pub b: usize,
    pub s: usize,
    pub points: Vec<[f32; 3]>,
    pub sh: Vec<f32>,
    /// The interval that turns a sample's density into its α (the spacing, or the inference step).
    pub delta: Vec<f32>,
    /// The spacing to the next sample: the quadrature interval of the ray's composite.
    pub delta_quad: Vec<f32>,
    /// Sample distances (image supervision's depth term).
    pub t: Vec<f32>,
    /// Mesh: ground-truth alpha per sample.
    pub gt_alpha: Vec<f32>,
    /// [B, 3]: mesh: the first hit's colour; image: the pixel's colour.
    pub gt_rgb: Vec<f32>,
    /// [B, 3] mesh: the ground-truth ray colour Σ T α c (no background).
    pub gt_ray: Vec<f32>,
    /// [B] mesh: the ground-truth ray's opacity (1 when it hits, else 0).
    pub gt_opacity: Vec<f32>,
    /// [B] image: the depth target and whether the ray has one.
    pub depth: Vec<f32>,
    pub depth_mask: Vec<f32>,
}

impl StepInputs {
    fn with_capacity(b: usize, s: usize) -> StepInputs {
        StepInputs {
            b,
            s,
            points: Vec::with_capacity(b * s),
            sh: Vec::with_capacity(b * s * SH_COEFFS),
            delta: Vec::with_capacity(b * s),
            delta_quad: Vec::with_capacity(b * s),
            t: Vec::with_capacity(b * s),
            gt_alpha: Vec::with_capacity(b * s),
            gt_rgb: Vec::with_capacity(b * 3),
            gt_ray: Vec::with_capacity(b * 3),
            gt_opacity: Vec::with_capacity(b),
            depth: Vec::with_capacity(b),
            depth_mask: Vec::with_capacity(b),
        }
    }

    fn push_ray_samples(&mut self, ray: &Ray, t: &[f32], t_far: f32, sh: &[f32; SH_COEFFS]) {
        for (i, &ti) in t.iter().enumerate() {
            self.points.push(ray.at(ti).to_array());
            self.sh.extend_from_slice(sh);
            let next = t.get(i + 1).copied().unwrap_or(t_far.max(ti));
            self.delta.push((next - ti).max(0.0));
            self.delta_quad.push((next - ti).max(0.0));
            self.t.push(ti);
        }
    }
}

pub(crate) fn ray_of(b: &RayBatch, i: usize) -> Ray {
    Ray {
        origin: Vec3::from_array(b.origins[i]),
        dir: Vec3::from_array(b.dirs[i]),
    }
}

/// The α = 0 band in front of a hit ray's shell (`TrainConfig::n_front`).
#[derive(Clone, Copy, Debug)]
pub(crate) struct FrontBand {
    pub n: u32,
    pub width: f32,
}

/// How mesh supervision draws a step's samples.
#[derive(Clone, Copy)]
pub(crate) struct MeshSampling<'a> {
    pub sched: Schedule,
    pub front: FrontBand,
    /// α's interval: the inference step over this many samples per chord (`None`: the spacing).
    pub interval: Option<usize>,
    /// `MissSamples::NearSurface`: a miss's second group goes where this grid marks occupied.
    pub near_surface: Option<&'a OccupancyGrid>,
    /// `SampleSpace::Occupied`: every group but a hit's shell goes where this grid marks
    /// occupied, and the quadrature counts only occupied space.
    pub occupied: Option<&'a OccupancyGrid>,
}

/// Mesh supervision: the supervision schedule's fresh samples and their ground truth.
pub(crate) fn mesh_inputs(
    batch: &RayBatch,
    k: usize,
    sampling: &MeshSampling,
    seed: u64,
    scene_key: u64,
    cube: &Aabb,
) -> StepInputs {
    let (sched, front) = (&sampling.sched, sampling.front);
    let s = sched.n_samples() + front.n as usize;
    let mut inp = StepInputs::with_capacity(batch.len(), s);
    let h = sched.half_thickness();
    let mut t = Vec::with_capacity(s);
    let mut runs = Vec::new();
    for i in 0..batch.len() {
        let ray = ray_of(batch, i);
        let hits: Vec<f32> = batch.hit_t[i * k..(i + 1) * k]
            .iter()
            .copied()
            .filter(|t| t.is_finite())
            .collect();
        let (t_near, t_far) = cube.intersect(&ray).unwrap_or((0.0, 0.0));
        let [view, x, y] = batch.pixel[i];
        let stream = Stream::new(seed, scene_key, view as u64, ((y as u64) << 32) | x as u64);
        match sampling.occupied {
            Some(grid) => {
                let hit = hits.first().copied();
                occupied_space_samples(&ray, t_near, t_far, hit, sampling, grid, &stream, &mut runs, &mut t)
            }
            None => cube_samples(&ray, t_near, t_far, hits.first().copied(), sampling, &stream, &mut t),
        }
        inp.push_ray_samples(&ray, &t, t_far, &sh4(batch.dirs[i]));
        if sampling.occupied.is_some() {
            // The composite's intervals: the spacing, cut at the end of the occupied run
            // (evaluation never samples the empty space between runs); none outside a run.
            let m = inp.delta_quad.len() - t.len();
            for (j, &tj) in t.iter().enumerate() {
                let end = runs.iter().find(|r| r.0 <= tj && tj < r.1).map(|r| r.1);
                let next = t.get(j + 1).copied().unwrap_or(t_far);
                inp.delta_quad[m + j] = end.map_or(0.0, |e| (next.min(e) - tj).max(0.0));
            }
        }
        if let Some(n) = sampling.interval {
            let d = (t_far - t_near).max(0.0) / n as f32;
            let m = inp.delta.len();
            inp.delta[m - t.len()..].iter_mut().for_each(|x| *x = d);
        }
        let mut any = false;
        for &ti in &t {
            let a = alpha(ti, &hits, h, sched.alpha);
            any |= a;
            inp.gt_alpha.push(a as u8 as f32);
        }
        // With binary alpha the composite of the ground truth is the hit colour once any sample
        // is opaque (the first opaque sample takes all the weight), else nothing.
        let c = batch.hit_rgb[i];
        inp.gt_rgb.extend_from_slice(&c);
        inp.gt_ray.extend_from_slice(&if any { c } else { [0.0; 3] });
        inp.gt_opacity.push(any as u8 as f32);
    }
    inp
}

/// `SampleSpace::Cube`: one ray's samples, ascending, in `t`: the schedule's own
/// (`draw_samples`; a miss's second group near the surface under `MissSamples::NearSurface`),
/// and the front band (draws n_strat + n_shell..) in front of a hit's shell or along a miss.
fn cube_samples(
    ray: &Ray,
    t_near: f32,
    t_far: f32,
    hit: Option<f32>,
    sampling: &MeshSampling,
    stream: &Stream,
    t: &mut Vec<f32>,
) {
    let (sched, front) = (&sampling.sched, sampling.front);
    match (hit, sampling.near_surface) {
        (None, Some(grid)) => {
            // A miss: the stratified samples, and the other group where the ray passes near
            // the surface (the mesh's occupancy grid) instead of along the whole ray.
            let strat = Schedule { n_shell: 0, ..*sched };
            draw_samples(&strat, stream, t_near, t_far, None, t);
            let n = sched.n_shell as usize;
            let mut near = Vec::with_capacity(n);
            occupied_stratified(ray, t_near, t_far, n, grid, stream, sched.n_strat as u64, &mut near);
            t.extend_from_slice(&near);
            t.sort_by(f32::total_cmp);
        }
        _ => draw_samples(sched, stream, t_near, t_far, hit, t),
    }
    if front.n > 0 {
        // Stratified over the band in front of the shell (clipped at the cube's entry), or
        // along the whole ray for a miss; draws after the schedule's own.
        let h = sched.half_thickness();
        let (lo, hi) = match hit {
            Some(th) => ((th - h - front.width).max(t_near), (th - h).max(t_near)),
            None => (t_near, t_far.max(t_near)),
        };
        let step = (hi - lo) / front.n as f32;
        let first = sched.n_samples() as u64;
        t.extend((0..front.n).map(|j| lo + (j as f32 + stream.uniform(first + j as u64)) * step));
        t.sort_by(f32::total_cmp);
    }
}

/// `SampleSpace::Occupied`: one ray's samples, ascending, in `t`, and its occupied runs in
/// `runs`. The stratified group (draws 0..n_strat) is stratified over the occupied runs laid
/// end to end; a hit's shell is the schedule's own (`draw_shell`), a miss's second group is
/// stratified over the runs too (draws n_strat..); the front band (draws n_strat + n_shell..)
/// is stratified over its part inside the runs, or over the whole band when none of it is.
/// A ray whose runs are empty (only a hit ray can reach here: the stream drops misses that
/// cross no occupied cell) uses its whole chord as one run.
#[allow(clippy::too_many_arguments)]
fn occupied_space_samples(
    ray: &Ray,
    t_near: f32,
    t_far: f32,
    hit: Option<f32>,
    sampling: &MeshSampling,
    grid: &OccupancyGrid,
    stream: &Stream,
    runs: &mut Vec<(f32, f32)>,
    t: &mut Vec<f32>,
) {
    let (sched, front) = (&sampling.sched, sampling.front);
    grid.occupied_runs(ray, t_near, t_far, runs);
    if runs.is_empty() {
        runs.push((t_near, t_far.max(t_near)));
    }
    t.clear();
    stratified_over_runs(runs, sched.n_strat, stream, 0, t);
    match hit {
        Some(_) => draw_shell(sched, stream, t_near, t_far, hit, t),
        None => stratified_over_runs(runs, sched.n_shell, stream, sched.n_strat as u64, t),
    }
    if front.n > 0 {
        let first = sched.n_samples() as u64;
        let band: Vec<(f32, f32)> = match hit {
            Some(th) => {
                let (lo, hi) = (
                    (th - sched.half_thickness() - front.width).max(t_near),
                    (th - sched.half_thickness()).max(t_near),
                );
                let inside: Vec<(f32, f32)> = runs
                    .iter()
                    .map(|r| (r.0.max(lo), r.1.min(hi)))
                    .filter(|r| r.1 > r.0)
                    .collect();
                if inside.is_empty() {
                    vec![(lo, hi)]
                } else {
                    inside
                }
            }
            None => runs.clone(),
        };
        stratified_over_runs(&band, front.n, stream, first, t);
    }
    t.sort_by(f32::total_cmp);
}

/// Appends `n` samples stratified over `runs` (ascending, disjoint) laid end to end: sample j
/// at (j + u) / n of their total length, u draw `first_draw + j` of `stream`.
fn stratified_over_runs(runs: &[(f32, f32)], n: u32, stream: &Stream, first_draw: u64, out: &mut Vec<f32>) {
    let total: f32 = runs.iter().map(|r| r.1 - r.0).sum();
    let mut r = 0;
    let mut before = 0.0f32;
    for j in 0..n {
        let s = (j as f32 + stream.uniform(first_draw + j as u64)) / n as f32 * total;
        while r + 1 < runs.len() && s >= before + (runs[r].1 - runs[r].0) {
            before += runs[r].1 - runs[r].0;
            r += 1;
        }
        out.push((runs[r].0 + (s - before)).min(runs[r].1));
    }
}

/// `n` stratified samples over the part of [t_near, t_far] that `grid` marks occupied (looked up
/// on a march of 4 bins per sample), drawn from `stream` at draws `first_draw..`; the whole
/// interval when nothing along the ray is marked. Returns the occupied length.
#[allow(clippy::too_many_arguments)]
fn occupied_stratified(
    ray: &Ray,
    t_near: f32,
    t_far: f32,
    n: usize,
    grid: &OccupancyGrid,
    stream: &Stream,
    first_draw: u64,
    out: &mut Vec<f32>,
) -> f32 {
    out.clear();
    if n == 0 {
        return 0.0;
    }
    let bins = 4 * n;
    let width = (t_far - t_near).max(0.0) / bins as f32;
    let mut occupied: Vec<usize> = (0..bins)
        .filter(|&j| grid.occupied(ray.at(t_near + (j as f32 + 0.5) * width)))
        .collect();
    if occupied.is_empty() {
        occupied.extend(0..bins);
    }
    // Stratified over the concatenated occupied bins (ascending).
    for j in 0..n {
        let u = (j as f32 + stream.uniform(first_draw + j as u64)) / n as f32 * occupied.len() as f32;
        let bin = (u as usize).min(occupied.len() - 1);
        out.push(t_near + (occupied[bin] as f32 + (u - bin as f32)) * width);
    }
    occupied.len() as f32 * width
}

/// Whether the ray (o, d) crosses a cell of `grid` inside `cube`.
pub(crate) fn crosses_occupied(grid: &OccupancyGrid, o: &[f32; 3], d: &[f32; 3], cube: &Aabb) -> bool {
    let ray = Ray {
        origin: Vec3::from_array(*o),
        dir: Vec3::from_array(*d),
    };
    let mut runs = Vec::new();
    if let Some((t_near, t_far)) = cube.intersect(&ray) {
        grid.occupied_runs(&ray, t_near, t_far, &mut runs);
    }
    !runs.is_empty()
}

/// Image supervision: `n` stratified samples per ray over the part of [t_near, t_far] the
/// learned grid marks occupied (the whole interval while nothing is marked); δ is the occupied
/// length per sample.
pub(crate) fn image_inputs(
    batch: &RayBatch,
    k: usize,
    n: usize,
    grid: &OccupancyGrid,
    seed: u64,
    scene_key: u64,
    cube: &Aabb,
) -> StepInputs {
    let mut inp = StepInputs::with_capacity(batch.len(), n);
    let mut t = Vec::with_capacity(n);
    for i in 0..batch.len() {
        let ray = ray_of(batch, i);
        let (t_near, t_far) = cube.intersect(&ray).unwrap_or((0.0, 0.0));
        let [view, x, y] = batch.pixel[i];
        let stream = Stream::new(seed, scene_key, view as u64, ((y as u64) << 32) | x as u64);
        let length = occupied_stratified(&ray, t_near, t_far, n, grid, &stream, 0, &mut t);
        let sh = sh4(batch.dirs[i]);
        for &ti in &t {
            inp.points.push(ray.at(ti).to_array());
            inp.sh.extend_from_slice(&sh);
            inp.delta.push(length / n as f32);
            inp.delta_quad.push(length / n as f32);
            inp.t.push(ti);
        }
        inp.gt_rgb.extend_from_slice(&batch.hit_rgb[i]);
        let hit = batch.hit_t[i * k];
        inp.depth.push(if hit.is_finite() { hit } else { 0.0 });
        inp.depth_mask.push(hit.is_finite() as u8 as f32);
    }
    inp
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_front_band_adds_transparent_samples_just_in_front_of_the_shell() {
        use crate::supervision::AlphaMode;
        // Two rays along +z from z = -3 into the cube [-1, 1]^3: one hits at t = 2.5, one misses.
        let batch = RayBatch {
            origins: vec![[0.0, 0.0, -3.0]; 2],
            dirs: vec![[0.0, 0.0, 1.0]; 2],
            hit_t: vec![2.5, f32::INFINITY],
            hit_rgb: vec![[0.2, 0.4, 0.6], [0.0; 3]],
            pixel: vec![[0, 0, 0], [0, 1, 0]],
        };
        let sched = Schedule {
            n_strat: 16,
            n_shell: 8,
            thickness: 0.01,
            alpha: AlphaMode::FirstHit,
        };
        let front = FrontBand { n: 10, width: 0.05 };
        let cube = Aabb::cube(1.0);
        let sampling = MeshSampling {
            sched,
            front,
            interval: None,
            near_surface: None,
            occupied: None,
        };
        let inp = mesh_inputs(&batch, 1, &sampling, 7, 3, &cube);
        assert_eq!((inp.b, inp.s), (2, 34));
        assert_eq!(inp.t.len(), 68);
        let hit = &inp.t[..34];
        assert!(hit.windows(2).all(|w| w[0] <= w[1]));
        // Ten strata of [2.5 − 0.005 − 0.05, 2.5 − 0.005): at least ten samples there (a
        // stratified one may land there too), all transparent; the shell's eight are opaque.
        let band: Vec<usize> = (0..34).filter(|&i| hit[i] >= 2.445 && hit[i] < 2.495).collect();
        assert!((10..=11).contains(&band.len()), "{}", band.len());
        assert!(band.iter().all(|&i| inp.gt_alpha[i] == 0.0));
        assert!(inp.gt_alpha[..34].iter().filter(|&&a| a == 1.0).count() >= 8);
        // The miss draws them along its chord of the cube (t in [2, 4]), all transparent.
        let miss = &inp.t[34..];
        assert!(miss.iter().all(|&t| (2.0..=4.0).contains(&t)));
        assert!(inp.gt_alpha[34..].iter().all(|&a| a == 0.0));
        assert_eq!(inp.gt_opacity, vec![1.0, 0.0]);
        // The quadrature intervals are the spacings, summing to the chord's remainder.
        let sum: f32 = inp.delta_quad[..34].iter().sum();
        assert!((sum - (4.0 - hit[0])).abs() < 1e-5, "{sum}");
    }

    #[test]
    fn occupied_space_samples_lie_where_evaluation_looks() {
        use crate::supervision::AlphaMode;
        // A 32³ grid over [-1, 1]³ with two occupied blobs on the z axis: around the surface at
        // z = 0.5 and around z = -0.4. Rays along +z from z = -3 (chord t in [2, 4]).
        let mut grid = OccupancyGrid::empty(32, 1.0);
        grid.mark(Vec3::new(0.0, 0.0, 0.5), 0.1);
        grid.mark(Vec3::new(0.0, 0.0, -0.4), 0.05);
        let batch = RayBatch {
            origins: vec![[0.0, 0.0, -3.0]; 2],
            dirs: vec![[0.0, 0.0, 1.0]; 2],
            hit_t: vec![3.5, f32::INFINITY],
            hit_rgb: vec![[0.2, 0.4, 0.6], [0.0; 3]],
            pixel: vec![[0, 0, 0], [0, 1, 0]],
        };
        let sampling = MeshSampling {
            sched: Schedule {
                n_strat: 16,
                n_shell: 8,
                thickness: 0.01,
                alpha: AlphaMode::FirstHit,
            },
            front: FrontBand { n: 10, width: 0.05 },
            interval: None,
            near_surface: None,
            occupied: Some(&grid),
        };
        let cube = Aabb::cube(1.0);
        let inp = mesh_inputs(&batch, 1, &sampling, 7, 3, &cube);
        assert_eq!((inp.b, inp.s), (2, 34));
        let ray = ray_of(&batch, 0);
        let mut runs = Vec::new();
        grid.occupied_runs(&ray, 2.0, 4.0, &mut runs);
        assert_eq!(runs.len(), 2, "{runs:?}");
        for r in 0..2 {
            let t = &inp.t[34 * r..34 * (r + 1)];
            assert!(t.windows(2).all(|w| w[0] <= w[1]));
            // Every sample where evaluation samples: in an occupied cell.
            assert!(t.iter().all(|&x| grid.occupied(ray.at(x))), "ray {r}: {t:?}");
            // The composite's intervals run from each run's first sample to the run's end,
            // and never across the empty gap between the runs.
            let dq = &inp.delta_quad[34 * r..34 * (r + 1)];
            for &(a, b) in &runs {
                let inside: Vec<usize> = (0..34).filter(|&j| t[j] >= a && t[j] < b).collect();
                assert!(!inside.is_empty(), "ray {r}: no sample in run {a}..{b}");
                let sum: f32 = inside.iter().map(|&j| dq[j]).sum();
                assert!((sum - (b - t[inside[0]])).abs() < 1e-5, "ray {r}: {sum} in {a}..{b}");
            }
        }
        // The hit: its shell's eight samples are opaque and the front band's ten transparent.
        assert!(inp.gt_alpha[..34].iter().filter(|&&a| a == 1.0).count() >= 8);
        let band = (0..34).filter(|&j| inp.t[j] >= 3.445 && inp.t[j] < 3.495).count();
        assert!((10..=12).contains(&band), "{band}");
        // The miss is transparent throughout.
        assert!(inp.gt_alpha[34..].iter().all(|&a| a == 0.0));
        assert_eq!(inp.gt_opacity, vec![1.0, 0.0]);
        // The stream keeps a miss only when it crosses an occupied cell.
        let cube = Aabb::cube(1.0);
        assert!(crosses_occupied(&grid, &[0.0, 0.0, -3.0], &[0.0, 0.0, 1.0], &cube));
        assert!(!crosses_occupied(&grid, &[0.9, 0.0, -3.0], &[0.0, 0.0, 1.0], &cube));
    }

    #[test]
    fn samples_stratified_over_runs_end_to_end() {
        // Two runs of length 1: four strata of half a unit, two in each run, in order.
        let runs = [(0.0, 1.0), (3.0, 4.0)];
        let mut t = Vec::new();
        stratified_over_runs(&runs, 4, &Stream::new(1, 2, 3, 4), 0, &mut t);
        let strata = [(0.0, 0.5), (0.5, 1.0), (3.0, 3.5), (3.5, 4.0)];
        for (x, (a, b)) in t.iter().zip(strata) {
            assert!(*x >= a && *x < b, "{t:?}");
        }
    }
}
