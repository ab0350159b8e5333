//! Evaluating a field on a baked scene's views: PSNR and SSIM of its renders against the baked
//! images, and where the rendered surface lies against the baked depth maps (silhouette IoU,
//! the opaque share of the ring around the silhouette, the depth error).

use std::path::PathBuf;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::dataset::files::read_depth_exr;
use crate::dataset::{DatasetError, Scene};
use crate::eval::metrics::{psnr, ssim, Image, SsimSettings};
use crate::render::{render_view_composites, BatchField, Composite, OccupancyGrid, UniformSampling};

/// What stops an evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("{path}: the image is not {width}x{height}")]
    Size { path: PathBuf, width: u32, height: u32 },
}

/// Held-out evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    pub psnr: f64,
    /// scikit-image defaults: 7×7 uniform window, sample covariance (SSDNeRF's setting).
    pub ssim: f64,
    /// Gaussian 11×11, σ 1.5 (most NeRF papers).
    pub ssim_gaussian: f64,
    pub views: usize,
    /// Field evaluations per pixel after empty-space skipping (of `eval_samples`).
    pub samples_per_pixel: f64,
    pub seconds: f64,
    /// Against the baked depth maps, when the scene has them (`depth_###.exr`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub geometry: Option<GeometryMetrics>,
}

/// Where the rendered surface is, against the baked depth maps of the same views.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GeometryMetrics {
    /// Intersection over union of the pixels whose rendered opacity exceeds 1/2 and the pixels
    /// whose ray hits the mesh.
    pub silhouette_iou: f64,
    /// Of the background pixels beside the silhouette (a 4-neighbour hits), the fraction
    /// rendered opaque: a density halo around the surface shows here first.
    pub ring_opaque: f64,
    /// Median of (expected termination distance − baked hit distance) over pixels that both
    /// hit and render opaque: negative when the density sits in front of the surface.
    pub depth_median: f64,
    /// Median of its absolute value.
    pub depth_median_abs: f64,
}

/// Accumulates [`GeometryMetrics`] over views.
#[derive(Default)]
pub(crate) struct GeometryTally {
    inter: usize,
    union: usize,
    ring: [usize; 2],
    depth: Vec<f32>,
}

impl GeometryTally {
    fn add(&mut self, width: usize, height: usize, gt_depth: &[f32], comps: &[Composite]) {
        let hit = |x: isize, y: isize| {
            x >= 0
                && y >= 0
                && (x as usize) < width
                && (y as usize) < height
                && gt_depth[y as usize * width + x as usize].is_finite()
        };
        for y in 0..height as isize {
            for x in 0..width as isize {
                let i = y as usize * width + x as usize;
                let (g, p) = (hit(x, y), comps[i].opacity > 0.5);
                self.inter += (g && p) as usize;
                self.union += (g || p) as usize;
                if g && p && comps[i].depth.is_finite() {
                    self.depth.push(comps[i].depth - gt_depth[i]);
                }
                if !g
                    && [(1, 0), (-1, 0), (0, 1), (0, -1)]
                        .iter()
                        .any(|&(a, b)| hit(x + a, y + b))
                {
                    self.ring[0] += p as usize;
                    self.ring[1] += 1;
                }
            }
        }
    }

    fn finish(mut self) -> GeometryMetrics {
        let median = |v: &mut Vec<f32>| {
            if v.is_empty() {
                return f64::NAN;
            }
            v.sort_by(f32::total_cmp);
            v[v.len() / 2] as f64
        };
        let depth_median = median(&mut self.depth);
        let mut abs: Vec<f32> = self.depth.iter().map(|d| d.abs()).collect();
        GeometryMetrics {
            silhouette_iou: self.inter as f64 / self.union.max(1) as f64,
            ring_opaque: self.ring[0] as f64 / self.ring[1].max(1) as f64,
            depth_median,
            depth_median_abs: median(&mut abs),
        }
    }
}

