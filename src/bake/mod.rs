//! Stage one: a resolved plan → rays → hits → colours → samples → shards and per-view files.
//!
//! Each scene is baked into a temporary folder beside its final place and renamed into place
//! when complete (after fsync), so a killed bake leaves nothing half-written and a rerun
//! finishes the rest. Work is split into tiles of rows of views, traced in parallel with rayon;
//! every random number depends only on (seed, scene, view, pixel, sample), so the output is
//! byte-identical for any thread count.

pub mod outputs;
pub mod publish;

use std::collections::BTreeMap;
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::camera::{CameraList, Intrinsics, PixelRays};
use crate::datagen;
use crate::geom::{Aabb, Pose, Ray, Vec3};
use crate::manifest::{lock_key, FloatDtype, GeneratorStamp, Layout, Lock, LockEntry, Plan, SceneConfig, ScenePlan};
use crate::mesh::{Mesh, NormalisationTransform};
use crate::raycast::{pinhole, Hit, RayCaster};
use crate::rng::{name_hash, Stream, RNG_NAME};
use crate::shade::{shade, SurfaceShader};
use crate::shard::{self, sha256_file};
use crate::supervision::{alpha, draw_samples, first_hit_alpha_run, pack_bits, pack_run, AlphaMode};

/// Bumped whenever the baker's output changes for the same inputs and configuration, so old
/// scenes are rebaked instead of skipped.
pub const BAKE_VERSION: u32 = 2;
pub const SCENE_FORMAT: &str = "mesh2nerf-scene/1";
/// Rows per tile: small enough to balance two cores on a 128² view, large enough to amortise.
const TILE_ROWS: u32 = 16;

/// Progress reports; the CLI draws them, libraries never print.
pub trait Progress: Sync {
    fn scene_start(&self, _index: usize, _n_scenes: usize, _name: &str, _n_views: usize, _n_rays: u64) {}
    fn rays_done(&self, _n_rays: u64) {}
    fn views_done(&self, _n_views: usize) {}
    fn scene_end(&self, _name: &str, _outcome: &SceneOutcome) {}
    /// Another process (pid `holder`, where known) is baking scene `name` into the same output
    /// folder; this bake waits for it before it looks at the scene.
    fn waiting(&self, _name: &str, _holder: Option<u32>) {}
}

/// A progress sink that ignores everything.
pub struct NoProgress;
impl Progress for NoProgress {}

#[derive(Clone, Debug, PartialEq)]
pub enum SceneOutcome {
    Baked { rays: u64, seconds: f64 },
    UpToDate,
    Failed(String),
}

#[derive(Debug, thiserror::Error)]
pub enum BakeError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("generating the embedded dataset into {path}: {message}")]
    Generate { path: PathBuf, message: String },
    #[error("cannot start {threads} threads: {message}")]
    Threads { threads: usize, message: String },
}

pub struct BakeOptions {
    pub force: bool,
    /// The lock file and its contents, when the plan's inputs must match it.
    pub lock: Option<(PathBuf, Lock)>,
    /// How the first K hits of the pixel rays are found. Both give the same shards, to the bit
    /// (for K ≥ 2; a closest hit, K = 1, may name the other triangle of an exact tie), so the
    /// choice is not part of a scene's configuration.
    pub hits: HitKernel,
}

/// The two ways the bake finds each pixel's hits.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum HitKernel {
    /// Object order: each triangle tests the pixels its projection covers ([`pinhole`]).
    #[default]
    Camera,
    /// A K-hit BVH query per pixel ray ([`RayCaster::hits`]).
    Bvh,
}

pub struct BakeReport {
    pub scenes: Vec<(String, SceneOutcome)>,
}

impl BakeReport {
    pub fn n_failed(&self) -> usize {
        self.scenes
            .iter()
            .filter(|(_, o)| matches!(o, SceneOutcome::Failed(_)))
            .count()
    }
}

