//! The stage-two commands: `train-scene`, `render`, `eval`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use burn::tensor::Device;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use mesh2nerf::camera::{CameraList, Intrinsics};
use mesh2nerf::train::config::{Supervision, TrainConfig};
use mesh2nerf::train::fit::{
    evaluate, fit, load_checkpoint, render_view, EvalResult, FitReport, NgpField, Scene, StepLoss, TrainProgress,
};

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum SupervisionArg {
    Mesh,
    Image,
}

#[derive(clap::Args)]
pub struct TrainSceneArgs {
    /// A training manifest: scenes × runs (see manifests/train-default.json).
    #[arg(long, conflicts_with_all = ["scene", "supervision"])]
    pub manifest: Option<PathBuf>,
    /// One baked scene folder (with scene.json and cameras.json).
    #[arg(long, requires = "out")]
    pub scene: Option<PathBuf>,
    #[arg(long, value_enum, requires = "scene")]
    pub supervision: Option<SupervisionArg>,
    #[arg(long)]
    pub steps: Option<u64>,
    /// Stop after this much training time.
    #[arg(long)]
    pub seconds: Option<f64>,
    /// A JSON file of training options (TrainConfig fields) for `--scene`.
    #[arg(long, requires = "scene")]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue from the latest checkpoint in the output folder.
    #[arg(long)]
    pub resume: bool,
    #[arg(long)]
    pub quiet: bool,
}

/// A training manifest: every run is fitted to every scene.
#[derive(Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TrainManifest {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Baked scene folders, relative to the manifest.
    pub scenes: Vec<PathBuf>,
    /// Output root, relative to the manifest; run r of scene s goes to OUT/<scene>/<r>.
    pub out: PathBuf,
    pub runs: Vec<TrainRun>,
}

#[derive(Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TrainRun {
    pub name: String,
    pub config: TrainConfig,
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
        match &self.bar {
            Some(b) => b.println(line),
            None => eprintln!("{line}"),
        }
    }
}

fn bar(quiet: bool, name: &str) -> Bar {
    let bar = (!quiet).then(|| {
        let b = ProgressBar::new(0);
        b.set_style(
            ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} steps ({eta}) {msg}")
                .expect("template")
                .progress_chars("=> "),
        );
        b
    });
    Bar {
        bar,
        name: name.to_string(),
    }
}

fn summary(r: &FitReport) -> serde_json::Value {
    serde_json::json!({
        "scene": r.scene,
        "supervision": r.supervision.name(),
        "steps": r.steps,
        "train_seconds": (r.train_seconds * 10.0).round() / 10.0,
        "model_bytes": r.model_bytes,
        "finest_resolution": r.model.grid.base_resolution as f64 * r.model.grid.per_level_scale.powi(r.model.grid.n_levels as i32 - 1),
        "log2_table": r.model.grid.log2_hashmap_size,
        "psnr": r.eval.psnr,
        "ssim": r.eval.ssim,
        "ssim_gaussian": r.eval.ssim_gaussian,
        "views": r.eval.views,
        "checkpoint": r.checkpoint,
    })
}

