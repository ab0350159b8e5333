//! Auto-decoding, the generator's step 3 (docs/generator.md): one triplane code per scene and
//! the shared decoder, fitted together to baked scenes, and optionally (`prior`) SSDNeRF's
//! single stage on top: the diffusion loss of the iteration's codes steps the U-Net first, and
//! its gradient on the codes is their prior gradient, held and added to the rendering loss's in
//! each of the iteration's passes ([`AutoDecoder::step`]). The moving averages of the decoder
//! and the U-Net follow every iteration (SSDNeRF's `decoder_ema` and `diffusion_ema`); the
//! averages are what `reconstruct` and `sample` use, the live decoder what the codes of the
//! training scenes are evaluated with during training (they were fitted against it).
//!
//! - A code is SSDNeRF's: raw values uniform in ±1e-4, the planes 2·tanh(raw). Each code has
//!   its own Adam state on the host (the per-scene cache: one file per scene on disk
//!   once the set is large).
//! - An iteration takes `scenes_per_iteration` different scenes in a seeded order (every scene at
//!   least once per epoch) and draws `rays_per_scene` training rays from each: runs of 16 shard rows at seeded
//!   positions, held-out views skipped. A draw is a pure function of (seed, scene, iteration),
//!   so nothing is held in memory but the iteration's rays and resuming needs no replay.
//! - Each scene's rays go through `train-scene`'s own samples and losses ([`step_loss`]) on a
//!   [`TriplaneField`]; SSDNeRF's code penalty 3e-3·mean(code²) is added. The scenes' losses
//!   are averaged; the decoder takes one Adam step, every code of the iteration one of its own.
//!
//! Mesh supervision draws issue 28's surface points too, as many per ray as `train-scene` does.
//! Not yet: a learned occupancy grid for image supervision (it samples the whole cube).

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::store::ModuleRecord;
use burn::tensor::{Device, Tensor, TensorData};

use super::codes::{Code, CodeCache, CodeStorage};
use super::diffusion::{q_sample, v_target, CodeNorm, DiffusionLoss, PriorSpace, Schedule as NoiseSchedule};
use super::ema::{ema_beta, Ema};
use super::unet::{Unet, UnetConfig};
use crate::dataset::shard::ShardReader;
use crate::dataset::{Scene, SceneRecord};
use crate::eval::view::{evaluate, EvalResult};
use crate::field::triplane::Triplane;
use crate::field::triplane_field::{LookupImpl, TriplaneDecoder, TriplaneField};
use crate::field::{to_vec, DeviceChoice, TensorField};
use crate::geom::Aabb;
use crate::render::OccupancyGrid;
use crate::rng::{mix64, name_hash, Stream};
use crate::supervision::Schedule;
use crate::train::config::{AlphaInterval, MissSamples, SampleSpace, Supervision, SurfaceViews, TrainConfig};
use crate::train::fit::{input, TrainError};
use crate::train::losses::step_loss;
use crate::train::samples::{crosses_occupied, image_inputs, mesh_inputs, FrontBand, MeshSampling};
use crate::train::sizing::mesh_occupancy;
use crate::train::stream::{permute, RayBatch, StreamError};
use crate::train::surface::{Cameras, SurfacePool};

/// What an auto-decoding run does.
#[derive(Clone, Debug)]
pub struct AutoDecodeConfig {
    pub triplane: Triplane,
    pub scenes_per_iteration: usize,
    pub rays_per_scene: usize,
    /// SSDNeRF's: 1e-2 for the codes, 1e-3 for the decoder.
    pub code_lr: f64,
    pub decoder_lr: f64,
    /// The weight of mean(code²) (SSDNeRF's 3e-3).
    pub code_l2: f32,
    pub seed: u64,
    /// The supervision, its samples and losses, and the view split, as `train-scene` takes them.
    pub train: TrainConfig,
    /// The diffusion prior trained beside the codes (SSDNeRF's single stage), or none.
    pub prior: Option<PriorConfig>,
    /// SSDNeRF's inner loop: `[from, n]` pairs, sorted by `from`; from iteration `from` on,
    /// each iteration first gives its codes `n` passes of their own (fresh rays each, the
    /// prior's gradient held), then the pass that also steps the decoder. SSDNeRF's cars: 15
    /// extra passes, 3 from iteration 2000. Empty: none.
    pub inner_passes: Vec<[u64; 2]>,
    /// `[from, n]` pairs, sorted by `from`: from iteration `from` on, each iteration ends with
    /// `n` steps of the U-Net alone on `scenes_per_iteration` codes drawn from the cache
    /// (detached: the codes are the prior's data here). Empty: none (SSDNeRF's schedule).
    pub prior_passes: Vec<[u64; 2]>,
    /// The first iteration with the prior's part (the diffusion loss of the iteration's codes,
    /// its U-Net step and the codes' prior gradient). Before it, codes and decoder auto-decode
    /// alone. 0 (SSDNeRF's single stage): from the start.
    pub prior_from: u64,
    /// Where the tensors live (how the run is carried out, not what it computes: a checkpoint
    /// made on one device resumes on another).
    pub device: DeviceChoice,
}

/// The diffusion prior of an auto-decoding run: the U-Net, its rate, and the weight of its
/// loss against the rendering loss.
#[derive(Clone, Debug)]
pub struct PriorConfig {
    pub unet: UnetConfig,
    /// Where it diffuses.
    pub space: PriorSpace,
    /// SSDNeRF's 1e-4.
    pub lr: f64,
    /// The diffusion loss's weight in the codes' total (SSDNeRF weighs its rendering loss 20·3
    /// against the diffusion loss's 4; this loss is the mesh or image one of `train-scene`).
    pub weight: f32,
}

