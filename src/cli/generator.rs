//! `train-cars`: the generator's command, with its progress bar (training time against the cap,
//! and the ETA).

use std::path::PathBuf;

use anyhow::{bail, Result};
use indicatif::ProgressBar;

use mesh2nerf::generator::reconstruct::{reconstruct, Generator, Method, Pick, ReconstructConfig};
use mesh2nerf::generator::run::{train_cars, CarsOptions, CarsProgress, GeneratorHistory, GeneratorReport};
use mesh2nerf::train::config::Supervision;
use mesh2nerf::train::fit::ExistingRun;

use super::train::{print_line, progress_bar, DeviceOpt, SupervisionArg};

#[derive(clap::Args)]
pub struct TrainCarsArgs {
    /// A generator manifest (see manifests/generator/cars.json).
    #[arg(long)]
    pub manifest: PathBuf,
    /// One supervision (its run goes to OUT/SUPERVISION); both, one after the other, without it.
    #[arg(long, value_enum)]
    pub supervision: Option<SupervisionArg>,
    /// The training-time cap of each supervision, in seconds (the manifest's `training.seconds`
    /// otherwise).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// An iteration cap besides (the manifest's `training.iterations` otherwise).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// The runs' folder.
    #[arg(long, default_value = "runs/train-cars")]
    pub out: PathBuf,
    /// Continue each run from its latest checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Replace runs already in the output folder.
    #[arg(long, conflicts_with = "resume")]
    pub force: bool,
    /// No progress bar; the evaluation lines and errors are still printed.
    #[arg(long)]
    pub quiet: bool,
    #[command(flatten)]
    pub device: DeviceOpt,
}

struct Bar {
    bar: Option<ProgressBar>,
    name: String,
    by_iterations: std::cell::Cell<bool>,
}

impl CarsProgress for Bar {
    fn start(&self, first: u64, train_seconds: f64, iterations: Option<u64>, seconds: f64) {
        let Some(b) = &self.bar else { return };
        // By iterations where a count is asked for, by training time otherwise.
        match iterations {
            Some(n) => {
                self.by_iterations.set(true);
                b.set_length(n);
                b.set_position(first);
            }
            _ => {
                b.set_length(seconds.ceil() as u64);
                b.set_position(train_seconds as u64);
            }
        }
    }
    fn step(&self, iteration: u64, train_seconds: f64, loss: f32) {
        if let Some(b) = &self.bar {
            b.set_position(if self.by_iterations.get() {
                iteration
            } else {
                train_seconds as u64
            });
            b.set_message(format!("{} iteration {iteration} loss {loss:.4e}", self.name));
        }
    }
    fn eval(&self, p: &GeneratorHistory) {
        let line = format!(
            "{}: iteration {} ({:.0} s): held-out PSNR {:.2} dB, SSIM {:.4} ({} scenes, {} views), loss {:.4e}",
            self.name, p.iteration, p.train_seconds, p.psnr, p.ssim, p.scenes, p.views, p.loss
        );
        print_line(&self.bar, line);
    }
}

fn bar(quiet: bool, name: &str) -> Bar {
    Bar {
        bar: progress_bar(quiet, ""),
        name: name.to_string(),
        by_iterations: std::cell::Cell::new(false),
    }
}

