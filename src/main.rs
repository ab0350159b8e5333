//! The `mesh2nerf` command line: argument parsing, progress bars and exit codes. Everything
//! else lives in the library; this file only decides what to print and how to exit.
//!
//! Exit codes: 0 all scenes baked or up to date (or the check passed), 1 some scenes failed
//! (or the lock check found differences), 2 usage or manifest error.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

use mesh2nerf::bake::{self, BakeOptions, Progress, SceneOutcome};
use mesh2nerf::camera::PixelRays;
use mesh2nerf::fsio::References;
use mesh2nerf::manifest::{self, CliOverrides, Lock, Plan, SceneOverrides, ScenePlan, ShadingModel, ShadingSpec};
use mesh2nerf::mesh::{Mesh, Normalisation};
use mesh2nerf::raycast::{pinhole, BvhPreset, RayCaster};
use mesh2nerf::{datagen, npy, shard};

mod train_cli;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(name = "mesh2nerf", version, about = "Mesh2NeRF: bake meshes into NeRF supervision")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Bake the scenes of a manifest (or one mesh with a camera list) into shards and per-view files.
    Bake(BakeArgs),
    /// Closest hits of rays from a .npy file (the interface for oracles and benchmarks).
    Raycast(RaycastArgs),
    /// Summarise a shard or a baked scene folder, verifying checksums.
    Inspect { path: PathBuf },
    /// Check or update datasets.lock against the inputs of every manifest.
    Lock(LockArgs),
    /// Draw a figure (a JSON `Figure` of measured series) as STEM.png and STEM.svg.
    Chart {
        /// The figure's JSON (`eval::chart::Figure`: a title, panels of measured series, a caption).
        #[arg(long)]
        figure: PathBuf,
        /// Output path without extension: STEM.png and STEM.svg are written.
        #[arg(long)]
        out: PathBuf,
    },
    /// Fit an Instant-NGP model to baked scenes, from the mesh or from images.
    TrainScene(train_cli::TrainSceneArgs),
    /// Render a checkpoint's views from a camera list into PNGs.
    Render(train_cli::RenderArgs),
    /// PSNR and SSIM of a checkpoint on a baked scene's held-out views (JSON on stdout).
    Eval(train_cli::EvalArgs),
    /// Write the embedded procedural dataset.
    Generate {
        /// The dataset's folder (cars/ and primitives/ are written under it).
        #[arg(long)]
        out: PathBuf,
        /// The seed the cars are drawn from (the same seed writes the same files).
        #[arg(long, default_value_t = 2024)]
        seed: u64,
        /// How many cars.
        #[arg(long, default_value_t = 4)]
        n_cars: usize,
    },
}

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
struct BakeArgs {
    /// A bake manifest (see manifests/default.json): its scenes and their settings.
    #[arg(long, conflicts_with_all = ["mesh", "cameras"])]
    manifest: Option<PathBuf>,
    /// One mesh to bake with `--cameras`.
    #[arg(long, requires = "cameras")]
    mesh: Option<PathBuf>,
    /// A camera-list JSON: {"width", "height", "fx", "fy", "cx", "cy", "cam2world_opencv": [...]}.
    #[arg(long, requires = "mesh")]
    cameras: Option<PathBuf>,
    /// Output folder: each scene goes to OUT/<scene>/ (a manifest's own `out` otherwise).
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
    /// Read the files a mesh names (MTL libraries, textures, glTF buffers) wherever they are,
    /// symbolic links and `../` included: for trusted data only. By default they must lie inside
    /// the mesh's folder (or the data root, where a manifest says `"references": "data_root"`).
    #[arg(long)]
    trust_references: bool,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum HitsArg {
    Camera,
    Bvh,
}

#[derive(clap::Args)]
struct RaycastArgs {
    /// The mesh (OBJ or glTF / GLB), traced as loaded unless --normalise says otherwise.
    #[arg(long)]
    mesh: PathBuf,
    /// float32 [N, 6]: origin, direction (in the mesh's own coordinates).
    #[arg(long, required_unless_present = "cameras", conflicts_with = "cameras")]
    rays: Option<PathBuf>,
    /// A camera list (the baker's `--cameras` JSON): trace the pixel rays of every view, row by
    /// row, view after view, and write them to OUT/rays.npy so that other systems can trace the
    /// same rays.
    #[arg(long)]
    cameras: Option<PathBuf>,
    /// How the closest hits are found: a BVH traversal per ray, or (with --cameras only) the
    /// camera kernel, which projects each triangle and tests the pixels its footprint covers.
    /// Both return the same hits, to the bit.
    #[arg(long, value_enum, default_value = "bvh")]
    kernel: KernelArg,
    /// Output folder for t.npy, tri.npy and bary.npy (and rays.npy with --cameras).
    #[arg(long)]
    out: PathBuf,
    /// Worker threads (default: every core).
    #[arg(long)]
    threads: Option<usize>,
    /// The BVH build preset.
    #[arg(long, value_enum, default_value = "medium-build")]
    bvh: BvhArg,
    /// Normalise the mesh as `bake` does before tracing (`unit-cube` is its default), so that
    /// the rays of a camera list made for a bake meet the mesh where the bake's rays do. Rays,
    /// hits and the mesh that --write-mesh writes are then in the normalised frame.
    #[arg(long, value_enum, default_value = "none")]
    normalise: NormaliseArg,
    /// Also write the triangle soup that was traced (vertices.npy, faces.npy).
    #[arg(long)]
    write_mesh: bool,
    /// Trace the rays this many times and report the fastest pass.
    #[arg(long, default_value_t = 1)]
    repeat: usize,
    /// Read the files the mesh names wherever they are (trusted data only; see `bake`).
    #[arg(long)]
    trust_references: bool,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum KernelArg {
    Bvh,
    Camera,
}

/// The manifest's `normalisation` modes, for `raycast --normalise`.
#[derive(Clone, Copy, ValueEnum)]
enum NormaliseArg {
    None,
    UnitCube,
    Srn,
    UnitLongestSide,
}

impl From<NormaliseArg> for Normalisation {
    fn from(a: NormaliseArg) -> Normalisation {
        match a {
            NormaliseArg::None => Normalisation::None,
            NormaliseArg::UnitCube => Normalisation::UnitCube,
            NormaliseArg::Srn => Normalisation::Srn,
            NormaliseArg::UnitLongestSide => Normalisation::UnitLongestSide,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum BvhArg {
    FastestBuild,
    VeryFastBuild,
    FastBuild,
    MediumBuild,
    SlowBuild,
    VerySlowBuild,
}

impl BvhArg {
    fn preset(self) -> BvhPreset {
        match self {
            BvhArg::FastestBuild => BvhPreset::FastestBuild,
            BvhArg::VeryFastBuild => BvhPreset::VeryFastBuild,
            BvhArg::FastBuild => BvhPreset::FastBuild,
            BvhArg::MediumBuild => BvhPreset::MediumBuild,
            BvhArg::SlowBuild => BvhPreset::SlowBuild,
            BvhArg::VerySlowBuild => BvhPreset::VerySlowBuild,
        }
    }
}

#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("mode").required(true).args(["check", "update"])))]
struct LockArgs {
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

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Bake(a) => cmd_bake(a),
        Command::Raycast(a) => cmd_raycast(a).map(|_| ExitCode::SUCCESS),
        Command::Inspect { path } => cmd_inspect(&path).map(|_| ExitCode::SUCCESS),
        Command::Lock(a) => cmd_lock(a),
        Command::TrainScene(a) => train_cli::cmd_train_scene(a).map(|_| ExitCode::SUCCESS),
        Command::Render(a) => train_cli::cmd_render(a).map(|_| ExitCode::SUCCESS),
        Command::Eval(a) => train_cli::cmd_eval(a).map(|_| ExitCode::SUCCESS),
        Command::Chart { figure, out } => cmd_chart(&figure, &out).map(|_| ExitCode::SUCCESS),
        Command::Generate { out, seed, n_cars } => datagen::DatasetSpec { seed, n_cars }
            .check()
            .map_err(anyhow::Error::msg)
            .and_then(|spec| datagen::generate(&out, &spec).map_err(anyhow::Error::from))
            .map(|files| {
                eprintln!("wrote {} files under {}", files.len(), out.display());
                ExitCode::SUCCESS
            }),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", error_line(&e));
            if e.downcast_ref::<UsageErrorMarker>().is_some()
                || e.chain().any(|c| c.downcast_ref::<manifest::ManifestError>().is_some())
            {
                ExitCode::from(2)
            } else {
                ExitCode::from(1)
            }
        }
    }
}

/// The error and its causes on one line, each said once. The library's errors name their cause
/// in their own message (so that `to_string()` is complete where a scene's failure is recorded),
/// and anyhow's `{:#}` would then print the cause twice ("cannot read: No such file or
/// directory (os error 2): No such file or directory (os error 2)").
fn error_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}

/// Marks an error as a usage error (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("usage error")]
struct UsageErrorMarker;

/// Rays one `raycast` traces: their origins, directions and hits take about 44 bytes each
/// (2^27 rays: 5.9 GB).
const MAX_RAYCAST_RAYS: usize = 1 << 27;

/// More threads than any machine has cores: `--threads 100000000` spent minutes starting them.
const MAX_THREADS: usize = 4096;

fn thread_pool(threads: Option<usize>) -> Result<rayon::ThreadPool> {
    let mut b = rayon::ThreadPoolBuilder::new();
    if let Some(n) = threads {
        if n == 0 {
            bail!("--threads must be at least 1");
        }
        if n > MAX_THREADS {
            bail!("--threads {n} is more than {MAX_THREADS}");
        }
        b = b.num_threads(n);
    }
    b.build().context("cannot start the thread pool")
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

fn scene_name_from(path: &Path) -> String {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scene".into());
    let clean: String = stem
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if clean.is_empty() || clean.starts_with('.') {
        "scene".into()
    } else {
        clean
    }
}

/// A one-scene plan for `bake --mesh FILE --cameras FILE`.
fn single_mesh_plan(
    mesh: &Path,
    cameras: &Path,
    out: &Path,
    shading: Option<ShadingArg>,
    sampling: Option<SamplingArg>,
    trust_references: bool,
) -> Result<Plan> {
    let mut o = SceneOverrides {
        cameras: Some(manifest::CameraSpec::List {
            file: cameras.display().to_string(),
        }),
        ..Default::default()
    };
    if let Some(s) = shading {
        o.shading = Some(ShadingSpec {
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
        });
    }
    o.texture_sampling = sampling.map(|s| match s {
        SamplingArg::AlignCorners => mesh2nerf::shade::TextureSampling::AlignCorners,
        SamplingArg::PixelCenters => mesh2nerf::shade::TextureSampling::PixelCenters,
    });
    let (config, poses, extra_inputs) = manifest::resolve_config(&o, Path::new(""), cameras, "")?;
    Ok(Plan {
        manifest: cameras.to_path_buf(),
        name: scene_name_from(mesh),
        out: out.to_path_buf(),
        generate: None,
        data_root: None,
        scenes: vec![ScenePlan {
            name: scene_name_from(mesh),
            mesh: mesh.to_path_buf(),
            config,
            poses,
            extra_inputs,
            references: if trust_references {
                References::Trusted
            } else {
                References::MeshFolder
            },
        }],
    })
}

fn cmd_bake(a: BakeArgs) -> Result<ExitCode> {
    let (plan, lock) = match (&a.manifest, &a.mesh, &a.cameras) {
        (Some(m), None, None) => {
            let cli = CliOverrides {
                out: a.out.clone(),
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
            let out = a
                .out
                .clone()
                .ok_or_else(|| anyhow::Error::new(UsageErrorMarker).context("bake --mesh needs --out DIR"))?;
            (
                single_mesh_plan(mesh, cams, &out, a.shading, a.texture_sampling, a.trust_references)?,
                None,
            )
        }
        _ => {
            return Err(anyhow::Error::new(UsageErrorMarker)
                .context("give either --manifest FILE or --mesh FILE --cameras FILE"))
        }
    };
    let pool = thread_pool(a.threads)?;
    let progress = CliProgress::new(a.quiet);
    let opts = BakeOptions {
        force: a.force,
        lock,
        hits: match a.hits {
            HitsArg::Camera => bake::HitKernel::Camera,
            HitsArg::Bvh => bake::HitKernel::Bvh,
        },
    };
    let report = pool.install(|| bake::bake_plan(&plan, &opts, &progress))?;
    let failed = report.n_failed();
    let up_to_date = report
        .scenes
        .iter()
        .filter(|(_, o)| *o == SceneOutcome::UpToDate)
        .count();
    let baked = report.scenes.len() - failed - up_to_date;
    if !a.quiet {
        eprintln!(
            "{baked} baked, {up_to_date} up to date, {failed} failed; output in {}",
            plan.out.display()
        );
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

fn cmd_raycast(a: RaycastArgs) -> Result<()> {
    if a.repeat == 0 {
        bail!("--repeat must be at least 1");
    }
    let refs = if a.trust_references {
        References::Trusted
    } else {
        References::MeshFolder
    };
    let mut mesh = Mesh::load_with(&a.mesh, &refs)?;
    mesh.normalise(a.normalise.into())?;
    // The rays: a file of them, or the pixel rays of a camera list.
    let (rays, cameras) = match (&a.rays, &a.cameras) {
        (Some(path), _) => {
            let (shape, rays) = npy::read_f32(path)?;
            if shape.len() == 2 && shape[0] > MAX_RAYCAST_RAYS {
                bail!(
                    "{}: {} rays, more than the {MAX_RAYCAST_RAYS} one run traces",
                    path.display(),
                    shape[0]
                );
            }
            if shape.len() != 2 || shape[1] != 6 {
                bail!(
                    "{}: expected float32 [N, 6] rays (origin, direction), got shape {shape:?}",
                    path.display()
                );
            }
            (rays, None)
        }
        (None, Some(path)) => {
            let list = manifest::load_camera_list(path).map_err(anyhow::Error::msg)?;
            let poses = list
                .poses()
                .map_err(|e| anyhow::anyhow!("camera list {}: {e}", path.display()))?;
            let k = list.intrinsics();
            let n = k.n_pixels() as u64 * poses.len() as u64;
            if n > MAX_RAYCAST_RAYS as u64 {
                bail!(
                    "camera list {}: {} views of {}x{} are {n} rays, more than the {MAX_RAYCAST_RAYS} one run traces",
                    path.display(),
                    poses.len(),
                    k.width,
                    k.height
                );
            }
            let mut rays = Vec::with_capacity(6 * k.n_pixels() * poses.len());
            for pose in &poses {
                let pixel = PixelRays::new(&k, pose);
                for y in 0..k.height {
                    for x in 0..k.width {
                        let r = pixel.ray(x, y);
                        rays.extend(r.origin.to_array().into_iter().chain(r.dir.to_array()));
                    }
                }
            }
            (rays, Some((k, poses)))
        }
        (None, None) => bail!("raycast needs --rays or --cameras"),
    };
    if a.kernel == KernelArg::Camera && cameras.is_none() {
        bail!("--kernel camera traces the pixel rays of a camera list: pass --cameras");
    }
    let n = rays.len() / 6;
    let pool = thread_pool(a.threads)?;
    let t0 = Instant::now();
    // What each kernel builds: the BVH, or the camera kernel's Morton sort of the triangles.
    let (caster, scene) = match a.kernel {
        KernelArg::Bvh => (
            Some(pool.install(|| RayCaster::build(&mesh.positions, &mesh.triangles, a.bvh.preset()))),
            None,
        ),
        KernelArg::Camera => (None, Some(pinhole::Scene::new(&mesh.positions, &mesh.triangles))),
    };
    let build_s = t0.elapsed().as_secs_f64();
    let mut t = vec![f32::INFINITY; n];
    let mut tri = vec![-1i64; n];
    let mut bary = vec![0f32; 2 * n];
    // The timed passes write the outputs too, as the native Embree harness writes its distances.
    let write = |hits: &[Option<mesh2nerf::raycast::Hit>], t: &mut [f32], tri: &mut [i64], bary: &mut [f32]| {
        let outs = t.iter_mut().zip(tri.iter_mut()).zip(bary.as_chunks_mut::<2>().0);
        for (h, ((t, tri), bary)) in hits.iter().zip(outs) {
            if let Some(h) = h {
                (*t, *tri, *bary) = (h.t, h.tri as i64, [h.u, h.v]);
            }
        }
    };
    // Rays per parallel job: a view for the camera kernel, 1,024 rays for the BVH.
    let chunk = match &cameras {
        Some((k, _)) if scene.is_some() => k.n_pixels(),
        _ => 1024,
    };
    // Each thread takes the next job from a shared counter, as the native Embree harness does:
    // the threads then trace neighbouring rays, which meet the same part of the BVH in the
    // shared cache. rayon's halving split gave each thread its own half of the views, each with
    // its own part of the BVH: bunny-sub1's camera rays at 2 threads were 4-6% slower with it
    // (interleaved A/B, BENCHMARKS.md).
    let jobs: Vec<Mutex<(&mut [f32], &mut [i64], &mut [f32], &[f32])>> = t
        .chunks_mut(chunk)
        .zip(tri.chunks_mut(chunk))
        .zip(bary.chunks_mut(2 * chunk))
        .zip(rays.chunks(6 * chunk))
        .map(|(((t, tri), bary), rays)| Mutex::new((t, tri, bary, rays)))
        .collect();
    let mut best = f64::INFINITY;
    for _ in 0..a.repeat {
        let next = AtomicUsize::new(0);
        let start = Instant::now();
        pool.broadcast(|_| {
            let (mut hits, mut bins) = (Vec::new(), None);
            loop {
                let job = next.fetch_add(1, Ordering::Relaxed);
                let Some(slot) = jobs.get(job) else { break };
                let mut slot = slot.lock().unwrap_or_else(|e| e.into_inner());
                let (t, tri, bary, chunk) = &mut *slot;
                let rays = chunk.as_chunks::<6>().0;
                hits.clear();
                hits.resize(rays.len(), None);
                match (&caster, &scene, &cameras) {
                    (_, Some(scene), Some((k, poses))) => {
                        let (view, band) =
                            bins.get_or_insert_with(|| (pinhole::View::new(k, 16), pinhole::BandHits::default()));
                        view.bin(scene, k, &poses[job]);
                        band.closest_view(view, scene, &PixelRays::new(k, &poses[job]), &mut hits);
                    }
                    (Some(caster), _, _) => caster.closest_rays(rays, &mut hits),
                    _ => unreachable!("the camera kernel is refused without a camera list"),
                }
                write(&hits, t, tri, bary);
            }
        });
        best = best.min(start.elapsed().as_secs_f64());
    }
    drop(jobs);
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    npy::write_f32(&a.out.join("t.npy"), &[n], &t)?;
    npy::write_i64(&a.out.join("tri.npy"), &[n], &tri)?;
    npy::write_f32(&a.out.join("bary.npy"), &[n, 2], &bary)?;
    if cameras.is_some() {
        npy::write_f32(&a.out.join("rays.npy"), &[n, 6], &rays)?;
    }
    if a.write_mesh {
        let v: Vec<f32> = mesh.positions.iter().flat_map(|p| p.to_array()).collect();
        let f: Vec<i32> = mesh.triangles.iter().flat_map(|t| t.map(|i| i as i32)).collect();
        npy::write_f32(&a.out.join("vertices.npy"), &[mesh.positions.len(), 3], &v)?;
        npy::write_i32(&a.out.join("faces.npy"), &[mesh.triangles.len(), 3], &f)?;
    }
    let mut summary = serde_json::json!({
        "rays": n, "hits": t.iter().filter(|x| x.is_finite()).count(), "triangles": mesh.triangles.len(),
        "threads": pool.current_num_threads(), "build_s": build_s,
        "kernel": match a.kernel { KernelArg::Bvh => "bvh", KernelArg::Camera => "camera" },
        "trace_s": best, "rays_per_s": n as f64 / best.max(1e-12),
    });
    // The BVH's preset and statistics, where one was built.
    if let Some(c) = &caster {
        let st = c.stats();
        let fields = serde_json::json!({
            "bvh": a.bvh.preset().name(),
            "bvh_nodes": st.nodes, "bvh_leaves": st.leaves, "bvh_packs": st.packs,
            "bvh_node_fill": st.node_fill, "bvh_pack_fill": st.pack_fill,
            "bvh_node_sah": st.node_sah, "bvh_pack_sah": st.pack_sah,
        });
        for (key, value) in fields.as_object().expect("an object") {
            summary[key] = value.clone();
        }
    }
    println!("{summary}");
    eprintln!(
        "{:.3} Mrays/s ({n} rays, {} threads, best of {})",
        n as f64 / best.max(1e-12) / 1e6,
        pool.current_num_threads(),
        a.repeat
    );
    Ok(())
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

fn cmd_inspect(path: &Path) -> Result<()> {
    if path.is_file() {
        return inspect_shard(path);
    }
    let scene_json = path.join("scene.json");
    let text = mesh2nerf::fsio::read_text(&scene_json, mesh2nerf::fsio::MAX_JSON_BYTES)
        .with_context(|| format!("{} is neither a shard nor a baked scene folder", path.display()))?;
    let rec: bake::SceneRecord =
        serde_json::from_str(&text).with_context(|| format!("{}: not a scene record", scene_json.display()))?;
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
        "  {} shards, {} bytes ({:.1} bytes/ray), {} bytes in all",
        rec.shards.len(),
        rec.bytes.shards,
        rec.bytes.per_ray,
        rec.bytes.scene_total
    );
    println!(
        "  {:.0} rays/s tracing, {:.2} s total",
        rec.timings.rays_per_s, rec.timings.total_s
    );
    for s in &rec.shards {
        let file = bake::SceneRecord::file_in(path, &s.file).map_err(anyhow::Error::msg)?;
        shard::verify_file(&file, &s.expected(rec.counts.max_hits))?;
    }
    println!("  all shard checksums ok");
    Ok(())
}

fn cmd_chart(figure: &Path, out: &Path) -> Result<()> {
    let text = mesh2nerf::fsio::read_text(figure, mesh2nerf::fsio::MAX_JSON_BYTES)
        .with_context(|| format!("cannot read {}", figure.display()))?;
    let f: mesh2nerf::eval::chart::Figure =
        serde_json::from_str(&text).with_context(|| format!("{}: not a figure", figure.display()))?;
    let (svg, png) = mesh2nerf::eval::chart::draw(&f, out)?;
    eprintln!("wrote {} and {}", svg.display(), png.display());
    Ok(())
}

fn cmd_lock(a: LockArgs) -> Result<ExitCode> {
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
    let mut new = Lock {
        version: 1,
        manifests: Default::default(),
    };
    let mut problems = Vec::new();
    for m in &files {
        let key = manifest::lock_key(m, &lock_dir, None);
        let cli = CliOverrides {
            out: None,
            data_root: a.data_root.clone(),
            trust_references: false,
        };
        let plan = match manifest::resolve_file(m, &cli) {
            Ok(p) => p,
            Err(manifest::ManifestError::Invalid { message, .. }) if message.contains("$DATA_ROOT") => {
                eprintln!("skipped {key}: {message}");
                if let Some(prev) = old.manifests.get(&key) {
                    new.manifests.insert(key, prev.clone());
                }
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        // The procedural dataset: --update writes it where the manifest says; --check must not
        // write, so it compares the files there with the generator's (a modified file is a
        // difference) and reads the pins from a scratch copy in the system's temporary folder.
        let mut plan = plan;
        let mut scratch = None;
        if let Some((gdir, spec)) = plan.generate.clone() {
            let spec = datagen::DatasetSpec {
                seed: spec.seed,
                n_cars: spec.n_cars,
            };
            if a.update {
                datagen::generate(&gdir, &spec)?;
            } else {
                for f in datagen::modified_files(&gdir, &spec)? {
                    problems.push(format!(
                        "{key}: {} differs from what the generator writes (seed {}, version {}): it was modified; \
                         `mesh2nerf generate` or `make bake` restores it",
                        f.display(),
                        spec.seed,
                        datagen::GENERATOR_VERSION
                    ));
                }
                let s = datagen::Scratch::generate(&spec)?;
                let gdir = manifest::normalize_lexically(&gdir);
                for scene in &mut plan.scenes {
                    if let Ok(rest) = manifest::normalize_lexically(&scene.mesh).strip_prefix(&gdir) {
                        scene.mesh = s.dir.join(rest);
                    }
                }
                scratch = Some((s, gdir));
            }
        }
        let relocate = scratch.as_ref().map(|(s, gdir)| (s.dir.as_path(), gdir.as_path()));
        let (entries, errors) = bake::plan_inputs(&plan, &lock_dir, relocate);
        for e in errors {
            problems.push(format!("{key}: {e}"));
        }
        new.manifests.insert(key, entries);
    }
    if a.update {
        shard::write_atomic(&a.lock, new.to_json().as_bytes())
            .with_context(|| format!("cannot write {}", a.lock.display()))?;
        let n: usize = new.manifests.values().map(|m| m.len()).sum();
        eprintln!(
            "wrote {} ({} files in {} manifests)",
            a.lock.display(),
            n,
            new.manifests.len()
        );
        for p in &problems {
            eprintln!("  could not pin: {p}");
        }
        return Ok(if problems.is_empty() {
            ExitCode::SUCCESS
        } else {
            ExitCode::from(1)
        });
    }
    let mut diffs = problems;
    for (m, entries) in &new.manifests {
        let pinned = old.manifests.get(m);
        for (file, e) in entries {
            match pinned.and_then(|p| p.get(file)) {
                Some(p) if p.sha256 == e.sha256 => {}
                Some(p) => diffs.push(format!(
                    "{m}: {file} has sha256 {} but the lock pins {}",
                    e.sha256, p.sha256
                )),
                None => diffs.push(format!("{m}: {file} is not in the lock")),
            }
        }
        if let Some(p) = pinned {
            for file in p.keys().filter(|f| !entries.contains_key(*f)) {
                diffs.push(format!("{m}: the lock pins {file}, which the manifest no longer reads"));
            }
        }
    }
    if diffs.is_empty() {
        eprintln!(
            "{} matches every input of {} manifests",
            a.lock.display(),
            new.manifests.len()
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
