//! The generator's manifest (`manifests/generator/cars.json`): which bakes are its training,
//! validation and test splits, the model's shapes, how it trains, and the losses' options (a
//! `train-scene` configuration, whose `supervision` the command line sets).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::autodecode::{AutoDecodeConfig, PriorConfig};
use super::codes::CodeStorage;
use super::GeneratorModel;
use crate::field::DeviceChoice;
use crate::manifest::{resolve_file, CliOverrides, Plan};
use crate::train::config::{Supervision, TrainConfig};
use crate::train::fit::{input, io, TrainError};

pub const GENERATOR_FORMAT: &str = "mesh2nerf-generator/1";

/// A generator manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeneratorManifest {
    pub format: String,
    #[serde(default)]
    pub description: String,
    /// Bake manifests, relative to this file.
    pub splits: Splits,
    pub model: GeneratorModel,
    pub training: Training,
    /// The losses, samples and view split of each scene, as `train-scene` takes them.
    #[serde(default)]
    pub train: TrainConfig,
    /// How `make train-cars` scores the generators (benches/train_cars.py reads it).
    #[serde(default)]
    pub evaluation: Evaluation,
}

/// The test protocol of `make train-cars`: reconstructions of each test (or validation) car
/// from SSDNeRF's conditioning views, scored on the other views.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Evaluation {
    /// Numbers of conditioning views for `guided`.
    pub views: Vec<usize>,
    /// The baselines, at `baseline_views` views.
    pub baselines: Vec<super::reconstruct::Method>,
    pub baseline_views: Vec<usize>,
    /// Reconstruction settings (SSDNeRF's: 75, 16,384, 64, 1).
    pub ddim_steps: usize,
    pub rays: usize,
    /// Rays per guided DDIM step, where they differ from `rays` (the fine-tuning's).
    pub guidance_rays: Option<usize>,
    pub samples: usize,
    /// The fine-tuning's outer steps, as a fraction of SSDNeRF's 25 / 50 / 100.
    pub finetune_scale: f64,
    /// Every N-th of the other views is scored (SSDNeRF: all, 1).
    pub score_every: usize,
    /// Unconditional samples drawn (turntables).
    pub unconditional: usize,
    /// The guidance gain as a multiple of SSDNeRF's (none: `reconstruct`'s default, the gain
    /// per unit of plane area).
    pub guidance_scale: Option<f64>,
    /// Guided DDIM draws per reconstruction (`reconstruct --draws`; SSDNeRF: 1) and how the
    /// fine-tuning's start is made of them (`--pick`).
    pub draws: usize,
    pub pick: super::reconstruct::Pick,
    pub seed: u64,
}

