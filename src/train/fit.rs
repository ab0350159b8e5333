//! Fitting one Instant-NGP model to one baked scene, from the mesh (Mesh2NeRF) or from images.
//!
//! - Rays stream out of the scene's shards (bounded memory, shuffled across views) on a reader
//!   thread; held-out views never reach training.
//! - Mesh supervision draws fresh samples every step with the same `supervision` code that
//!   baked the shards ([`super::samples`]), by default only in the cells the mesh's occupancy grid
//!   marks (the only ones evaluation looks at), and minimises L_alpha + w_color·L_color +
//!   w_integral·L_integral (REFERENCE §2, [`super::losses`]).
//! - Image supervision minimises the photometric error of each pixel's colour (optionally plus
//!   a depth term), with samples placed in the space an occupancy grid learned from the
//!   model's own density marks occupied (Instant-NGP's scheme, [`super::occupancy`]).
//! - Checkpoints ([`super::checkpoint`]) are written atomically every N steps and at the end; a
//!   resumed run continues the same run. A non-finite or diverging loss stops the run and keeps
//!   the last good checkpoint.
//!
//! [`SceneTrainer`] holds a run and takes one optimiser step at a time ([`SceneTrainer::step`]);
//! [`fit`] runs it to the end.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::dataset::{DatasetError, Scene};
use crate::eval::view::{evaluate, EvalError, EvalResult};
use crate::field::ngp::{Ngp, NgpConfig};
use crate::field::{DeviceChoice, TensorField};
use crate::geom::Aabb;
use crate::render::OccupancyGrid;
use crate::rng::{mix64, name_hash};
use crate::supervision::Schedule;
use crate::train::checkpoint::{
    checkpoint_dir, latest_checkpoint, load_checkpoint, save_checkpoint, CheckpointState, CHECKPOINT_FORMAT,
};
use crate::train::config::{
    AlphaInterval, ConfigError, MissSamples, SampleSpace, Supervision, SurfaceViews, TrainConfig,
};
use crate::train::losses::step_loss;
use crate::train::occupancy::update_learned_occupancy;
use crate::train::samples::{crosses_occupied, image_inputs, mesh_inputs, FrontBand, MeshSampling};
use crate::train::schedule::OneCycle;
use crate::train::sizing::{mesh_occupancy, model_config};
use crate::train::stream::{RayBatch, RayStream, StreamError};
use crate::train::surface::{Cameras, SurfacePool};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{path}: {message}")]
    Input { path: PathBuf, message: String },
    #[error("{path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Stream(#[from] StreamError),
    #[error(transparent)]
    Eval(#[from] EvalError),
    #[error("{path}: training configuration")]
    Config {
        path: PathBuf,
        #[source]
        source: ConfigError,
    },
    #[error("{path}: not a checkpoint state")]
    State {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: cannot {what}")]
    Record {
        path: PathBuf,
        what: &'static str,
        #[source]
        source: burn::store::RecordError,
    },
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

pub(crate) fn input(path: &Path, message: impl Into<String>) -> TrainError {
    TrainError::Input {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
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
    /// Mesh: the surface points' part of the total (weighted; 0 without them or in records
    /// written before they existed).
    #[serde(default)]
    pub surface: f32,
    pub lr: f64,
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

/// What a finished fit reports.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FitReport {
    pub scene: String,
    pub supervision: Supervision,
    pub steps: u64,
    pub train_seconds: f64,
    pub model: NgpConfig,
    pub model_bytes: usize,
    /// Mesh supervision: the surface points each step drew (0 for none).
    #[serde(default)]
    pub surface_points_per_step: usize,
    pub final_loss: StepLoss,
    pub eval: EvalResult,
    pub checkpoint: PathBuf,
    pub history: Vec<HistoryPoint>,
    /// Where this invocation trained (`--device`; a resumed run's earlier part may have run
    /// elsewhere, and `train_seconds` counts both).
    #[serde(default)]
    pub device: String,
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

/// How a run is carried out (not part of its configuration: the same run either way).
#[derive(Clone, Copy, Debug, Default)]
pub struct FitOptions {
    pub device: DeviceChoice,
    /// A test hook: the loss of this step is made NaN, to exercise the divergence guard.
    pub inject_nan_at_step: Option<u64>,
}

/// One scene's run: the model and its optimiser, the occupancy grid, the ray reader and the
/// run's state, one optimiser step at a time.
pub struct SceneTrainer {
    scene: Scene,
    out: PathBuf,
    config: TrainConfig,
    options: FitOptions,
    device: Device,
    infer: Device,
    /// `None` only inside [`SceneTrainer::step`], while the optimiser owns it.
    model: Option<Ngp>,
    optim: ModuleOptimizer,
    state: CheckpointState,
    occupancy: OccupancyGrid,
    sched: Schedule,
    one_cycle: OneCycle,
    cube: Aabb,
    scene_key: u64,
    eval_views: Vec<usize>,
    /// The learned grid's densities (image supervision), rebuilt from zero on resume: the grid
    /// itself is restored, and the EMA refills within a few updates.
    learned_density: Vec<f32>,
    step_length: f32,
    /// Mesh supervision with `surface_points`: the scene's surface samples.
    surface: Option<SurfacePool>,
    max_hits: usize,
    rx: Option<mpsc::Receiver<Result<RayBatch, StreamError>>>,
    reader: Option<std::thread::JoinHandle<()>>,
    last_checkpoint: Option<PathBuf>,
    first_losses: Vec<f32>,
    last_loss: StepLoss,
}

impl SceneTrainer {
    /// Opens the scene in `scene_dir` and starts (or resumes) the run in `out`; `existing` says
    /// what happens to a run already there.
    pub fn new(
        scene_dir: &Path,
        out: &Path,
        config: &TrainConfig,
        existing: ExistingRun,
        options: FitOptions,
    ) -> Result<SceneTrainer, TrainError> {
        let device = options.device.training();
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
        let mut surface_samples = scene.verify_shards()?;
        if existing != ExistingRun::Resume || previous.is_none() {
            config.validate().map_err(|source| TrainError::Config {
                path: out.to_path_buf(),
                source,
            })?;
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
        let (config, model, optim, state, occupancy) = match resumed {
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
                let optim = super::checkpoint::read_optimizer(adam(&ck.state.config), &op)?;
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
                let (mut mesh_grid, surface) = mesh_occupancy(&scene, &train_views, 128, 0.5 * thickness)?;
                if config.supervision == Supervision::Mesh && config.surface_grid {
                    for p in &need_surface(surface_samples.as_ref(), &scene)?.point {
                        mesh_grid.mark(crate::geom::Vec3::from_array(*p), 0.5 * thickness);
                    }
                }
                let model_config = model_config(config, &scene, &surface);
                let occupancy = match config.supervision {
                    Supervision::Mesh => mesh_grid,
                    Supervision::Image => {
                        let r = config.occupancy.resolution;
                        OccupancyGrid::everywhere(r, scene.bound)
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
                    object: Some(scene.record.object_key()),
                };
                (config.clone(), model, adam(config), state, occupancy)
            }
        };
        let thickness = config.thickness.unwrap_or(scene.record.config.schedule.thickness);
        let surface = if config.supervision == Supervision::Mesh && config.surface_points > 0 {
            let samples = need_surface(surface_samples.take(), &scene)?;
            let eyes: Vec<crate::geom::Vec3> = state
                .train_views
                .iter()
                .map(|&v| scene.poses[v].eye().as_vec3())
                .collect();
            let cameras = match config.surface_views {
                SurfaceViews::Training => Cameras::Training(eyes),
                SurfaceViews::Sphere => {
                    Cameras::Sphere(eyes.iter().map(|e| e.length()).sum::<f32>() / eyes.len().max(1) as f32)
                }
            };
            // The training views' hit rays: the scene's, by their share of the views.
            let counts = &scene.record.counts;
            let train_hits = counts.hit_rays * state.train_views.len() as u64 / counts.views.max(1) as u64;
            Some(SurfacePool {
                samples,
                shading: scene.record.config.shading.clone(),
                cameras,
                per_step: config.surface_points_for(train_hits),
            })
        } else {
            None
        };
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
        let eval_views: Vec<usize> = match config.eval_views {
            Some(n) => state.test_views.iter().copied().take(n.max(1)).collect(),
            None => state.test_views.clone(),
        };

        // The reader thread: batches in the order of (epoch, position), the first `state.step`
        // skipped, so a resumed run sees what the uninterrupted one would have.
        let mut stream =
            RayStream::open(&scene.dir, 4096, 64, config.seed)?.with_views(scene.view_mask(&state.train_views));
        if config.supervision == Supervision::Mesh && config.sample_space == SampleSpace::Occupied {
            // A miss that crosses no occupied cell renders as background whatever the field does.
            let grid = occupancy.clone();
            stream = stream.with_ray_filter(Box::new(move |o, d, hits| {
                hits.first().is_some_and(|t| t.is_finite()) || crosses_occupied(&grid, o, d, &cube)
            }));
        }
        let max_hits = stream.max_hits;
        let (tx, rx) = mpsc::sync_channel::<Result<RayBatch, StreamError>>(4);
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
                    let _ = tx.send(Err(e));
                    return;
                }
                if closed || produced == 0 {
                    return;
                }
            }
        });
        let last_checkpoint = latest_checkpoint(out).filter(|_| state.step > 0);
        Ok(SceneTrainer {
            scene_key: name_hash(&scene.record.scene),
            learned_density: vec![0.0f32; occupancy.cells().len()],
            step_length: 2.0 * 3f32.sqrt() * scene.bound / config.image_samples as f32,
            surface,
            scene,
            out: out.to_path_buf(),
            options,
            infer: options.device.inference(),
            device,
            model: Some(model),
            optim,
            state,
            occupancy,
            sched,
            one_cycle,
            cube,
            eval_views,
            max_hits,
            rx: Some(rx),
            reader: Some(reader),
            last_checkpoint,
            first_losses: Vec::new(),
            last_loss: StepLoss::default(),
            config,
        })
    }

    /// The run's configuration (a resumed run's own).
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// Steps taken so far.
    pub fn steps_done(&self) -> u64 {
        self.state.step
    }

    /// Whether the run has taken its steps or used its time.
    pub fn done(&self) -> bool {
        self.state.step >= self.config.steps || self.config.max_seconds.is_some_and(|m| self.state.train_seconds >= m)
    }

    fn model(&self) -> &Ngp {
        self.model.as_ref().expect("the model is back after every step")
    }

    /// One optimiser step on the next batch: the step's samples and loss, the divergence guard,
    /// the update, the learned grid's refresh, and the evaluation and checkpoint that fall due.
    pub fn step(&mut self, progress: &dyn TrainProgress) -> Result<StepLoss, TrainError> {
        let config = &self.config;
        let rx = self.rx.as_ref().expect("the reader runs until the trainer is dropped");
        let batch = match rx.recv() {
            Ok(Ok(b)) => b,
            Ok(Err(e)) => return Err(e.into()),
            Err(_) => return Err(input(&self.scene.dir, "the scene has no full batch of training rays")),
        };
        let t0 = Instant::now();
        let step = self.state.step;
        let seed = mix64(config.seed ^ mix64(step + 1));
        // 1. The step's samples and their ground truth.
        let inputs = match config.supervision {
            Supervision::Mesh => {
                let sampling = MeshSampling {
                    sched: self.sched,
                    front: FrontBand {
                        n: config.n_front,
                        width: config.front_width,
                    },
                    interval: (config.alpha_interval == AlphaInterval::Inference).then_some(config.eval_samples),
                    near_surface: (config.miss_samples == MissSamples::NearSurface).then_some(&self.occupancy),
                    occupied: (config.sample_space == SampleSpace::Occupied).then_some(&self.occupancy),
                };
                mesh_inputs(&batch, self.max_hits, &sampling, seed, self.scene_key, &self.cube)
            }
            Supervision::Image => image_inputs(
                &batch,
                self.max_hits,
                config.image_samples,
                &self.occupancy,
                seed,
                self.scene_key,
                &self.cube,
            ),
        };
        // The surface points, with the inference step over the cube's side as their interval.
        let surface = self.surface.as_ref().map(|pool| {
            let points = pool.draw(
                pool.per_step,
                self.sched.half_thickness(),
                config.surface_band,
                seed,
                self.scene_key,
            );
            (points, 2.0 * self.scene.bound / config.eval_samples as f32)
        });
        // 2. The loss and its terms.
        let poisoned = self.options.inject_nan_at_step == Some(step);
        let (mut total, terms) = step_loss(
            self.model(),
            inputs,
            surface,
            config,
            self.scene.background,
            &self.device,
        );
        if poisoned {
            total = total * f32::NAN;
        }
        let t: Vec<f32> = terms.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32");
        // A time-budgeted run anneals over whichever of its steps or its seconds runs out first,
        // so that it ends at the schedule's low rate either way.
        let schedule_step = match config.max_seconds {
            Some(m) => (step as f64).max(self.state.train_seconds / m * config.steps as f64),
            None => step as f64,
        };
        let lr = self.one_cycle.lr_at(schedule_step);
        let loss = StepLoss {
            total: if poisoned { f32::NAN } else { t[0] },
            alpha: t[1],
            color: t[2],
            integral: t[3],
            surface: t[4],
            lr,
        };
        // 3. The guard: a non-finite loss, or one far above where the run started.
        if !loss.total.is_finite() {
            return Err(TrainError::Diverged {
                step,
                loss: loss.total,
                why: "not finite".into(),
                checkpoint: self.last_checkpoint.clone(),
            });
        }
        if let Some(r) = self.state.reference_loss {
            if loss.total > config.divergence_factor * r {
                return Err(TrainError::Diverged {
                    step,
                    loss: loss.total,
                    why: format!("over {} times the first steps' mean {r}", config.divergence_factor),
                    checkpoint: self.last_checkpoint.clone(),
                });
            }
        } else {
            self.first_losses.push(loss.total);
            if self.first_losses.len() == 10 {
                self.state.reference_loss = Some(self.first_losses.iter().sum::<f32>() / 10.0);
            }
        }
        // 4. The update, and the learned grid's refresh where it falls due.
        let model = self.model.take().expect("the model is back after every step");
        let grads = GradientsParams::from_grads(total.backward(), &model);
        self.model = Some(self.optim.step(lr, model, grads));
        if config.supervision == Supervision::Image
            && step + 1 >= config.occupancy.warmup_steps
            && (step + 1) % config.occupancy.update_every == 0
        {
            let valid = self.model().valid();
            update_learned_occupancy(
                &valid,
                &mut self.learned_density,
                &mut self.occupancy,
                config,
                step,
                self.step_length,
                &self.infer,
            );
        }
        self.state.step += 1;
        self.state.train_seconds += t0.elapsed().as_secs_f64();
        self.last_loss = loss;
        progress.step(self.state.step, &loss);
        // 5. The evaluation, history point and checkpoint that fall due.
        let last = self.done();
        let config = &self.config;
        let eval = if config.eval_every > 0 && self.state.step % config.eval_every == 0 && !last {
            let e = self.evaluate()?;
            progress.eval(self.state.step, &e);
            Some(e)
        } else {
            None
        };
        if eval.is_some() || self.state.step % 50 == 0 || self.state.step == 1 {
            self.state.history.push(HistoryPoint {
                step: self.state.step,
                train_seconds: self.state.train_seconds,
                loss,
                eval,
            });
        }
        if self.state.step % self.config.checkpoint_every == 0 && !last {
            if !finite_params(self.model()) {
                return Err(TrainError::Diverged {
                    step: self.state.step,
                    loss: loss.total,
                    why: "the parameters are no longer finite".into(),
                    checkpoint: self.last_checkpoint.clone(),
                });
            }
            self.last_checkpoint = Some(save_checkpoint(
                &self.out,
                &self.state,
                self.model(),
                &self.optim,
                &self.occupancy,
            )?);
        }
        Ok(loss)
    }

    /// The model's held-out evaluation now.
    fn evaluate(&self) -> Result<EvalResult, TrainError> {
        let valid = self.model().valid();
        Ok(evaluate(
            &TensorField { field: &valid },
            &self.occupancy,
            &self.scene,
            &self.eval_views,
            self.config.eval_samples,
        )?)
    }

    /// Ends the run: the final evaluation, checkpoint and `report.json`.
    pub fn finish(mut self, progress: &dyn TrainProgress) -> Result<FitReport, TrainError> {
        self.stop_reader();
        if !finite_params(self.model()) {
            return Err(TrainError::Diverged {
                step: self.state.step,
                loss: self.last_loss.total,
                why: "the parameters are no longer finite".into(),
                checkpoint: self.last_checkpoint.clone(),
            });
        }
        let eval = self.evaluate()?;
        progress.eval(self.state.step, &eval);
        self.state.history.push(HistoryPoint {
            step: self.state.step,
            train_seconds: self.state.train_seconds,
            loss: self.last_loss,
            eval: Some(eval.clone()),
        });
        let checkpoint = save_checkpoint(&self.out, &self.state, self.model(), &self.optim, &self.occupancy)?;
        let report = FitReport {
            scene: self.state.scene.clone(),
            supervision: self.config.supervision,
            steps: self.state.step,
            train_seconds: self.state.train_seconds,
            model: self.state.model.clone(),
            model_bytes: self.state.model_bytes,
            surface_points_per_step: self.surface.as_ref().map_or(0, |p| p.per_step),
            final_loss: self.last_loss,
            eval,
            checkpoint,
            history: self.state.history.clone(),
            device: self.options.device.name().into(),
        };
        let rp = self.out.join("report.json");
        crate::dataset::files::write_atomic(&rp, &serde_json::to_vec_pretty(&report).expect("serialises"))
            .map_err(io(&rp))?;
        Ok(report)
    }

    /// Closes the channel and waits for the reader thread (it stops at its next batch).
    fn stop_reader(&mut self) {
        drop(self.rx.take());
        if let Some(reader) = self.reader.take() {
            let _ = reader.join();
        }
    }
}

impl Drop for SceneTrainer {
    fn drop(&mut self) {
        self.stop_reader();
    }
}

/// Fits a model to the baked scene in `scene_dir`, writing checkpoints under `out`; `existing`
/// says what happens to a run already there.
pub fn fit(
    scene_dir: &Path,
    out: &Path,
    config: &TrainConfig,
    existing: ExistingRun,
    options: FitOptions,
    progress: &dyn TrainProgress,
) -> Result<FitReport, TrainError> {
    let mut trainer = SceneTrainer::new(scene_dir, out, config, existing, options)?;
    progress.start(trainer.steps_done(), trainer.config().steps);
    while !trainer.done() {
        trainer.step(progress)?;
    }
    trainer.finish(progress)
}

/// The scene's surface samples (owned or borrowed), or an error that says how to get them.
fn need_surface<T>(samples: Option<T>, scene: &Scene) -> Result<T, TrainError> {
    samples.ok_or_else(|| {
        input(
            &scene.dir.join("scene.json"),
            "the scene has no surface samples (it was baked before they were, or with samples.surface 0), \
             which surface_points and surface_grid use: rebake it, or train with surface_points 0 and \
             surface_grid false",
        )
    })
}

fn finite_params(model: &Ngp) -> bool {
    let mut ok = model.table.val().sum().into_scalar::<f32>().is_finite();
    for l in model.density.iter().chain(&model.color) {
        ok &= l.weight.val().sum().into_scalar::<f32>().is_finite();
    }
    ok
}

fn adam(config: &TrainConfig) -> ModuleOptimizer {
    AdamConfig::new()
        .with_beta_1(config.adam_beta1)
        .with_beta_2(config.adam_beta2)
        .with_epsilon(config.adam_epsilon)
        .init()
}
