//! Volume rendering of any radiance field along sorted samples (REFERENCE §1):
//! C = Σ_i T_i α_i c_i + T_N · background, T_i = Π_{j<i} (1 − α_j), α_i = 1 − exp(−σ_i δ_i).
//! The same code serves training targets (the ground-truth field a mesh defines) and
//! evaluation; it takes a field through [`RadianceField`] and never names a model.

use crate::geom::Ray;
use crate::supervision::{alpha, AlphaMode};

/// A field queried at the sorted sample distances of one ray.
pub trait RadianceField {
    /// Fills the alpha (opacity of each sample's interval) and colour of every sample.
    /// # Shapes
    /// `t`, `alpha`: [S]; `color`: [S] RGB.
    fn alpha_and_color(&self, ray: &Ray, t: &[f32], alpha: &mut [f32], color: &mut [[f32; 3]]);
}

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

/// The ground-truth field a mesh defines along one baked ray: binary alpha in the shell around
/// the ray's hits (the supervision's definition), and the first hit's shaded colour everywhere.
pub struct MeshField<'a> {
    pub hit_t: &'a [f32],
    pub hit_rgb: [f32; 3],
    pub half_thickness: f32,
    pub mode: AlphaMode,
}

impl RadianceField for MeshField<'_> {
    fn alpha_and_color(&self, _ray: &Ray, t: &[f32], out_alpha: &mut [f32], color: &mut [[f32; 3]]) {
        for i in 0..t.len() {
            out_alpha[i] = alpha(t[i], self.hit_t, self.half_thickness, self.mode) as u8 as f32;
            color[i] = self.hit_rgb;
        }
    }
}

/// Renders a field along `ray` with `n` samples at the centres of n equal steps of
/// [t_near, t_far] (evaluation's uniform sampling; the paper uses 800 inside the cube).
pub fn render_uniform(
    field: &dyn RadianceField,
    ray: &Ray,
    t_near: f32,
    t_far: f32,
    n: usize,
    background: [f32; 3],
) -> Composite {
    let step = (t_far - t_near).max(0.0) / n.max(1) as f32;
    let t: Vec<f32> = (0..n).map(|i| t_near + (i as f32 + 0.5) * step).collect();
    let mut a = vec![0.0; n];
    let mut c = vec![[0.0; 3]; n];
    field.alpha_and_color(ray, &t, &mut a, &mut c);
    composite(&t, &a, &c, background)
}

/// Which cells of the cube `[-bound, bound]^3` can hold anything: built from the baked hits
/// (every surface point a training ray sees), dilated so that every sample within the shell's
/// half-thickness of a hit falls in a marked cell. Renderers skip samples in empty cells, which
/// the mesh lets us know exactly instead of learning it from the density.
#[derive(Clone, Debug)]
pub struct OccupancyGrid {
    pub resolution: usize,
    pub bound: f32,
    cells: Vec<bool>,
}

impl OccupancyGrid {
    pub fn empty(resolution: usize, bound: f32) -> OccupancyGrid {
        assert!(
            resolution > 0 && bound > 0.0,
            "an occupancy grid needs cells and extent"
        );
        OccupancyGrid {
            resolution,
            bound,
            cells: vec![false; resolution.pow(3)],
        }
    }

    fn cell(&self, p: crate::geom::Vec3) -> Option<[usize; 3]> {
        let r = self.resolution as f32;
        let q = (p + self.bound) / (2.0 * self.bound) * r;
        (q.min_element() >= 0.0 && q.max_element() < r).then(|| [q.x as usize, q.y as usize, q.z as usize])
    }

    /// Marks the cells within `margin` (world units) of point `p`.
    pub fn mark(&mut self, p: crate::geom::Vec3, margin: f32) {
        let cell = 2.0 * self.bound / self.resolution as f32;
        // One extra cell absorbs the rounding of the cell lookup.
        let reach = (margin / cell).ceil() as isize + 1;
        let Some(c) = self.cell(p.clamp(
            crate::geom::Vec3::splat(-self.bound),
            crate::geom::Vec3::splat(self.bound * 0.999_999),
        )) else {
            return;
        };
        let n = self.resolution as isize;
        for dz in -reach..=reach {
            for dy in -reach..=reach {
                for dx in -reach..=reach {
                    let (x, y, z) = (c[0] as isize + dx, c[1] as isize + dy, c[2] as isize + dz);
                    if (0..n).contains(&x) && (0..n).contains(&y) && (0..n).contains(&z) {
                        self.cells[((z * n + y) * n + x) as usize] = true;
                    }
                }
            }
        }
    }

    pub fn occupied(&self, p: crate::geom::Vec3) -> bool {
        match self.cell(p) {
            Some([x, y, z]) => self.cells[(z * self.resolution + y) * self.resolution + x],
            None => false,
        }
    }

    pub fn fraction_occupied(&self) -> f64 {
        self.cells.iter().filter(|&&c| c).count() as f64 / self.cells.len() as f64
    }

    /// Bytes the grid takes (one per cell here; a bitfield would take an eighth).
    pub fn n_bytes(&self) -> usize {
        self.cells.len()
    }
}

/// [`render_uniform`] that evaluates the field only at samples in occupied cells (the others
/// have α = 0 and contribute nothing). Returns the composite and how many samples it evaluated.
pub fn render_uniform_skipping(
    field: &dyn RadianceField,
    grid: &OccupancyGrid,
    ray: &Ray,
    t_near: f32,
    t_far: f32,
    n: usize,
    background: [f32; 3],
) -> (Composite, usize) {
    let step = (t_far - t_near).max(0.0) / n.max(1) as f32;
    let t: Vec<f32> = (0..n)
        .map(|i| t_near + (i as f32 + 0.5) * step)
        .filter(|&t| grid.occupied(ray.at(t)))
        .collect();
    let mut a = vec![0.0; t.len()];
    let mut c = vec![[0.0; 3]; t.len()];
    field.alpha_and_color(ray, &t, &mut a, &mut c);
    (composite(&t, &a, &c, background), t.len())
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
