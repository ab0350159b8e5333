//! The stage-two commands: `train-scene`, `render`, `eval`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use burn::tensor::Device;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use mesh2nerf::camera::{CameraList, Intrinsics};
use mesh2nerf::train::config::{Supervision, TrainConfig, MAX_EVAL_SAMPLES};
use mesh2nerf::train::fit::{
    evaluate, fit, load_checkpoint, render_view, EvalResult, ExistingRun, FitReport, NgpField, Scene, StepLoss,
    TrainProgress,
};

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
    /// Repeat the run with each of these seeds (outputs `<name>/seed_<s>`); the comparison then
    /// reports each run's mean and spread over its seeds.
    #[serde(default)]
    pub seeds: Vec<u64>,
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
            Some(b) if !b.is_hidden() => b.println(line),
            _ => eprintln!("{line}"),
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
        "geometry": r.eval.geometry,
        "checkpoint": r.checkpoint,
    })
}

pub fn cmd_train_scene(a: TrainSceneArgs) -> Result<()> {
    let mut jobs: Vec<(PathBuf, PathBuf, TrainConfig, String)> = Vec::new();
    if let Some(m) = &a.manifest {
        let text = mesh2nerf::fsio::read_text(m, mesh2nerf::fsio::MAX_JSON_BYTES)
            .with_context(|| format!("{}: cannot read", m.display()))?;
        let man: TrainManifest =
            serde_json::from_str(&text).with_context(|| format!("{}: not a training manifest", m.display()))?;
        let base = m.parent().unwrap_or(Path::new("."));
        let out = a.out.clone().unwrap_or_else(|| base.join(&man.out));
        // Each (scene, run) gets OUT/<scene folder name>/<run name>: two that share a folder would
        // write their checkpoints over each other's.
        let mut seen: Vec<(String, usize)> = Vec::new();
        for (i, r) in man.runs.iter().enumerate() {
            // Any folder name that stays in its parent (the shipped names use '+' and '^').
            if r.name.is_empty()
                || r.name.starts_with('.')
                || r.name.contains(['/', '\\'])
                || r.name.chars().any(char::is_control)
            {
                bail!(
                    "{}: runs[{i}].name: run name {:?} must be a folder name: not empty, no '/' or '\\', not starting with '.'",
                    m.display(),
                    r.name
                );
            }
            if let Some((_, j)) = seen.iter().find(|(n, _)| *n == r.name) {
                bail!(
                    "{}: runs[{i}].name: run name {} is also used by runs[{j}]",
                    m.display(),
                    r.name
                );
            }
            seen.push((r.name.clone(), i));
        }
        let mut names: Vec<(String, usize)> = Vec::new();
        for (i, s) in man.scenes.iter().enumerate() {
            let name = s
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            if let Some((_, j)) = names.iter().find(|(n, _)| *n == name) {
                bail!(
                    "{}: scenes[{i}]: {} has the folder name {name:?} of scenes[{j}], and both would train into {}",
                    m.display(),
                    s.display(),
                    out.join(&name).display()
                );
            }
            names.push((name, i));
        }
        for s in &man.scenes {
            let scene = base.join(s);
            let name = s
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            for r in &man.runs {
                let seeds: Vec<Option<u64>> = if r.seeds.is_empty() {
                    vec![None]
                } else {
                    r.seeds.iter().copied().map(Some).collect()
                };
                for seed in seeds {
                    let mut c = r.config.clone();
                    if let Some(n) = a.steps {
                        c.steps = n;
                    }
                    if a.seconds.is_some() {
                        c.max_seconds = a.seconds;
                    }
                    let (dir, label) = match seed {
                        Some(sd) => {
                            c.seed = sd;
                            (
                                out.join(&name).join(&r.name).join(format!("seed_{sd}")),
                                format!("{name}/{}/seed_{sd}", r.name),
                            )
                        }
                        None => (out.join(&name).join(&r.name), format!("{name}/{}", r.name)),
                    };
                    jobs.push((scene.clone(), dir, c, label));
                }
            }
        }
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
        jobs.push((scene, out, c, String::new()));
    }
    if jobs.is_empty() {
        bail!("nothing to train: the manifest lists no scenes or no runs");
    }
    let mut failed = 0;
    let mut reports: Vec<(String, PathBuf, FitReport)> = Vec::new();
    for (scene, out, config, name) in jobs {
        let label = if name.is_empty() {
            config.supervision.name().to_string()
        } else {
            name.clone()
        };
        let progress = bar(a.quiet, &label);
        let existing = match (a.resume, a.force) {
            (true, _) => ExistingRun::Resume,
            (false, true) => ExistingRun::Replace,
            (false, false) => ExistingRun::Refuse,
        };
        let r = fit(&scene, &out, &config, existing, &progress);
        if let Some(b) = &progress.bar {
            b.finish_and_clear();
        }
        match r {
            Ok(report) => {
                println!("{}", summary(&report));
                reports.push((name.clone(), out.clone(), report));
            }
            Err(e) => {
                eprintln!("error: {label}: {e}");
                failed += 1;
            }
        }
    }
    if a.manifest.is_some() {
        compare_runs(&reports)?;
    }
    if failed > 0 {
        bail!("{failed} training run(s) failed");
    }
    Ok(())
}

