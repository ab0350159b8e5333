//! Sizing the model to the scene (`model: "auto"`), and the occupancy grid the mesh gives:
//! every first hit of the training rays, dilated by the shell's half-thickness.

use crate::dataset::Scene;
use crate::field::ngp::NgpConfig;
use crate::geom::Vec3;
use crate::render::OccupancyGrid;
use crate::train::config::{ModelSize, TrainConfig};
use crate::train::fit::TrainError;
use crate::train::stream::RayStream;

/// The model size `auto` picks (REFERENCE §6 keeps 16 levels × 2 features and base 16):
/// - finest resolution: the cube's side over the smallest pixel footprint on the object (the
///   nearest camera's distance to the cube, over fx), rounded up to a power of two, so the finest
///   level is as fine as one pixel and no finer;
/// - table: the number of finest-level vertices near the surface, estimated from the occupied
///   cells that hold a hit at a coarse resolution (surface area scales with the square of the
///   resolution),
///   rounded up to a power of two in [2^14, 2^19].
pub fn auto_size(scene: &Scene, surface: &SurfaceCells) -> (f64, u32) {
    let k = scene.intrinsics();
    let nearest = scene
        .poses
        .iter()
        .map(|p| {
            let c = p.world_from_camera.w_axis.truncate();
            // Distance from the camera to the cube's surface (at least a tenth of the bound).
            let d = (c.abs() - glam::DVec3::splat(scene.bound as f64))
                .max(glam::DVec3::ZERO)
                .length();
            d.max(0.1 * scene.bound as f64)
        })
        .fold(f64::INFINITY, f64::min);
    let footprint = nearest / k.fx.max(k.fy);
    let finest = (2.0 * scene.bound as f64 / footprint).clamp(32.0, 4096.0);
    let finest = finest.log2().ceil().exp2();
    let occupied = surface.cells as f64;
    let ratio = finest / surface.resolution as f64;
    let surface_vertices = occupied * ratio * ratio;
    let log2 = surface_vertices.max(1.0).log2().ceil().clamp(14.0, 19.0) as u32;
    (finest, log2)
}

/// How many cells of a `resolution`³ grid over the cube hold a training ray's first hit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfaceCells {
    pub resolution: usize,
    pub cells: usize,
}

/// The model configuration a training configuration resolves to.
pub fn model_config(config: &TrainConfig, scene: &Scene, surface: &SurfaceCells) -> NgpConfig {
    let (finest, log2) = match config.model {
        ModelSize::Default => (2048.0, 19),
        ModelSize::Auto => auto_size(scene, surface),
        ModelSize::Explicit {
            finest_resolution,
            log2_table,
        } => (finest_resolution, log2_table),
    };
    let mut m = NgpConfig::ngp(finest, log2, scene.bound);
    m.encoding = config.encoding;
    m.max_log_density = config.max_log_density;
    m
}

/// The occupancy grid the mesh gives: every first hit of the training views' rays, dilated by
/// the shell's half-thickness (one pass over the shards).
pub fn mesh_occupancy(
    scene: &Scene,
    train_views: &[usize],
    resolution: usize,
    margin: f32,
) -> Result<(OccupancyGrid, SurfaceCells), TrainError> {
    let stream = RayStream::open(&scene.dir, 65_536, 1, 0)?.with_views(scene.view_mask(train_views));
    let k = stream.max_hits;
    let mut grid = OccupancyGrid::empty(resolution, scene.bound);
    let mut surface = OccupancyGrid::empty(resolution, scene.bound);
    stream.for_each_batch(0, 65_536, |b| {
        for i in 0..b.len() {
            let t = b.hit_t[i * k];
            if t.is_finite() {
                let o = Vec3::from_array(b.origins[i]);
                let d = Vec3::from_array(b.dirs[i]);
                grid.mark(o + d * t, margin);
                surface.set(o + d * t);
            }
        }
    })?;
    let cells = surface.cells().iter().filter(|c| **c).count();
    Ok((grid, SurfaceCells { resolution, cells }))
}