/// What `scene.json` holds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SceneRecord {
    pub format: String,
    pub scene: String,
    pub mesh: String,
    pub config: SceneConfig,
    pub config_sha256: String,
    /// Every input file and its sha256.
    pub inputs: BTreeMap<String, String>,
    pub normalisation: NormalisationTransform,
    pub mesh_stats: MeshStats,
    pub counts: Counts,
    pub bytes: Bytes,
    pub shards: Vec<ShardRecord>,
    /// Every file of the scene folder but scene.json, with its size in bytes (the incremental
    /// shortcut checks them; absent in records written before it was kept).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub files: BTreeMap<String, u64>,
    pub timings: Timings,
    pub tool: String,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct MeshStats {
    pub triangles: usize,
    pub vertices: usize,
    pub materials: usize,
    pub textures: usize,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Counts {
    pub views: usize,
    pub rays: u64,
    pub hit_rays: u64,
    pub samples_per_ray: usize,
    pub max_hits: u32,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Bytes {
    pub shards: u64,
    pub per_ray: f64,
    pub scene_total: u64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ShardRecord {
    pub file: String,
    pub first_view: usize,
    pub n_views: usize,
    pub rays: u64,
    pub bytes: u64,
    /// BLAKE3 hash of the shard's data section, as its header records it (`ShardReader::verify`).
    /// A scene baked in shard format 1 records the sha256 under `data_sha256`; it is read into
    /// this field, and compared with its shards' own format-1 headers.
    #[serde(alias = "data_sha256")]
    pub data_blake3: String,
    /// BLAKE3 of the shard's header (length prefix included), which its data checksum cannot
    /// cover; absent in records written before it was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub header_blake3: Option<String>,
}

impl ShardRecord {
    /// What [`shard::verify_file`] checks the shard against, for a scene of `max_hits` hits.
    pub fn expected(&self, max_hits: u32) -> shard::Expected<'_> {
        shard::Expected {
            data_blake3: &self.data_blake3,
            header_blake3: self.header_blake3.as_deref(),
            rays: self.rays,
            max_hits: max_hits as usize,
        }
    }
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Timings {
    pub load_s: f64,
    pub bvh_s: f64,
    pub trace_s: f64,
    pub write_s: f64,
    pub total_s: f64,
    pub rays_per_s: f64,
}

/// Bakes every scene of a plan; one scene's failure never stops the others.
pub fn bake_plan(plan: &Plan, opts: &BakeOptions, progress: &dyn Progress) -> Result<BakeReport, BakeError> {
    if let Some((dir, spec)) = &plan.generate {
        let spec = datagen::DatasetSpec {
            seed: spec.seed,
            n_cars: spec.n_cars,
        };
        datagen::generate(dir, &spec).map_err(|e| BakeError::Generate {
            path: dir.clone(),
            message: e.to_string(),
        })?;
    }
    std::fs::create_dir_all(&plan.out).map_err(|source| BakeError::Io {
        path: plan.out.clone(),
        source,
    })?;
    let names: std::collections::HashSet<&str> = plan.scenes.iter().map(|s| s.name.as_str()).collect();
    let stale = publish::temporaries_by_scene(&plan.out, &names).map_err(|source| BakeError::Io {
        path: plan.out.clone(),
        source,
    })?;
    let mut scenes = Vec::new();
    for (i, scene) in plan.scenes.iter().enumerate() {
        let n_rays = scene.poses.len() as u64 * scene.config.intrinsics.n_pixels() as u64;
        progress.scene_start(i, plan.scenes.len(), &scene.name, scene.poses.len(), n_rays);
        let stale = stale.get(&scene.name).map_or(&[][..], Vec::as_slice);
        let outcome = match bake_locked(scene, stale, &plan.out, plan, opts, progress) {
            Ok(o) => o,
            Err(message) => SceneOutcome::Failed(message),
        };
        progress.scene_end(&scene.name, &outcome);
        scenes.push((scene.name.clone(), outcome));
    }
    Ok(BakeReport { scenes })
}

/// [`bake_plan`] on a pool of its own with `threads` threads (`--threads` in the CLI).
pub fn bake_plan_on(
    plan: &Plan,
    threads: usize,
    opts: &BakeOptions,
    progress: &dyn Progress,
) -> Result<BakeReport, BakeError> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| BakeError::Threads {
            threads,
            message: e.to_string(),
        })?;
    pool.install(|| bake_plan(plan, opts, progress))
}

/// The hash that decides whether a baked scene is up to date: baker version, mesh path and the
/// resolved configuration (input file contents are compared separately).
pub fn config_hash(scene: &ScenePlan) -> String {
    use sha2::Digest;
    let key = serde_json::json!({
        "bake_version": BAKE_VERSION,
        "shard_format": shard::FORMAT_VERSION,
        "scene": scene.name,
        "mesh": scene.mesh.display().to_string(),
        "config": scene.config,
    });
    shard::hex(&sha2::Sha256::digest(key.to_string().as_bytes()))
}

/// The sha256 of every file, by lock key; `known` is a file already hashed, with its result.
fn hash_inputs(
    files: &[PathBuf],
    lock_dir: &Path,
    data_root: Option<&Path>,
    known: Option<(&Path, &std::io::Result<String>)>,
) -> Result<BTreeMap<String, String>, String> {
    let mut out = BTreeMap::new();
    for f in files {
        let h = match known {
            Some((path, hash)) if path == f.as_path() => hash.as_ref().cloned().map_err(|e| e.to_string()),
            _ => sha256_file(f).map_err(|e| e.to_string()),
        };
        let h = h.map_err(|e| format!("{}: cannot hash input: {e}", f.display()))?;
        out.insert(lock_key(f, lock_dir, data_root), h);
    }
    Ok(out)
}

/// Whether the scene at `final_dir` may be kept as it is: its record has this scene's
/// configuration hash, every input hashes as recorded, and every file it records is there with
/// its recorded size (a deleted or truncated shard rebakes; records from before file sizes were
/// kept check their shards). An input that the lock pins otherwise is an error, as it is when
/// the scene is rebaked: the shortcut never hides it.
fn is_up_to_date(
    final_dir: &Path,
    scene: &ScenePlan,
    lock_dir: &Path,
    data_root: Option<&Path>,
    check_lock: impl Fn(&BTreeMap<String, String>) -> Result<(), String>,
) -> Result<bool, String> {
    let Ok(bytes) = crate::fsio::read_regular(&final_dir.join("scene.json"), crate::fsio::MAX_JSON_BYTES) else {
        return Ok(false);
    };
    let Ok(rec) = serde_json::from_slice::<SceneRecord>(&bytes) else {
        return Ok(false);
    };
    if rec.config_sha256 != config_hash(scene) {
        return Ok(false);
    }
    let mut sizes: Vec<(String, u64)> = rec.files.iter().map(|(f, &n)| (f.clone(), n)).collect();
    if sizes.is_empty() {
        sizes = rec.shards.iter().map(|s| (s.file.clone(), s.bytes)).collect();
    }
    for (file, size) in sizes {
        let Ok(path) = SceneRecord::file_in(final_dir, &file) else {
            return Ok(false);
        };
        match std::fs::symlink_metadata(&path) {
            Ok(m) if m.is_file() && m.len() == size => {}
            _ => return Ok(false),
        }
    }
    // Every recorded input must still hash the same (keys are lock keys, files re-found by them).
    let files: Vec<PathBuf> = rec.inputs.keys().map(|k| key_to_path(k, lock_dir, data_root)).collect();
    match hash_inputs(&files, lock_dir, data_root, None) {
        Ok(now) if now == rec.inputs => {}
        _ => return Ok(false),
    }
    check_lock(&rec.inputs)?;
    Ok(true)
}

impl SceneRecord {
    /// The path of `file`, a file a scene record names, inside the scene folder `dir`: a relative
    /// path without `..` that, symbolic links resolved, stays inside `dir`. A record that names
    /// `/etc/passwd` or `../x` as a shard is refused, not followed.
    pub fn file_in(dir: &Path, file: &str) -> Result<PathBuf, String> {
        let rel = Path::new(file);
        let plain = !file.is_empty()
            && rel
                .components()
                .all(|c| matches!(c, std::path::Component::Normal(_) | std::path::Component::CurDir));
        if !plain {
            return Err(format!(
                "{}: the scene record names {file:?}, which is not a path inside the scene folder",
                dir.join("scene.json").display()
            ));
        }
        let path = dir.join(rel);
        if let (Ok(target), Ok(root)) = (path.canonicalize(), dir.canonicalize()) {
            if !target.starts_with(&root) {
                return Err(format!(
                    "{}: {file} leads to {}, outside the scene folder",
                    dir.join("scene.json").display(),
                    target.display()
                ));
            }
        }
        Ok(path)
    }
}

fn key_to_path(key: &str, lock_dir: &Path, data_root: Option<&Path>) -> PathBuf {
    use crate::manifest::text_path;
    match (key.strip_prefix("$DATA_ROOT/"), data_root) {
        (Some(rest), Some(root)) => root.join(text_path(rest)),
        _ => lock_dir.join(text_path(key)),
    }
}

/// Per-scene state shared by every tile.
struct SceneCtx<'a> {
    config: &'a SceneConfig,
    k: Intrinsics,
    poses: &'a [Pose],
    hits: HitFinder,
    shader: SurfaceShader<'a>,
    cube: Aabb,
    scene_key: u64,
}

