//! Volume rendering of any radiance field along sorted samples (REFERENCE §1):
//! C = Σ_i T_i α_i c_i + T_N · background, T_i = Π_{j<i} (1 − α_j), α_i = 1 − exp(−σ_i δ_i).
//! It takes a field through [`BatchField`] and never names a model: [`render_rays`] samples
//! rays uniformly through the cube, skipping the cells an [`OccupancyGrid`] marks empty, and
//! [`render_view`] renders a camera's view. [`tensor`] holds the same compositing as tensor
//! operations, for training.

mod occupancy;
#[cfg(feature = "learn")]
pub mod tensor;

pub use occupancy::OccupancyGrid;

use crate::camera::{Intrinsics, PixelRays};
use crate::geom::{Pose, Ray};

/// What compositing one ray gives.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Composite {
    pub color: [f32; 3],
    /// Σ T_i α_i: how much of the ray the field stops.
    pub opacity: f32,
    /// Σ T_i α_i t_i / opacity (the expected termination distance); +inf when nothing stops it.
    pub depth: f32,
}

/// Front-to-back compositing of sorted samples over a background.
pub fn composite(t: &[f32], alpha: &[f32], color: &[[f32; 3]], background: [f32; 3]) -> Composite {
    assert!(
        t.len() == alpha.len() && t.len() == color.len(),
        "one alpha and one colour per sample"
    );
    let mut transmittance = 1.0f32;
    let mut c = [0.0f32; 3];
    let mut depth = 0.0f32;
    for i in 0..t.len() {
        let w = transmittance * alpha[i];
        for k in 0..3 {
            c[k] += w * color[i][k];
        }
        depth += w * t[i];
        transmittance *= 1.0 - alpha[i];
    }
    for k in 0..3 {
        c[k] += transmittance * background[k];
    }
    let opacity = 1.0 - transmittance;
    Composite {
        color: c,
        opacity,
        depth: if opacity > 0.0 { depth / opacity } else { f32::INFINITY },
    }
}

/// α of a density over an interval: 1 − exp(−σ δ).
#[inline]
pub fn alpha_from_density(sigma: f32, delta: f32) -> f32 {
    1.0 - (-sigma * delta).exp()
}

/// A field evaluated at many points at once (a learned model runs in batches).
pub trait BatchField {
    /// Density σ ≥ 0 and colour at `points`, each seen along the unit direction in `dirs`.
    /// # Shapes
    /// `points`, `dirs`: [M]; returns ([M], [M] RGB).
    fn density_and_color(&self, points: &[[f32; 3]], dirs: &[[f32; 3]]) -> (Vec<f32>, Vec<[f32; 3]>);
}

/// Evaluation's sampling: `n_samples` at the centres of equal steps between the ray's entry to
/// and exit from the cube `[-bound, bound]³` (the paper: 800), over `background`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UniformSampling {
    pub n_samples: usize,
    pub bound: f32,
    pub background: [f32; 3],
    /// Samples per field call (bounds memory).
    pub chunk_samples: usize,
}

/// Renders `rays` through a batched field with uniform samples, skipping samples in cells the
/// grid marks empty (they add nothing: α = 0). Returns the composites and the number of samples
/// the field evaluated.
pub fn render_rays(
    field: &dyn BatchField,
    grid: Option<&OccupancyGrid>,
    rays: &[Ray],
    s: &UniformSampling,
) -> (Vec<Composite>, usize) {
    let cube = crate::geom::Aabb::cube(s.bound);
    let mut out = Vec::with_capacity(rays.len());
    let mut evaluated = 0;
    let mut start = 0;
    while start < rays.len() {
        // Gather the kept samples of as many rays as fit in one chunk.
        let (mut pts, mut dirs, mut ts, mut owner) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut steps = Vec::new();
        let mut end = start;
        while end < rays.len() && (pts.len() + s.n_samples <= s.chunk_samples.max(s.n_samples)) {
            let ray = &rays[end];
            let (t0, t1) = cube.intersect(ray).unwrap_or((0.0, 0.0));
            let step = (t1 - t0).max(0.0) / s.n_samples.max(1) as f32;
            steps.push(step);
            if step > 0.0 {
                for i in 0..s.n_samples {
                    let t = t0 + (i as f32 + 0.5) * step;
                    let p = ray.at(t);
                    if grid.is_none_or(|g| g.occupied(p)) {
                        pts.push(p.to_array());
                        dirs.push(ray.dir.to_array());
                        ts.push(t);
                        owner.push(end - start);
                    }
                }
            }
            end += 1;
        }
        let (sigma, color) = if pts.is_empty() {
            (Vec::new(), Vec::new())
        } else {
            field.density_and_color(&pts, &dirs)
        };
        evaluated += pts.len();
        // Composite each ray's kept samples (they are contiguous and ascending).
        let mut k = 0;
        for r in 0..end - start {
            let first = k;
            while k < owner.len() && owner[k] == r {
                k += 1;
            }
            let alpha: Vec<f32> = sigma[first..k]
                .iter()
                .map(|&sg| alpha_from_density(sg, steps[r]))
                .collect();
            out.push(composite(&ts[first..k], &alpha, &color[first..k], s.background));
        }
        start = end;
    }
    (out, evaluated)
}

/// Renders view `pose` at intrinsics `k`: RGB floats (row-major) and samples evaluated.
pub fn render_view(
    field: &dyn BatchField,
    grid: Option<&OccupancyGrid>,
    k: &Intrinsics,
    pose: &Pose,
    sampling: &UniformSampling,
) -> (Vec<f32>, usize) {
    let (comps, n) = render_view_composites(field, grid, k, pose, sampling);
    (comps.iter().flat_map(|c| c.color).collect(), n)
}

/// [`render_view`]'s per-pixel composites (colour, opacity, depth), row-major.
pub fn render_view_composites(
    field: &dyn BatchField,
    grid: Option<&OccupancyGrid>,
    k: &Intrinsics,
    pose: &Pose,
    sampling: &UniformSampling,
) -> (Vec<Composite>, usize) {
    let px = PixelRays::new(k, pose);
    let rays: Vec<Ray> = (0..k.height)
        .flat_map(|y| (0..k.width).map(move |x| (x, y)))
        .map(|(x, y)| px.ray(x, y))
        .collect();
    render_rays(field, grid, &rays, sampling)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compositing_by_hand() {
        // Two samples of alpha 0.5: weights 0.5 and 0.25, transmittance 0.25 to the background.
        let c = composite(
            &[1.0, 2.0],
            &[0.5, 0.5],
            &[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            [0.0, 0.0, 1.0],
        );
        assert_eq!(c.color, [0.5, 0.25, 0.25]);
        assert_eq!(c.opacity, 0.75);
        assert!((c.depth - (0.5 * 1.0 + 0.25 * 2.0) / 0.75).abs() < 1e-6);
        // An opaque sample hides everything behind it.
        let c = composite(&[1.0, 2.0], &[1.0, 1.0], &[[0.2, 0.3, 0.4], [1.0, 1.0, 1.0]], [1.0; 3]);
        assert_eq!((c.color, c.depth), ([0.2, 0.3, 0.4], 1.0));
        // Nothing there: the background, infinite depth.
        let c = composite(&[1.0], &[0.0], &[[1.0; 3]], [0.1, 0.2, 0.3]);
        assert_eq!((c.color, c.opacity), ([0.1, 0.2, 0.3], 0.0));
        assert!(c.depth.is_infinite());
        assert!((alpha_from_density(2.0, 0.5) - (1.0 - (-1.0f32).exp())).abs() < 1e-7);
    }
}
