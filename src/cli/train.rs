//! `train-scene`, `render` and `eval`: stage two's commands, with the training progress bars.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};

use mesh2nerf::camera::{CameraList, Intrinsics};
use mesh2nerf::dataset::Scene;
use mesh2nerf::eval::report::{compare_runs, summary};
use mesh2nerf::eval::view::{evaluate, EvalResult};
use mesh2nerf::field::{DeviceChoice, TensorField};
use mesh2nerf::manifest::train::{JobOverrides, TrainJob, TrainManifest};
use mesh2nerf::render::render_view;
use mesh2nerf::train::checkpoint::load_checkpoint;
use mesh2nerf::train::config::{Supervision, TrainConfig, MAX_EVAL_SAMPLES};
use mesh2nerf::train::fit::{fit, ExistingRun, FitOptions, FitReport, StepLoss, TrainProgress};

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum SupervisionArg {
    Mesh,
    Image,
}

#[derive(clap::Args)]
pub struct TrainSceneArgs {
    /// A training manifest: scenes × runs (see manifests/train/default.json).
    #[arg(long, conflicts_with_all = ["scene", "supervision"])]
    pub manifest: Option<PathBuf>,
    /// One baked scene folder (with scene.json and cameras.json).
    #[arg(long, requires = "out")]
    pub scene: Option<PathBuf>,
    #[arg(long, value_enum, requires = "scene")]
    pub supervision: Option<SupervisionArg>,
    /// Training steps (overrides the configuration's `steps`).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Stop after this much training time, in seconds (evaluation excluded).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// A JSON file of training options (TrainConfig fields) for `--scene`.
    #[arg(long, requires = "scene")]
    pub config: Option<PathBuf>,
    /// The run's folder for `--scene` (checkpoints/, report.json).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue from the latest checkpoint in the output folder, with the run's own options.
    #[arg(long)]
    pub resume: bool,
    /// Replace a run already in the output folder (without --resume or --force, a folder that
    /// holds a checkpoint is refused).
    #[arg(long, conflicts_with = "resume")]
    pub force: bool,
    /// No progress lines; errors are still printed.
    #[arg(long)]
    pub quiet: bool,
    #[command(flatten)]
    pub device: DeviceOpt,
    /// Test hook: make this step's loss NaN, to exercise the divergence guard.
    #[arg(long, hide = true)]
    pub inject_nan_at_step: Option<u64>,
}

/// `--device`: the backends built into this binary: burn's CPU backend (`flex`), with the
/// `gpu-train` feature burn's wgpu backend, with `gpu-cuda` its CUDA backend.
#[derive(Clone, Copy, clap::ValueEnum)]
pub enum DeviceArg {
    Cpu,
    #[cfg(feature = "gpu-train")]
    Wgpu,
    #[cfg(feature = "gpu-cuda")]
    Cuda,
}

/// `--device` of the commands that hold tensors (training, rendering, evaluation, the
/// generator's), checked before anything is read or written.
#[derive(Clone, Copy, clap::Args)]
pub struct DeviceOpt {
    /// Where the tensors live.
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: DeviceArg,
}

impl DeviceOpt {
    /// See [`DeviceArg::checked`].
    pub fn checked(self) -> Result<DeviceChoice> {
        self.device.checked()
    }
}

impl DeviceArg {
    fn choice(self) -> DeviceChoice {
        match self {
            DeviceArg::Cpu => DeviceChoice::Cpu,
            #[cfg(feature = "gpu-train")]
            DeviceArg::Wgpu => DeviceChoice::Wgpu,
            #[cfg(feature = "gpu-cuda")]
            DeviceArg::Cuda => DeviceChoice::Cuda,
        }
    }

    /// The device, after checking that it exists where a GPU is asked for: burn's GPU backends
    /// would panic on the first tensor instead.
    pub fn checked(self) -> Result<DeviceChoice> {
        match self {
            #[cfg(feature = "gpu-train")]
            DeviceArg::Wgpu => {
                let gpu = mesh2nerf::gpu::context().context("--device wgpu")?;
                eprintln!("GPU: {}", gpu.adapter());
            }
            #[cfg(feature = "gpu-cuda")]
            DeviceArg::Cuda => {
                let name = mesh2nerf::field::cuda::probe().context("--device cuda")?;
                eprintln!("GPU: {name} (CUDA)");
            }
            DeviceArg::Cpu => {}
        }
        Ok(self.choice())
    }
}