/// PSNR and both SSIMs of `field`'s renders of `views` against the baked images (with the
/// geometry against the baked depth maps, where every view has one).
pub fn evaluate(
    field: &dyn BatchField,
    grid: &OccupancyGrid,
    scene: &Scene,
    views: &[usize],
    n_samples: usize,
) -> Result<EvalResult, EvalError> {
    let start = Instant::now();
    let k = scene.intrinsics();
    let poses = &scene.poses;
    let sampling = UniformSampling {
        n_samples,
        bound: scene.bound,
        background: scene.background,
        chunk_samples: 1 << 18,
    };
    let (mut p, mut s1, mut s2, mut evaluated) = (0.0, 0.0, 0.0, 0usize);
    // Geometry against the baked depth maps, when every evaluated view has one.
    let mut geometry = views
        .iter()
        .all(|&v| scene.depth_path(v).is_file())
        .then(GeometryTally::default);
    for &v in views {
        let image = scene.image(v)?;
        let gt = Image::new(
            image.width as usize,
            image.height as usize,
            3,
            image.rgb.into_iter().map(|v| v as f64).collect(),
        );
        let (comps, n) = render_view_composites(field, Some(grid), &k, &poses[v], &sampling);
        let rgb: Vec<f32> = comps.iter().flat_map(|c| c.color).collect();
        evaluated += n;
        if let Some(tally) = geometry.as_mut() {
            let path = scene.depth_path(v);
            let (w, h, depth) = read_depth_exr(&path).map_err(DatasetError::from)?;
            if (w, h) != (k.width, k.height) {
                return Err(EvalError::Size {
                    path,
                    width: k.width,
                    height: k.height,
                });
            }
            tally.add(w as usize, h as usize, &depth, &comps);
        }
        let pred = Image::new(
            k.width as usize,
            k.height as usize,
            3,
            rgb.iter().map(|&c| c.clamp(0.0, 1.0) as f64).collect(),
        );
        if (gt.width, gt.height) != (pred.width, pred.height) {
            return Err(EvalError::Size {
                path: scene.dir.join(format!("color_{v:03}.png")),
                width: k.width,
                height: k.height,
            });
        }
        p += psnr(&pred, &gt, 1.0);
        s1 += ssim(&pred, &gt, 1.0, SsimSettings::Uniform7);
        s2 += ssim(&pred, &gt, 1.0, SsimSettings::Gaussian11);
    }
    let n = views.len().max(1) as f64;
    Ok(EvalResult {
        psnr: p / n,
        ssim: s1 / n,
        ssim_gaussian: s2 / n,
        views: views.len(),
        samples_per_pixel: evaluated as f64 / (n * k.n_pixels() as f64),
        seconds: start.elapsed().as_secs_f64(),
        geometry: geometry.map(GeometryTally::finish),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geometry_metrics_on_a_hand_made_view() {
        // 4×1 pixels: the mesh is hit at pixels 1 and 2 (distances 2.0 and 3.0). The render is
        // opaque at pixels 0, 1 and 2, with depths 1.0 (a halo), 1.9 and 3.05.
        let inf = f32::INFINITY;
        let gt = [inf, 2.0, 3.0, inf];
        let comp = |opacity: f32, depth: f32| Composite {
            color: [0.0; 3],
            opacity,
            depth,
        };
        let comps = [comp(0.9, 1.0), comp(1.0, 1.9), comp(0.6, 3.05), comp(0.1, inf)];
        let mut t = GeometryTally::default();
        t.add(4, 1, &gt, &comps);
        let g = t.finish();
        // Both opaque and hit: pixels 1, 2; either: 0, 1, 2.
        assert!((g.silhouette_iou - 2.0 / 3.0).abs() < 1e-12);
        // The ring is pixels 0 and 3; pixel 0 renders opaque.
        assert_eq!(g.ring_opaque, 0.5);
        // Depth errors −0.1 and +0.05: the upper median of two is +0.05, and of |·| 0.1.
        assert!((g.depth_median - 0.05).abs() < 1e-6, "{}", g.depth_median);
        assert!((g.depth_median_abs - 0.1).abs() < 1e-6);
    }
}