impl PriorConfig {
    /// The 2-core plan's U-Net at SSDNeRF's rate.
    pub fn plan() -> PriorConfig {
        PriorConfig {
            unet: UnetConfig::plan(),
            space: PriorSpace::default(),
            lr: 1e-4,
            weight: 1.0,
        }
    }
}

/// An iteration's prior part, computed and not yet applied ([`AutoDecoder::prior_step`]).
struct PriorUpdate {
    code_grad: Vec<f32>,
    loss: f32,
    unet_grads: GradientsParams,
    norm: DiffusionLoss,
}

/// The prior's state: the U-Net, its optimiser, its moving average and the loss's normaliser.
struct Prior {
    unet: Option<Unet>,
    optim: ModuleOptimizer,
    ema: Ema<Unet>,
    loss: DiffusionLoss,
    schedule: NoiseSchedule,
}

impl AutoDecodeConfig {
    /// The 2-core plan's triplanes, 4 scenes × 256 rays an iteration (bench-generator: about
    /// 0.1 s a pass), today's `train-scene` defaults for the losses.
    pub fn plan() -> AutoDecodeConfig {
        AutoDecodeConfig {
            triplane: Triplane {
                channels: 6,
                resolution: 32,
            },
            scenes_per_iteration: 4,
            rays_per_scene: 256,
            code_lr: 1e-2,
            decoder_lr: 1e-3,
            code_l2: 3e-3,
            seed: 0,
            train: TrainConfig::default(),
            prior: None,
            inner_passes: Vec::new(),
            prior_passes: Vec::new(),
            prior_from: 0,
            device: DeviceChoice::Cpu,
        }
    }

    /// The extra code passes of iteration `it` (see [`AutoDecodeConfig::inner_passes`]).
    pub fn extra_passes(&self, it: u64) -> u64 {
        at(&self.inner_passes, it)
    }

    /// The U-Net's own steps at the end of iteration `it` (see [`AutoDecodeConfig::prior_passes`]).
    pub fn prior_passes_at(&self, it: u64) -> u64 {
        at(&self.prior_passes, it)
    }

    /// How many steps the U-Net took before iteration `it`: one per iteration from
    /// `prior_from` and its prior passes. The moving average's ramp counts these (it is `it`
    /// with neither).
    pub fn unet_steps_before(&self, it: u64) -> u64 {
        let p = &self.prior_passes;
        let extra: u64 = p
            .iter()
            .enumerate()
            .map(|(j, &[from, n])| {
                let end = p.get(j + 1).map_or(it, |q| q[0].min(it));
                end.saturating_sub(from) * n
            })
            .sum();
        it.saturating_sub(self.prior_from) + extra
    }
}

/// The value of a `[from, n]` schedule at iteration `it` (0 before its first entry).
fn at(schedule: &[[u64; 2]], it: u64) -> u64 {
    schedule.iter().take_while(|p| p[0] <= it).last().map_or(0, |p| p[1])
}

/// A scene the run reads: its record, split, mesh occupancy and shards.
struct Source {
    scene: Scene,
    train_mask: Vec<bool>,
    test_views: Vec<usize>,
    occupancy: OccupancyGrid,
    /// All cells: image supervision samples the whole cube.
    everywhere: OccupancyGrid,
    key: u64,
    cube: Aabb,
    shards: Vec<(PathBuf, usize)>,
    max_hits: usize,
    /// Mesh supervision with `surface_points`: the scene's surface samples, and as many points
    /// an iteration as `train-scene` draws for as many rays.
    surface: Option<SurfacePool>,
}

const RUN: usize = 16;

impl Source {
    fn open(dir: &Path, config: &TrainConfig, rays: usize) -> Result<Source, TrainError> {
        let scene = Scene::open(dir)?;
        let samples = scene.verify_shards()?;
        let (train, test) = scene.split(config.test_every, config.train_views);
        if train.is_empty() || test.is_empty() {
            return Err(TrainError::Input {
                path: dir.to_path_buf(),
                message: "the view split leaves no training or no held-out views".into(),
            });
        }
        let thickness = config.thickness.unwrap_or(scene.record.config.schedule.thickness);
        let (mut occupancy, _) = mesh_occupancy(&scene, &train, 128, 0.5 * thickness)?;
        // As train-scene: the surface samples' cells too, or the grid leaves holes.
        if config.supervision == Supervision::Mesh && config.surface_grid {
            if let Some(samples) = &samples {
                for p in &samples.point {
                    occupancy.mark(crate::geom::Vec3::from_array(*p), 0.5 * thickness);
                }
            }
        }
        let r = config.occupancy.resolution;
        let everywhere = OccupancyGrid::everywhere(r, scene.bound);
        let shards = scene
            .record
            .shards
            .iter()
            .map(|s| SceneRecord::file_in(dir, &s.file).map(|p| (p, s.rays as usize)))
            .collect::<Result<Vec<_>, _>>()?;
        if shards.iter().all(|s| s.1 == 0) {
            return Err(TrainError::Input {
                path: dir.join("scene.json"),
                message: "the scene has no rays".into(),
            });
        }
        let surface = if config.supervision == Supervision::Mesh && config.surface_points > 0 {
            let samples = samples.ok_or_else(|| TrainError::Input {
                path: dir.join("scene.json"),
                message: "the scene has no surface samples, which surface_points uses: rebake it, or set \
                          surface_points 0"
                    .into(),
            })?;
            let eyes: Vec<crate::geom::Vec3> = train.iter().map(|&v| scene.poses[v].eye().as_vec3()).collect();
            let cameras = match config.surface_views {
                SurfaceViews::Training => Cameras::Training(eyes),
                SurfaceViews::Sphere => {
                    Cameras::Sphere(eyes.iter().map(|e| e.length()).sum::<f32>() / eyes.len().max(1) as f32)
                }
            };
            let counts = &scene.record.counts;
            let train_hits = counts.hit_rays * train.len() as u64 / counts.views.max(1) as u64;
            let per_batch = config.surface_points_for(train_hits);
            Some(SurfacePool {
                samples,
                shading: scene.record.config.shading.clone(),
                cameras,
                per_step: (per_batch * rays).div_ceil(config.batch_rays).max(1),
            })
        } else {
            None
        };
        Ok(Source {
            surface,
            train_mask: scene.view_mask(&train),
            test_views: test,
            occupancy,
            everywhere,
            key: name_hash(&scene.record.scene),
            cube: Aabb::cube(scene.bound),
            shards,
            max_hits: scene.record.counts.max_hits as usize,
            scene,
        })
    }

