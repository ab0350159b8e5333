//! `train-cars`: one supervision's generator trained as its manifest says, into a run folder
//! that survives being killed.
//!
//! - `checkpoints/step_N/` holds the decoder and the U-Net, their moving averages and their
//!   optimisers (burn records; format 2 added the decoder's average), the codes when they live in memory, and `state.json` (the run's own manifest,
//!   its scenes, iterations, training seconds, history). It is written into a temporary folder,
//!   renamed, and only then named in `checkpoints/latest`; the newest two are kept.
//! - Codes on disk live in `codes/` (see [`super::codes`]).
//! - Every draw of an iteration is a pure function of (seed, iteration), so a resumed run
//!   repeats, bit for bit, what the killed one would have done after its last checkpoint.
//! - The time cap counts training iterations only; evaluation and checkpoints are excluded, as
//!   in `train-scene`, so both supervisions get the same training time.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::autodecode::{AutoDecodeState, AutoDecoder};
use super::codes::CodeStorage;
use super::manifest::GeneratorManifest;
use crate::dataset::files::write_atomic;
use crate::eval::view::EvalResult;
use crate::field::DeviceChoice;
use crate::train::config::Supervision;
use crate::train::fit::{input, io, ExistingRun, TrainError};

pub const GENERATOR_CHECKPOINT_FORMAT: &str = "mesh2nerf-generator-checkpoint/2";

/// One point of a run's curve.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeneratorHistory {
    pub iteration: u64,
    pub train_seconds: f64,
    /// Mean iteration loss since the previous point.
    pub loss: f64,
    /// Held-out PSNR and SSIM of the evaluated training scenes (mean over scenes).
    pub psnr: f64,
    pub ssim: f64,
    pub scenes: usize,
    pub views: usize,
    /// The mean over the iterations since the previous point of each iteration's mean
    /// unweighted diffusion loss over its U-Net steps (none without a prior, or in a
    /// checkpoint older than this field).
    #[serde(default)]
    pub diffusion: Option<f64>,
}

/// What a generator checkpoint records besides its tensors.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeneratorState {
    pub format: String,
    /// The manifest the run was started with (its caps as last asked).
    pub manifest: GeneratorManifest,
    pub supervision: Supervision,
    /// The training scenes' names and folders, in code order.
    pub scenes: Vec<String>,
    pub scene_dirs: Vec<PathBuf>,
    pub autodecode: AutoDecodeState,
    /// The scenes' frame: the cube's half-extent and the background, the same for all.
    pub bound: f32,
    pub background: [f32; 3],
    pub train_seconds: f64,
    pub history: Vec<GeneratorHistory>,
    /// The iteration losses since the history's last point (sum, count), so that a resumed
    /// run's next point averages the same iterations.
    pub pending_loss: (f64, usize),
    /// The same for the diffusion loss ([`GeneratorHistory::diffusion`]).
    #[serde(default)]
    pub pending_diffusion: (f64, usize),
}

/// What a finished run reports (`report.json` in its folder).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct GeneratorReport {
    /// The iteration a resumed run went on from (none: a new run).
    pub resumed_from: Option<u64>,
    pub supervision: Supervision,
    pub iterations: u64,
    pub train_seconds: f64,
    pub seconds_per_iteration: f64,
    pub scenes: usize,
    pub codes: CodeStorage,
    pub final_eval: Option<GeneratorHistory>,
    pub history: Vec<GeneratorHistory>,
    /// The latest checkpoint: what `reconstruct` and `sample` take.
    pub checkpoint: PathBuf,
    /// Where this invocation trained (`--device`; a resumed run's earlier part may have run
    /// elsewhere, and `train_seconds` counts both).
    #[serde(default)]
    pub device: String,
}

/// Progress reports; the CLI draws them.
pub trait CarsProgress {
    /// `first`: iterations already done; the caps in iterations (if any) and seconds.
    fn start(&self, _first: u64, _train_seconds: f64, _iterations: Option<u64>, _seconds: f64) {}
    fn step(&self, _iteration: u64, _train_seconds: f64, _loss: f32) {}
    fn eval(&self, _point: &GeneratorHistory) {}
}

pub struct NoCarsProgress;
impl CarsProgress for NoCarsProgress {}

/// What the command line changes.
#[derive(Clone, Debug)]
pub struct CarsOptions {
    pub supervision: Supervision,
    pub existing: ExistingRun,
    /// Caps instead of the manifest's (a resumed run may be given longer ones).
    pub seconds: Option<f64>,
    pub iterations: Option<u64>,
    /// Where the tensors live.
    pub device: DeviceChoice,
}