struct Bar {
    bar: Option<ProgressBar>,
    name: String,
}

impl TrainProgress for Bar {
    fn start(&self, first: u64, steps: u64) {
        if let Some(b) = &self.bar {
            b.set_length(steps);
            b.set_position(first);
        }
    }
    fn step(&self, step: u64, loss: &StepLoss) {
        if let Some(b) = &self.bar {
            b.set_position(step);
            if step % 10 == 0 {
                b.set_message(format!("{} loss {:.4e} lr {:.1e}", self.name, loss.total, loss.lr));
            }
        }
    }
    fn eval(&self, step: u64, e: &EvalResult) {
        let line = format!(
            "{}: step {step}: test PSNR {:.2} dB, SSIM {:.4} ({} views)",
            self.name, e.psnr, e.ssim, e.views
        );
        print_line(&self.bar, line);
    }
}

/// A training progress bar whose position counts `unit` (a word after the count, or ""), or
/// none with `quiet`.
pub(super) fn progress_bar(quiet: bool, unit: &str) -> Option<ProgressBar> {
    (!quiet).then(|| {
        let b = ProgressBar::new(0);
        b.set_style(
            ProgressStyle::with_template(&format!(
                "{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}}{unit} ({{eta}}) {{msg}}"
            ))
            .expect("template")
            .progress_chars("=> "),
        );
        b
    })
}

/// A line above the progress bar, or on stderr where there is none to show.
pub(super) fn print_line(bar: &Option<ProgressBar>, line: String) {
    match bar {
        Some(b) if !b.is_hidden() => b.println(line),
        _ => eprintln!("{line}"),
    }
}

fn bar(quiet: bool, name: &str) -> Bar {
    Bar {
        bar: progress_bar(quiet, " steps"),
        name: name.to_string(),
    }
}