pub fn cmd_train_cars(a: TrainCarsArgs) -> Result<()> {
    let supervisions = match a.supervision {
        Some(SupervisionArg::Mesh) => vec![Supervision::Mesh],
        Some(SupervisionArg::Image) => vec![Supervision::Image],
        None => vec![Supervision::Mesh, Supervision::Image],
    };
    let existing = match (a.resume, a.force) {
        (true, _) => ExistingRun::Resume,
        (false, true) => ExistingRun::Replace,
        (false, false) => ExistingRun::Refuse,
    };
    let device = a.device.checked()?;
    let mut reports: Vec<GeneratorReport> = Vec::new();
    for s in supervisions {
        let out = a.out.join(s.name());
        let progress = bar(a.quiet, s.name());
        let options = CarsOptions {
            supervision: s,
            existing,
            seconds: a.seconds,
            iterations: a.iterations,
            device,
        };
        let r = train_cars(&a.manifest, &out, &options, &progress);
        if let Some(b) = &progress.bar {
            b.finish_and_clear();
        }
        match r {
            Ok(report) => {
                println!(
                    "{}: {} iterations in {:.0} s ({:.3} s each), held-out PSNR {:.2} dB; {}",
                    s.name(),
                    report.iterations,
                    report.train_seconds,
                    report.seconds_per_iteration,
                    report.final_eval.as_ref().map_or(f64::NAN, |e| e.psnr),
                    report.checkpoint.display()
                );
                reports.push(report);
            }
            Err(e) => bail!("{}: {}", s.name(), mesh2nerf::error::chain(&e)),
        }
    }
    Ok(())
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum MethodArg {
    Guided,
    Fit,
    Mean,
    Nearest,
}

#[derive(clap::Args)]
pub struct ReconstructArgs {
    /// A train-cars run folder (its latest checkpoint) or one checkpoint folder.
    #[arg(long)]
    pub generator: PathBuf,
    /// An SRN-layout folder (intrinsics.txt, rgb/, pose/); only the listed views are read.
    #[arg(long)]
    pub srn: PathBuf,
    /// The conditioning views, e.g. 64 or 64,104.
    #[arg(long, value_delimiter = ',', required = true)]
    pub views: Vec<usize>,
    /// The reconstruction's folder (reconstruction.json, code.code, decoder.bpk).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value = "guided")]
    pub method: MethodArg,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// DDIM steps of `guided` (SSDNeRF's 75 by default).
    #[arg(long)]
    pub ddim_steps: Option<usize>,
    /// Rays per guided or fine-tuning step (SSDNeRF's 16,384 by default).
    #[arg(long)]
    pub rays: Option<usize>,
    /// Rays per guided DDIM step, where they differ from `--rays` (the fine-tuning's).
    #[arg(long)]
    pub guidance_rays: Option<usize>,
    /// Samples per ray across the cube (64 by default).
    #[arg(long)]
    pub samples: Option<usize>,
    /// Fine-tuning steps: outer prior gradients (SSDNeRF's 25, 50 or 100 by the number of views).
    #[arg(long)]
    pub finetune_outer: Option<usize>,
    /// The fine-tuning's learning rate as a multiple of SSDNeRF's (0.005, 0.01 or 0.02 by the
    /// number of views).
    #[arg(long, default_value_t = 1.0)]
    pub finetune_lr_scale: f64,
    /// The diffusion loss's weight in fine-tuning (SSDNeRF's c'_diff, 1).
    #[arg(long)]
    pub finetune_prior: Option<f64>,
    /// The guidance gain as a multiple of SSDNeRF's (by default (R/128)² for R² planes, the
    /// gain per unit of plane area that SSDNeRF's is at 128²). The step is taken in the prior's
    /// space: with a prior_space scale s, the planes move s² times as far.
    #[arg(long)]
    pub guidance_scale: Option<f64>,
    /// Guided DDIM runs from independent noise (SSDNeRF's 1); `--pick` chooses the start that
    /// the fine-tuning takes among them.
    #[arg(long, default_value_t = 1)]
    pub draws: usize,
    /// With several draws: `best`, the draw whose renders best match the views, or `mean`,
    /// the draws' planes averaged.
    #[arg(long, value_enum, default_value = "best")]
    pub pick: PickArg,
    #[command(flatten)]
    pub device: DeviceOpt,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum PickArg {
    Best,
    Mean,
}

pub fn cmd_reconstruct(a: ReconstructArgs) -> Result<()> {
    let method = match a.method {
        MethodArg::Guided => Method::Guided,
        MethodArg::Fit => Method::Fit,
        MethodArg::Mean => Method::Mean,
        MethodArg::Nearest => Method::Nearest,
    };
    let mut config = ReconstructConfig::ssdnerf(method, a.views.len());
    config.seed = a.seed;
    if let Some(n) = a.ddim_steps {
        config.ddim_steps = n;
    }
    if let Some(n) = a.rays {
        config.rays = n;
    }
    config.guidance_rays = a.guidance_rays;
    if let Some(n) = a.samples {
        config.samples = n;
    }
    if let Some(n) = a.finetune_outer {
        config.finetune.outer = n;
    }
    if !(a.finetune_lr_scale.is_finite() && a.finetune_lr_scale > 0.0) {
        bail!(
            "--finetune-lr-scale must be a positive number (got {})",
            a.finetune_lr_scale
        );
    }
    config.finetune.lr *= a.finetune_lr_scale;
    if let Some(w) = a.finetune_prior {
        if !(w.is_finite() && w >= 0.0) {
            bail!("--finetune-prior must be a number ≥ 0 (got {w})");
        }
        config.prior_scale = w;
    }
    config.guidance_scale = a.guidance_scale;
    if a.draws == 0 {
        bail!("--draws must be at least 1");
    }
    config.draws = a.draws;
    config.pick = match a.pick {
        PickArg::Best => Pick::Best,
        PickArg::Mean => Pick::Mean,
    };
    let g = Generator::load(&a.generator, a.device.checked()?)?;
    let state = reconstruct(&g, &a.srn, &a.views, &config, &a.out)?;
    let mut line = serde_json::json!({
        "method": method.name(),
        "views": state.views,
        "nearest": state.nearest,
        "mse": state.mse,
        "seconds": state.seconds,
        "out": a.out,
    });
    if !state.draw_mse.is_empty() {
        line["draw_mse"] = state.draw_mse.clone().into();
    }
    println!("{line}");
    Ok(())
}

#[derive(clap::Args)]
pub struct SampleArgs {
    /// A train-cars run folder (its latest checkpoint) or one checkpoint folder.
    #[arg(long)]
    pub generator: PathBuf,
    /// How many samples (seeds SEED, SEED+1, ...).
    #[arg(long, default_value_t = 8)]
    pub n: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Where sample_II/frame_FF.png and samples.json go.
    #[arg(long)]
    pub out: PathBuf,
    /// Turntable frames per sample.
    #[arg(long, default_value_t = 8)]
    pub frames: usize,
    /// Frame size in pixels (square, SRN's field of view).
    #[arg(long, default_value_t = 128)]
    pub size: u32,
    /// DDIM steps (SSDNeRF's unconditional 50).
    #[arg(long, default_value_t = 50)]
    pub ddim_steps: usize,
    #[command(flatten)]
    pub device: DeviceOpt,
}

pub fn cmd_sample(a: SampleArgs) -> Result<()> {
    let g = Generator::load(&a.generator, a.device.checked()?)?;
    let config = mesh2nerf::generator::sample::SampleConfig {
        n: a.n,
        seed: a.seed,
        ddim_steps: a.ddim_steps,
        frames: a.frames,
        size: a.size,
        ..Default::default()
    };
    let records = mesh2nerf::generator::sample::sample(&g, &config, &a.out)?;
    for r in &records {
        println!(
            "sample {} (seed {}): nearest training car {} at silhouette IoU {:.3} (the sample covers {:.0}% \
             of the frame, that car {:.0}%)",
            r.index,
            r.seed,
            r.nearest,
            r.nearest_iou,
            100.0 * r.coverage,
            100.0 * r.nearest_coverage
        );
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct PriorCheckArgs {
    /// A train-cars run folder (its latest checkpoint) or one checkpoint folder.
    #[arg(long)]
    pub generator: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Codes drawn by DDIM (no rendering), set against the training codes.
    #[arg(long, default_value_t = 4)]
    pub draws: usize,
    #[arg(long, default_value_t = 50)]
    pub ddim_steps: usize,
    #[command(flatten)]
    pub device: DeviceOpt,
}

/// Prints one JSON object: per timestep the U-Net's one-step x̂₀ error on the training codes,
/// the mean code's, and their ratio; and DDIM draws' scale and distance to the training codes.
pub fn cmd_prior_check(a: PriorCheckArgs) -> Result<()> {
    let g = Generator::load(&a.generator, a.device.checked()?)?;
    let check = mesh2nerf::generator::sample::prior_check(&g, a.seed, a.draws, a.ddim_steps)?;
    let out = serde_json::json!({"generator": g.checkpoint, "codes": g.codes.len(),
                                 "denoising": check.denoising, "draws": check.draws});
    println!("{out}");
    Ok(())
}