fn checkpoints(out: &Path) -> PathBuf {
    out.join("checkpoints")
}

/// The latest checkpoint of a generator run folder (or the folder itself when it is one).
pub fn latest_generator_checkpoint(out: &Path) -> Option<PathBuf> {
    crate::train::checkpoint::latest_checkpoint(out)
}

/// Reads a generator checkpoint's state.
pub fn read_generator_state(dir: &Path) -> Result<GeneratorState, TrainError> {
    let sp = dir.join("state.json");
    let text = crate::fsio::read_text(&sp, crate::fsio::MAX_JSON_BYTES).map_err(io(&sp))?;
    let state: GeneratorState = serde_json::from_str(&text).map_err(|source| TrainError::State {
        path: sp.clone(),
        source,
    })?;
    if state.format != GENERATOR_CHECKPOINT_FORMAT {
        return Err(input(
            &sp,
            format!("format {} is not {GENERATOR_CHECKPOINT_FORMAT}", state.format),
        ));
    }
    check_bound(state.bound, &sp)?;
    Ok(state)
}

/// Refuses a cube half-extent that is not a positive number (a hand-edited or corrupt file):
/// every render and sample is taken inside that cube.
pub(crate) fn check_bound(bound: f32, path: &Path) -> Result<(), TrainError> {
    if bound.is_finite() && bound > 0.0 {
        Ok(())
    } else {
        Err(input(
            path,
            format!("bound {bound}: the cube's half-extent must be a positive number"),
        ))
    }
}

/// The fields of two manifests that differ, but for the caps (`training.seconds` and
/// `training.iterations`, which a resumed run may extend) and `evaluation` (what scores the run
/// afterwards, not how it trains).
fn manifest_differences(a: &GeneratorManifest, b: &GeneratorManifest) -> Vec<String> {
    let strip = |m: &GeneratorManifest| {
        let mut m = m.clone();
        m.training.seconds = 0.0;
        m.training.iterations = None;
        m.description.clear();
        m.evaluation = Default::default();
        serde_json::to_value(&m).expect("a manifest serialises")
    };
    crate::train::config::json_differences(&strip(a), &strip(b))
}

/// Whether `out` holds anything of a generator run (a checkpoint folder or `latest`).
fn holds_a_run(out: &Path) -> bool {
    std::fs::read_dir(checkpoints(out)).is_ok_and(|rd| {
        rd.flatten().any(|e| {
            e.file_name()
                .to_str()
                .is_some_and(|n| n.starts_with("step_") || n == "latest")
        })
    })
}

