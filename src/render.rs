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

    /// Marks the one cell that holds `p` (nothing when `p` is outside).
    pub fn set(&mut self, p: crate::geom::Vec3) {
        if let Some([x, y, z]) = self.cell(p) {
            self.cells[(z * self.resolution + y) * self.resolution + x] = true;
        }
    }

    pub fn occupied(&self, p: crate::geom::Vec3) -> bool {
        match self.cell(p) {
            Some([x, y, z]) => self.cells[(z * self.resolution + y) * self.resolution + x],
            None => false,
        }
    }

    /// The parts of [t_near, t_far] along `ray` that the grid marks occupied, as ascending,
    /// disjoint runs [start, end) written to `out` (cleared first). The ray is looked up at the
    /// centres of bins a quarter of a cell long (finer than the evaluation's 800 samples over
    /// the cube's diagonal in a 128³ grid), and an occupied bin counts whole.
    pub fn occupied_runs(&self, ray: &Ray, t_near: f32, t_far: f32, out: &mut Vec<(f32, f32)>) {
        out.clear();
        let span = t_far - t_near;
        if !(span > 0.0) {
            return;
        }
        let cell = 2.0 * self.bound / self.resolution as f32;
        let bins = (span / (0.25 * cell)).ceil().max(1.0) as usize;
        let width = span / bins as f32;
        let mut open: Option<f32> = None;
        for j in 0..bins {
            let t0 = t_near + j as f32 * width;
            let occupied = self.occupied(ray.at(t0 + 0.5 * width));
            match (occupied, open) {
                (true, None) => open = Some(t0),
                (false, Some(start)) => {
                    out.push((start, t0));
                    open = None;
                }
                _ => {}
            }
        }
        if let Some(start) = open {
            out.push((start, t_far));
        }
    }

    pub fn fraction_occupied(&self) -> f64 {
        self.cells.iter().filter(|&&c| c).count() as f64 / self.cells.len() as f64
    }

    /// The cells, x fastest, then y, then z.
    pub fn cells(&self) -> &[bool] {
        &self.cells
    }

    /// A grid from its cells (x fastest); `None` when the count is not resolution³.
    pub fn from_cells(resolution: usize, bound: f32, cells: Vec<bool>) -> Option<OccupancyGrid> {
        (resolution > 0 && bound > 0.0 && cells.len() == resolution.pow(3)).then_some(OccupancyGrid {
            resolution,
            bound,
            cells,
        })
    }

    /// Centre of cell (x, y, z) in world units.
    pub fn cell_center(&self, x: usize, y: usize, z: usize) -> [f32; 3] {
        let size = 2.0 * self.bound / self.resolution as f32;
        [x, y, z].map(|i| -self.bound + (i as f32 + 0.5) * size)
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
