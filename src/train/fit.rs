//! Fitting one Instant-NGP model to one baked scene, from the mesh (Mesh2NeRF) or from images.
//!
//! - Rays stream out of the scene's shards (bounded memory, shuffled across views) on a reader
//!   thread; held-out views never reach training.
//! - Mesh supervision draws fresh samples every step with the same `supervision` code that
//!   baked the shards (stratified + shell samples, ground-truth alpha from `hit_t`), by default
//!   only in the cells the mesh's occupancy grid marks (the only ones evaluation looks at), and
//!   minimises L_alpha + w_color·L_color + w_integral·L_integral (REFERENCE §2).
//! - Image supervision minimises the photometric error of each pixel's colour (optionally plus
//!   a depth term), with samples placed in the space an occupancy grid learned from the
//!   model's own density marks occupied (Instant-NGP's scheme).
//! - Checkpoints (burn records, optimiser state, the resolved configuration and the occupancy
//!   grid) are written atomically every N steps and at the end; a resumed run continues the
//!   same run. A non-finite or diverging loss stops the run and keeps the last good checkpoint.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::store::ModuleRecord;
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::bake::outputs::read_depth_exr;
use crate::bake::SceneRecord;
use crate::camera::{CameraList, Intrinsics, PixelRays};
use crate::eval::metrics::{psnr, ssim, Image, SsimSettings};
use crate::field::ngp::{points_tensor, sh4, to_vec, Ngp, NgpConfig, SH_COEFFS};
use crate::geom::{Aabb, Ray, Vec3};
use crate::render::{render_rays, BatchField, Composite, OccupancyGrid, UniformSampling};
use crate::rng::{mix64, name_hash, Stream};
use crate::supervision::{alpha, draw_samples, draw_shell, Schedule};
use crate::train::config::{AlphaInterval, MissSamples, ModelSize, SampleSpace, Supervision, TrainConfig};
use crate::train::losses::LossWeights;
use crate::train::schedule::OneCycle;
use crate::train::stream::{RayBatch, RayStream};

pub const CHECKPOINT_FORMAT: &str = "mesh2nerf-checkpoint/1";

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{path}: {message}")]
    Input { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error(
        "training diverged at step {step}: loss {loss} ({why}); the last good checkpoint is {}",
        checkpoint.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "none (no checkpoint was written yet)".into())
    )]
    Diverged {
        step: u64,
        loss: f32,
        why: String,
        checkpoint: Option<PathBuf>,
    },
}