impl Default for Evaluation {
    fn default() -> Evaluation {
        Evaluation {
            views: vec![1, 2, 3, 4],
            baselines: vec![
                super::reconstruct::Method::Fit,
                super::reconstruct::Method::Mean,
                super::reconstruct::Method::Nearest,
            ],
            baseline_views: vec![1],
            ddim_steps: 75,
            rays: 16_384,
            guidance_rays: None,
            samples: 64,
            finetune_scale: 1.0,
            score_every: 1,
            unconditional: 8,
            guidance_scale: None,
            draws: 1,
            pick: super::reconstruct::Pick::Best,
            seed: 0,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Splits {
    pub train: PathBuf,
    pub val: PathBuf,
    pub test: PathBuf,
}

/// How the generator trains.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Training {
    pub scenes_per_iteration: usize,
    pub rays_per_scene: usize,
    pub code_lr: f64,
    pub decoder_lr: f64,
    /// The U-Net's rate; no U-Net trains when `prior_weight` is 0.
    pub unet_lr: f64,
    pub code_l2: f32,
    /// The diffusion loss's weight against the rendering loss.
    pub prior_weight: f32,
    /// `[from iteration, extra code passes]` (SSDNeRF's inner loop).
    #[serde(default)]
    pub inner_passes: Vec<[u64; 2]>,
    /// `[from iteration, U-Net steps]`: from iteration `from` on, each iteration also gives
    /// the U-Net this many steps of its own on codes drawn from the cache (no rendering; the
    /// codes are its data and do not move). Not in SSDNeRF: the 2-core plan's way to give
    /// the prior more steps than the rendering iterations the time cap allows.
    #[serde(default)]
    pub prior_passes: Vec<[u64; 2]>,
    /// The first iteration with the prior's part (its diffusion loss on the iteration's codes,
    /// the U-Net's step, the codes' prior gradient); before it the codes and the decoder
    /// auto-decode alone, at a quarter of the cost an iteration. 0, SSDNeRF's single stage
    /// from the start, by default.
    #[serde(default)]
    pub prior_from: u64,
    /// The wall-clock cap of one supervision's training, in seconds (evaluation and
    /// checkpoints excluded); the same for both.
    pub seconds: f64,
    /// An iteration cap besides (none: the time alone).
    #[serde(default)]
    pub iterations: Option<u64>,
    /// A checkpoint every this many iterations, and at the end.
    pub checkpoint_every: u64,
    /// Held-out PSNR of `eval_scenes` training scenes (their held-out views, `eval_views` of
    /// them) every `eval_every` iterations: the curve against training time.
    pub eval_every: u64,
    pub eval_scenes: usize,
    pub eval_views: usize,
    pub seed: u64,
    /// Where the per-scene codes live; `auto` keeps them on disk when they would take more
    /// than `memory_codes_max_bytes`.
    #[serde(default)]
    pub codes: CodeStorageChoice,
    #[serde(default = "default_memory_codes")]
    pub memory_codes_max_bytes: u64,
}

fn default_memory_codes() -> u64 {
    1 << 30
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CodeStorageChoice {
    #[default]
    Auto,
    Memory,
    Disk,
}

/// A manifest's splits resolved: each one's scene names and scene folders.
pub struct ResolvedSplits {
    pub train: (Vec<String>, Vec<PathBuf>),
    pub val: (Vec<String>, Vec<PathBuf>),
    pub test: (Vec<String>, Vec<PathBuf>),
}

impl GeneratorManifest {
    pub fn load(path: &Path) -> Result<GeneratorManifest, TrainError> {
        let text = crate::fsio::read_text(path, crate::fsio::MAX_JSON_BYTES).map_err(io(path))?;
        let m: GeneratorManifest =
            serde_json::from_str(&text).map_err(|e| input(path, format!("not a generator manifest: {e}")))?;
        m.validate(path)?;
        Ok(m)
    }

    /// Refuses what cannot train: another format, shapes that do not fit, zero sizes.
    pub fn validate(&self, path: &Path) -> Result<(), TrainError> {
        if self.format != GENERATOR_FORMAT {
            return Err(input(
                path,
                format!("format {:?} is not {GENERATOR_FORMAT}", self.format),
            ));
        }
        self.model.validate().map_err(|m| input(path, format!("model: {m}")))?;
        let t = &self.training;
        let positive = [
            ("scenes_per_iteration", t.scenes_per_iteration as f64),
            ("rays_per_scene", t.rays_per_scene as f64),
            ("code_lr", t.code_lr),
            ("decoder_lr", t.decoder_lr),
            ("seconds", t.seconds),
            ("checkpoint_every", t.checkpoint_every as f64),
            ("eval_every", t.eval_every as f64),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(input(path, format!("training.{name} must be positive, not {v}")));
            }
        }
        if !(t.prior_weight.is_finite() && t.prior_weight >= 0.0) || !(t.unet_lr.is_finite() && t.unet_lr >= 0.0) {
            return Err(input(
                path,
                "training.prior_weight and unet_lr must be finite and not negative",
            ));
        }
        if let Some(s) = self.evaluation.guidance_scale.filter(|s| !(s.is_finite() && *s >= 0.0)) {
            return Err(input(
                path,
                format!("evaluation.guidance_scale must be finite and not negative, not {s}"),
            ));
        }
        if self.evaluation.guidance_rays == Some(0) {
            return Err(input(path, "evaluation.guidance_rays must be positive (or left out)"));
        }
        if self.evaluation.draws == 0 {
            return Err(input(path, "evaluation.draws must be at least 1"));
        }
        for (name, passes) in [("inner_passes", &t.inner_passes), ("prior_passes", &t.prior_passes)] {
            if passes.windows(2).any(|w| w[0][0] >= w[1][0]) {
                return Err(input(
                    path,
                    format!("training.{name}: the iterations they start from must increase"),
                ));
            }
        }
        if t.prior_weight == 0.0 && t.prior_passes.iter().any(|p| p[1] > 0) {
            return Err(input(
                path,
                "training.prior_passes: no U-Net trains when prior_weight is 0",
            ));
        }
        self.train.validate().map_err(|source| TrainError::Config {
            path: path.to_path_buf(),
            source,
        })
    }

    /// The three splits' scene names and folders. A split names a bake manifest (its scenes,
    /// in its output folder) or an `index.json` written by `mesh2nerf index` (the scenes it
    /// indexed, each checked to be the generation it indexed).
    pub fn resolve(&self, path: &Path) -> Result<ResolvedSplits, TrainError> {
        let dir = path.parent().unwrap_or(Path::new("."));
        let plan = |p: &Path| -> Result<(Vec<String>, Vec<PathBuf>), TrainError> {
            let file = dir.join(p);
            if crate::dataset::index::is_index_file(&file) {
                let dirs =
                    crate::dataset::index::scene_dirs(&file).map_err(|e| input(&file, crate::error::chain(&e)))?;
                let names = dirs
                    .iter()
                    .map(|d| {
                        d.file_name()
                            .map(|n| n.to_string_lossy().into_owned())
                            .unwrap_or_default()
                    })
                    .collect();
                return Ok((names, dirs));
            }
            let plan: Plan = resolve_file(&file, &CliOverrides::default())
                .map_err(|e| input(&file, format!("not a bake manifest: {}", crate::error::chain(&e))))?;
            let scenes = plan.scenes.iter().map(|s| plan.out.join(&s.name)).collect();
            Ok((plan.scenes.iter().map(|s| s.name.clone()).collect(), scenes))
        };
        let r = ResolvedSplits {
            train: plan(&self.splits.train)?,
            val: plan(&self.splits.val)?,
            test: plan(&self.splits.test)?,
        };
        let names = |p: &Vec<String>| p.iter().cloned().collect::<std::collections::BTreeSet<_>>();
        let (a, b, c) = (names(&r.train.0), names(&r.val.0), names(&r.test.0));
        for (x, y, what) in [
            (&a, &b, "training and validation"),
            (&a, &c, "training and test"),
            (&b, &c, "validation and test"),
        ] {
            if let Some(n) = x.intersection(y).next() {
                return Err(input(path, format!("the {what} splits share scene {n}")));
            }
        }
        Ok(r)
    }

    /// The auto-decoding configuration of one supervision.
    pub fn autodecode(&self, supervision: Supervision, device: DeviceChoice) -> AutoDecodeConfig {
        let t = &self.training;
        AutoDecodeConfig {
            triplane: self.model.triplane,
            scenes_per_iteration: t.scenes_per_iteration,
            rays_per_scene: t.rays_per_scene,
            code_lr: t.code_lr,
            decoder_lr: t.decoder_lr,
            code_l2: t.code_l2,
            seed: t.seed,
            train: TrainConfig {
                supervision,
                ..self.train.clone()
            },
            prior: (t.prior_weight > 0.0).then(|| PriorConfig {
                unet: self.model.unet.clone(),
                space: self.model.prior_space,
                lr: t.unet_lr,
                weight: t.prior_weight,
            }),
            inner_passes: t.inner_passes.clone(),
            prior_passes: t.prior_passes.clone(),
            prior_from: t.prior_from,
            device,
        }
    }

    /// Where `n` scenes' codes live under this manifest's choice.
    pub fn code_storage(&self, n: usize) -> CodeStorage {
        match self.training.codes {
            CodeStorageChoice::Memory => CodeStorage::Memory,
            CodeStorageChoice::Disk => CodeStorage::Disk,
            CodeStorageChoice::Auto => {
                // The values and both Adam moments, 4 bytes each.
                let bytes = 12 * self.model.triplane.scene_len() as u64 * n as u64;
                if bytes > self.training.memory_codes_max_bytes {
                    CodeStorage::Disk
                } else {
                    CodeStorage::Memory
                }
            }
        }
    }
}