    /// `n` training rays for `(seed, visit)`: runs of [`RUN`] consecutive shard rows at seeded
    /// positions, rays of held-out views (and, with occupied-space sampling, misses that cross
    /// no occupied cell) left out.
    fn draw(&self, n: usize, seed: u64, visit: u64, occupied_only: bool) -> Result<RayBatch, TrainError> {
        let total: usize = self.shards.iter().map(|s| s.1).sum();
        let s = Stream::new(seed, self.key, visit, 0x6472_6177);
        let mut readers: Vec<Option<ShardReader>> = (0..self.shards.len()).map(|_| None).collect();
        let mut out = RayBatch::default();
        let k = self.max_hits;
        let mut attempt = 0u64;
        while out.len() < n {
            if attempt > 64 + 16 * n as u64 {
                return Err(TrainError::Input {
                    path: self.scene.dir.clone(),
                    message: format!("{n} training rays could not be drawn (too few in the training views)"),
                });
            }
            // A run's start is uniform over [−(RUN − 1), total), clipped to the rows, so that
            // every row is as likely to be read as any other.
            let start = (s.uniform_f64(attempt) * (total + RUN - 1) as f64) as usize;
            attempt += 1;
            let (mut lo, hi) = (start.saturating_sub(RUN - 1), (start + 1).min(total));
            // The run's rows, across a shard's end where it crosses one.
            let mut run = RayBatch::default();
            while lo < hi {
                let (mut shard, mut pos) = (0, lo);
                while pos >= self.shards[shard].1 {
                    pos -= self.shards[shard].1;
                    shard += 1;
                }
                let len = (hi - lo).min(self.shards[shard].1 - pos);
                if readers[shard].is_none() {
                    let r = ShardReader::open(&self.shards[shard].0).map_err(StreamError::from)?;
                    r.check_ray_layout(k).map_err(StreamError::from)?;
                    readers[shard] = Some(r);
                }
                readers[shard]
                    .as_mut()
                    .expect("opened")
                    .read_rays(pos, len, k, &mut run)
                    .map_err(StreamError::from)?;
                lo += len;
            }
            for i in 0..run.len() {
                if out.len() == n {
                    break;
                }
                let view = run.pixel[i][0] as usize;
                if !self.train_mask.get(view).copied().unwrap_or(false) {
                    continue;
                }
                let hits = &run.hit_t[i * k..(i + 1) * k];
                let hit = hits.first().is_some_and(|t| t.is_finite());
                if occupied_only
                    && !hit
                    && !crosses_occupied(&self.occupancy, &run.origins[i], &run.dirs[i], &self.cube)
                {
                    continue;
                }
                out.origins.push(run.origins[i]);
                out.dirs.push(run.dirs[i]);
                out.hit_t.extend_from_slice(hits);
                out.hit_rgb.push(run.hit_rgb[i]);
                out.pixel.push(run.pixel[i]);
            }
        }
        Ok(out)
    }
}

/// An auto-decoding run over a set of baked scenes.
pub struct AutoDecoder {
    pub config: AutoDecodeConfig,
    sources: Vec<Source>,
    codes: CodeCache,
    /// `None` only inside [`AutoDecoder::step`], while the optimiser owns it.
    decoder: Option<TriplaneDecoder>,
    /// The decoder's moving average.
    decoder_ema: Ema<TriplaneDecoder>,
    optim: ModuleOptimizer,
    prior: Option<Prior>,
    pub iteration: u64,
    /// The mean unweighted diffusion loss of the last iteration's U-Net steps (its own pass
    /// and its prior passes); none without a prior.
    pub last_diffusion: Option<f32>,
    device: Device,
}

/// What a checkpoint of an auto-decoding run records besides its tensor files.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AutoDecodeState {
    /// Iterations done.
    pub iteration: u64,
    /// The diffusion loss's running normaliser (with a prior).
    pub diffusion_norm: Option<f64>,
    pub codes: CodeStorage,
}

fn adam() -> ModuleOptimizer {
    AdamConfig::new().with_epsilon(1e-8).init()
}