thread_local! {
    /// Each worker's camera-kernel scratch (one tile's hits and ray shears), kept across tiles,
    /// shards and scenes.
    static BAND_SCRATCH: std::cell::RefCell<pinhole::BandHits> = Default::default();
}

/// A scene's hit kernel with what it searches: the camera kernel's sorted triangles, or a BVH.
enum HitFinder {
    Camera(pinhole::Scene),
    Bvh(RayCaster),
}

/// What one tile of rows of one view produced, struct-of-arrays in ray order.
#[derive(Default)]
struct TileOut {
    origins: Vec<f32>,
    dirs: Vec<f32>,
    pixel: Vec<u32>,
    hit_t: Vec<f32>,
    rgb: Vec<f32>,
    normal: Vec<f32>,
    alpha: Vec<u8>,
    sample_t: Vec<f32>,
    n_hit: u64,
    /// The first pixel (x, y) whose colour or normal is not finite in the shard's dtype, with them.
    non_finite: Option<(u32, u32, Vec3, Vec3)>,
}

impl TileOut {
    /// Empties the tile and makes room for `n` rays of `k` hits and `samples` samples (stored
    /// sample distances only when `sample_t`), so that filling it never reallocates: growing
    /// from empty copied every buffer several times over (3.4M of a bunny view's 43M instructions
    /// in the first shard, whose buffers are fresh) and touched twice the memory.
    fn clear_for(&mut self, n: usize, k: usize, samples: usize, sample_t: bool) {
        for (v, per_ray) in [
            (&mut self.origins, 3),
            (&mut self.dirs, 3),
            (&mut self.hit_t, k),
            (&mut self.rgb, 3),
            (&mut self.normal, 3),
            (&mut self.sample_t, if sample_t { samples } else { 0 }),
        ] {
            v.clear();
            v.reserve_exact(n * per_ray);
        }
        self.pixel.clear();
        self.pixel.reserve_exact(3 * n);
        self.alpha.clear();
        self.alpha.reserve_exact(n * samples.div_ceil(8));
        self.n_hit = 0;
        self.non_finite = None;
    }
}