/// Trains one supervision's generator of `manifest_path` into `out`.
pub fn train_cars(
    manifest_path: &Path,
    out: &Path,
    options: &CarsOptions,
    progress: &dyn CarsProgress,
) -> Result<GeneratorReport, TrainError> {
    let mut manifest = GeneratorManifest::load(manifest_path)?;
    let latest = latest_generator_checkpoint(out);
    let resumed = match (options.existing, latest) {
        (ExistingRun::Replace, _) => None,
        (ExistingRun::Refuse, _) if holds_a_run(out) => {
            return Err(input(
                out,
                "holds a generator run already: --resume it, or --force to replace it",
            ))
        }
        (ExistingRun::Resume, Some(ck)) => Some((read_generator_state(&ck)?, ck)),
        // Checkpoints without a usable `latest`: never started over silently.
        (ExistingRun::Resume, None) if holds_a_run(out) => {
            return Err(input(
                &checkpoints(out),
                "has checkpoints but no readable `latest` naming a complete one: fix `latest` by hand, \
                 or --force to replace the run",
            ))
        }
        (ExistingRun::Resume | ExistingRun::Refuse, _) => None,
    };
    if let Some(s) = options.seconds {
        manifest.training.seconds = s;
    }
    if options.iterations.is_some() {
        manifest.training.iterations = options.iterations;
    }
    manifest.validate(manifest_path)?;
    let (scene_dirs, mut ledger) = match &resumed {
        Some((state, ck)) => {
            let mut d = manifest_differences(&state.manifest, &manifest);
            if state.supervision != options.supervision {
                d.push(format!(
                    "supervision: {}, asked {}",
                    state.supervision.name(),
                    options.supervision.name()
                ));
            }
            if !d.is_empty() {
                return Err(input(
                    ck,
                    format!(
                        "this run was trained with other options ({}); resume it with the manifest it was \
                         started with, or train into a new --out",
                        d.join("; ")
                    ),
                ));
            }
            (
                state.scene_dirs.clone(),
                Ledger {
                    train_seconds: state.train_seconds,
                    history: state.history.clone(),
                    pending: state.pending_loss,
                    pending_diffusion: state.pending_diffusion,
                },
            )
        }
        None => {
            let dirs = manifest.resolve(manifest_path)?.train.1;
            let dirs = dirs
                .iter()
                .map(|d| std::path::absolute(d).map_err(io(d)))
                .collect::<Result<Vec<_>, _>>()?;
            (dirs, Ledger::default())
        }
    };
    for d in &scene_dirs {
        if !d.join("scene.json").is_file() {
            return Err(input(
                d,
                format!(
                    "the training scene is not baked: run mesh2nerf bake --manifest {} first",
                    manifest_path
                        .parent()
                        .unwrap_or(Path::new("."))
                        .join(&manifest.splits.train)
                        .display()
                ),
            ));
        }
    }
    let config = manifest.autodecode(options.supervision, options.device);
    // Every input is checked (the scenes open, the shapes fit) before anything is removed.
    let mut run = AutoDecoder::new(&scene_dirs, config)?;
    if let Some((state, ck)) = &resumed {
        if state.scenes != run.scene_names() {
            return Err(input(ck, "the run's scenes are not the ones its folders hold now"));
        }
    } else {
        // A new run: nothing of an older one is left to be mistaken for its own.
        for sub in ["checkpoints", "codes", "report.json"] {
            let p = out.join(sub);
            let r = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
            match r {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(io(&p)(e)),
                _ => {}
            }
        }
    }
    std::fs::create_dir_all(out).map_err(io(out))?;
    remove_temporaries(&checkpoints(out))?;
    let storage = manifest.code_storage(scene_dirs.len());
    if storage == CodeStorage::Disk {
        run.store_codes_on_disk(&out.join("codes"))?;
    }
    if let Some((state, ck)) = &resumed {
        run.restore(ck, &state.autodecode)?;
    }
    let resumed_from = resumed.as_ref().map(|(s, _)| s.autodecode.iteration);
    let t = manifest.training.clone();
    progress.start(run.iteration, ledger.train_seconds, t.iterations, t.seconds);
    let eval_scenes = spread(run.n_scenes(), t.eval_scenes);
    let mut last_saved = resumed.as_ref().map(|(s, _)| s.autodecode.iteration);
    let mut last_eval = ledger.history.last().map(|h| h.iteration);
    let mut latest_ck = resumed.as_ref().map(|(_, ck)| ck.clone());
    let done = |run: &AutoDecoder, secs: f64| secs >= t.seconds || t.iterations.is_some_and(|n| run.iteration >= n);
    let save_now =
        |run: &AutoDecoder, ledger: &Ledger| save(out, &manifest, options.supervision, run, &scene_dirs, ledger);
    while !done(&run, ledger.train_seconds) {
        let start = Instant::now();
        let loss = run.step().map_err(|e| match e {
            TrainError::Diverged { step, loss, why, .. } => TrainError::Diverged {
                step,
                loss,
                why,
                checkpoint: latest_ck.clone(),
            },
            e => e,
        })?;
        ledger.train_seconds += start.elapsed().as_secs_f64();
        ledger.pending.0 += loss as f64;
        ledger.pending.1 += 1;
        if let Some(d) = run.last_diffusion {
            ledger.pending_diffusion.0 += d as f64;
            ledger.pending_diffusion.1 += 1;
        }
        progress.step(run.iteration, ledger.train_seconds, loss);
        let finished = done(&run, ledger.train_seconds);
        if run.iteration % t.eval_every == 0 || finished {
            let point = evaluate(&run, &eval_scenes, t.eval_views, &ledger)?;
            progress.eval(&point);
            ledger.history.push(point);
            last_eval = Some(run.iteration);
            ledger.pending = (0.0, 0);
            ledger.pending_diffusion = (0.0, 0);
        }
        if run.iteration % t.checkpoint_every == 0 || finished {
            latest_ck = Some(save_now(&run, &ledger)?);
            last_saved = Some(run.iteration);
        }
    }
    // Nothing to train (a resumed run already at its caps): still a report.
    if last_eval != Some(run.iteration) && ledger.history.is_empty() {
        let point = evaluate(
            &run,
            &eval_scenes,
            t.eval_views,
            &Ledger {
                pending: (f64::NAN, 1),
                ..ledger.clone()
            },
        )?;
        ledger.history.push(point);
    }
    if last_saved != Some(run.iteration) || latest_ck.is_none() {
        latest_ck = Some(save_now(&run, &ledger)?);
    }
    let Ledger {
        train_seconds, history, ..
    } = ledger;
    let report = GeneratorReport {
        resumed_from,
        supervision: options.supervision,
        iterations: run.iteration,
        train_seconds,
        seconds_per_iteration: train_seconds / run.iteration.max(1) as f64,
        scenes: run.n_scenes(),
        codes: storage,
        final_eval: history.last().cloned(),
        history,
        checkpoint: latest_ck.expect("saved above"),
        device: options.device.name().into(),
    };
    let rp = out.join("report.json");
    write_atomic(&rp, &serde_json::to_vec_pretty(&report).expect("a report serialises")).map_err(io(&rp))?;
    Ok(report)
}