impl AutoDecoder {
    pub fn new(scene_dirs: &[PathBuf], config: AutoDecodeConfig) -> Result<AutoDecoder, TrainError> {
        if scene_dirs.is_empty() || config.scenes_per_iteration == 0 || config.rays_per_scene == 0 {
            return Err(TrainError::Input {
                path: PathBuf::from("."),
                message: "auto-decoding needs scenes, and scenes and rays per iteration".into(),
            });
        }
        for (name, passes) in [
            ("inner_passes", &config.inner_passes),
            ("prior_passes", &config.prior_passes),
        ] {
            if passes.windows(2).any(|w| w[0][0] >= w[1][0]) {
                return Err(input(
                    Path::new("."),
                    format!("{name}: the iterations they start from must increase"),
                ));
            }
        }
        if config.prior.is_none() && config.prior_passes.iter().any(|p| p[1] > 0) {
            return Err(input(Path::new("."), "prior_passes: there is no prior to train"));
        }
        if config
            .prior
            .as_ref()
            .is_some_and(|p| !(p.weight.is_finite() && p.weight > 0.0))
        {
            return Err(input(Path::new("."), "a prior's weight must be positive"));
        }
        config.train.validate().map_err(|source| TrainError::Config {
            path: PathBuf::from("."),
            source,
        })?;
        let sources = scene_dirs
            .iter()
            .map(|d| Source::open(d, &config.train, config.rays_per_scene))
            .collect::<Result<Vec<_>, _>>()?;
        // One frame for all: a code means the same place in every scene.
        let first = &sources[0].scene;
        if let Some(other) = sources
            .iter()
            .find(|s| s.scene.bound != first.bound || s.scene.background != first.background)
        {
            return Err(input(
                &other.scene.dir,
                format!(
                    "its cube (half-extent {}) or background {:?} is not {}'s ({}, {:?}): a generator's \
                     scenes share one frame",
                    other.scene.bound, other.scene.background, first.record.scene, first.bound, first.background
                ),
            ));
        }
        let len = config.triplane.scene_len();
        let keys: Vec<u64> = sources.iter().map(|s| s.key).collect();
        let codes = CodeCache::new(CodeStorage::Memory, Path::new("."), &keys, len, config.seed)?;
        let device = config.device.training();
        let prior = match &config.prior {
            Some(p) => {
                let model = crate::generator::GeneratorModel {
                    description: String::new(),
                    triplane: config.triplane,
                    unet: p.unet.clone(),
                    prior_space: p.space,
                };
                model.validate().map_err(|message| TrainError::Input {
                    path: PathBuf::from("."),
                    message,
                })?;
                let unet = Unet::new(p.unet.clone(), config.seed, &device);
                Some(Prior {
                    ema: Ema::new(unet.valid()),
                    unet: Some(unet),
                    optim: adam(),
                    loss: DiffusionLoss::default(),
                    schedule: NoiseSchedule::ssdnerf(),
                })
            }
            None => None,
        };
        let decoder = TriplaneDecoder::new(config.triplane, config.seed, &device);
        Ok(AutoDecoder {
            decoder_ema: Ema::new(decoder.valid()),
            decoder: Some(decoder),
            optim: adam(),
            prior,
            sources,
            codes,
            iteration: 0,
            last_diffusion: None,
            device,
            config,
        })
    }

    /// Keeps the codes on disk under `dir` (one file per scene and version) instead of in
    /// memory; before the first iteration only. Versions already in `dir` are read (a resumed
    /// run's: [`AutoDecoder::restore`] goes back to its checkpoint's).
    pub fn store_codes_on_disk(&mut self, dir: &Path) -> Result<(), TrainError> {
        assert_eq!(self.iteration, 0, "the codes move to disk before training");
        let keys: Vec<u64> = self.sources.iter().map(|s| s.key).collect();
        self.codes = CodeCache::new(
            CodeStorage::Disk,
            dir,
            &keys,
            self.config.triplane.scene_len(),
            self.config.seed,
        )?;
        Ok(())
    }

    /// Scene `i`'s code.
    pub fn code(&self, i: usize) -> Result<Code, TrainError> {
        self.codes.get(i)
    }

    /// The scenes' cube half-extent and background (one for all, checked at the start).
    pub fn frame(&self) -> (f32, [f32; 3]) {
        (self.sources[0].scene.bound, self.sources[0].scene.background)
    }

    /// The names of the run's scenes, in order.
    pub fn scene_names(&self) -> Vec<String> {
        self.sources.iter().map(|s| s.scene.record.scene.clone()).collect()
    }

    /// The scenes of iteration `it`, all different: an epoch is ⌈N/S⌉ iterations over a seeded
    /// order of the N scenes, S at a time; an epoch's last iteration, where it is short, takes
    /// the rest from the start of the same order. Every scene comes once an epoch or twice.
    pub fn scenes_of(&self, it: u64) -> Vec<usize> {
        let n = self.sources.len();
        let per = self.config.scenes_per_iteration.min(n);
        let per_epoch = n.div_ceil(per) as u64;
        let (epoch, j) = (it / per_epoch, (it % per_epoch) as usize);
        let mut order: Vec<usize> = (0..n).collect();
        let s = Stream::new(self.config.seed, 0x6570_6f63, epoch, 0);
        permute(&mut order, &s);
        let mut out: Vec<usize> = order[j * per..((j + 1) * per).min(n)].to_vec();
        // Disjoint from the tail above, since per ≤ n.
        out.extend_from_slice(&order[..per - out.len()]);
        out
    }

