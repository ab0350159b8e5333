//! `bake`, `inspect`, `lock`, `generate` and `chart`: stage one's commands, with the bake's
//! progress bars.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use indicatif::{ProgressBar, ProgressStyle};

use super::{thread_pool, UsageError};
use mesh2nerf::bake::{self, BakeOptions, Progress, SceneOutcome};
use mesh2nerf::datagen;
use mesh2nerf::dataset::files::write_atomic;
use mesh2nerf::dataset::{shard, SceneRecord};
use mesh2nerf::fsio::References;
use mesh2nerf::manifest::lock::{self, PinMode};
use mesh2nerf::manifest::{self, CliOverrides, Lock, Plan, SceneOverrides, ShadingModel, ShadingSpec};
use mesh2nerf::shade::TextureSampling;

#[derive(Clone, Copy, ValueEnum)]
enum ShadingArg {
    Phong,
    Unlit,
}

#[derive(Clone, Copy, ValueEnum)]
enum SamplingArg {
    AlignCorners,
    PixelCenters,
}

#[derive(clap::Args)]
pub struct BakeArgs {
    /// A bake manifest (see manifests/default.json): its scenes and their settings.
    #[arg(long, conflicts_with_all = ["mesh", "cameras"])]
    manifest: Option<PathBuf>,
    /// One mesh to bake with `--cameras`.
    #[arg(long, requires = "cameras")]
    mesh: Option<PathBuf>,
    /// A camera-list JSON: {"width", "height", "fx", "fy", "cx", "cy", "cam2world_opencv": [...]}.
    #[arg(long, requires = "mesh")]
    cameras: Option<PathBuf>,
    /// Output folder: each scene goes to OUT/<scene>/ (a manifest's own `out` otherwise); or
    /// an object store, s3://bucket/prefix (endpoint and credentials from the AWS_* variables).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Worker threads (default: every core).
    #[arg(long)]
    threads: Option<usize>,
    /// Rebake scenes that are up to date.
    #[arg(long)]
    force: bool,
    /// No progress and no per-scene lines; the scenes that failed, and why, are still printed.
    #[arg(long)]
    quiet: bool,
    /// Root of external datasets (`$DATA_ROOT` in manifests).
    #[arg(long)]
    data_root: Option<PathBuf>,
    /// Shading for `--mesh` bakes.
    #[arg(long, value_enum, requires = "mesh")]
    shading: Option<ShadingArg>,
    /// Texture-sampling convention for `--mesh` bakes (Blender's is `pixel-centers`).
    #[arg(long, value_enum, requires = "mesh")]
    texture_sampling: Option<SamplingArg>,
    /// The lock file to check inputs against (default: datasets.lock beside or above the manifest).
    #[arg(long)]
    lock: Option<PathBuf>,
    /// How pixel rays find their first K hits: `camera` projects each triangle onto the views
    /// (the default), `bvh` queries the BVH per ray. The shards are the same; this is for
    /// benchmarks and cross-checks.
    #[arg(long, value_enum, default_value = "camera")]
    hits: HitsArg,
    /// Where the hits are found: `cpu` (the default, by `--hits`), or `wgpu`: the BVH's queries
    /// on a GPU through wgpu (Vulkan, Metal or DX12; `--hits` is then ignored). The shards agree
    /// with the CPU's up to the shader's float rules.
    #[arg(long, value_enum, default_value = "cpu")]
    device: DeviceArg,
    /// Read the files a mesh names (MTL libraries, textures, glTF buffers) wherever they are,
    /// symbolic links and `../` included: for trusted data only. By default they must lie inside
    /// the mesh's folder (or the data root, where a manifest says `"references": "data_root"`).
    #[arg(long)]
    trust_references: bool,
    /// Bake only partition I of N (`I/N`; scenes are split by a stable hash of their names), or
    /// `auto`: the partition a Slurm job array's or a Kubernetes Indexed Job's variables give
    /// (with `MESH2NERF_PARTITIONS`). Without it, every scene, inside an array job too.
    #[arg(long, requires = "manifest")]
    partition: Option<String>,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum HitsArg {
    Camera,
    Bvh,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum DeviceArg {
    Cpu,
    Wgpu,
}

#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("mode").required(true).args(["check", "update"])))]
pub struct LockArgs {
    /// Compare every manifest's inputs with the lock (exit 1 on a difference).
    #[arg(long)]
    check: bool,
    /// Rewrite the lock from the inputs as they are now.
    #[arg(long)]
    update: bool,
    #[arg(long, default_value = "datasets.lock")]
    lock: PathBuf,
    /// Folder of manifests (default: `manifests/` beside the lock file).
    #[arg(long)]
    manifests: Option<PathBuf>,
    #[arg(long)]
    data_root: Option<PathBuf>,
}

/// indicatif bars on a terminal, one plain line per scene otherwise, nothing with --quiet (the
/// failures are then listed at the end, by `cmd_bake`).
struct CliProgress {
    quiet: bool,
    tty: bool,
    bar: Mutex<Option<ProgressBar>>,
    rays: AtomicU64,
    views: AtomicU64,
    n_views: AtomicU64,
    started: Mutex<Instant>,
}

impl CliProgress {
    fn new(quiet: bool) -> CliProgress {
        CliProgress {
            quiet,
            tty: std::io::stderr().is_terminal(),
            bar: Mutex::new(None),
            rays: AtomicU64::new(0),
            views: AtomicU64::new(0),
            n_views: AtomicU64::new(0),
            started: Mutex::new(Instant::now()),
        }
    }
}

impl Progress for CliProgress {
    fn scene_start(&self, index: usize, n_scenes: usize, name: &str, n_views: usize, n_rays: u64) {
        *self.started.lock().expect("progress lock") = Instant::now();
        self.rays.store(0, Ordering::Relaxed);
        self.views.store(0, Ordering::Relaxed);
        self.n_views.store(n_views as u64, Ordering::Relaxed);
        if self.quiet || !self.tty {
            return;
        }
        // The bar counts rays (they arrive tile by tile), the message views and speed.
        let bar = ProgressBar::new(n_rays);
        bar.set_style(
            ProgressStyle::with_template("{prefix} [{bar:30}] {msg}  ETA {eta}")
                .expect("valid template")
                .progress_chars("=> "),
        );
        bar.set_prefix(format!("[{}/{}] {name}", index + 1, n_scenes));
        *self.bar.lock().expect("progress lock") = Some(bar);
    }

    fn rays_done(&self, n: u64) {
        let total = self.rays.fetch_add(n, Ordering::Relaxed) + n;
        if let Some(bar) = self.bar.lock().expect("progress lock").as_ref() {
            let secs = self
                .started
                .lock()
                .expect("progress lock")
                .elapsed()
                .as_secs_f64()
                .max(1e-6);
            let views = self.views.load(Ordering::Relaxed);
            let n_views = self.n_views.load(Ordering::Relaxed);
            bar.set_position(total);
            bar.set_message(format!(
                "{views}/{n_views} views  {:.2} Mrays/s",
                total as f64 / secs / 1e6
            ));
        }
    }

    fn views_done(&self, n: usize) {
        self.views.fetch_add(n as u64, Ordering::Relaxed);
    }

    fn waiting(&self, name: &str, holder: Option<u32>) {
        if !self.quiet {
            let who = holder.map(|pid| format!(" (pid {pid})")).unwrap_or_default();
            eprintln!("waiting for {name}: another bake{who} is baking it into the same folder");
        }
    }

    fn scene_end(&self, name: &str, outcome: &SceneOutcome) {
        if let Some(bar) = self.bar.lock().expect("progress lock").take() {
            bar.finish_and_clear();
        }
        if self.quiet {
            return;
        }
        match outcome {
            SceneOutcome::Baked { rays, seconds } => {
                eprintln!(
                    "baked {name}: {rays} rays in {seconds:.2} s ({:.2} Mrays/s)",
                    *rays as f64 / seconds.max(1e-9) / 1e6
                )
            }
            SceneOutcome::UpToDate => {
                eprintln!("up to date {name}: inputs and configuration unchanged (use --force to rebake)")
            }
            SceneOutcome::Failed(m) => eprintln!("FAILED {name}: {m}"),
        }
    }
}

/// `--out` as an object store's address, where it is one.
fn s3_out(out: &Option<PathBuf>) -> Option<String> {
    out.as_ref()
        .and_then(|o| o.to_str())
        .filter(|o| o.starts_with("s3://"))
        .map(str::to_string)
}

pub fn cmd_bake(a: BakeArgs) -> Result<ExitCode> {
    let s3 = s3_out(&a.out);
    if s3.is_some() && a.manifest.is_none() {
        bail!("--out s3://... bakes a manifest's scenes; bake a single mesh into a folder");
    }
    let (plan, lock) = match (&a.manifest, &a.mesh, &a.cameras) {
        (Some(m), None, None) => {
            let cli = CliOverrides {
                out: if s3.is_some() { None } else { a.out.clone() },
                data_root: a.data_root.clone(),
                trust_references: a.trust_references,
            };
            let plan = manifest::resolve_file(m, &cli)?;
            let lock_path = a.lock.clone().or_else(|| manifest::find_lock(m));
            let lock = match lock_path {
                Some(p) => Some((p.clone(), Lock::load(&p)?)),
                None => {
                    if !a.quiet {
                        eprintln!(
                            "warning: no datasets.lock found beside or above {}; inputs are not checked",
                            m.display()
                        );
                    }
                    None
                }
            };
            (plan, lock)
        }
        (None, Some(mesh), Some(cams)) => {
            let out = a.out.clone().ok_or(UsageError("bake --mesh needs --out DIR"))?;
            let overrides = SceneOverrides {
                shading: a.shading.map(|s| ShadingSpec {
                    model: match s {
                        ShadingArg::Phong => ShadingModel::Phong,
                        ShadingArg::Unlit => ShadingModel::Unlit,
                    },
                    preset: None,
                    light: None,
                    ambient: None,
                    diffuse: None,
                    specular: None,
                    shininess: None,
                }),
                texture_sampling: a.texture_sampling.map(|s| match s {
                    SamplingArg::AlignCorners => TextureSampling::AlignCorners,
                    SamplingArg::PixelCenters => TextureSampling::PixelCenters,
                }),
                ..Default::default()
            };
            let references = if a.trust_references {
                References::Trusted
            } else {
                References::MeshFolder
            };
            (Plan::single_mesh(mesh, cams, &out, overrides, references)?, None)
        }
        _ => return Err(UsageError("give either --manifest FILE or --mesh FILE --cameras FILE").into()),
    };
    let env = |k: &str| std::env::var(k).ok();
    let partition = match &a.partition {
        Some(text) => bake::partition::Partition::from_arg(text, &env)?,
        None => {
            if let Some(task) = bake::partition::unpartitioned_array_task(&env) {
                if !a.quiet {
                    eprintln!(
                        "note: {task} without --partition: baking every scene of the manifest \
                         (give --partition auto to bake this task's share)"
                    );
                }
            }
            bake::partition::Partition::ALL
        }
    };
    let pool = thread_pool(a.threads)?;
    if a.device == DeviceArg::Wgpu {
        // Before any scene: without an adapter every scene would fail the same way.
        let gpu = mesh2nerf::gpu::context().context("bake --device wgpu")?;
        if !a.quiet {
            eprintln!("GPU: {}", gpu.adapter());
        }
    }
    let progress = CliProgress::new(a.quiet);
    let opts = BakeOptions {
        partition,
        force: a.force,
        lock,
        hits: match (a.device, a.hits) {
            (DeviceArg::Wgpu, _) => bake::HitKernel::Gpu,
            (DeviceArg::Cpu, HitsArg::Camera) => bake::HitKernel::Camera,
            (DeviceArg::Cpu, HitsArg::Bvh) => bake::HitKernel::Bvh,
        },
    };
    let report = match &s3 {
        #[cfg(feature = "s3")]
        Some(url) => pool.install(|| bake::bake_plan_to_s3(&plan, url, &opts, &progress))?,
        #[cfg(not(feature = "s3"))]
        Some(_) => bail!("this mesh2nerf was built without object storage (cargo feature `s3`)"),
        None => pool.install(|| bake::bake_plan(&plan, &opts, &progress))?,
    };
    let out_name = s3.clone().unwrap_or_else(|| plan.out.display().to_string());
    let failed = report.n_failed();
    let up_to_date = report
        .scenes
        .iter()
        .filter(|(_, o)| *o == SceneOutcome::UpToDate)
        .count();
    let baked = report.scenes.len() - failed - up_to_date;
    if !a.quiet {
        let share = if partition == bake::partition::Partition::ALL {
            String::new()
        } else {
            format!(
                " (partition {partition}: {} of the manifest's {} scenes)",
                report.scenes.len(),
                plan.scenes.len()
            )
        };
        eprintln!("{baked} baked, {up_to_date} up to date, {failed} failed{share}; output in {out_name}");
    }
    // A failure is an error, not progress: a quiet nightly job still says which scene failed
    // and why.
    let indent = if a.quiet { "" } else { "  " };
    for (name, o) in &report.scenes {
        if let SceneOutcome::Failed(m) = o {
            eprintln!("{indent}failed {name}: {m}");
        }
    }
    Ok(if failed > 0 {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    })
}

fn inspect_shard(path: &Path) -> Result<()> {
    let mut r = shard::ShardReader::open(path)?;
    println!("{}", path.display());
    for (name, info) in &r.tensors {
        println!("  {name:14} {:4} {:?}", info.dtype.name(), info.shape);
    }
    for key in ["format", "scene", "views", "rng", "thickness", "schedule"] {
        if let Some(v) = r.metadata.get(key) {
            println!("  {key}: {v}");
        }
    }
    r.verify()?;
    println!("  checksum ok");
    Ok(())
}

pub fn cmd_inspect(path: &Path) -> Result<()> {
    if path.is_file() {
        return inspect_shard(path);
    }
    if !path.join("scene.json").exists() {
        bail!("{} is neither a shard nor a baked scene folder", path.display());
    }
    let rec = SceneRecord::read(path)?;
    println!("scene {} ({})", rec.scene, rec.mesh);
    println!(
        "  {} triangles, {} materials, {} textures",
        rec.mesh_stats.triangles, rec.mesh_stats.materials, rec.mesh_stats.textures
    );
    println!(
        "  {} views {}x{}, {} rays, {:.1}% hit, {} samples/ray, up to {} hits/ray",
        rec.counts.views,
        rec.config.intrinsics.width,
        rec.config.intrinsics.height,
        rec.counts.rays,
        100.0 * rec.counts.hit_rays as f64 / rec.counts.rays.max(1) as f64,
        rec.counts.samples_per_ray,
        rec.counts.max_hits
    );
    println!(
        "  {} shards of format {}, {} bytes ({:.1} bytes/ray), {} bytes in all",
        rec.shards.len(),
        shard::format_name(rec.config.shard_format),
        rec.bytes.shards,
        rec.bytes.per_ray,
        rec.bytes.scene_total
    );
    println!(
        "  {:.0} rays/s tracing, {:.2} s total",
        rec.timings.rays_per_s, rec.timings.total_s
    );
    for s in &rec.shards {
        let file = SceneRecord::file_in(path, &s.file)?;
        shard::verify_file(&file, &s.expected(rec.counts.max_hits))?;
    }
    println!("  all shard checksums ok");
    match &rec.surface {
        Some(r) => {
            let file = SceneRecord::file_in(path, &r.file)?;
            mesh2nerf::dataset::surface::SurfaceSamples::read(&file, r)?;
            println!("  {} surface samples ({} bytes), checksum ok", r.points, r.bytes);
        }
        None => println!("  no surface samples (baked before they were, or with samples.surface 0)"),
    }
    Ok(())
}

pub fn cmd_chart(figure: &Path, out: &Path) -> Result<()> {
    let text = mesh2nerf::fsio::read_text(figure, mesh2nerf::fsio::MAX_JSON_BYTES)
        .with_context(|| format!("cannot read {}", figure.display()))?;
    let f: mesh2nerf::eval::chart::Figure =
        serde_json::from_str(&text).with_context(|| format!("{}: not a figure", figure.display()))?;
    let (svg, png) = mesh2nerf::eval::chart::draw(&f, out)?;
    eprintln!("wrote {} and {}", svg.display(), png.display());
    Ok(())
}

pub fn cmd_lock(a: LockArgs) -> Result<ExitCode> {
    let lock_dir = a
        .lock
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
        .to_path_buf();
    let dir = a.manifests.clone().unwrap_or_else(|| lock_dir.join("manifests"));
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("cannot list manifests in {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .collect();
    files.sort();
    let old = if a.lock.exists() {
        // --update needs the old lock too: it keeps the pins of manifests it cannot resolve here.
        Lock::load(&a.lock).with_context(|| {
            format!(
                "the lock {} cannot be read; restore it, or delete it and run `mesh2nerf lock --update`",
                a.lock.display()
            )
        })?
    } else {
        Lock {
            version: 1,
            ..Default::default()
        }
    };
    let mode = if a.update { PinMode::Update } else { PinMode::Check };
    let pins = lock::pin(&files, &lock_dir, a.data_root.as_deref(), &old, mode)?;
    for (key, why) in &pins.skipped {
        eprintln!("skipped {key}: {why}");
    }
    if a.update {
        write_atomic(&a.lock, pins.lock.to_json().as_bytes())
            .with_context(|| format!("cannot write {}", a.lock.display()))?;
        let n: usize = pins.lock.manifests.values().map(|m| m.len()).sum();
        eprintln!(
            "wrote {} ({} files in {} manifests)",
            a.lock.display(),
            n,
            pins.lock.manifests.len()
        );
        for p in &pins.problems {
            eprintln!("  could not pin: {p}");
        }
        return Ok(if pins.problems.is_empty() {
            ExitCode::SUCCESS
        } else {
            ExitCode::from(1)
        });
    }
    let mut diffs = pins.problems.clone();
    diffs.extend(lock::differences(&old, &pins.lock));
    if diffs.is_empty() {
        eprintln!(
            "{} matches every input of {} manifests",
            a.lock.display(),
            pins.lock.manifests.len()
        );
        Ok(ExitCode::SUCCESS)
    } else {
        for d in &diffs {
            eprintln!("  {d}");
        }
        eprintln!(
            "{}: {} differences; run `mesh2nerf lock --update` if they are intended",
            a.lock.display(),
            diffs.len()
        );
        Ok(ExitCode::from(1))
    }
}

/// `mesh2nerf generate`: the embedded dataset, its size checked first.
pub fn cmd_generate(out: &Path, seed: u64, n_cars: usize, family: datagen::Family) -> Result<ExitCode> {
    let spec = datagen::DatasetSpec { seed, n_cars, family }.check()?;
    let files = datagen::generate(out, &spec)?;
    eprintln!("wrote {} files under {}", files.len(), out.display());
    Ok(ExitCode::SUCCESS)
}

#[derive(clap::Args)]
pub struct IndexArgs {
    /// The output folder the bake workers wrote (a manifest's `out` by default), or
    /// s3://bucket/prefix.
    #[arg(long, required_unless_present = "manifest")]
    out: Option<PathBuf>,
    /// Also delete what no committed record names (in an object store: replaced generations,
    /// killed uploads) once older than --gc-min-age.
    #[arg(long)]
    gc: bool,
    /// Seconds an unreferenced object must have existed before --gc deletes it (a younger one
    /// may belong to a bake still uploading).
    #[arg(long, default_value_t = 3600)]
    gc_min_age: i64,
    /// The bake manifest: its scenes are the ones indexed, and those neither baked nor failed
    /// are reported missing.
    #[arg(long)]
    manifest: Option<PathBuf>,
    /// Root of external datasets (`$DATA_ROOT` in the manifest).
    #[arg(long)]
    data_root: Option<PathBuf>,
}

/// `mesh2nerf index`: exit 1 when a scene failed or is missing, so that a nightly job's last
/// step fails where a worker did.
pub fn cmd_index(a: IndexArgs) -> Result<ExitCode> {
    let s3 = s3_out(&a.out);
    let (out, expected) = match &a.manifest {
        Some(m) => {
            let cli = CliOverrides {
                out: if s3.is_some() { None } else { a.out.clone() },
                data_root: a.data_root.clone(),
                trust_references: false,
            };
            let plan = manifest::resolve_file(m, &cli)?;
            let names: Vec<String> = plan.scenes.iter().map(|s| s.name.clone()).collect();
            (plan.out, Some(names))
        }
        None => (a.out.clone().expect("clap requires --out without --manifest"), None),
    };
    use mesh2nerf::dataset::index::{self, Catalog};
    let built = match &s3 {
        #[cfg(feature = "s3")]
        Some(url) => {
            let store = mesh2nerf::dataset::s3::S3Store::open(url)?;
            let built = index::build(&store, expected.as_deref())?;
            if a.gc {
                let (n, bytes) = store.gc(a.gc_min_age, false)?;
                eprintln!(
                    "gc: deleted {n} objects ({:.1} MB) that no record names",
                    bytes as f64 / 1e6
                );
            }
            (built, store.location(index::INDEX_FILE))
        }
        #[cfg(not(feature = "s3"))]
        Some(_) => bail!("this mesh2nerf was built without object storage (cargo feature `s3`)"),
        None => {
            let folder = index::Folder(&out);
            let built = index::build(&folder, expected.as_deref())?;
            if a.gc {
                // A folder's leftovers are the temporaries of killed bakes: this host's are
                // swept by its next bake of the scene, under the scene's lock; another host's
                // are that host's to remove.
                eprintln!("gc: nothing to delete in a folder (each host's bakes sweep their own temporaries)");
            }
            (built, folder.location(index::INDEX_FILE))
        }
    };
    let (built, where_) = built;
    let r = &built.report;
    let t = &built.index.totals;
    eprintln!(
        "{}: {} scenes, {} shards, {} rays, {:.1} MB{}",
        where_,
        t.scenes,
        t.shards,
        t.rays,
        t.bytes as f64 / 1e6,
        if built.changed { "" } else { " (unchanged)" }
    );
    eprintln!(
        "  {} added, {} rebaked, {} unchanged, {} removed, {} failed, {} missing",
        r.added.len(),
        r.rebaked.len(),
        r.unchanged.len(),
        r.removed.len(),
        r.failed.len(),
        r.missing.len()
    );
    for (name, why) in &r.rebaked {
        eprintln!("  rebaked {name}: {why}");
    }
    for (name, why) in &r.failed {
        eprintln!("  failed {name}: {why}");
    }
    for name in &r.missing {
        eprintln!("  missing {name}: neither baked nor failed (did a worker stop early?)");
    }
    Ok(if r.has_failures() {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    })
}

/// `mesh2nerf pull s3://bucket/prefix/SCENE DIR`.
#[cfg(feature = "s3")]
pub fn cmd_pull(from: &str, dir: &Path) -> Result<ExitCode> {
    let rest = from
        .strip_prefix("s3://")
        .with_context(|| format!("{from}: expected s3://bucket/prefix/scene"))?
        .trim_end_matches('/');
    let (store_url, scene) = rest
        .rsplit_once('/')
        .with_context(|| format!("{from}: expected s3://bucket/prefix/scene"))?;
    let store = mesh2nerf::dataset::s3::S3Store::open(&format!("s3://{store_url}"))?;
    let rec = store.pull(scene, dir)?;
    eprintln!(
        "pulled {scene} into {}: {} files, {} shards, checksums ok",
        dir.display(),
        rec.files.len() + 1,
        rec.shards.len()
    );
    Ok(ExitCode::SUCCESS)
}