/// `k` of `n` indices, evenly spread (all when k ≥ n).
fn spread(n: usize, k: usize) -> Vec<usize> {
    let k = k.min(n);
    (0..k).map(|i| i * n / k.max(1)).collect()
}

/// What a run has measured so far besides its tensors: its training time, its curve, and the
/// losses since the curve's last point (sum, count).
#[derive(Clone, Debug, Default)]
struct Ledger {
    train_seconds: f64,
    history: Vec<GeneratorHistory>,
    pending: (f64, usize),
    pending_diffusion: (f64, usize),
}

fn mean((sum, n): (f64, usize)) -> Option<f64> {
    (n > 0).then(|| sum / n as f64)
}

fn evaluate(
    run: &AutoDecoder,
    scenes: &[usize],
    views: usize,
    ledger: &Ledger,
) -> Result<GeneratorHistory, TrainError> {
    let mut results: Vec<EvalResult> = Vec::new();
    for &i in scenes {
        let held = run.test_views(i);
        let pick: Vec<usize> = spread(held.len(), views).into_iter().map(|j| held[j]).collect();
        results.push(run.evaluate_views(i, &pick)?);
    }
    let n = results.len().max(1) as f64;
    Ok(GeneratorHistory {
        iteration: run.iteration,
        train_seconds: ledger.train_seconds,
        loss: mean(ledger.pending).unwrap_or(f64::NAN),
        psnr: results.iter().map(|r| r.psnr).sum::<f64>() / n,
        ssim: results.iter().map(|r| r.ssim).sum::<f64>() / n,
        scenes: results.len(),
        views: results.iter().map(|r| r.views).sum(),
        diffusion: mean(ledger.pending_diffusion),
    })
}

/// Removes the temporaries that a killed run left in `dir` (names starting with a dot); one
/// run writes a run folder at a time.
fn remove_temporaries(dir: &Path) -> Result<(), TrainError> {
    let Ok(rd) = std::fs::read_dir(dir) else { return Ok(()) };
    for e in rd.flatten() {
        if e.file_name().to_string_lossy().starts_with('.') {
            let p = e.path();
            let r = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
            r.map_err(io(&p))?;
        }
    }
    Ok(())
}

/// Writes a checkpoint after the run's latest iteration and makes it the latest; it and the
/// previous latest are kept (and, codes on disk, the code versions both need).
fn save(
    out: &Path,
    manifest: &GeneratorManifest,
    supervision: Supervision,
    run: &AutoDecoder,
    scene_dirs: &[PathBuf],
    ledger: &Ledger,
) -> Result<PathBuf, TrainError> {
    let root = checkpoints(out);
    std::fs::create_dir_all(&root).map_err(io(&root))?;
    let name = format!("step_{:08}", run.iteration);
    let tmp = root.join(format!(".{name}.tmp-{}", std::process::id()));
    match std::fs::remove_dir_all(&tmp) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(io(&tmp)(e)),
        _ => {}
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let autodecode = run.save(&tmp)?;
    let state = GeneratorState {
        format: GENERATOR_CHECKPOINT_FORMAT.into(),
        manifest: manifest.clone(),
        supervision,
        scenes: run.scene_names(),
        scene_dirs: scene_dirs.to_vec(),
        autodecode,
        bound: run.frame().0,
        background: run.frame().1,
        train_seconds: ledger.train_seconds,
        history: ledger.history.clone(),
        pending_loss: ledger.pending,
        pending_diffusion: ledger.pending_diffusion,
    };
    let sp = tmp.join("state.json");
    write_atomic(&sp, &serde_json::to_vec_pretty(&state).expect("a state serialises")).map_err(io(&sp))?;
    let (dest, previous) = crate::train::checkpoint::commit_checkpoint(&root, &tmp, &name)?;
    // The code versions that the older kept checkpoint needs stay.
    let oldest_kept = previous
        .as_deref()
        .and_then(|p| p.strip_prefix("step_")?.parse::<u64>().ok())
        .map_or(run.iteration, |p| p.min(run.iteration));
    run.committed(oldest_kept)?;
    Ok(dest)
}