/// Per scene of a manifest: the held-out PSNR against training time of every run, drawn as
/// `<scene>/psnr_vs_time.{png,svg}`, and `<scene>/comparison.json` with each run's final numbers
/// and when each run first reached every other run's final PSNR.
fn compare_runs(reports: &[(String, PathBuf, FitReport)]) -> Result<()> {
    use mesh2nerf::eval::chart::{draw, Chart, Figure, Series};
    let mut scenes: Vec<&str> = reports.iter().map(|r| r.2.scene.as_str()).collect();
    scenes.dedup();
    for scene in scenes {
        let runs: Vec<&(String, PathBuf, FitReport)> = reports.iter().filter(|r| r.2.scene == scene).collect();
        // OUT/<scene>/<run>[/seed_<s>]: the scene folder is the one above the run's.
        let run_dir = |r: &(String, PathBuf, FitReport)| {
            if r.0.rsplit('/').next().is_some_and(|l| l.starts_with("seed_")) {
                r.1.parent().map(Path::to_path_buf).unwrap_or_default()
            } else {
                r.1.clone()
            }
        };
        let dir = run_dir(runs[0]).parent().unwrap_or(Path::new(".")).to_path_buf();
        if runs.iter().any(|r| r.0.contains("/seed_")) {
            seeded_summary(scene, &dir, &runs)?;
            continue;
        }
        let curve = |r: &FitReport| -> Vec<[f64; 2]> {
            r.history
                .iter()
                .filter_map(|h| h.eval.as_ref().map(|e| [h.train_seconds, e.psnr]))
                .collect()
        };
        let series: Vec<Series> = runs
            .iter()
            .map(|(name, _, r)| Series {
                name: format!(
                    "{} ({} steps, {:.1} MB model)",
                    name.rsplit('/').next().unwrap_or(name),
                    r.steps,
                    r.model_bytes as f64 / 1e6
                ),
                points: curve(r),
                labels: Vec::new(),
                points_only: false,
            })
            .collect();
        let fig = Figure {
            title: format!("{scene}: held-out PSNR against training time"),
            caption: Some("mesh2nerf train-scene --manifest (one CPU run each; evaluation time excluded)".into()),
            panels: vec![
                Chart {
                    title: "test PSNR (dB) vs training seconds".into(),
                    x_label: "training time (s)".into(),
                    y_label: "PSNR (dB)".into(),
                    log_x: false,
                    log_y: false,
                    series,
                },
                Chart {
                    title: "final test PSNR (dB) vs model bytes".into(),
                    x_label: "model size (MB, f32 parameters)".into(),
                    y_label: "PSNR (dB)".into(),
                    log_x: true,
                    log_y: false,
                    series: vec![Series {
                        name: "runs".into(),
                        points: runs
                            .iter()
                            .map(|(_, _, r)| [r.model_bytes as f64 / 1e6, r.eval.psnr])
                            .collect(),
                        labels: runs
                            .iter()
                            .map(|(n, _, _)| n.rsplit('/').next().unwrap_or(n).to_string())
                            .collect(),
                        points_only: true,
                    }],
                },
            ],
        };
        draw(&fig, &dir.join("psnr_vs_time")).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
        let mut reach = serde_json::Map::new();
        for (a_name, _, a_r) in &runs {
            for (b_name, _, b_r) in &runs {
                if a_name == b_name {
                    continue;
                }
                let target = b_r.eval.psnr;
                let when = curve(a_r).into_iter().find(|p| p[1] >= target).map(|p| p[0]);
                reach.insert(
                    format!("{a_name} reaches {b_name}'s final {target:.2} dB after (s)"),
                    when.map(serde_json::Value::from).unwrap_or(serde_json::Value::Null),
                );
            }
        }
        let finals: Vec<serde_json::Value> = runs.iter().map(|(_, _, r)| summary(r)).collect();
        let json = serde_json::json!({"scene": scene, "runs": finals, "time_to_reach": reach});
        let p = dir.join("comparison.json");
        std::fs::write(&p, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("{}: cannot write", p.display()))?;
        eprintln!("{}: {}", scene, serde_json::to_string(&json["time_to_reach"])?);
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
    let text = mesh2nerf::fsio::read_text(&a.cameras, mesh2nerf::fsio::MAX_JSON_BYTES)
        .with_context(|| format!("{}: cannot read", a.cameras.display()))?;
    let cams: CameraList =
        serde_json::from_str(&text).with_context(|| format!("{}: not a camera list", a.cameras.display()))?;
    let poses = cams
        .poses()
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.cameras.display()))?;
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
        k.validate().map_err(|e| anyhow::anyhow!("--res {w}: {e}"))?;
        mesh2nerf::camera::check_views(&k, &poses).map_err(|e| anyhow::anyhow!("--res {w}: {e}"))?;
    }
    let device = Device::flex();
    let ck = load_checkpoint(&a.checkpoint, &device)?;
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
    #[arg(long)]
    pub scene: PathBuf,
    /// Evaluate every view of the folder instead of the run's held-out views.
    #[arg(long)]
    pub all_views: bool,
    /// Samples per ray inside the cube (default: the run's `eval_samples`).
    #[arg(long)]
    pub samples: Option<usize>,
}