impl SceneCtx<'_> {
    /// Traces rows [y0, y1) of `view`: hits, shading, samples and alphas of every pixel.
    /// `out` is cleared first and keeps its capacity, so buffers recycled from the previous shard
    /// are filled without fresh page faults. `bins` is the view binned for the camera kernel
    /// (`None` for the BVH kernel); the rows are one of its bands, traced into `band` (a
    /// worker's scratch, reused from tile to tile: one per tile was 32 MB touched per shard).
    fn trace_tile(
        &self,
        view: usize,
        y0: u32,
        y1: u32,
        bins: Option<&pinhole::View>,
        band: &mut pinhole::BandHits,
        out: &mut TileOut,
    ) {
        let c = self.config;
        let kmax = c.max_hits as usize;
        let n_samples = c.schedule.n_samples();
        out.clear_for(((y1 - y0) * self.k.width) as usize, kmax, n_samples, c.store_sample_t);
        let pose = &self.poses[view];
        let eye = pose.eye().as_vec3();
        let rays = PixelRays::new(&self.k, pose);
        let h = c.schedule.half_thickness();
        let background = Vec3::from(c.background);
        // Colours are stored as f16 by default, where anything above 65504 is infinite.
        let largest = match c.color_dtype {
            FloatDtype::F16 => half::f16::MAX.to_f32(),
            FloatDtype::F32 => f32::MAX,
        };
        let mut bvh_hits: Vec<Hit> = Vec::with_capacity(2 * kmax);
        let mut t_hits: Vec<f32> = Vec::with_capacity(kmax);
        let mut samples: Vec<f32> = Vec::with_capacity(n_samples);
        if let HitFinder::Camera(scene) = &self.hits {
            let bins = bins.expect("the camera kernel bins every view first");
            debug_assert_eq!(y0 % TILE_ROWS, 0, "tiles are the binning's bands");
            // K = 1 asks for the closest hit, which the camera kernel finds as a list of one.
            band.trace(bins, (y0 / TILE_ROWS) as usize, scene, &rays, kmax);
        }
        for y in y0..y1 {
            for x in 0..self.k.width {
                // 1. The pixel's ray and every hit along it, closest first (the camera kernel
                // made the band's rays already).
                let (ray, hits): (Ray, &[Hit]) = match &self.hits {
                    HitFinder::Camera(_) => {
                        let (row, x) = ((y - y0) as usize, x as usize);
                        // The shader's reads for the pixels ahead, in two stages (a triangle's
                        // indices, then its corners): one pixel's work is too long for the
                        // processor to reach the next pixel's loads by itself.
                        let width = self.k.width as usize;
                        if self.shader.prefetches() {
                            if let Some(h) = (x + 8 < width).then(|| band.pixel(row, x + 8).first()).flatten() {
                                self.shader.prefetch_triangle(h.tri);
                            }
                            if let Some(h) = (x + 4 < width).then(|| band.pixel(row, x + 4).first()).flatten() {
                                self.shader.prefetch_corners(h.tri);
                            }
                        }
                        (
                            Ray {
                                origin: eye,
                                dir: band.dir(row, x),
                            },
                            band.pixel(row, x),
                        )
                    }
                    HitFinder::Bvh(caster) => {
                        let ray = rays.ray(x, y);
                        caster.hits(ray.origin, ray.dir, f32::INFINITY, kmax, &mut bvh_hits);
                        (ray, &bvh_hits)
                    }
                };
                t_hits.clear();
                t_hits.extend(hits.iter().map(|h| h.t));
                t_hits.resize(kmax, f32::INFINITY);
                // 2. Shade the first hit; a miss sees the background.
                let (rgb, normal) = match hits.first() {
                    Some(hit) => {
                        out.n_hit += 1;
                        let s = self.shader.surface(hit);
                        (shade(&c.shading, &s, eye), s.normal)
                    }
                    None => (background, Vec3::ZERO),
                };
                if !(rgb.abs().max_element() <= largest && normal.is_finite()) && out.non_finite.is_none() {
                    out.non_finite = Some((x, y, rgb, normal));
                }
                // 3. Samples between the ray's entry and exit of the cube, plus the shell.
                let (t_near, t_far) = self.cube.intersect(&ray).unwrap_or((0.0, 0.0));
                let pixel_index = (y * self.k.width + x) as u64;
                let stream = Stream::new(c.sample_seed, self.scene_key, view as u64, pixel_index);
                let full = c.store_sample_t || (c.schedule.alpha == AlphaMode::AllHits && hits.len() > 1);
                match hits.first() {
                    _ if full => {
                        let t_hit = hits.first().map(|h| h.t);
                        draw_samples(&c.schedule, &stream, t_near, t_far, t_hit, &mut samples);
                        let alphas = samples.iter().map(|&t| alpha(t, &t_hits, h, c.schedule.alpha));
                        pack_bits(alphas, &mut out.alpha, n_samples);
                        if c.store_sample_t {
                            out.sample_t.extend_from_slice(&samples);
                        }
                    }
                    // One surface: the opaque samples are one run, found without drawing them all.
                    Some(hit) => {
                        let (first, count) = first_hit_alpha_run(&c.schedule, &stream, t_near, t_far, hit.t);
                        pack_run(first, count, &mut out.alpha, n_samples);
                    }
                    // A miss is transparent everywhere, whatever its samples.
                    None => pack_run(0, 0, &mut out.alpha, n_samples),
                }
                out.origins.extend_from_slice(&ray.origin.to_array());
                out.dirs.extend_from_slice(&ray.dir.to_array());
                out.pixel.extend_from_slice(&[view as u32, x, y]);
                out.hit_t.extend_from_slice(&t_hits);
                out.rgb.extend_from_slice(&rgb.to_array());
                out.normal.extend_from_slice(&normal.to_array());
            }
        }
    }
}

/// Writes a file inside a scene's temporary folder. Not synced one by one: [`publish::publish`] flushes the
/// whole file system once (`syncfs`) before the folder is renamed into place, which costs one
/// flush per scene instead of one per file.
fn write_file(path: &Path, bytes: &[u8]) -> Result<(), String> {
    std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()))
}