pub fn cmd_train_scene(a: TrainSceneArgs) -> Result<()> {
    let mut jobs: Vec<(PathBuf, PathBuf, TrainConfig, String)> = Vec::new();
    if let Some(m) = &a.manifest {
        let text = std::fs::read_to_string(m).with_context(|| format!("{}: cannot read", m.display()))?;
        let man: TrainManifest =
            serde_json::from_str(&text).with_context(|| format!("{}: not a training manifest", m.display()))?;
        let base = m.parent().unwrap_or(Path::new("."));
        let out = a.out.clone().unwrap_or_else(|| base.join(&man.out));
        for s in &man.scenes {
            let scene = base.join(s);
            let name = s.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            for r in &man.runs {
                let mut c = r.config.clone();
                if let Some(n) = a.steps {
                    c.steps = n;
                }
                if a.seconds.is_some() {
                    c.max_seconds = a.seconds;
                }
                jobs.push((scene.clone(), out.join(&name).join(&r.name), c, format!("{name}/{}", r.name)));
            }
        }
    } else {
        let scene = a.scene.clone().ok_or_else(|| anyhow::anyhow!("give --manifest, or --scene with --out"))?;
        let mut c: TrainConfig = match &a.config {
            Some(p) => serde_json::from_str(&std::fs::read_to_string(p).with_context(|| format!("{}: cannot read", p.display()))?)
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
        jobs.push((scene, out, c, String::new()));
    }
    if jobs.is_empty() {
        bail!("nothing to train: the manifest lists no scenes or no runs");
    }
    let mut failed = 0;
    for (scene, out, config, name) in jobs {
        let label = if name.is_empty() {
            config.supervision.name().to_string()
        } else {
            name.clone()
        };
        let progress = bar(a.quiet, &label);
        let r = fit(&scene, &out, &config, a.resume, &progress);
        if let Some(b) = &progress.bar {
            b.finish_and_clear();
        }
        match r {
            Ok(report) => println!("{}", summary(&report)),
            Err(e) => {
                eprintln!("error: {label}: {e}");
                failed += 1;
            }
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
    #[arg(long)]
    pub cameras: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// Render at this width (height keeps the cameras' aspect; intrinsics scale with it).
    #[arg(long)]
    pub res: Option<u32>,
    /// Samples per ray inside the cube.
    #[arg(long, default_value_t = 800)]
    pub samples: usize,
}

pub fn cmd_render(a: RenderArgs) -> Result<()> {
    let device = Device::flex();
    let ck = load_checkpoint(&a.checkpoint, &device)?;
    let text = std::fs::read_to_string(&a.cameras).with_context(|| format!("{}: cannot read", a.cameras.display()))?;
    let cams: CameraList =
        serde_json::from_str(&text).with_context(|| format!("{}: not a camera list", a.cameras.display()))?;
    let poses = cams.poses().map_err(|e| anyhow::anyhow!("{}: {e}", a.cameras.display()))?;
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
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("{}: cannot create", a.out.display()))?;
    let field = NgpField {
        model: &ck.model,
        device: device.clone(),
    };
    let sampling = mesh2nerf::render::UniformSampling {
        n_samples: a.samples,
        bound: ck.state.model.bound,
        background: ck.state.background,
        chunk_samples: 1 << 18,
    };
    for (i, pose) in poses.iter().enumerate() {
        let (rgb, _) = render_view(&field, Some(&ck.occupancy), &k, pose, &sampling);
        let png = mesh2nerf::bake::outputs::png16(k.width, k.height, &rgb).map_err(|e| anyhow::anyhow!(e))?;
        let p = a.out.join(format!("render_{i:03}.png"));
        mesh2nerf::shard::write_atomic(&p, &png).with_context(|| format!("{}: cannot write", p.display()))?;
    }
    eprintln!("rendered {} views at {}x{} into {}", poses.len(), k.width, k.height, a.out.display());
    Ok(())
}

#[derive(clap::Args)]
pub struct EvalArgs {
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The baked scene folder whose held-out views are rendered and compared.
    #[arg(long)]
    pub scene: PathBuf,
    /// Evaluate every view of the folder instead of the run's held-out views.
    #[arg(long)]
    pub all_views: bool,
    #[arg(long)]
    pub samples: Option<usize>,
}

pub fn cmd_eval(a: EvalArgs) -> Result<()> {
    let device = Device::flex();
    let ck = load_checkpoint(&a.checkpoint, &device)?;
    let scene = Scene::open(&a.scene)?;
    let views: Vec<usize> = if a.all_views {
        (0..scene.n_views()).collect()
    } else {
        ck.state.test_views.clone()
    };
    if let Some(v) = views.iter().find(|v| **v >= scene.n_views()) {
        bail!("{}: view {v} is not in this scene ({} views)", a.scene.display(), scene.n_views());
    }
    let e = evaluate(
        &ck.model,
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
        })
    );
    Ok(())
}