    /// The mean rendering loss (with the code penalty) of `scenes` under `planes` (one row per
    /// scene), on the rays of (iteration `it`, pass `pass`); pass 0 is the one that steps the
    /// decoder, and its draws are those of [`AutoDecoder::rays_of`].
    fn render_loss(
        &self,
        decoder: &TriplaneDecoder,
        planes: &Tensor<2>,
        scenes: &[usize],
        it: u64,
        pass: u64,
    ) -> Result<Tensor<1>, TrainError> {
        let cfg = &self.config.train;
        let mut total: Option<Tensor<1>> = None;
        let visit = it + (pass << 48);
        let seed = mix64(self.config.seed ^ mix64(it + 1) ^ (pass << 48));
        for (j, &si) in scenes.iter().enumerate() {
            let src = &self.sources[si];
            let occupied_only = cfg.supervision == Supervision::Mesh && cfg.sample_space == SampleSpace::Occupied;
            let batch = src.draw(self.config.rays_per_scene, self.config.seed, visit, occupied_only)?;
            let thickness = cfg.thickness.unwrap_or(src.scene.record.config.schedule.thickness);
            let sched = Schedule {
                n_strat: cfg.n_strat,
                n_shell: cfg.n_shell,
                thickness,
                alpha: src.scene.record.config.schedule.alpha,
            };
            let inputs = match cfg.supervision {
                Supervision::Mesh => {
                    let sampling = MeshSampling {
                        sched,
                        front: FrontBand {
                            n: cfg.n_front,
                            width: cfg.front_width,
                        },
                        interval: (cfg.alpha_interval == AlphaInterval::Inference).then_some(cfg.eval_samples),
                        near_surface: (cfg.miss_samples == MissSamples::NearSurface).then_some(&src.occupancy),
                        occupied: (cfg.sample_space == SampleSpace::Occupied).then_some(&src.occupancy),
                    };
                    mesh_inputs(&batch, src.max_hits, &sampling, seed, src.key, &src.cube)
                }
                Supervision::Image => image_inputs(
                    &batch,
                    src.max_hits,
                    cfg.image_samples,
                    &src.everywhere,
                    seed,
                    src.key,
                    &src.cube,
                ),
            };
            let code = planes.clone().narrow(0, j, 1);
            let field = TriplaneField {
                decoder,
                planes: code.clone(),
                bound: src.scene.bound,
                lookup: LookupImpl::Fused,
            };
            let surface = src.surface.as_ref().map(|pool| {
                let points = pool.draw(pool.per_step, sched.half_thickness(), cfg.surface_band, seed, src.key);
                (points, 2.0 * src.scene.bound / cfg.eval_samples as f32)
            });
            let (loss, _) = step_loss(&field, inputs, surface, cfg, src.scene.background, &self.device);
            let loss = loss + code.powi_scalar(2).mean() * self.config.code_l2;
            total = Some(match total {
                Some(t) => t + loss,
                None => loss,
            });
        }
        Ok(total.expect("at least one scene") / scenes.len() as f32)
    }

    /// The codes' raw values as a tensor to differentiate, and their planes.
    fn code_tensor(&self, codes: &[Code]) -> (Tensor<2>, Tensor<2>) {
        let len = self.config.triplane.scene_len();
        let raw: Vec<f32> = codes.iter().flat_map(|c| c.raw.iter().copied()).collect();
        let raw = Tensor::<2>::from_data(TensorData::new(raw, [codes.len(), len]), &self.device).require_grad();
        let planes = raw.clone().tanh() * 2.0;
        (raw, planes)
    }

    /// One iteration; returns its mean rendering loss plus the weighted diffusion loss. An
    /// iteration whose rendering passes fail (a loss not finite, a shard that cannot be read)
    /// changes nothing: its updates land together after its last pass. Its prior passes
    /// ([`AutoDecodeConfig::prior_passes`]) come after those updates, and one that fails leaves
    /// the U-Net steps before it applied: the run stops, and resuming starts from its latest
    /// checkpoint.
    ///
    /// As SSDNeRF's `train_step`: with a prior, the diffusion loss of the iteration's codes
    /// first steps the U-Net and gives the codes their prior gradient, which is then held; the
    /// codes take the iteration's extra passes alone (rendering loss on fresh rays, plus the
    /// prior gradient); the last pass steps the decoder and the codes together.
    pub fn step(&mut self) -> Result<f32, TrainError> {
        let it = self.iteration;
        let scenes = self.scenes_of(it);
        let len = self.config.triplane.scene_len();
        let mut codes: Vec<Code> = scenes.iter().map(|&s| self.codes.get(s)).collect::<Result<_, _>>()?;
        let mut prior = self.prior_step(it, &codes)?;
        // The weighted diffusion loss of this iteration's codes; none without a prior's part.
        let main_loss = prior.as_ref().map(|p| p.loss);
        let prior_loss = main_loss.unwrap_or(0.0);
        let prior_grad = prior.as_ref().map(|p| p.code_grad.clone());
        let add_prior = |g: &mut [f32]| {
            if let Some(p) = &prior_grad {
                for (a, b) in g.iter_mut().zip(p) {
                    *a += b;
                }
            }
        };
        let code_lr = self.config.code_lr;
        let decoder = self.decoder.take().expect("the decoder is back after every step");
        let extra = self.config.extra_passes(it);
        for pass in (0..=extra).rev() {
            let (raw, planes) = self.code_tensor(&codes);
            let loss = match self.render_loss(&decoder, &planes, &scenes, it, pass) {
                Ok(l) => l,
                Err(e) => {
                    self.decoder = Some(decoder);
                    return Err(e);
                }
            };
            let value = loss.clone().into_scalar::<f32>();
            if !value.is_finite() {
                self.decoder = Some(decoder);
                return Err(TrainError::Diverged {
                    step: it,
                    loss: value,
                    why: format!("the rendering loss is not finite (pass {pass})"),
                    checkpoint: None,
                });
            }
            let grads = loss.backward();
            let mut g_raw: Vec<f32> = to_vec(raw.grad(&grads).expect("the codes are differentiated"));
            add_prior(&mut g_raw);
            for (j, code) in codes.iter_mut().enumerate() {
                code.adam(&g_raw[j * len..(j + 1) * len], code_lr);
            }
            if pass == 0 {
                // Every pass went through: the iteration's updates land together. The U-Net
                // takes no part in the passes, so stepping it here is stepping it first.
                if let Some(u) = prior.take() {
                    let step = self.config.unet_steps_before(it);
                    self.step_unet(step, u.unet_grads, u.norm);
                }
                let grads = GradientsParams::from_grads(grads, &decoder);
                let decoder = self.optim.step(self.config.decoder_lr, decoder, grads);
                self.decoder_ema
                    .update(&decoder, ema_beta(it, self.config.scenes_per_iteration));
                self.decoder = Some(decoder);
                for (code, &si) in codes.into_iter().zip(&scenes) {
                    self.codes.put(si, code, it + 1)?;
                }
                self.iteration += 1;
                // The U-Net's own steps come last: they read the codes just written. A pass
                // that fails stops the run after this iteration's updates (resume goes on from
                // the latest checkpoint).
                let main = main_loss.zip(self.config.prior.as_ref()).map(|(l, p)| l / p.weight);
                self.last_diffusion = match (main, self.prior_passes(it)?) {
                    (Some(m), Some(p)) => {
                        let n = self.config.prior_passes_at(it) as f32;
                        Some((m + p * n) / (n + 1.0))
                    }
                    (m, _) => m,
                };
                return Ok(value + prior_loss);
            }
        }
        unreachable!("pass 0 returns")
    }

