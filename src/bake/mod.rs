//! Stage one: a resolved plan → rays → hits → colours → samples → shards and per-view files.
//!
//! Each scene is staged in a [`Store`] (for a folder: a temporary folder beside its final place)
//! and committed when complete, so a killed bake leaves nothing half-written and a rerun finishes
//! the rest. Work is split into tiles of rows of views, traced in parallel with rayon ([`trace`]);
//! every random number depends only on (seed, scene, view, pixel, sample), so the output is
//! byte-identical for any thread count. [`write`] streams the tiles into the scene's files and
//! shards; [`inputs`] hashes the inputs, checks them against the lock and decides whether a
//! stored scene is up to date.

mod inputs;
pub mod partition;
pub mod surface;
mod trace;
mod write;

use std::collections::BTreeMap;
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::time::Instant;

use inputs::KeyBase;
use trace::{HitFinder, SceneCtx};

use crate::datagen;
use crate::dataset::store::{LocalDir, Stage, Store, StoreError};
use crate::dataset::{shard, Bytes, MeshStats, SceneRecord, Timings, SCENE_FORMAT};
use crate::geom::{Aabb, Pose};
use crate::manifest::{FloatDtype, Lock, Plan, ScenePlan};
use crate::mesh::{Mesh, MeshError};
use crate::raycast::{pinhole, RayCaster};
use crate::rng::name_hash;
use crate::shade::SurfaceShader;

/// Bumped whenever the baker's output changes for the same inputs and configuration, so old
/// scenes are rebaked instead of skipped.
pub const BAKE_VERSION: u32 = 3;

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
    Baked {
        rays: u64,
        seconds: f64,
    },
    UpToDate,
    /// The scene's error with its causes, on one line ([`crate::error::chain`]).
    Failed(String),
}