/// Flushes every dirty page of the file system that holds `dir` (Linux `syncfs`).
pub(crate) fn sync_file_system(dir: &Path) -> std::io::Result<()> {
    use std::os::fd::AsRawFd;
    let f = std::fs::File::open(dir)?;
    // SAFETY: a valid, open file descriptor for the duration of the call.
    if unsafe { libc::syncfs(f.as_raw_fd()) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    f.sync_all()
}

/// Asks the kernel to start writing `path`'s dirty pages to disk now, without waiting for them
/// (Linux `sync_file_range` with `SYNC_FILE_RANGE_WRITE`). A shard written while the next one is
/// traced is then mostly on disk when [`publish::publish`]'s flush comes, which waited about 200 ms for a
/// 32-view bunny bake's 40 MB without it. Only a hint: the flush before the rename still
/// guarantees durability and reports any error, so a failure here is ignored.
fn start_writeback(path: &Path) {
    use std::os::fd::AsRawFd;
    if let Ok(f) = std::fs::File::open(path) {
        // SAFETY: a valid, open file descriptor for the duration of the call.
        unsafe { libc::sync_file_range(f.as_raw_fd(), 0, 0, libc::SYNC_FILE_RANGE_WRITE) };
    }
}

fn mkdir(path: &Path) -> Result<(), String> {
    std::fs::create_dir_all(path).map_err(|e| format!("{}: {e}", path.display()))
}

/// [`bake_scene`] under the scene's lock, after its stale temporaries are swept: two bakes into
/// one folder take turns on a scene (the second waits, and says so) instead of renaming each
/// other's folders away.
fn bake_locked(
    scene: &ScenePlan,
    stale: &[PathBuf],
    out: &Path,
    plan: &Plan,
    opts: &BakeOptions,
    progress: &dyn Progress,
) -> Result<SceneOutcome, String> {
    let lock_error =
        |e: std::io::Error| format!("{}: cannot lock the scene: {e}", out.join(publish::LOCK_DIR).display());
    let _lock = match publish::SceneLock::acquire(out, &scene.name).map_err(lock_error)? {
        publish::Acquired::Free(lock) => lock,
        publish::Acquired::Busy { holder, waiter } => {
            progress.waiting(&scene.name, holder);
            waiter.wait().map_err(lock_error)?
        }
    };
    publish::remove_stale_temporaries(stale).map_err(|e| format!("{}: {e}", out.display()))?;
    bake_scene(scene, out, plan, opts, progress)
}

fn bake_scene(
    scene: &ScenePlan,
    out: &Path,
    plan: &Plan,
    opts: &BakeOptions,
    progress: &dyn Progress,
) -> Result<SceneOutcome, String> {
    let t_start = Instant::now();
    let final_dir = out.join(&scene.name);
    let lock_dir = match &opts.lock {
        Some((p, _)) => p.parent().unwrap_or(Path::new(".")).to_path_buf(),
        None => plan
            .manifest
            .parent()
            .and_then(Path::parent)
            .unwrap_or(Path::new("."))
            .to_path_buf(),
    };
    let data_root = plan.data_root.as_deref();
    // Nothing of the user's is replaced or read from inside what this scene's output replaces.
    publish::check_replaceable(&final_dir)?;
    publish::check_inputs_outside(&final_dir, std::slice::from_ref(&scene.mesh))?;
    let check_lock = |inputs: &BTreeMap<String, String>| match &opts.lock {
        Some((lock_path, lock)) => check_against_lock(inputs, lock, lock_path, &plan.manifest, &lock_dir),
        None => Ok(()),
    };
    if !opts.force && is_up_to_date(&final_dir, scene, &lock_dir, data_root, check_lock)? {
        return Ok(SceneOutcome::UpToDate);
    }

    // Load (a loader panic on a hostile file must not take the other scenes down), and hash the
    // mesh file beside it: on the bunny the hash is a third of the parse's time, and with two
    // threads it overlaps it.
    let (loaded, mesh_hash) = rayon::join(
        || std::panic::catch_unwind(AssertUnwindSafe(|| Mesh::load_with(&scene.mesh, &scene.references))),
        || sha256_file(&scene.mesh),
    );
    let mut mesh = match loaded {
        Ok(Ok(m)) => m,
        Ok(Err(e)) => return Err(e.to_string()),
        Err(_) => {
            return Err(format!(
                "{}: the loader crashed on this file (please report it)",
                scene.mesh.display()
            ))
        }
    };
    let mut input_files = mesh.inputs.clone();
    input_files.extend(scene.extra_inputs.iter().cloned());
    publish::check_inputs_outside(&final_dir, &input_files)?;
    let inputs = hash_inputs(&input_files, &lock_dir, data_root, Some((&scene.mesh, &mesh_hash)))?;
    check_lock(&inputs)?;
    let normalisation = mesh.normalise(scene.config.normalisation).map_err(|e| e.to_string())?;
    let load_s = t_start.elapsed().as_secs_f64();

    // What the hit kernel searches (timed as `bvh_s`): the camera kernel's sorted triangles, or
    // the BVH, built on one thread so its layout (and so tie-breaking between equal hits) never
    // depends on the thread count. The camera kernel needs no BVH.
    let t_bvh = Instant::now();
    let hits = match opts.hits {
        HitKernel::Camera => HitFinder::Camera(pinhole::Scene::new(&mesh.positions, &mesh.triangles)),
        HitKernel::Bvh => {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .map_err(|e| e.to_string())?;
            HitFinder::Bvh(pool.install(|| RayCaster::build(&mesh.positions, &mesh.triangles, scene.config.bvh)))
        }
    };
    let bvh_s = t_bvh.elapsed().as_secs_f64();

    let config = &scene.config;
    let ctx = SceneCtx {
        config,
        k: config.intrinsics,
        poses: &scene.poses,
        hits,
        shader: SurfaceShader::new(&mesh, config.normals, config.texture_sampling),
        cube: Aabb::cube(config.bound),
        scene_key: name_hash(&scene.name),
    };

    // Any folder of this name is a stale temporary of ours, swept under the scene's lock.
    let tmp = publish::temporary_dir(out, &scene.name);
    // The mesh file's hash, from the input hashes already taken (the mesh is read first).
    let mesh_sha = mesh
        .inputs
        .first()
        .and_then(|p| inputs.get(&lock_key(p, &lock_dir, data_root)))
        .cloned()
        .unwrap_or_default();
    let result = write_scene(&ctx, scene, &mesh_sha, &tmp, progress).and_then(|(shards, counts, trace_s, write_s)| {
        let shard_bytes: u64 = shards.iter().map(|s| s.bytes).sum();
        let mut record = SceneRecord {
            format: SCENE_FORMAT.into(),
            scene: scene.name.clone(),
            mesh: scene.mesh.display().to_string(),
            config: config.clone(),
            config_sha256: config_hash(scene),
            inputs: inputs.clone(),
            normalisation,
            mesh_stats: MeshStats {
                triangles: mesh.triangles.len(),
                vertices: mesh.positions.len(),
                materials: mesh.materials.len(),
                textures: mesh.textures.len(),
            },
            bytes: Bytes {
                shards: shard_bytes,
                per_ray: shard_bytes as f64 / counts.rays.max(1) as f64,
                scene_total: 0,
            },
            counts,
            shards,
            files: BTreeMap::new(),
            timings: Timings {
                load_s,
                bvh_s,
                trace_s,
                write_s,
                total_s: 0.0,
                rays_per_s: 0.0,
            },
            tool: format!("mesh2nerf {}", env!("CARGO_PKG_VERSION")),
        };
        // Every file but scene.json itself, which lists them (and is not in the total either).
        record.files = dir_files(&tmp);
        record.bytes.scene_total = record.files.values().sum();
        record.timings.total_s = t_start.elapsed().as_secs_f64();
        record.timings.rays_per_s = record.counts.rays as f64 / trace_s.max(1e-9);
        let json = serde_json::to_string_pretty(&record).expect("scene record serialises") + "\n";
        write_file(&tmp.join("scene.json"), json.as_bytes())?;
        Ok(record)
    });
    let record = match result {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    publish::publish(&tmp, &final_dir, out)?;
    Ok(SceneOutcome::Baked {
        rays: record.counts.rays,
        seconds: record.timings.total_s,
    })
}

fn check_against_lock(
    inputs: &BTreeMap<String, String>,
    lock: &Lock,
    lock_path: &Path,
    manifest: &Path,
    lock_dir: &Path,
) -> Result<(), String> {
    let key = lock_key(manifest, lock_dir, None);
    let pinned = lock.manifests.get(&key);
    for (file, sha) in inputs {
        match pinned.and_then(|m| m.get(file)) {
            Some(e) if &e.sha256 == sha => {}
            Some(e) => {
                return Err(format!(
                    "input {file} has sha256 {sha}, but {} pins {}; if the change is intended, run `mesh2nerf lock --update`",
                    lock_path.display(),
                    e.sha256
                ))
            }
            None => return Err(format!("input {file} is not pinned in {} (manifest {key}); run `mesh2nerf lock --update`", lock_path.display())),
        }
    }
    Ok(())
}

/// Every file under `dir` (relative path, size), folders walked, links not followed.
fn dir_files(dir: &Path) -> BTreeMap<String, u64> {
    let mut files = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            match e.metadata() {
                Ok(m) if m.is_dir() => stack.push(e.path()),
                Ok(m) => {
                    let rel = e.path().strip_prefix(dir).map(Path::to_path_buf).unwrap_or_default();
                    files.insert(rel.display().to_string(), m.len());
                }
                Err(_) => {}
            }
        }
    }
    files
}