    /// The prior's part of iteration `it`: the weighted diffusion loss of `codes` at seeded
    /// timesteps and noise, its gradient on the codes' raw values and on the U-Net, and the
    /// normaliser it was divided by; none without a prior. Nothing changes until
    /// [`PriorUpdate`] is applied, so that an iteration that fails leaves the run as it was.
    fn prior_step(&mut self, it: u64, codes: &[Code]) -> Result<Option<PriorUpdate>, TrainError> {
        let Some(pc) = self.config.prior.clone() else {
            return Ok(None);
        };
        if it < self.config.prior_from {
            return Ok(None);
        }
        let (raw, planes) = self.code_tensor(codes);
        let (loss, norm) = self.diffusion_loss(planes, it, 0)?;
        let loss = loss * pc.weight;
        let value = loss.clone().into_scalar::<f32>();
        let mut grads = loss.backward();
        let g_raw: Vec<f32> = to_vec(raw.grad(&grads).expect("the codes are differentiated"));
        let prior = self.prior.as_ref().expect("a prior with a prior configuration");
        let unet = prior.unet.as_ref().expect("the U-Net is back after every step");
        let unet_grads = GradientsParams::from_module(&mut grads, unet);
        Ok(Some(PriorUpdate {
            code_grad: g_raw,
            loss: value,
            unet_grads,
            norm,
        }))
    }

    /// The normalised diffusion loss (unweighted) of the codes' `planes` [n, len] at the
    /// timesteps and noise of (iteration `it`, U-Net step `k` of it), and the normaliser it was
    /// divided by (updated by these codes, not yet kept). Refuses a loss that is not finite.
    fn diffusion_loss(&self, planes: Tensor<2>, it: u64, k: u64) -> Result<(Tensor<1>, DiffusionLoss), TrainError> {
        let pc = self.config.prior.as_ref().expect("a diffusion loss needs a prior");
        let prior = self.prior.as_ref().expect("a prior with a prior configuration");
        let unet = prior.unet.as_ref().expect("the U-Net is back after every step");
        let tri = self.config.triplane;
        let seed = self.config.seed;
        let device = &self.device;
        let n_codes = planes.dims()[0];
        let shape = [n_codes, tri.n_features(), tri.resolution, tri.resolution];
        let norm = CodeNorm::new(pc.space, &self.codes.mean_planes(), [shape[1], shape[2], shape[3]]);
        let x0 = norm.to_prior(planes.reshape(shape));
        let noise = Stream::new(seed, 0x6e6f_6973_65, it, k);
        let steps = prior.schedule.steps();
        let t: Vec<usize> = (0..n_codes)
            .map(|j| ((noise.uniform_f64(j as u64) * steps as f64) as usize).min(steps - 1))
            .collect();
        let n: usize = shape.iter().product();
        let eps = Tensor::<4>::from_data(
            TensorData::new(
                (0..n).map(|i| noise.normal(1 << 32 | i as u64)).collect::<Vec<f32>>(),
                shape,
            ),
            device,
        );
        let x0_sq = x0.clone().detach().powi_scalar(2).mean().into_scalar::<f32>() as f64;
        let mut loss_norm = prior.loss.clone();
        loss_norm.update_norm(x0_sq);
        let xt = q_sample(&prior.schedule, x0.clone(), eps.clone(), &t);
        let v = v_target(&prior.schedule, x0, eps, &t);
        // Dropout draws from the device's generator: seeded from (seed, iteration, step), so
        // that the iteration stays a pure function of them (and a resumed run repeats it).
        if pc.unet.dropout > 0.0 {
            device.seed(mix64(seed ^ mix64(it ^ 0x6472_6f70) ^ k));
        }
        let loss = loss_norm.loss(&prior.schedule, unet.forward(xt, &t), v, &t);
        let value = loss.clone().into_scalar::<f32>();
        if !value.is_finite() {
            return Err(TrainError::Diverged {
                step: it,
                loss: value,
                why: format!("the diffusion loss is not finite (U-Net step {k} of the iteration)"),
                checkpoint: None,
            });
        }
        Ok((loss, loss_norm))
    }

