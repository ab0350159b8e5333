//! Which cells of the render cube can hold anything: the grid renderers skip samples in empty
//! cells with (the mesh's, built from its hits, or one learned from a model's density).

use crate::geom::Ray;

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

    /// A `resolution`³ grid with every cell occupied: sampling across the whole cube.
    pub fn everywhere(resolution: usize, bound: f32) -> OccupancyGrid {
        OccupancyGrid::from_cells(resolution, bound, vec![true; resolution.pow(3)]).expect("a positive size and bound")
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