/// Traces all views shard by shard and writes every file of the scene into `tmp`.
fn write_scene(
    ctx: &SceneCtx,
    scene: &ScenePlan,
    mesh_sha: &str,
    tmp: &Path,
    progress: &dyn Progress,
) -> Result<(Vec<ShardRecord>, Counts, f64, f64), String> {
    let c = ctx.config;
    let k = ctx.k;
    let n_views = scene.poses.len();
    let depth_renderer = c.layouts.contains(&Layout::DepthRenderer);
    let srn = c.layouts.contains(&Layout::Srn);
    mkdir(&tmp.join("shards"))?;
    if srn {
        mkdir(&tmp.join("rgb"))?;
        mkdir(&tmp.join("pose"))?;
        write_file(&tmp.join("intrinsics.txt"), outputs::srn_intrinsics_text(&k).as_bytes())?;
    }
    if depth_renderer {
        write_file(&tmp.join("cam_K.txt"), outputs::cam_k_text(&k).as_bytes())?;
    }
    // The camera list in the `--cameras` format, so a Blender script can render the same views.
    let cams = serde_json::to_string_pretty(&CameraList::from_poses(&k, &scene.poses)).expect("cameras serialise");
    write_file(&tmp.join("cameras.json"), cams.as_bytes())?;

    let views_per_shard = (c.shard_max_rays / k.n_pixels().max(1)).max(1);
    let (mut trace_s, mut write_s) = (0.0, 0.0);
    let mut shards = Vec::new();
    let mut counts = Counts {
        views: n_views,
        rays: 0,
        hit_rays: 0,
        samples_per_ray: c.schedule.n_samples(),
        max_hits: c.max_hits,
    };
    // Tile buffers live across shards: refilled in place rather than reallocated.
    let mut outs: Vec<TileOut> = Vec::new();
    // The camera kernel's binnings, one per view being traced (about one per thread), kept
    // across views and shards. Binning every view of a shard at once held 16 binnings, about
    // 40 MB on the Stanford bunny (peak RSS 150 -> 106 MB at one thread without them) and
    // hundreds of MB on a mesh of millions of triangles.
    let spare_bins: Mutex<Vec<pinhole::View>> = Mutex::new(Vec::new());
    let tiles_per_view = k.height.div_ceil(TILE_ROWS) as usize;
    for (shard_index, first_view) in (0..n_views).step_by(views_per_shard).enumerate() {
        let views = first_view..(first_view + views_per_shard).min(n_views);
        let t0 = Instant::now();
        // 1. Each view of the shard in parallel: for the camera kernel, its triangles sorted
        // into its tiles' bands; then its tiles, also in parallel, in row order.
        outs.resize_with(views.len() * tiles_per_view, TileOut::default);
        outs.par_chunks_mut(tiles_per_view)
            .zip(views.clone().into_par_iter())
            .for_each(|(view_outs, v)| {
                let bins = match &ctx.hits {
                    HitFinder::Camera(kernel_scene) => {
                        let spare = spare_bins.lock().unwrap_or_else(|e| e.into_inner()).pop();
                        let mut b = spare.unwrap_or_else(|| pinhole::View::new(&k, TILE_ROWS));
                        b.bin(kernel_scene, &k, &scene.poses[v]);
                        Some(b)
                    }
                    HitFinder::Bvh(_) => None,
                };
                view_outs.par_iter_mut().enumerate().for_each(|(tile, o)| {
                    let y0 = tile as u32 * TILE_ROWS;
                    let y1 = (y0 + TILE_ROWS).min(k.height);
                    BAND_SCRATCH.with_borrow_mut(|band| ctx.trace_tile(v, y0, y1, bins.as_ref(), band, o));
                    progress.rays_done(((y1 - y0) * k.width) as u64);
                });
                if let Some(b) = bins {
                    spare_bins.lock().unwrap_or_else(|e| e.into_inner()).push(b);
                }
            });
        trace_s += t0.elapsed().as_secs_f64();
        // Supervision must be finite as stored: a shininess or light that gives an infinite
        // colour fails the scene here, naming the first pixel, instead of writing inf.
        for (i, t) in outs.iter().enumerate() {
            if let Some((x, y, rgb, normal)) = t.non_finite {
                return Err(format!(
                    "view {} pixel ({x}, {y}): colour {:?} or normal {:?} is not finite as {:?} \
                     (check the shading's light and the materials' colours)",
                    views.start + i / tiles_per_view,
                    rgb.to_array(),
                    normal.to_array(),
                    c.color_dtype
                ));
            }
        }

        // 2. Per-view files, in parallel over views.
        let t1 = Instant::now();
        views
            .clone()
            .into_par_iter()
            .map(|v| {
                let i = v - first_view;
                let view_tiles = &outs[i * tiles_per_view..(i + 1) * tiles_per_view];
                // Sized up front: flat_map gives no exact size, and growing reallocates and faults.
                let kmax = c.max_hits as usize;
                let mut rgb: Vec<f32> = Vec::with_capacity(3 * k.n_pixels());
                let mut depth: Vec<f32> = Vec::with_capacity(k.n_pixels());
                for t in view_tiles {
                    rgb.extend_from_slice(&t.rgb);
                    depth.extend(t.hit_t.chunks_exact(kmax).map(|h| h[0]));
                }
                let pose = &scene.poses[v];
                let png = outputs::png16(k.width, k.height, &rgb)?;
                if depth_renderer {
                    write_file(&tmp.join(format!("color_{v:03}.png")), &png)?;
                    let exr = tmp.join(format!("depth_{v:03}.exr"));
                    outputs::write_depth_exr(&exr, k.width, k.height, &depth)
                        .map_err(|e| format!("{}: {e}", exr.display()))?;
                    write_file(
                        &tmp.join(format!("cam_RT_{v:03}.txt")),
                        outputs::cam_rt_text(pose).as_bytes(),
                    )?;
                }
                if srn {
                    write_file(&tmp.join("rgb").join(format!("{v:06}.png")), &png)?;
                    write_file(
                        &tmp.join("pose").join(format!("{v:06}.txt")),
                        outputs::srn_pose_text(pose).as_bytes(),
                    )?;
                }
                Ok(())
            })
            .collect::<Result<Vec<()>, String>>()?;

        // 3. The shard, streamed from the tiles in ray order: no shard-sized buffer is built.
        let n_rays: usize = outs.iter().map(|t| t.pixel.len() / 3).sum();
        let kmax = c.max_hits as usize;
        let color = match c.color_dtype {
            FloatDtype::F16 => shard::Dtype::F16,
            FloatDtype::F32 => shard::Dtype::F32,
        };
        let outs = &outs;
        let source =
            |name: &str, cols: usize, dtype: shard::Dtype, field: fn(&TileOut) -> &[f32]| shard::TensorSource {
                name: name.into(),
                dtype,
                shape: vec![n_rays, cols],
                chunks: Box::new(move |emit: &mut dyn FnMut(&[u8])| {
                    for t in outs {
                        tile_bytes(field(t), dtype, emit);
                    }
                }),
            };
        let mut tensors = vec![
            source("origins", 3, shard::Dtype::F32, |t| &t.origins),
            source("dirs", 3, shard::Dtype::F32, |t| &t.dirs),
            shard::TensorSource {
                name: "pixel".into(),
                dtype: shard::Dtype::U32,
                shape: vec![n_rays, 3],
                chunks: Box::new(move |emit: &mut dyn FnMut(&[u8])| {
                    outs.iter().for_each(|t| emit(bytemuck::cast_slice(&t.pixel)))
                }),
            },
            source("hit_t", kmax, shard::Dtype::F32, |t| &t.hit_t),
            source("hit_rgb", 3, color, |t| &t.rgb),
            source("hit_normal", 3, color, |t| &t.normal),
            shard::TensorSource {
                name: "sample_alpha".into(),
                dtype: shard::Dtype::U8,
                shape: vec![n_rays, c.schedule.n_samples().div_ceil(8)],
                chunks: Box::new(move |emit: &mut dyn FnMut(&[u8])| outs.iter().for_each(|t| emit(&t.alpha))),
            },
        ];
        if c.store_sample_t {
            tensors.push(source("sample_t", c.schedule.n_samples(), shard::Dtype::F32, |t| {
                &t.sample_t
            }));
        }
        let meta = shard_metadata(ctx, scene, mesh_sha, views.start, views.len());
        let file = format!("shards/shard_{shard_index:04}.safetensors");
        let written = shard::write_streamed(&tmp.join(&file), &tensors, meta)
            .map_err(|e| format!("{}: {e}", tmp.join(&file).display()))?;
        start_writeback(&tmp.join(&file));
        write_s += t1.elapsed().as_secs_f64();
        shards.push(ShardRecord {
            file,
            first_view: views.start,
            n_views: views.len(),
            rays: n_rays as u64,
            bytes: written.bytes,
            data_blake3: written.data_blake3,
            header_blake3: Some(written.header_blake3),
        });
        counts.rays += n_rays as u64;
        counts.hit_rays += outs.iter().map(|t| t.n_hit).sum::<u64>();
        progress.views_done(views.len());
    }
    Ok((shards, counts, trace_s, write_s))
}