    /// The U-Net's own steps at the end of iteration `it` ([`AutoDecodeConfig::prior_passes`]):
    /// each on `scenes_per_iteration` different codes drawn from the cache by (seed, it, step),
    /// detached. Returns the mean unweighted diffusion loss (none without passes).
    fn prior_passes(&mut self, it: u64) -> Result<Option<f32>, TrainError> {
        let n = self.config.prior_passes_at(it);
        if n == 0 {
            return Ok(None);
        }
        let len = self.config.triplane.scene_len();
        let first = self.config.unet_steps_before(it) + 1;
        let mut sum = 0.0;
        for k in 1..=n {
            let draw = Stream::new(self.config.seed, 0x7072_696f_72, it, k);
            let mut order: Vec<usize> = (0..self.n_scenes()).collect();
            let take = self.config.scenes_per_iteration.min(order.len());
            for j in 0..take {
                let r = j + ((draw.uniform_f64(j as u64) * (order.len() - j) as f64) as usize).min(order.len() - j - 1);
                order.swap(j, r);
            }
            let mut raw = Vec::with_capacity(take * len);
            for &s in &order[..take] {
                raw.extend(self.codes.get(s)?.raw);
            }
            let planes = Tensor::<2>::from_data(TensorData::new(raw, [take, len]), &self.device).tanh() * 2.0;
            let (loss, norm) = self.diffusion_loss(planes, it, k)?;
            sum += loss.clone().into_scalar::<f32>();
            let prior = self.prior.as_ref().expect("a prior");
            let mut grads = loss.backward();
            let unet_grads = GradientsParams::from_module(
                &mut grads,
                prior.unet.as_ref().expect("the U-Net is back after every step"),
            );
            self.step_unet(first + k - 1, unet_grads, norm);
        }
        Ok(Some(sum / n as f32))
    }

    /// Steps the U-Net by `grads` as its `step`-th step (counted over the run; its moving
    /// average's ramp follows it), its average after it, and keeps the normaliser `norm`.
    fn step_unet(&mut self, step: u64, grads: GradientsParams, norm: DiffusionLoss) {
        let pc = self.config.prior.as_ref().expect("a U-Net step comes from a prior");
        let batch = self.config.scenes_per_iteration;
        let prior = self.prior.as_mut().expect("a prior");
        let unet = prior.unet.take().expect("the U-Net is back after every step");
        let unet = prior.optim.step(pc.lr, unet, grads);
        prior.ema.update(&unet, ema_beta(step, batch));
        prior.unet = Some(unet);
        prior.loss = norm;
    }

    /// Writes the run's tensors into the checkpoint folder `dir` (the decoder, the U-Net, their
    /// averages and optimisers, and the codes as [`CodeCache::checkpoint`] keeps them);
    /// returns what the checkpoint's state records besides.
    pub fn save(&self, dir: &Path) -> Result<AutoDecodeState, TrainError> {
        let record = |path: PathBuf, r: ModuleRecord| -> Result<(), TrainError> {
            r.save(&path).map_err(|source| TrainError::Record {
                path: path.clone(),
                what: "write a model record",
                source,
            })
        };
        let optim = |path: PathBuf, o: &ModuleOptimizer| -> Result<(), TrainError> {
            o.save(&path).map_err(|source| TrainError::Record {
                path: path.clone(),
                what: "write an optimiser state",
                source,
            })
        };
        let decoder = self.decoder.as_ref().expect("the decoder is back after every step");
        record(dir.join("decoder.bpk"), decoder.clone().into_record())?;
        record(
            dir.join("decoder_ema.bpk"),
            self.decoder_ema.model.clone().into_record(),
        )?;
        optim(dir.join("decoder_optim.bpk"), &self.optim)?;
        if let Some(p) = &self.prior {
            let unet = p.unet.as_ref().expect("the U-Net is back after every step");
            record(dir.join("unet.bpk"), unet.clone().into_record())?;
            record(dir.join("unet_ema.bpk"), p.ema.model.clone().into_record())?;
            optim(dir.join("unet_optim.bpk"), &p.optim)?;
        }
        self.codes.checkpoint(dir)?;
        Ok(AutoDecodeState {
            iteration: self.iteration,
            diffusion_norm: self.prior.as_ref().map(|p| p.loss.norm),
            codes: self.codes.storage(),
        })
    }

    /// Once the checkpoint of [`AutoDecoder::save`] is the run's latest: drops the code
    /// versions that no kept checkpoint needs (codes on disk); `oldest_kept` is the iterations
    /// of the oldest checkpoint kept.
    pub fn committed(&self, oldest_kept: u64) -> Result<(), TrainError> {
        self.codes.prune(oldest_kept)
    }