pub fn cmd_train_scene(a: TrainSceneArgs) -> Result<()> {
    let jobs: Vec<TrainJob> = if let Some(m) = &a.manifest {
        let overrides = JobOverrides {
            steps: a.steps,
            seconds: a.seconds,
            out: a.out.clone(),
        };
        TrainManifest::load(m)?.jobs(m, &overrides)?
    } else {
        let scene = a
            .scene
            .clone()
            .ok_or_else(|| anyhow::anyhow!("give --manifest, or --scene with --out"))?;
        let mut c: TrainConfig = match &a.config {
            Some(p) => serde_json::from_str(
                &mesh2nerf::fsio::read_text(p, mesh2nerf::fsio::MAX_JSON_BYTES)
                    .with_context(|| format!("{}: cannot read", p.display()))?,
            )
            .with_context(|| format!("{}: not a training configuration", p.display()))?,
            None => TrainConfig::default(),
        };
        if let Some(s) = a.supervision {
            c.supervision = match s {
                SupervisionArg::Mesh => Supervision::Mesh,
                SupervisionArg::Image => Supervision::Image,
            };
        }
        if let Some(n) = a.steps {
            c.steps = n;
        }
        if a.seconds.is_some() {
            c.max_seconds = a.seconds;
        }
        let out = a.out.clone().expect("clap requires --out with --scene");
        vec![TrainJob {
            scene_name: String::new(),
            scene_out: out.clone(),
            run: c.supervision.name().to_string(),
            seed: None,
            out,
            scene,
            config: c,
        }]
    };
    if jobs.is_empty() {
        bail!("nothing to train: the manifest lists no scenes or no runs");
    }
    let options = FitOptions {
        device: a.device.checked()?,
        inject_nan_at_step: a.inject_nan_at_step,
    };
    let mut failed = 0;
    let mut reports: Vec<(TrainJob, FitReport)> = Vec::new();
    for job in jobs {
        let label = if a.manifest.is_some() {
            job.label()
        } else {
            job.run.clone()
        };
        let progress = bar(a.quiet, &label);
        let existing = match (a.resume, a.force) {
            (true, _) => ExistingRun::Resume,
            (false, true) => ExistingRun::Replace,
            (false, false) => ExistingRun::Refuse,
        };
        let r = fit(&job.scene, &job.out, &job.config, existing, options, &progress);
        if let Some(b) = &progress.bar {
            b.finish_and_clear();
        }
        match r {
            Ok(report) => {
                println!("{}", summary(&report));
                reports.push((job, report));
            }
            Err(e) => {
                eprintln!("error: {label}: {}", mesh2nerf::error::chain(&e));
                failed += 1;
            }
        }
    }
    if a.manifest.is_some() {
        for (scene, shown) in compare_runs(&reports)? {
            eprintln!("{scene}: {}", serde_json::to_string(&shown)?);
        }
    }
    if failed > 0 {
        bail!("{failed} training run(s) failed");
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct RenderArgs {
    /// A run folder (its latest checkpoint) or one checkpoint folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// A camera list (the baker's `--cameras` JSON) whose views are rendered.
    #[arg(long)]
    pub cameras: PathBuf,
    /// Output folder for render_###.png (16-bit, linear).
    #[arg(long)]
    pub out: PathBuf,
    /// Render at this width (height keeps the cameras' aspect; intrinsics scale with it).
    #[arg(long)]
    pub res: Option<u32>,
    /// Samples per ray inside the cube.
    #[arg(long, default_value_t = 800)]
    pub samples: usize,
    #[command(flatten)]
    pub device: DeviceOpt,
}

/// Refuses a per-ray sample count of 0 or above [`MAX_EVAL_SAMPLES`].
fn check_samples(samples: usize) -> Result<()> {
    if samples == 0 {
        bail!("--samples must be at least 1");
    }
    if samples > MAX_EVAL_SAMPLES {
        bail!("--samples {samples} is more than the {MAX_EVAL_SAMPLES} samples per ray allowed");
    }
    Ok(())
}

pub fn cmd_render(a: RenderArgs) -> Result<()> {
    check_samples(a.samples)?;
    // The views first: a size no machine can render is refused before the checkpoint loads.
    let cams = CameraList::load(&a.cameras)?;
    let poses = cams.poses().with_context(|| a.cameras.display().to_string())?;
    let mut k = cams.intrinsics();
    if let Some(w) = a.res {
        let s = w as f64 / k.width as f64;
        k = Intrinsics {
            width: w,
            height: ((k.height as f64 * s).round() as u32).max(1),
            fx: k.fx * s,
            fy: k.fy * s,
            cx: k.cx * s,
            cy: k.cy * s,
        };
        k.validate().with_context(|| format!("--res {w}"))?;
        mesh2nerf::camera::check_views(&k, &poses).with_context(|| format!("--res {w}"))?;
    }
    let device = a.device.checked()?;
    // A reconstruction (`reconstruct`'s folder) renders its triplane field over the whole cube,
    // as `eval --srn` scores it; a train-scene run its model inside its occupancy grid.
    if a.checkpoint.join("reconstruction.json").is_file() {
        let r = mesh2nerf::generator::reconstruct::Reconstruction::load(&a.checkpoint, device)?;
        let field = r.field();
        let grid = mesh2nerf::generator::reconstruct::whole_cube(field.bound);
        let looks = (r.state.bound, r.state.background);
        return render_views(&TensorField { field: &field }, &grid, looks, &k, &poses, &a);
    }
    let ck = load_checkpoint(&a.checkpoint, &device.inference())?;
    let looks = (ck.state.model.bound, ck.state.background);
    render_views(&TensorField { field: &ck.model }, &ck.occupancy, looks, &k, &poses, &a)
}

/// Renders `poses` through `field` inside `grid` into `a.out`; `looks` is the field's cube
/// half-extent and background.
fn render_views(
    field: &dyn mesh2nerf::render::BatchField,
    grid: &mesh2nerf::render::OccupancyGrid,
    (bound, background): (f32, [f32; 3]),
    k: &Intrinsics,
    poses: &[mesh2nerf::geom::Pose],
    a: &RenderArgs,
) -> Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("{}: cannot create", a.out.display()))?;
    let sampling = mesh2nerf::render::UniformSampling {
        n_samples: a.samples,
        bound,
        background,
        chunk_samples: 1 << 18,
    };
    for (i, pose) in poses.iter().enumerate() {
        let (rgb, _) = render_view(field, Some(grid), k, pose, &sampling);
        let png = mesh2nerf::dataset::files::png16(k.width, k.height, &rgb)?;
        let p = a.out.join(format!("render_{i:03}.png"));
        mesh2nerf::dataset::files::write_atomic(&p, &png).with_context(|| format!("{}: cannot write", p.display()))?;
    }
    eprintln!(
        "rendered {} views at {}x{} into {}",
        poses.len(),
        k.width,
        k.height,
        a.out.display()
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct EvalArgs {
    /// A run folder (its latest checkpoint) or one checkpoint folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The baked scene folder whose held-out views are rendered and compared.
    #[arg(long, required_unless_present = "srn")]
    pub scene: Option<PathBuf>,
    /// For a reconstruction (`reconstruct`'s folder): the SRN-layout folder whose views it is
    /// scored on, all but `--exclude` (8-bit quantised, SSDNeRF's protocol).
    #[arg(long, conflicts_with_all = ["scene", "all_views", "other_rig"])]
    pub srn: Option<PathBuf>,
    /// The conditioning views, left out of the score.
    #[arg(long, value_delimiter = ',', requires = "srn")]
    pub exclude: Vec<usize>,
    /// Score every N-th of the other views only (1: all).
    #[arg(long, default_value_t = 1, requires = "srn")]
    pub every: usize,
    /// Evaluate every view of the folder instead of the run's held-out views.
    #[arg(long)]
    pub all_views: bool,
    /// The folder is another bake of the trained object, with other cameras (a test rig): it is
    /// accepted when its inputs, normalisation and bound are the run's; implies --all-views.
    #[arg(long)]
    pub other_rig: bool,
    /// Samples per ray inside the cube (default: the run's `eval_samples`).
    #[arg(long)]
    pub samples: Option<usize>,
    #[command(flatten)]
    pub device: DeviceOpt,
}

pub fn cmd_eval(a: EvalArgs) -> Result<()> {
    if let Some(n) = a.samples {
        check_samples(n)?;
    }
    if let Some(srn) = &a.srn {
        let r = mesh2nerf::generator::reconstruct::Reconstruction::load(&a.checkpoint, a.device.checked()?)?;
        let views = mesh2nerf::generator::reconstruct::other_views(srn, &a.exclude, a.every)?;
        let field = r.field();
        let e = mesh2nerf::generator::reconstruct::score_srn_views(
            &field,
            r.state.background,
            srn,
            &views,
            a.samples.unwrap_or(r.state.config.samples),
        )?;
        println!(
            "{}",
            serde_json::json!({
                "psnr": e.psnr,
                "ssim": e.ssim,
                "ssim_setting": "skimage default: 7x7 uniform window, sample covariance; 8-bit quantised",
                "views": e.views,
                "seconds": e.seconds,
            })
        );
        return Ok(());
    }
    let scene_dir = a.scene.clone().expect("clap requires --scene without --srn");
    let ck = load_checkpoint(&a.checkpoint, &a.device.checked()?.inference())?;
    let scene = Scene::open(&scene_dir)?;
    if a.other_rig {
        ck.check_object(&scene)?;
    } else {
        ck.check_scene(&scene)?;
    }
    let views: Vec<usize> = if a.all_views || a.other_rig {
        (0..scene.n_views()).collect()
    } else {
        ck.state.test_views.clone()
    };
    if let Some(v) = views.iter().find(|v| **v >= scene.n_views()) {
        bail!(
            "{}: view {v} is not in this scene ({} views)",
            scene_dir.display(),
            scene.n_views()
        );
    }
    let e = evaluate(
        &TensorField { field: &ck.model },
        &ck.occupancy,
        &scene,
        &views,
        a.samples.unwrap_or(ck.state.config.eval_samples),
    )?;
    println!(
        "{}",
        serde_json::json!({
            "psnr": e.psnr,
            "ssim": e.ssim,
            "ssim_setting": "skimage default: 7x7 uniform window, sample covariance",
            "ssim_gaussian": e.ssim_gaussian,
            "views": e.views,
            "samples_per_pixel": e.samples_per_pixel,
            "geometry": e.geometry,
        })
    );
    Ok(())
}