/// Little-endian bytes of one tile's values as `dtype` (F32 is the memory itself, F16 converted).
fn tile_bytes(values: &[f32], dtype: shard::Dtype, emit: &mut dyn FnMut(&[u8])) {
    const _: () = assert!(cfg!(target_endian = "little"), "shards are little-endian");
    match dtype {
        shard::Dtype::F32 => emit(bytemuck::cast_slice(values)),
        shard::Dtype::F16 => {
            // The slice conversion checks for F16C once, not once per value (`f16::from_f32`
            // did); both round to nearest even.
            use half::slice::HalfFloatSliceExt;
            let mut halves = vec![half::f16::ZERO; values.len()];
            halves.convert_from_f32_slice(values);
            let bits: &[u16] = halves.reinterpret_cast();
            emit(bytemuck::cast_slice(bits));
        }
        other => unreachable!("float tensors only, got {other:?}"),
    }
}

/// The shard header's metadata: everything a consumer needs to interpret and regenerate it.
fn shard_metadata(
    ctx: &SceneCtx,
    scene: &ScenePlan,
    mesh_sha: &str,
    first_view: usize,
    n_views: usize,
) -> BTreeMap<String, String> {
    let c = ctx.config;
    let json = |v: serde_json::Value| v.to_string();
    let mut m = BTreeMap::new();
    m.insert("scene".into(), scene.name.clone());
    m.insert("mesh".into(), scene.mesh.display().to_string());
    m.insert("mesh_sha256".into(), mesh_sha.to_string());
    m.insert(
        "config".into(),
        json(serde_json::to_value(c).expect("config serialises")),
    );
    m.insert(
        "views".into(),
        json(serde_json::json!({"first": first_view, "count": n_views})),
    );
    m.insert(
        "intrinsics".into(),
        json(serde_json::to_value(ctx.k).expect("intrinsics serialise")),
    );
    m.insert("thickness".into(), c.schedule.thickness.to_string());
    m.insert(
        "schedule".into(),
        json(serde_json::to_value(c.schedule).expect("schedule serialises")),
    );
    m.insert(
        "shading".into(),
        json(serde_json::to_value(c.shading).expect("shading serialises")),
    );
    m.insert(
        "background".into(),
        json(serde_json::to_value(c.background).expect("serialises")),
    );
    m.insert("rng".into(), RNG_NAME.into());
    m.insert(
        "rng_key".into(),
        json(serde_json::json!({"seed": c.sample_seed, "scene": ctx.scene_key.to_string(), "scene_hash": "fnv1a64(scene name)", "view": "pixel[0]", "pixel": "y * width + x"})),
    );
    m.insert("bound".into(), c.bound.to_string());
    m.insert("alpha_bit_order".into(), "little".into());
    m
}