    /// Back to the checkpoint in `dir` whose state is `state`, written by a run of the same
    /// configuration and scenes.
    pub fn restore(&mut self, dir: &Path, state: &AutoDecodeState) -> Result<(), TrainError> {
        if state.codes != self.codes.storage() {
            return Err(input(
                dir,
                "the checkpoint keeps its codes elsewhere (memory against disk)",
            ));
        }
        let load = |name: &str| crate::train::checkpoint::read_record(&dir.join(name));
        let load_optim = |name: &str| crate::train::checkpoint::read_optimizer(adam(), &dir.join(name));
        // Everything is read before anything changes: a failed restore leaves the run as it was.
        let decoder = (
            load("decoder.bpk")?,
            load("decoder_ema.bpk")?,
            load_optim("decoder_optim.bpk")?,
        );
        let prior = match &self.prior {
            Some(_) => Some((
                load("unet.bpk")?,
                load("unet_ema.bpk")?,
                load_optim("unet_optim.bpk")?,
                state
                    .diffusion_norm
                    .ok_or_else(|| input(dir, "the checkpoint has no diffusion normaliser, and this run a prior"))?,
            )),
            None => None,
        };
        self.codes.restore(dir, state.iteration)?;
        let d = self.decoder.take().expect("the decoder is back after every step");
        self.decoder = Some(d.load_record(decoder.0));
        self.decoder_ema.model = self.decoder_ema.model.clone().load_record(decoder.1);
        self.optim = decoder.2;
        if let (Some(p), Some((unet, ema, optim, norm))) = (self.prior.as_mut(), prior) {
            let u = p.unet.take().expect("the U-Net is back after every step");
            p.unet = Some(u.load_record(unet));
            p.ema.model = p.ema.model.clone().load_record(ema);
            p.optim = optim;
            p.loss.norm = norm;
        }
        self.iteration = state.iteration;
        Ok(())
    }

    /// The number of scenes.
    pub fn n_scenes(&self) -> usize {
        self.sources.len()
    }

    /// Scene `i`'s held-out evaluation with its current code.
    pub fn evaluate(&self, i: usize) -> Result<EvalResult, TrainError> {
        self.evaluate_views(i, &self.sources[i].test_views)
    }

    /// The rays iteration `it` draws from scene `i` (for checks: a pure function of the seed).
    pub fn rays_of(&self, i: usize, it: u64) -> Result<RayBatch, TrainError> {
        let cfg = &self.config.train;
        let occupied_only = cfg.supervision == Supervision::Mesh && cfg.sample_space == SampleSpace::Occupied;
        self.sources[i].draw(self.config.rays_per_scene, self.config.seed, it, occupied_only)
    }

    /// Scene `i`'s held-out views.
    pub fn test_views(&self, i: usize) -> Vec<usize> {
        self.sources[i].test_views.clone()
    }

    /// Scene `i`'s training views.
    pub fn train_views(&self, i: usize) -> Vec<usize> {
        let mask = &self.sources[i].train_mask;
        (0..mask.len()).filter(|&v| mask[v]).collect()
    }

    /// Scene `i` rendered with its current code on `views`, scored against its bake.
    pub fn evaluate_views(&self, i: usize, views: &[usize]) -> Result<EvalResult, TrainError> {
        let infer = self.config.device.inference();
        let decoder = self
            .decoder
            .as_ref()
            .expect("the decoder is back after every step")
            .valid();
        let src = &self.sources[i];
        let len = self.config.triplane.scene_len();
        let field = TriplaneField {
            decoder: &decoder,
            planes: Tensor::from_data(TensorData::new(self.codes.get(i)?.planes(), [1, len]), &infer),
            bound: src.scene.bound,
            lookup: LookupImpl::Fused,
        };
        // The mesh's grid is part of the model only where training sampled inside it alone (as
        // train-scene's default does); image supervision has none, and whole-chord sampling
        // (`cube`) supervises every cell, so those render every cell, as reconstructions do.
        let grid = match (self.config.train.supervision, self.config.train.sample_space) {
            (Supervision::Mesh, SampleSpace::Occupied) => &src.occupancy,
            _ => &src.everywhere,
        };
        Ok(evaluate(
            &TensorField { field: &field },
            grid,
            &src.scene,
            views,
            self.config.train.eval_samples,
        )?)
    }

    /// The prior U-Net's parameters and its moving average's (for checks); none without a prior.
    pub fn unet_params(&self) -> Option<(Vec<f32>, Vec<f32>)> {
        let p = self.prior.as_ref()?;
        let w = |u: &Unet| -> Vec<f32> { to_vec(u.conv_out.weight.val()) };
        Some((
            w(p.unet.as_ref().expect("the U-Net is back after every step")),
            w(&p.ema.model),
        ))
    }

    /// The decoder's parameters and its moving average's (for checks).
    pub fn decoder_params(&self) -> (Vec<f32>, Vec<f32>) {
        let w = |d: &TriplaneDecoder| to_vec(d.params.val());
        (
            w(self.decoder.as_ref().expect("the decoder is back after every step")),
            w(&self.decoder_ema.model),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_schedules_step_at_their_iterations_and_the_unet_steps_add_up() {
        let mut c = AutoDecodeConfig::plan();
        c.inner_passes = vec![[0, 15], [2000, 3]];
        assert_eq!(
            (c.extra_passes(0), c.extra_passes(1999), c.extra_passes(2000)),
            (15, 15, 3)
        );
        assert_eq!(c.prior_passes_at(7), 0);
        assert_eq!(
            c.unet_steps_before(7),
            7,
            "without prior passes, one U-Net step an iteration"
        );
        c.prior_passes = vec![[10, 2], [20, 0], [30, 5]];
        let counted = |it: u64| (0..it).map(|i| 1 + c.prior_passes_at(i)).sum::<u64>();
        for it in [0, 1, 9, 10, 11, 19, 20, 25, 30, 31, 100] {
            assert_eq!(c.unet_steps_before(it), counted(it), "iteration {it}");
        }
        assert_eq!(c.unet_steps_before(35), 35 + 10 * 2 + 5 * 5);
        // A prior that starts at iteration 12 takes no main step before it.
        c.prior_from = 12;
        let counted = |it: u64| (0..it).map(|i| u64::from(i >= 12) + c.prior_passes_at(i)).sum::<u64>();
        for it in [0, 11, 12, 13, 30, 100] {
            assert_eq!(c.unet_steps_before(it), counted(it), "iteration {it}, prior from 12");
        }
    }
}