/// What stops a whole bake (a scene's own failure is a [`SceneOutcome::Failed`]).
#[derive(Debug, thiserror::Error)]
pub enum BakeError {
    #[error("generating the embedded dataset into {path}")]
    Generate {
        path: PathBuf,
        #[source]
        source: datagen::DatagenError,
    },
    #[error("cannot start {threads} threads")]
    Threads {
        threads: usize,
        #[source]
        source: rayon::ThreadPoolBuildError,
    },
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// Why one scene failed.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error(transparent)]
    Mesh(#[from] MeshError),
    #[error("{path}: the loader crashed on this file (please report it)")]
    LoaderCrashed { path: PathBuf },
    #[error("{path}: cannot hash input")]
    Hash {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Pin(#[from] crate::manifest::lock::PinError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("{file}")]
    Encode {
        file: String,
        #[source]
        source: crate::dataset::files::FileError,
    },
    #[error(
        "view {view} pixel ({x}, {y}): colour {rgb:?} or normal {normal:?} is not finite as {dtype:?} \
         (check the shading's light and the materials' colours)"
    )]
    NonFinite {
        view: usize,
        x: u32,
        y: u32,
        rgb: [f32; 3],
        normal: [f32; 3],
        dtype: FloatDtype,
    },
    #[error("cannot start the BVH build's thread")]
    Pool(#[source] rayon::ThreadPoolBuildError),
    #[error("finding the hits on the GPU")]
    Gpu(#[source] crate::gpu::GpuError),
    #[error("max_hits {k}: the GPU's query keeps at most {max} hits a ray (bake this scene with --device cpu)")]
    GpuMaxHits { k: u32, max: usize },
}

pub struct BakeOptions {
    pub force: bool,
    /// The lock file and its contents, when the plan's inputs must match it.
    pub lock: Option<(PathBuf, Lock)>,
    /// How the first K hits of the pixel rays are found. The two CPU kernels give the same
    /// shards, to the bit (for K ≥ 2; a closest hit, K = 1, may name the other triangle of an
    /// exact tie), and the GPU the same up to its float rules (`shaders/raycast.wgsl`), so the
    /// choice is not part of a scene's configuration.
    pub hits: HitKernel,
    /// The scenes this worker bakes (`--partition I/N`; [`Partition::ALL`]: every scene).
    pub partition: partition::Partition,
}

/// The two ways the bake finds each pixel's hits.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum HitKernel {
    /// Object order: each triangle tests the pixels its projection covers ([`pinhole`]).
    #[default]
    Camera,
    /// A K-hit BVH query per pixel ray ([`RayCaster::hits`]).
    Bvh,
    /// The same BVH (built on the CPU) queried on the GPU, a shard's rays at a time
    /// ([`crate::gpu`]; `bake --device wgpu`).
    Gpu,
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

/// Bakes every scene of a plan into its output folder; one scene's failure never stops the
/// others.
pub fn bake_plan(plan: &Plan, opts: &BakeOptions, progress: &dyn Progress) -> Result<BakeReport, BakeError> {
    let plan = prepare(plan, opts)?;
    let store = LocalDir::open(&plan.out, plan.scenes.iter().map(|s| s.name.as_str()))?;
    bake_plan_into(&plan, &store, opts, progress)
}

/// [`bake_plan`] into an object store (`s3://bucket/prefix`).
#[cfg(feature = "s3")]
pub fn bake_plan_to_s3(
    plan: &Plan,
    url: &str,
    opts: &BakeOptions,
    progress: &dyn Progress,
) -> Result<BakeReport, BakeError> {
    let plan = prepare(plan, opts)?;
    let store = crate::dataset::s3::S3Store::open(url)?;
    bake_plan_into(&plan, &store, opts, progress)
}

/// The embedded dataset generated (if the plan has one; idempotent, so every worker may), and
/// the plan cut to this worker's partition.
fn prepare<'a>(plan: &'a Plan, opts: &BakeOptions) -> Result<std::borrow::Cow<'a, Plan>, BakeError> {
    if let Some((dir, spec)) = &plan.generate {
        let spec = datagen::DatasetSpec {
            seed: spec.seed,
            n_cars: spec.n_cars,
            family: spec.family,
        };
        datagen::generate(dir, &spec).map_err(|source| BakeError::Generate {
            path: dir.clone(),
            source,
        })?;
    }
    if opts.partition == partition::Partition::ALL {
        return Ok(std::borrow::Cow::Borrowed(plan));
    }
    Ok(std::borrow::Cow::Owned(Plan {
        scenes: plan
            .scenes
            .iter()
            .filter(|s| opts.partition.holds(&s.name))
            .cloned()
            .collect(),
        ..plan.clone()
    }))
}

/// [`bake_plan`] into any store (the embedded dataset, if the plan has one, already generated).
pub fn bake_plan_into(
    plan: &Plan,
    store: &impl Store,
    opts: &BakeOptions,
    progress: &dyn Progress,
) -> Result<BakeReport, BakeError> {
    let mut scenes = Vec::new();
    for (i, scene) in plan.scenes.iter().enumerate() {
        let n_rays = scene.poses.len() as u64 * scene.config.intrinsics.n_pixels() as u64;
        progress.scene_start(i, plan.scenes.len(), &scene.name, scene.poses.len(), n_rays);
        // A lost race is no failure of the scene (another worker committed it), so it leaves
        // no failure record behind for the index.
        let mut raced = false;
        let outcome = match bake_scene(scene, store, plan, opts, progress) {
            Ok(o) => o,
            Err(e) => {
                raced = matches!(e, SceneError::Store(StoreError::Raced { .. }));
                SceneOutcome::Failed(crate::error::chain(&e))
            }
        };
        // What the index step reports: a failed scene's reason stays beside the scenes until
        // the scene bakes.
        // Neither stops the plan: a scene whose record cannot be kept says so in its outcome.
        let outcome = match outcome {
            SceneOutcome::Failed(why) if raced => SceneOutcome::Failed(why),
            SceneOutcome::Failed(why) => match store.record_failure(&scene.name, &why) {
                Ok(()) => SceneOutcome::Failed(why),
                Err(e) => SceneOutcome::Failed(format!(
                    "{why} (and its failure record for the index could not be written: {})",
                    crate::error::chain(&e)
                )),
            },
            ok => match store.clear_failure(&scene.name) {
                Ok(()) => ok,
                Err(e) => SceneOutcome::Failed(format!(
                    "baked, but its earlier failure record could not be removed, so the index would \
                     report it failed: {}",
                    crate::error::chain(&e)
                )),
            },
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
        .map_err(|source| BakeError::Threads { threads, source })?;
    pool.install(|| bake_plan(plan, opts, progress))
}

/// A scene's mesh as its record and shards name it: its key (relative to the lock's folder, or
/// `$DATA_ROOT/...`, as the input hashes are keyed; never an absolute path, so a node that
/// mounts the data elsewhere finds its scenes up to date) and its SHA-256.
pub(crate) struct MeshId<'a> {
    pub key: &'a str,
    pub sha256: &'a str,
}

/// The hash that decides whether a baked scene is up to date: baker version, the mesh's key
/// ([`MeshId`]) and the resolved configuration (input file contents are compared separately).
pub fn config_hash(scene: &ScenePlan, mesh_key: &str) -> String {
    use sha2::Digest;
    let mut key = serde_json::json!({
        "bake_version": BAKE_VERSION,
        "shard_format": shard::format_name(scene.config.shard_format),
        "scene": scene.name,
        "mesh": mesh_key,
        "config": scene.config,
    });
    // SRN-layout poses are written in SRN's own world since 2026-12-22 (they were in the
    // project's): such scenes rebake, the others keep their hash.
    if scene.config.layouts.contains(&crate::manifest::Layout::Srn) {
        key["srn_pose_world"] = "srn".into();
    }
    crate::fsio::hex(&sha2::Sha256::digest(key.to_string().as_bytes()))
}

/// Bakes one scene under its lock (two bakes into one store take turns on a scene, the second
/// waiting and saying so), unless the stored one is up to date.
fn bake_scene(
    scene: &ScenePlan,
    store: &impl Store,
    plan: &Plan,
    opts: &BakeOptions,
    progress: &dyn Progress,
) -> Result<SceneOutcome, SceneError> {
    let _lock = store.lock(&scene.name, &|holder| progress.waiting(&scene.name, holder))?;
    let t_start = Instant::now();
    let lock_dir = match &opts.lock {
        Some((p, _)) => p.parent().unwrap_or(Path::new(".")).to_path_buf(),
        None => plan
            .manifest
            .parent()
            .and_then(Path::parent)
            .unwrap_or(Path::new("."))
            .to_path_buf(),
    };
    let base = KeyBase {
        lock_dir: &lock_dir,
        data_root: plan.data_root.as_deref(),
    };
    // 1. Nothing of the user's is replaced, or read from inside what this scene's output replaces.
    store.check_replaceable(&scene.name)?;
    store.check_inputs_outside(&scene.name, std::slice::from_ref(&scene.mesh))?;
    let manifest_key = crate::manifest::lock_key(&plan.manifest, &lock_dir, None);
    let check_lock = |inputs: &BTreeMap<String, String>| -> Result<(), SceneError> {
        match &opts.lock {
            Some((lock_path, lock)) => Ok(lock.check_inputs(inputs, lock_path, &manifest_key)?),
            None => Ok(()),
        }
    };
    if !opts.force && inputs::is_up_to_date(store, scene, &base, check_lock)? {
        return Ok(SceneOutcome::UpToDate);
    }

    if opts.hits == HitKernel::Gpu && scene.config.max_hits as usize > crate::gpu::K_MAX {
        return Err(SceneError::GpuMaxHits {
            k: scene.config.max_hits,
            max: crate::gpu::K_MAX,
        });
    }

    // 2. Load (a loader panic on a hostile file must not take the other scenes down), and hash
    // the mesh file beside it: on the bunny the hash is a third of the parse's time, and with two
    // threads it overlaps it.
    let (loaded, mesh_hash) = rayon::join(
        || std::panic::catch_unwind(AssertUnwindSafe(|| Mesh::load_with(&scene.mesh, &scene.references))),
        || crate::fsio::sha256_file(&scene.mesh),
    );
    let mut mesh = match loaded {
        Ok(m) => m?,
        Err(_) => {
            return Err(SceneError::LoaderCrashed {
                path: scene.mesh.clone(),
            })
        }
    };
    let mut input_files = mesh.inputs.clone();
    input_files.extend(scene.extra_inputs.iter().cloned());
    store.check_inputs_outside(&scene.name, &input_files)?;
    let inputs = inputs::hash_inputs(&input_files, &base, Some((&scene.mesh, &mesh_hash)))?;
    check_lock(&inputs)?;
    let normalisation = mesh.normalise(scene.config.normalisation)?;
    let load_s = t_start.elapsed().as_secs_f64();

    // 3. What the hit kernel searches (timed as `bvh_s`): the camera kernel's sorted triangles,
    // or the BVH, built on one thread so its layout (and so tie-breaking between equal hits)
    // never depends on the thread count. The camera kernel needs no BVH.
    let t_bvh = Instant::now();
    let hits = match opts.hits {
        HitKernel::Camera => HitFinder::Camera(pinhole::Scene::new(&mesh.positions, &mesh.triangles)),
        HitKernel::Bvh => {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .map_err(SceneError::Pool)?;
            HitFinder::Bvh(pool.install(|| RayCaster::build(&mesh.positions, &mesh.triangles, scene.config.bvh)))
        }
        HitKernel::Gpu => {
            let gpu = crate::gpu::context().map_err(SceneError::Gpu)?;
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .map_err(SceneError::Pool)?;
            let caster = pool.install(|| RayCaster::build(&mesh.positions, &mesh.triangles, scene.config.bvh));
            HitFinder::Gpu(gpu.upload(&caster).map_err(SceneError::Gpu)?)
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

    // 4. Trace and write every view and shard into the stage, then the record that lists them;
    // the stage is removed if anything fails, and committed whole otherwise.
    let mesh_key = base.key(&scene.mesh);
    let config_sha256 = config_hash(scene, &mesh_key);
    let generation = crate::dataset::index::generation_of(&config_sha256, &inputs);
    let stage = store.stage(&scene.name, &generation)?;
    // The mesh file's hash, from the input hashes already taken (the mesh is read first).
    let mesh_sha = mesh
        .inputs
        .first()
        .and_then(|p| inputs.get(&base.key(p)))
        .cloned()
        .unwrap_or_default();
    let mesh_id = MeshId {
        key: &mesh_key,
        sha256: &mesh_sha,
    };
    let w = write::write_scene(&ctx, scene, &mesh_id, &stage, progress)?;
    // The surface samples, for supervision between the rays.
    let t_surface = Instant::now();
    let surface_record = if config.surface_samples > 0 {
        let samples = surface::draw(
            &mesh,
            &ctx.shader,
            config.surface_samples,
            config.sample_seed,
            ctx.scene_key,
        );
        let (bytes, record) = samples.encode(shard::format_name(config.shard_format));
        stage.put(&record.file, &bytes)?;
        Some(record)
    } else {
        None
    };
    let surface_s = t_surface.elapsed().as_secs_f64();
    let shard_bytes: u64 = w.shards.iter().map(|s| s.bytes).sum();
    // Every file but scene.json itself, which lists them (and is not in the total either).
    let files = stage.files();
    let mut record = SceneRecord {
        format: SCENE_FORMAT.into(),
        scene: scene.name.clone(),
        mesh: mesh_key.clone(),
        config: config.clone(),
        config_sha256,
        generation,
        objects: String::new(),
        inputs,
        normalisation,
        mesh_stats: MeshStats {
            triangles: mesh.triangles.len(),
            vertices: mesh.positions.len(),
            materials: mesh.materials.len(),
            textures: mesh.textures.len(),
        },
        bytes: Bytes {
            shards: shard_bytes,
            per_ray: shard_bytes as f64 / w.counts.rays.max(1) as f64,
            scene_total: files.values().sum(),
        },
        counts: w.counts,
        shards: w.shards,
        cam2world: scene.poses.iter().map(Pose::rows).collect(),
        surface: surface_record,
        files,
        timings: Timings {
            load_s,
            bvh_s,
            trace_s: w.trace_s,
            write_s: w.write_s,
            surface_s,
            total_s: 0.0,
            rays_per_s: 0.0,
            parts: w.parts,
        },
        tool: format!("mesh2nerf {}", env!("CARGO_PKG_VERSION")),
        bake_version: BAKE_VERSION,
    };
    record.timings.total_s = t_start.elapsed().as_secs_f64();
    record.timings.rays_per_s = record.counts.rays as f64 / w.trace_s.max(1e-9);
    let json = serde_json::to_string_pretty(&record).expect("scene record serialises") + "\n";
    stage.put("scene.json", json.as_bytes())?;
    stage.commit()?;
    Ok(SceneOutcome::Baked {
        rays: record.counts.rays,
        seconds: record.timings.total_s,
    })
}

#[cfg(test)]
mod tests {
    use crate::dataset::ShardRecord;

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