/// Lock entries for the files a plan reads (used by `mesh2nerf lock`). Scenes whose mesh fails
/// to load are returned as errors so the caller can name them. With `relocate` = (from, to),
/// files under `from` are pinned as if they lay under `to` (`lock --check` reads the generated
/// dataset from a scratch copy, never writing into the user's tree).
pub fn plan_inputs(
    plan: &Plan,
    lock_dir: &Path,
    relocate: Option<(&Path, &Path)>,
) -> (BTreeMap<String, LockEntry>, Vec<String>) {
    let mut entries = BTreeMap::new();
    let mut errors = Vec::new();
    let gen_dir = plan
        .generate
        .as_ref()
        .map(|(d, s)| (crate::manifest::normalize_lexically(d), s.clone()));
    let pinned_as = |f: &Path| match relocate.and_then(|(from, to)| f.strip_prefix(from).ok().map(|r| to.join(r))) {
        Some(p) => p,
        None => f.to_path_buf(),
    };
    for scene in &plan.scenes {
        let mesh = match std::panic::catch_unwind(AssertUnwindSafe(|| Mesh::load_with(&scene.mesh, &scene.references)))
        {
            Ok(Ok(m)) => m,
            Ok(Err(e)) => {
                errors.push(format!("scene {}: {e}", scene.name));
                continue;
            }
            Err(_) => {
                errors.push(format!("scene {}: the loader crashed", scene.name));
                continue;
            }
        };
        for f in mesh.inputs.iter().chain(&scene.extra_inputs) {
            let sha = match sha256_file(f) {
                Ok(s) => s,
                Err(e) => {
                    errors.push(format!("{}: {e}", f.display()));
                    continue;
                }
            };
            let as_pinned = pinned_as(f);
            let generator = gen_dir.as_ref().and_then(|(d, s)| {
                crate::manifest::normalize_lexically(&as_pinned)
                    .starts_with(d)
                    .then(|| GeneratorStamp {
                        name: "mesh2nerf datagen".into(),
                        version: datagen::GENERATOR_VERSION,
                        seed: s.seed,
                    })
            });
            entries.insert(
                lock_key(&as_pinned, lock_dir, plan.data_root.as_deref()),
                LockEntry { sha256: sha, generator },
            );
        }
    }
    (entries, errors)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scene_record_of_shard_format_1_still_reads() {
        // Scenes baked before shard format 2 name the (sha256) checksum data_sha256: training
        // and `inspect` must still open them rather than fail on a missing field.
        let v1 = r#"{"file": "shard_0000.m2n", "first_view": 0, "n_views": 16, "rays": 262144,
                     "bytes": 1000, "data_sha256": "ab12"}"#;
        let r: ShardRecord = serde_json::from_str(v1).unwrap();
        assert_eq!(r.data_blake3, "ab12");
        let v2 = v1.replace("data_sha256", "data_blake3");
        assert_eq!(serde_json::from_str::<ShardRecord>(&v2).unwrap(), r);
    }
}
