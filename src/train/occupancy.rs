//! The occupancy grid image supervision learns from its own density (Instant-NGP's scheme): an
//! exponential moving average of the density at one jittered point per cell, thresholded.

use burn::tensor::Device;

use crate::field::{points_tensor, to_vec, Field};
use crate::render::OccupancyGrid;
use crate::rng::Stream;
use crate::train::config::TrainConfig;

/// Updates the learned occupancy grid from the model's density at one jittered point per cell
/// (EMA with `decay`, Instant-NGP's max-of-decayed rule).
pub(crate) fn update_learned_occupancy(
    model: &impl Field,
    density: &mut [f32],
    grid: &mut OccupancyGrid,
    config: &TrainConfig,
    step: u64,
    step_length: f32,
    device: &Device,
) {
    let r = grid.resolution;
    let cell = 2.0 * grid.bound / r as f32;
    let s = Stream::new(config.seed, 0x6f63_63, step, 0);
    let mut values = Vec::with_capacity(density.len());
    const CHUNK: usize = 1 << 17;
    let mut start = 0;
    while start < density.len() {
        let end = (start + CHUNK).min(density.len());
        let pts: Vec<[f32; 3]> = (start..end)
            .map(|i| {
                let (x, y, z) = (i % r, (i / r) % r, i / (r * r));
                let c = grid.cell_center(x, y, z);
                [0, 1, 2].map(|d| c[d] + (s.uniform((3 * i + d) as u64) - 0.5) * cell)
            })
            .collect();
        let sigma = model.sigma(points_tensor(&pts, device));
        values.extend(to_vec(sigma));
        start = end;
    }
    let o = config.occupancy;
    for (d, v) in density.iter_mut().zip(values) {
        *d = (*d * o.decay).max(v);
    }
    // Instant-NGP's rule: the threshold is the configured one or the grid's mean, whichever is
    // lower, so a young model whose density is still small everywhere does not empty the grid.
    let alpha = |d: f32| 1.0 - (-d * step_length).exp();
    let mean = density.iter().map(|&d| alpha(d) as f64).sum::<f64>() / density.len() as f64;
    let threshold = o.threshold.min(mean as f32);
    let cells: Vec<bool> = density.iter().map(|&d| alpha(d) > threshold).collect();
    *grid = OccupancyGrid::from_cells(r, grid.bound, cells).expect("same size");
}