fn input(path: &Path, message: impl Into<String>) -> TrainError {
    TrainError::Input {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Progress reports; the CLI draws them.
pub trait TrainProgress {
    fn start(&self, _first_step: u64, _steps: u64) {}
    fn step(&self, _step: u64, _loss: &StepLoss) {}
    fn eval(&self, _step: u64, _eval: &EvalResult) {}
}

pub struct NoTrainProgress;
impl TrainProgress for NoTrainProgress {}

/// The loss terms of one step (batch means).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepLoss {
    pub total: f32,
    /// Mesh: L_alpha; image: 0.
    pub alpha: f32,
    /// Mesh: L_color; image: the photometric MSE.
    pub color: f32,
    /// Mesh: L_integral; image: the depth term.
    pub integral: f32,
    pub lr: f64,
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
struct GeometryTally {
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

/// One point of the training curve.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HistoryPoint {
    pub step: u64,
    /// Training wall time so far (evaluation and checkpoints excluded).
    pub train_seconds: f64,
    pub loss: StepLoss,
    pub eval: Option<EvalResult>,
}

/// What a checkpoint records besides the tensors.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointState {
    pub format: String,
    pub scene_dir: PathBuf,
    pub scene: String,
    pub config: TrainConfig,
    pub model: NgpConfig,
    pub model_bytes: usize,
    /// Views trained on and held out.
    pub train_views: Vec<usize>,
    pub test_views: Vec<usize>,
    pub background: [f32; 3],
    pub step: u64,
    pub train_seconds: f64,
    /// Mean loss of the first steps (the divergence test's reference).
    pub reference_loss: Option<f32>,
    pub history: Vec<HistoryPoint>,
    pub occupancy_resolution: usize,
    pub occupancy_bound: f32,
}

/// A baked scene as training sees it.
pub struct Scene {
    pub dir: PathBuf,
    pub record: SceneRecord,
    pub cameras: CameraList,
    pub background: [f32; 3],
    pub bound: f32,
}

impl Scene {
    pub fn open(dir: &Path) -> Result<Scene, TrainError> {
        let path = dir.join("scene.json");
        let text = crate::fsio::read_text(&path, crate::fsio::MAX_JSON_BYTES).map_err(io(&path))?;
        let record: SceneRecord =
            serde_json::from_str(&text).map_err(|e| input(&path, format!("not a baked scene record: {e}")))?;
        let cam_path = dir.join("cameras.json");
        let text = crate::fsio::read_text(&cam_path, crate::fsio::MAX_JSON_BYTES).map_err(io(&cam_path))?;
        let cameras: CameraList =
            serde_json::from_str(&text).map_err(|e| input(&cam_path, format!("not a camera list: {e}")))?;
        cameras.poses().map_err(|e| input(&cam_path, e))?;
        if cameras.cam2world_opencv.len() != record.counts.views {
            return Err(input(
                &cam_path,
                format!(
                    "{} cameras but scene.json records {} views",
                    cameras.cam2world_opencv.len(),
                    record.counts.views
                ),
            ));
        }
        let background = record.config.background;
        let bound = record.config.bound;
        Ok(Scene {
            dir: dir.to_path_buf(),
            record,
            cameras,
            background,
            bound,
        })
    }

    pub fn n_views(&self) -> usize {
        self.record.counts.views
    }

    /// Checks every shard against the checksum its record holds, once before training: the
    /// stream reads rows chunk by chunk, and a flipped bit inside a chunk would otherwise train
    /// the model on wrong hits.
    pub fn verify_shards(&self) -> Result<(), TrainError> {
        for s in &self.record.shards {
            let path = SceneRecord::file_in(&self.dir, &s.file).map_err(|e| input(&self.dir, e))?;
            crate::shard::verify_file(&path, &s.expected(self.record.counts.max_hits))
                .map_err(|e| input(&self.dir, e.to_string()))?;
        }
        Ok(())
    }

    /// (train, test) views: every `test_every`-th view from `test_every / 2` is held out; of the
    /// rest, `train_views` evenly spread ones (all when `None`).
    pub fn split(&self, test_every: usize, train_views: Option<usize>) -> (Vec<usize>, Vec<usize>) {
        let n = self.n_views();
        let test: Vec<usize> = (0..n)
            .filter(|v| v % test_every == test_every / 2 % test_every)
            .collect();
        let rest: Vec<usize> = (0..n).filter(|v| !test.contains(v)).collect();
        let train = match train_views {
            Some(k) if k < rest.len() => (0..k).map(|i| rest[i * rest.len() / k.max(1)]).collect(),
            _ => rest,
        };
        (train, test)
    }

    fn view_mask(&self, views: &[usize]) -> Vec<bool> {
        let mut m = vec![false; self.n_views()];
        for &v in views {
            m[v] = true;
        }
        m
    }

    /// The baked colour image of `view` (16-bit PNG, linear values in [0, 1]).
    pub fn image(&self, view: usize) -> Result<Image, TrainError> {
        let path = self.dir.join(format!("color_{view:03}.png"));
        let bytes = crate::fsio::read_regular(&path, crate::fsio::MAX_IMAGE_FILE_BYTES).map_err(io(&path))?;
        let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
            .map_err(|e| input(&path, format!("cannot read the ground-truth image: {e}")))?
            .to_rgb32f();
        let (w, h) = img.dimensions();
        Ok(Image::new(
            w as usize,
            h as usize,
            3,
            img.into_raw().into_iter().map(|v| v as f64).collect(),
        ))
    }
}

/// The model size `auto` picks (REFERENCE §6 keeps 16 levels × 2 features and base 16):
/// - finest resolution: the cube's side over the smallest pixel footprint on the object (the
///   nearest camera's distance to the cube, over fx), rounded up to a power of two, so the finest
///   level is as fine as one pixel and no finer;
/// - table: the number of finest-level vertices near the surface, estimated from the occupied
///   cells that hold a hit at a coarse resolution (surface area scales with the square of the
///   resolution),
///   rounded up to a power of two in [2^14, 2^19].
pub fn auto_size(scene: &Scene, surface: &SurfaceCells) -> (f64, u32) {
    let k = scene.cameras.intrinsics();
    let nearest = scene
        .cameras
        .poses()
        .expect("checked when opened")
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
    let stream = RayStream::open(&scene.dir, 65_536, 1, 0)
        .map_err(|e| input(&scene.dir, e.to_string()))?
        .with_views(scene.view_mask(train_views));
    let k = stream.max_hits;
    let mut grid = OccupancyGrid::empty(resolution, scene.bound);
    let mut surface = OccupancyGrid::empty(resolution, scene.bound);
    stream
        .for_each_batch(0, 65_536, |b| {
            for i in 0..b.len() {
                let t = b.hit_t[i * k];
                if t.is_finite() {
                    let o = Vec3::from_array(b.origins[i]);
                    let d = Vec3::from_array(b.dirs[i]);
                    grid.mark(o + d * t, margin);
                    surface.set(o + d * t);
                }
            }
        })
        .map_err(|e| input(&scene.dir, e.to_string()))?;
    let cells = surface.cells().iter().filter(|c| **c).count();
    Ok((grid, SurfaceCells { resolution, cells }))
}

/// Tensors of one step's samples, [B, S] layout.
struct StepInputs {
    b: usize,
    s: usize,
    points: Vec<[f32; 3]>,
    sh: Vec<f32>,
    /// The interval that turns a sample's density into its α (the spacing, or the inference step).
    delta: Vec<f32>,
    /// The spacing to the next sample: the quadrature interval of the ray's composite.
    delta_quad: Vec<f32>,
    /// Sample distances (image supervision's depth term).
    t: Vec<f32>,
    /// Mesh: ground-truth alpha per sample.
    gt_alpha: Vec<f32>,
    /// [B, 3]: mesh: the first hit's colour; image: the pixel's colour.
    gt_rgb: Vec<f32>,
    /// [B, 3] mesh: the ground-truth ray colour Σ T α c (no background).
    gt_ray: Vec<f32>,
    /// [B] mesh: the ground-truth ray's opacity (1 when it hits, else 0).
    gt_opacity: Vec<f32>,
    /// [B] image: the depth target and whether the ray has one.
    depth: Vec<f32>,
    depth_mask: Vec<f32>,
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

fn ray_of(b: &RayBatch, i: usize) -> Ray {
    Ray {
        origin: Vec3::from_array(b.origins[i]),
        dir: Vec3::from_array(b.dirs[i]),
    }
}

/// The α = 0 band in front of a hit ray's shell (`TrainConfig::n_front`).
#[derive(Clone, Copy, Debug)]
struct FrontBand {
    n: u32,
    width: f32,
}

/// How mesh supervision draws a step's samples.
#[derive(Clone, Copy)]
struct MeshSampling<'a> {
    sched: Schedule,
    front: FrontBand,
    /// α's interval: the inference step over this many samples per chord (`None`: the spacing).
    interval: Option<usize>,
    /// `MissSamples::NearSurface`: a miss's second group goes where this grid marks occupied.
    near_surface: Option<&'a OccupancyGrid>,
    /// `SampleSpace::Occupied`: every group but a hit's shell goes where this grid marks
    /// occupied, and the quadrature counts only occupied space.
    occupied: Option<&'a OccupancyGrid>,
}

/// Mesh supervision: the supervision schedule's fresh samples and their ground truth.
fn mesh_inputs(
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
fn crosses_occupied(grid: &OccupancyGrid, o: &[f32; 3], d: &[f32; 3], cube: &Aabb) -> bool {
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
fn image_inputs(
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

fn tensor2(v: Vec<f32>, shape: [usize; 2], device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// Compositing weights of [B, S] densities over [B, S] intervals: (α, w = T·α, T after the last).
/// T_i = exp(−Σ_{j<i} σ_j δ_j) exactly, with no log of 1 − α.
fn weights(sigma: Tensor<2>, delta: Tensor<2>) -> (Tensor<2>, Tensor<2>, Tensor<2>) {
    let sd = sigma * delta;
    let cum = sd.clone().cumsum(1);
    let [b, s] = cum.dims();
    let alpha = -(sd.clone().neg().exp()) + 1.0;
    let t_before = (-(cum.clone() - sd)).exp();
    let t_after = (-cum.narrow(1, s - 1, 1)).exp().reshape([b, 1]);
    (alpha.clone(), t_before * alpha, t_after)
}

/// Mesh2NeRF's loss (REFERENCE §2) on [B, S] predicted alphas and [B, S, 3] colours, with their
/// composited [B, 3] ray colours, against the ground truth; the per-ray sums are averaged over
/// the batch as `losses::batch_mean` does. Returns (total, [total, L_alpha, L_color, L_integral]).
pub fn mesh_loss(
    alpha: Tensor<2>,
    rgb: Tensor<3>,
    ray_rgb: Tensor<2>,
    gt_alpha: Tensor<2>,
    gt_rgb: Tensor<2>,
    gt_ray: Tensor<2>,
    w: LossWeights,
) -> (Tensor<1>, Tensor<1>) {
    let inv_b = 1.0 / alpha.dims()[0] as f32;
    let l_alpha = (alpha - gt_alpha.clone()).powi_scalar(2).sum() * inv_b;
    let diff: Tensor<3> = rgb - gt_rgb.unsqueeze_dim::<3>(1);
    let l_color = (diff.powi_scalar(2) * gt_alpha.unsqueeze_dim::<3>(2)).sum() * inv_b;
    let l_int = (ray_rgb - gt_ray).powi_scalar(2).sum() * inv_b;
    let total = l_alpha.clone() * w.w_alpha + l_color.clone() * w.w_color + l_int.clone() * w.w_integral;
    let terms = Tensor::cat(vec![total.clone(), l_alpha, l_color, l_int], 0);
    (total, terms)
}

/// The loss of one step and its terms (a [4] tensor of the scalars, read once).
fn step_loss(
    model: &Ngp,
    inp: StepInputs,
    config: &TrainConfig,
    background: [f32; 3],
    device: &Device,
) -> (Tensor<1>, Tensor<1>) {
    let (b, s) = (inp.b, inp.s);
    let points = points_tensor(&inp.points, device);
    let sh = tensor2(inp.sh, [b * s, SH_COEFFS], device);
    let out = model.forward(points, sh);
    let sigma = out.sigma.reshape([b, s]);
    let rgb: Tensor<3> = out.rgb.reshape([b, s, 3]);
    let delta = tensor2(inp.delta, [b, s], device);
    let (alpha, w, t_after) = weights(sigma.clone(), delta);
    // A ray's colour from its compositing weights [B, S] (computed only where a loss uses it).
    let composite = |w: Tensor<2>| -> Tensor<2> { (w.unsqueeze_dim::<3>(2) * rgb.clone()).sum_dim(1).reshape([b, 3]) };
    let gt_rgb = tensor2(inp.gt_rgb, [b, 3], device);
    let inv_b = 1.0 / b as f32;
    match config.supervision {
        Supervision::Mesh => {
            let gt_alpha = tensor2(inp.gt_alpha, [b, s], device);
            let mut gt_ray = tensor2(inp.gt_ray, [b, 3], device);
            // The ray's composite for L_integral: with the samples' own spacing as quadrature
            // intervals (what the continuous ray integral is), or with α's intervals.
            let (mut ray_rgb, t_after) = if config.integral_quadrature {
                let (_, wq, tq) = weights(sigma, tensor2(inp.delta_quad, [b, s], device));
                (composite(wq), tq)
            } else {
                (composite(w), t_after)
            };
            if config.integral_opacity {
                // The ray's opacity as a fourth channel of L_integral: a miss that renders an
                // opaque black halo costs as much as one that renders a wrong colour.
                ray_rgb = Tensor::cat(vec![ray_rgb, -t_after + 1.0], 1);
                gt_ray = Tensor::cat(vec![gt_ray, tensor2(inp.gt_opacity, [b, 1], device)], 1);
            }
            mesh_loss(alpha, rgb, ray_rgb, gt_alpha, gt_rgb, gt_ray, config.weights)
        }
        Supervision::Image => {
            let bg = Tensor::<2>::from_data(TensorData::new(background.to_vec(), [1, 3]), device);
            let pred = composite(w.clone()) + t_after * bg;
            let l_color = (pred - gt_rgb).powi_scalar(2).sum() * (inv_b / 3.0);
            let mut total = l_color.clone();
            let mut l_depth = Tensor::<1>::zeros([1], device);
            if config.depth_weight > 0.0 {
                let t = tensor2(inp.t, [b, s], device);
                let depth = (w * t).sum_dim(1);
                let target = tensor2(inp.depth, [b, 1], device);
                let mask = tensor2(inp.depth_mask, [b, 1], device);
                l_depth = ((depth - target).powi_scalar(2) * mask).sum() * inv_b;
                total = total + l_depth.clone() * config.depth_weight;
            }
            let zero = Tensor::<1>::zeros([1], device);
            let terms = Tensor::cat(vec![total.clone(), zero, l_color, l_depth], 0);
            (total, terms)
        }
    }
}

/// The model as a batched field for rendering (inference: no autodiff).
pub struct NgpField<'a> {
    pub model: &'a Ngp,
    pub device: Device,
}

impl BatchField for NgpField<'_> {
    fn density_and_color(&self, points: &[[f32; 3]], dirs: &[[f32; 3]]) -> (Vec<f32>, Vec<[f32; 3]>) {
        let sh: Vec<f32> = dirs.iter().flat_map(|d| sh4(*d)).collect();
        let out = self.model.forward(
            points_tensor(points, &self.device),
            tensor2(sh, [dirs.len(), SH_COEFFS], &self.device),
        );
        let rgb = to_vec(out.rgb);
        (
            to_vec(out.sigma),
            rgb.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        )
    }
}

/// Renders view `pose` at intrinsics `k`: RGB floats (row-major) and samples evaluated.
pub fn render_view(
    field: &dyn BatchField,
    grid: Option<&OccupancyGrid>,
    k: &Intrinsics,
    pose: &crate::geom::Pose,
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
    pose: &crate::geom::Pose,
    sampling: &UniformSampling,
) -> (Vec<Composite>, usize) {
    let px = PixelRays::new(k, pose);
    let rays: Vec<Ray> = (0..k.height)
        .flat_map(|y| (0..k.width).map(move |x| (x, y)))
        .map(|(x, y)| px.ray(x, y))
        .collect();
    render_rays(field, grid, &rays, sampling)
}

/// PSNR and both SSIMs of the model's renders of `views` against the baked images.
pub fn evaluate(
    model: &Ngp,
    grid: &OccupancyGrid,
    scene: &Scene,
    views: &[usize],
    n_samples: usize,
) -> Result<EvalResult, TrainError> {
    let start = Instant::now();
    let device = model.table.val().device();
    let field = NgpField { model, device };
    let k = scene.cameras.intrinsics();
    let poses = scene.cameras.poses().map_err(|e| input(&scene.dir, e))?;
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
        .all(|v| scene.dir.join(format!("depth_{v:03}.exr")).is_file())
        .then(GeometryTally::default);
    for &v in views {
        let gt = scene.image(v)?;
        let (comps, n) = render_view_composites(&field, Some(grid), &k, &poses[v], &sampling);
        let rgb: Vec<f32> = comps.iter().flat_map(|c| c.color).collect();
        evaluated += n;
        if let Some(tally) = geometry.as_mut() {
            let path = scene.dir.join(format!("depth_{v:03}.exr"));
            let (w, h, depth) = read_depth_exr(&path).map_err(|e| input(&path, e))?;
            if (w, h) != (k.width, k.height) {
                return Err(input(&path, format!("the depth map is not {}x{}", k.width, k.height)));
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
            return Err(input(
                &scene.dir,
                format!("view {v}: the image is not {}x{}", k.width, k.height),
            ));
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

/// Where the checkpoints of a run live.
pub fn checkpoint_dir(out: &Path) -> PathBuf {
    out.join("checkpoints")
}

/// The latest complete checkpoint of a run folder (or the folder itself when it is one).
pub fn latest_checkpoint(out: &Path) -> Option<PathBuf> {
    if out.join("state.json").is_file() {
        return Some(out.to_path_buf());
    }
    let name = crate::fsio::read_text(&checkpoint_dir(out).join("latest"), 4096).ok()?;
    let p = checkpoint_dir(out).join(name.trim());
    p.join("state.json").is_file().then_some(p)
}

/// A loaded checkpoint: the model on `device`, its occupancy grid and its state.
pub struct Checkpoint {
    pub dir: PathBuf,
    pub state: CheckpointState,
    pub model: Ngp,
    pub occupancy: OccupancyGrid,
}

impl Checkpoint {
    /// Refuses a scene other than the one this checkpoint was trained on: resuming on it, or
    /// evaluating against its images, would mean nothing.
    pub fn check_scene(&self, scene: &Scene) -> Result<(), TrainError> {
        if self.state.scene == scene.record.scene {
            return Ok(());
        }
        Err(input(
            &self.dir,
            format!(
                "the checkpoint is of scene {}, and {} holds scene {}",
                self.state.scene,
                scene.dir.display(),
                scene.record.scene
            ),
        ))
    }
}

pub fn load_checkpoint(path: &Path, device: &Device) -> Result<Checkpoint, TrainError> {
    let dir = latest_checkpoint(path)
        .ok_or_else(|| input(path, "no checkpoint here (no state.json, no checkpoints/latest)"))?;
    let sp = dir.join("state.json");
    let text = crate::fsio::read_text(&sp, crate::fsio::MAX_JSON_BYTES).map_err(io(&sp))?;
    let state = parse_checkpoint_state(&text).map_err(|e| input(&sp, format!("not a checkpoint state: {e}")))?;
    if state.format != CHECKPOINT_FORMAT {
        return Err(input(
            &sp,
            format!("format {} is not {CHECKPOINT_FORMAT}", state.format),
        ));
    }
    let mp = dir.join("model.bpk");
    // burn opens the file itself: make sure it is a regular file first (a FIFO blocks forever).
    crate::fsio::open_regular(&mp).map_err(io(&mp))?;
    let record = ModuleRecord::load(&mp).map_err(|e| input(&mp, format!("cannot read the model record: {e}")))?;
    let model = Ngp::new(state.model.clone(), 0, device).load_record(record);
    let op = dir.join("occupancy.bin");
    let bytes = crate::fsio::read_regular(&op, crate::fsio::MAX_MESH_BYTES).map_err(io(&op))?;
    let occupancy = OccupancyGrid::from_cells(
        state.occupancy_resolution,
        state.occupancy_bound,
        bytes.iter().map(|&b| b != 0).collect(),
    )
    .ok_or_else(|| input(&op, "the occupancy grid has the wrong number of cells"))?;
    Ok(Checkpoint {
        dir,
        state,
        model,
        occupancy,
    })
}

/// The options a checkpoint's configuration may lack because it was written before they
/// existed, with the value that such a run trained with (the paper's form of the losses). Missing
/// fields otherwise take today's defaults, which would switch an old run's losses on resume.
fn options_added_later() -> [(&'static str, serde_json::Value); 4] {
    [
        ("n_front", serde_json::json!(0)),
        ("integral_quadrature", serde_json::json!(false)),
        ("integral_opacity", serde_json::json!(false)),
        ("sample_space", serde_json::json!("cube")),
    ]
}

/// Reads a checkpoint's `state.json`, filling [`options_added_later`] where its configuration
/// has no such field.
fn parse_checkpoint_state(text: &str) -> Result<CheckpointState, serde_json::Error> {
    let mut v: serde_json::Value = serde_json::from_str(text)?;
    if let Some(config) = v.get_mut("config").and_then(|c| c.as_object_mut()) {
        for (key, old) in options_added_later() {
            config.entry(key).or_insert(old);
        }
    }
    serde_json::from_value(v)
}

fn save_checkpoint(
    out: &Path,
    state: &CheckpointState,
    model: &Ngp,
    optim: &ModuleOptimizer,
    occupancy: &OccupancyGrid,
) -> Result<PathBuf, TrainError> {
    let root = checkpoint_dir(out);
    std::fs::create_dir_all(&root).map_err(io(&root))?;
    let name = format!("step_{:08}", state.step);
    let tmp = root.join(format!(".{name}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let mp = tmp.join("model.bpk");
    model
        .clone()
        .into_record()
        .save(&mp)
        .map_err(|e| input(&mp, format!("cannot write the model record: {e}")))?;
    let op = tmp.join("optim.bpk");
    optim
        .save(&op)
        .map_err(|e| input(&op, format!("cannot write the optimiser state: {e}")))?;
    let gp = tmp.join("occupancy.bin");
    let cells: Vec<u8> = occupancy.cells().iter().map(|&c| c as u8).collect();
    crate::shard::write_atomic(&gp, &cells).map_err(io(&gp))?;
    let sp = tmp.join("state.json");
    let json = serde_json::to_vec_pretty(state).expect("state serialises");
    crate::shard::write_atomic(&sp, &json).map_err(io(&sp))?;
    let dest = root.join(&name);
    let _ = std::fs::remove_dir_all(&dest);
    std::fs::rename(&tmp, &dest).map_err(io(&dest))?;
    let lp = root.join("latest");
    let previous = crate::fsio::read_text(&lp, 4096).ok();
    crate::shard::write_atomic(&lp, name.as_bytes()).map_err(io(&lp))?;
    // Keep the newest two.
    if let Some(prev) = previous {
        let prev = prev.trim().to_string();
        if prev != name {
            let mut all: Vec<String> = std::fs::read_dir(&root)
                .map_err(io(&root))?
                .filter_map(|e| e.ok()?.file_name().into_string().ok())
                .filter(|n| n.starts_with("step_") && *n != name && *n != prev)
                .collect();
            all.sort();
            for old in all {
                let _ = std::fs::remove_dir_all(root.join(old));
            }
        }
    }
    Ok(dest)
}

fn finite_params(model: &Ngp) -> bool {
    let mut ok = model.table.val().sum().into_scalar::<f32>().is_finite();
    for l in model.density.iter().chain(&model.color) {
        ok &= l.weight.val().sum().into_scalar::<f32>().is_finite();
    }
    ok
}

/// Updates the learned occupancy grid from the model's density at one jittered point per cell
/// (EMA with `decay`, Instant-NGP's max-of-decayed rule).
fn update_learned_occupancy(
    model: &Ngp,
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
        let (sigma, _) = model.density(points_tensor(&pts, device));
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

/// What a finished fit reports.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FitReport {
    pub scene: String,
    pub supervision: Supervision,
    pub steps: u64,
    pub train_seconds: f64,
    pub model: NgpConfig,
    pub model_bytes: usize,
    pub final_loss: StepLoss,
    pub eval: EvalResult,
    pub checkpoint: PathBuf,
    pub history: Vec<HistoryPoint>,
}

/// What [`fit`] does with a run already in its output folder (one with a checkpoint).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExistingRun {
    /// Stop with an error that names it: a fresh run would mix its checkpoints with the old
    /// run's, and a forgotten `--resume` would start over.
    Refuse,
    /// Continue it from its latest checkpoint, with its own options (others are refused).
    Resume,
    /// Delete its checkpoints and report, then start afresh.
    Replace,
}

/// Fits a model to the baked scene in `scene_dir`, writing checkpoints under `out`; `existing`
/// says what happens to a run already there.
pub fn fit(
    scene_dir: &Path,
    out: &Path,
    config: &TrainConfig,
    existing: ExistingRun,
    progress: &dyn TrainProgress,
) -> Result<FitReport, TrainError> {
    let device = Device::flex().autodiff();
    let scene = Scene::open(scene_dir)?;
    let previous = latest_checkpoint(out);
    if let (ExistingRun::Refuse, Some(p)) = (existing, &previous) {
        return Err(input(
            out,
            format!(
                "already holds a run (latest checkpoint {}); --resume continues it, --force replaces it",
                p.display()
            ),
        ));
    }
    // Before anything is replaced, the scene and the options of a fresh start are checked: a
    // corrupt shard or a typo must not cost the run that is there.
    scene.verify_shards()?;
    if existing != ExistingRun::Resume || previous.is_none() {
        config
            .validate()
            .map_err(|e| input(out, format!("training configuration: {e}")))?;
    }
    let resumed = match (existing, previous) {
        (ExistingRun::Resume, p) => p,
        (ExistingRun::Replace, Some(_)) => {
            let ck = checkpoint_dir(out);
            if ck.exists() {
                std::fs::remove_dir_all(&ck).map_err(io(&ck))?;
            }
            let report = out.join("report.json");
            if report.exists() {
                std::fs::remove_file(&report).map_err(io(&report))?;
            }
            None
        }
        (ExistingRun::Refuse, _) | (_, None) => None,
    };
    std::fs::create_dir_all(out).map_err(io(out))?;
    let (config, mut model, mut optim, mut state, mut occupancy) = match resumed {
        Some(dir) => {
            let ck = load_checkpoint(&dir, &device)?;
            ck.check_scene(&scene)?;
            // Resuming continues the same run; other options would silently be ignored (the
            // run's recorded ones are what its schedule and checkpoints were made with).
            let differences = ck.state.config.differences(config);
            if !differences.is_empty() {
                return Err(input(
                    &dir,
                    format!(
                        "this run was trained with other options ({}); resume it with the options it \
                         was started with, or train into a new --out",
                        differences.join("; ")
                    ),
                ));
            }
            let op = ck.dir.join("optim.bpk");
            crate::fsio::open_regular(&op).map_err(io(&op))?;
            let optim = adam(&ck.state.config)
                .load(&op)
                .map_err(|e| input(&op, format!("cannot read the optimiser state: {e}")))?;
            (ck.state.config.clone(), ck.model, optim, ck.state, ck.occupancy)
        }
        None => {
            let (train_views, test_views) = scene.split(config.test_every, config.train_views);
            if train_views.is_empty() || test_views.is_empty() {
                return Err(input(
                    scene_dir,
                    "the view split leaves no training or no held-out views",
                ));
            }
            let thickness = config.thickness.unwrap_or(scene.record.config.schedule.thickness);
            let (mesh_grid, surface) = mesh_occupancy(&scene, &train_views, 128, 0.5 * thickness)?;
            let model_config = model_config(config, &scene, &surface);
            let occupancy = match config.supervision {
                Supervision::Mesh => mesh_grid,
                Supervision::Image => {
                    let r = config.occupancy.resolution;
                    OccupancyGrid::from_cells(r, scene.bound, vec![true; r * r * r]).expect("sized")
                }
            };
            let model = Ngp::new(model_config.clone(), config.seed, &device);
            let state = CheckpointState {
                format: CHECKPOINT_FORMAT.into(),
                scene_dir: scene_dir.to_path_buf(),
                scene: scene.record.scene.clone(),
                config: config.clone(),
                model_bytes: model_config.n_bytes(),
                model: model_config,
                train_views,
                test_views,
                background: scene.background,
                step: 0,
                train_seconds: 0.0,
                reference_loss: None,
                history: Vec::new(),
                occupancy_resolution: occupancy.resolution,
                occupancy_bound: occupancy.bound,
            };
            (config.clone(), model, adam(config), state, occupancy)
        }
    };
    let thickness = config.thickness.unwrap_or(scene.record.config.schedule.thickness);
    let sched = Schedule {
        n_strat: config.n_strat,
        n_shell: config.n_shell,
        thickness,
        alpha: scene.record.config.schedule.alpha,
    };
    let one_cycle = OneCycle {
        max_lr: config.max_lr,
        total_steps: config.steps,
        pct_start: config.pct_start,
        div_factor: 25.0,
        final_div_factor: 1e4,
    };
    let cube = Aabb::cube(scene.bound);
    let scene_key = name_hash(&scene.record.scene);
    let eval_views: Vec<usize> = match config.eval_views {
        Some(n) => state.test_views.iter().copied().take(n.max(1)).collect(),
        None => state.test_views.clone(),
    };
    // The learned grid's densities (image supervision), rebuilt from zero on resume: the grid
    // itself is restored, and the EMA refills within a few updates.
    let mut learned_density = vec![0.0f32; occupancy.cells().len()];
    let step_length = 2.0 * 3f32.sqrt() * scene.bound / config.image_samples as f32;

    // The reader thread: batches in the order of (epoch, position), the first `state.step`
    // skipped, so a resumed run sees what the uninterrupted one would have.
    let mut stream = RayStream::open(&scene.dir, 4096, 64, config.seed)
        .map_err(|e| input(&scene.dir, e.to_string()))?
        .with_views(scene.view_mask(&state.train_views));
    if config.supervision == Supervision::Mesh && config.sample_space == SampleSpace::Occupied {
        // A miss that crosses no occupied cell renders as background whatever the field does.
        let grid = occupancy.clone();
        stream = stream.with_ray_filter(Box::new(move |o, d, hits| {
            hits.first().is_some_and(|t| t.is_finite()) || crosses_occupied(&grid, o, d, &cube)
        }));
    }
    let k = stream.max_hits;
    let (tx, rx) = mpsc::sync_channel::<Result<RayBatch, String>>(4);
    let skip = state.step;
    let batch_rays = config.batch_rays;
    let reader = std::thread::spawn(move || {
        let mut produced = 0u64;
        for epoch in 0.. {
            let mut closed = false;
            let r = stream.for_each_batch(epoch, batch_rays, |b| {
                if closed || b.len() < batch_rays {
                    return;
                }
                produced += 1;
                if produced <= skip {
                    return;
                }
                closed = tx.send(Ok(b.clone())).is_err();
            });
            if let Err(e) = r {
                let _ = tx.send(Err(e.to_string()));
                return;
            }
            if closed || produced == 0 {
                return;
            }
        }
    });

    let fault_step: Option<u64> = std::env::var("MESH2NERF_FAULT_NAN_AT_STEP")
        .ok()
        .and_then(|v| v.parse().ok());
    progress.start(state.step, config.steps);
    let mut last_ckpt = latest_checkpoint(out).filter(|_| state.step > 0);
    let mut first_losses: Vec<f32> = Vec::new();
    let mut last_loss = StepLoss::default();
    let infer = Device::flex();
    let result = loop {
        if state.step >= config.steps || config.max_seconds.is_some_and(|m| state.train_seconds >= m) {
            break Ok(());
        }
        let batch = match rx.recv() {
            Ok(Ok(b)) => b,
            Ok(Err(e)) => break Err(input(&scene.dir, e)),
            Err(_) => break Err(input(&scene.dir, "the scene has no full batch of training rays")),
        };
        let t0 = Instant::now();
        let step = state.step;
        let seed = mix64(config.seed ^ mix64(step + 1));
        let inputs = match config.supervision {
            Supervision::Mesh => {
                let sampling = MeshSampling {
                    sched,
                    front: FrontBand {
                        n: config.n_front,
                        width: config.front_width,
                    },
                    interval: (config.alpha_interval == AlphaInterval::Inference).then_some(config.eval_samples),
                    near_surface: (config.miss_samples == MissSamples::NearSurface).then_some(&occupancy),
                    occupied: (config.sample_space == SampleSpace::Occupied).then_some(&occupancy),
                };
                mesh_inputs(&batch, k, &sampling, seed, scene_key, &cube)
            }
            Supervision::Image => image_inputs(&batch, k, config.image_samples, &occupancy, seed, scene_key, &cube),
        };
        let (mut total, terms) = step_loss(&model, inputs, &config, scene.background, &device);
        if fault_step == Some(step) {
            total = total * f32::NAN;
        }
        let t: Vec<f32> = terms.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32");
        // A time-budgeted run anneals over whichever of its steps or its seconds runs out first,
        // so that it ends at the schedule's low rate either way.
        let schedule_step = match config.max_seconds {
            Some(m) => (step as f64).max(state.train_seconds / m * config.steps as f64),
            None => step as f64,
        };
        let lr = one_cycle.lr_at(schedule_step);
        let loss = StepLoss {
            total: if fault_step == Some(step) { f32::NAN } else { t[0] },
            alpha: t[1],
            color: t[2],
            integral: t[3],
            lr,
        };
        // The guard: a non-finite loss, or one far above where the run started.
        if !loss.total.is_finite() {
            break Err(TrainError::Diverged {
                step,
                loss: loss.total,
                why: "not finite".into(),
                checkpoint: last_ckpt.clone(),
            });
        }
        if let Some(r) = state.reference_loss {
            if loss.total > config.divergence_factor * r {
                break Err(TrainError::Diverged {
                    step,
                    loss: loss.total,
                    why: format!("over {} times the first steps' mean {r}", config.divergence_factor),
                    checkpoint: last_ckpt.clone(),
                });
            }
        } else {
            first_losses.push(loss.total);
            if first_losses.len() == 10 {
                state.reference_loss = Some(first_losses.iter().sum::<f32>() / 10.0);
            }
        }
        let grads = GradientsParams::from_grads(total.backward(), &model);
        model = optim.step(lr, model, grads);
        if config.supervision == Supervision::Image
            && step + 1 >= config.occupancy.warmup_steps
            && (step + 1) % config.occupancy.update_every == 0
        {
            let valid = model.valid();
            update_learned_occupancy(
                &valid,
                &mut learned_density,
                &mut occupancy,
                &config,
                step,
                step_length,
                &infer,
            );
        }
        state.step += 1;
        state.train_seconds += t0.elapsed().as_secs_f64();
        last_loss = loss;
        progress.step(state.step, &loss);
        let last = state.step >= config.steps || config.max_seconds.is_some_and(|m| state.train_seconds >= m);
        let eval = if config.eval_every > 0 && state.step % config.eval_every == 0 && !last {
            let e = evaluate(&model.valid(), &occupancy, &scene, &eval_views, config.eval_samples)?;
            progress.eval(state.step, &e);
            Some(e)
        } else {
            None
        };
        if eval.is_some() || state.step % 50 == 0 || state.step == 1 {
            state.history.push(HistoryPoint {
                step: state.step,
                train_seconds: state.train_seconds,
                loss,
                eval,
            });
        }
        if state.step % config.checkpoint_every == 0 && !last {
            if !finite_params(&model) {
                break Err(TrainError::Diverged {
                    step: state.step,
                    loss: loss.total,
                    why: "the parameters are no longer finite".into(),
                    checkpoint: last_ckpt.clone(),
                });
            }
            last_ckpt = Some(save_checkpoint(out, &state, &model, &optim, &occupancy)?);
        }
    };
    drop(rx);
    let _ = reader.join();
    result?;
    if !finite_params(&model) {
        return Err(TrainError::Diverged {
            step: state.step,
            loss: last_loss.total,
            why: "the parameters are no longer finite".into(),
            checkpoint: last_ckpt,
        });
    }
    let eval = evaluate(&model.valid(), &occupancy, &scene, &eval_views, config.eval_samples)?;
    progress.eval(state.step, &eval);
    state.history.push(HistoryPoint {
        step: state.step,
        train_seconds: state.train_seconds,
        loss: last_loss,
        eval: Some(eval.clone()),
    });
    let checkpoint = save_checkpoint(out, &state, &model, &optim, &occupancy)?;
    let report = FitReport {
        scene: state.scene.clone(),
        supervision: config.supervision,
        steps: state.step,
        train_seconds: state.train_seconds,
        model: state.model.clone(),
        model_bytes: state.model_bytes,
        final_loss: last_loss,
        eval,
        checkpoint,
        history: state.history.clone(),
    };
    let rp = out.join("report.json");
    crate::shard::write_atomic(&rp, &serde_json::to_vec_pretty(&report).expect("serialises")).map_err(io(&rp))?;
    Ok(report)
}

fn adam(config: &TrainConfig) -> ModuleOptimizer {
    AdamConfig::new()
        .with_beta_1(config.adam_beta1)
        .with_beta_2(config.adam_beta2)
        .with_epsilon(config.adam_epsilon)
        .init()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::losses::{batch_mean, ray_loss};

    #[test]
    fn a_checkpoint_from_before_the_halo_options_resumes_in_the_paper_form() {
        let state = CheckpointState {
            format: CHECKPOINT_FORMAT.into(),
            scene_dir: "out/default/car_000".into(),
            scene: "car_000".into(),
            config: TrainConfig::default(),
            model: NgpConfig::ngp(512.0, 14, 1.0),
            model_bytes: 0,
            train_views: vec![0, 1],
            test_views: vec![2],
            background: [1.0; 3],
            step: 10,
            train_seconds: 1.0,
            reference_loss: None,
            history: Vec::new(),
            occupancy_resolution: 8,
            occupancy_bound: 1.0,
        };
        let mut v = serde_json::to_value(&state).unwrap();
        // Today's checkpoints keep what they record.
        let now = parse_checkpoint_state(&v.to_string()).unwrap();
        assert_eq!(
            (
                now.config.n_front,
                now.config.integral_quadrature,
                now.config.integral_opacity
            ),
            (16, true, true)
        );
        assert_eq!(now.config.sample_space, SampleSpace::Occupied);
        // One written after the halo options but before `sample_space` drew its samples over
        // the cube, and keeps the rest.
        let config = v["config"].as_object_mut().unwrap();
        config.remove("sample_space");
        let mid = parse_checkpoint_state(&v.to_string()).unwrap();
        assert_eq!(mid.config.sample_space, SampleSpace::Cube);
        assert_eq!((mid.config.n_front, mid.config.integral_opacity), (16, true));
        // One written before the options existed trained without them, and resumes so.
        let config = v["config"].as_object_mut().unwrap();
        for key in ["n_front", "integral_quadrature", "integral_opacity"] {
            config.remove(key);
        }
        let old = parse_checkpoint_state(&v.to_string()).unwrap();
        assert_eq!(
            (
                old.config.n_front,
                old.config.integral_quadrature,
                old.config.integral_opacity
            ),
            (0, false, false)
        );
        assert_eq!(
            old.config.n_strat, state.config.n_strat,
            "every other field as recorded"
        );
    }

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

    #[test]
    fn the_tensor_losses_equal_the_per_ray_reference() {
        // Random densities, intervals and colours on 7 rays × 9 samples; binary ground truth with
        // an opaque run on some rays. The tensor path (compositing weights from cumsum, batch
        // mean) must equal losses::ray_loss, which is checked by hand on its own.
        let (b, s) = (7, 9);
        let r = Stream::new(3, 1, 4, 1);
        let u = |i: u64| r.uniform(i);
        let sigma: Vec<f32> = (0..b * s).map(|i| 30.0 * u(i as u64)).collect();
        let delta: Vec<f32> = (0..b * s).map(|i| 0.05 * u(1000 + i as u64)).collect();
        let rgb: Vec<f32> = (0..b * s * 3).map(|i| u(2000 + i as u64)).collect();
        let gt_alpha: Vec<f32> = (0..b * s)
            .map(|i| ((i % s) >= 3 && (i % s) < 3 + (i / s) % 3) as u8 as f32)
            .collect();
        let gt_c: Vec<f32> = (0..b * 3).map(|i| u(3000 + i as u64)).collect();
        let gt_ray: Vec<f32> = (0..b * 3)
            .map(|i| {
                if gt_alpha[(i / 3) * s..(i / 3 + 1) * s].iter().any(|a| *a > 0.0) {
                    gt_c[i]
                } else {
                    0.0
                }
            })
            .collect();
        let w = LossWeights {
            w_alpha: 0.7,
            w_color: 1.3,
            w_integral: 10.0,
        };
        let device = Device::flex();
        let (alpha, wt, _) = weights(
            tensor2(sigma.clone(), [b, s], &device),
            tensor2(delta.clone(), [b, s], &device),
        );
        let rgb_t: Tensor<3> = Tensor::from_data(TensorData::new(rgb.clone(), [b, s, 3]), &device);
        let ray_rgb: Tensor<2> = (wt.unsqueeze_dim::<3>(2) * rgb_t.clone()).sum_dim(1).reshape([b, 3]);
        let (_, terms) = mesh_loss(
            alpha,
            rgb_t,
            ray_rgb,
            tensor2(gt_alpha.clone(), [b, s], &device),
            tensor2(gt_c.clone(), [b, 3], &device),
            tensor2(gt_ray, [b, 3], &device),
            w,
        );
        let got = terms.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        let per_ray: Vec<_> = (0..b)
            .map(|i| {
                let a: Vec<f32> = (0..s)
                    .map(|j| 1.0 - (-sigma[i * s + j] * delta[i * s + j]).exp())
                    .collect();
                let c: Vec<[f32; 3]> = (0..s).map(|j| [0, 1, 2].map(|k| rgb[(i * s + j) * 3 + k])).collect();
                let t: Vec<f32> = (0..s).map(|j| j as f32).collect();
                let g = [gt_c[3 * i], gt_c[3 * i + 1], gt_c[3 * i + 2]];
                ray_loss(&t, &a, &c, &gt_alpha[i * s..(i + 1) * s], &vec![g; s], w)
            })
            .collect();
        let want = batch_mean(&per_ray);
        for (g, w) in got.iter().zip([want.total, want.alpha, want.color, want.integral]) {
            assert!(
                (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                "tensor {got:?} vs reference {want:?}"
            );
        }
        assert!(
            want.alpha > 0.1 && want.color > 0.1 && want.integral > 0.01,
            "every term is exercised: {want:?}"
        );
    }
}