pub fn cmd_eval(a: EvalArgs) -> Result<()> {
    if let Some(n) = a.samples {
        check_samples(n)?;
    }
    let device = Device::flex();
    let ck = load_checkpoint(&a.checkpoint, &device)?;
    let scene = Scene::open(&a.scene)?;
    ck.check_scene(&scene)?;
    let views: Vec<usize> = if a.all_views {
        (0..scene.n_views()).collect()
    } else {
        ck.state.test_views.clone()
    };
    if let Some(v) = views.iter().find(|v| **v >= scene.n_views()) {
        bail!(
            "{}: view {v} is not in this scene ({} views)",
            a.scene.display(),
            scene.n_views()
        );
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
            "geometry": e.geometry,
        })
    );
    Ok(())
}

/// Runs repeated over seeds: mean, min and max of the final held-out PSNR per run, in manifest
/// order, drawn as `<scene>/ablation.{png,svg}` and written to `<scene>/ablation.json`. A run
/// whose mean is more than 3 dB below the best run's is marked as failing.
fn seeded_summary(scene: &str, dir: &Path, runs: &[&(String, PathBuf, FitReport)]) -> Result<()> {
    use mesh2nerf::eval::chart::{draw, Chart, Figure, Series};
    let mut groups: Vec<(String, Vec<&FitReport>)> = Vec::new();
    for (label, _, r) in runs {
        let parts: Vec<&str> = label.split('/').collect();
        let name = parts[parts.len().saturating_sub(2)].to_string();
        match groups.iter_mut().find(|g| g.0 == name) {
            Some(g) => g.1.push(r),
            None => groups.push((name, vec![r])),
        }
    }
    let stats: Vec<(String, f64, f64, f64, usize, bool)> = groups
        .iter()
        .map(|(n, rs)| {
            let p: Vec<f64> = rs.iter().map(|r| r.eval.psnr).collect();
            let mean = p.iter().sum::<f64>() / p.len() as f64;
            let finite = rs.iter().all(|r| r.final_loss.total.is_finite());
            (
                n.clone(),
                mean,
                p.iter().copied().fold(f64::INFINITY, f64::min),
                p.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                p.len(),
                finite,
            )
        })
        .collect();
    let best = stats.iter().map(|s| s.1).fold(f64::NEG_INFINITY, f64::max);
    let rows: Vec<serde_json::Value> = stats
        .iter()
        .map(|(n, mean, lo, hi, k, finite)| {
            serde_json::json!({"run": n, "psnr_mean": mean, "psnr_min": lo, "psnr_max": hi, "seeds": k,
                "finished_without_nan": finite, "failing": *mean < best - 3.0})
        })
        .collect();
    let x = |i: usize| (i + 1) as f64;
    let labels: Vec<String> = stats.iter().map(|s| s.0.clone()).collect();
    let fig = Figure {
        title: format!("{scene}: final held-out PSNR per configuration, mean and range over seeds"),
        caption: Some("mesh2nerf train-scene --manifest (make ablation); a run more than 3 dB below the best is marked failing in ablation.json".into()),
        panels: vec![Chart {
            title: "PSNR (dB) per configuration".into(),
            x_label: "configuration".into(),
            y_label: "PSNR (dB)".into(),
            log_x: false,
            log_y: false,
            series: vec![
                Series { name: "mean".into(), points: stats.iter().enumerate().map(|(i, s)| [x(i), s.1]).collect(), labels, points_only: true },
                Series { name: "min over seeds".into(), points: stats.iter().enumerate().map(|(i, s)| [x(i), s.2]).collect(), labels: Vec::new(), points_only: true },
                Series { name: "max over seeds".into(), points: stats.iter().enumerate().map(|(i, s)| [x(i), s.3]).collect(), labels: Vec::new(), points_only: true },
            ],
        }],
    };
    draw(&fig, &dir.join("ablation")).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
    let p = dir.join("ablation.json");
    let json = serde_json::json!({"scene": scene, "runs": rows});
    std::fs::write(&p, serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("{}: cannot write", p.display()))?;
    eprintln!("{scene}: {}", serde_json::to_string(&json["runs"])?);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every shipped training manifest parses, its configurations validate, and its paths climb
    /// out of `manifests/train/` to the repository root (they are relative to the manifest).
    #[test]
    fn shipped_training_manifests_parse_and_validate() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("manifests/train");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_none_or(|e| e != "json") {
                continue;
            }
            let text = std::fs::read_to_string(&path).unwrap();
            let m: TrainManifest = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert!(!m.runs.is_empty(), "{}: no runs", path.display());
            for r in &m.runs {
                r.config
                    .validate()
                    .unwrap_or_else(|e| panic!("{}: run {}: {e}", path.display(), r.name));
            }
            for p in m.scenes.iter().chain([&m.out]) {
                let joined = dir.join(p);
                let up = joined
                    .components()
                    .filter(|c| matches!(c, std::path::Component::ParentDir))
                    .count();
                assert_eq!(
                    up,
                    2,
                    "{}: {} should climb to the repository root",
                    path.display(),
                    p.display()
                );
            }
            n += 1;
        }
        assert!(n >= 5, "found {n} training manifests");
    }
}
