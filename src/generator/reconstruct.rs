//! Reconstruction of a car from a few views of an SRN-layout folder with a trained generator
//! (`reconstruct`), and the score of a reconstruction on the folder's other views (`eval
//! --srn`). Only the listed views' files are read: no mesh, no shard.
//!
//! Methods (issue 24):
//! - `guided`, SSDNeRF's: DDIM from noise with the U-Net's moving average, each x̂₀ stepped
//!   against the rendering loss's gradient on the conditioning views ([`super::guidance`]),
//!   then fine-tuning of the code alone (rendering loss plus the prior's gradient).
//! - `fit`: a code from SSDNeRF's start (±1e-4), the same fine-tuning with no prior.
//! - `mean`: the mean training code, then the same fine-tuning as `guided`'s.
//! - `nearest`: the training code whose renders best match the views, then the same.
//!
//! The loss is SSDNeRF's: 20·3·s·MSE with s = 1 − exp(−0.1·P/16384), P one view's pixels, plus
//! the code penalty; the guidance gain is 3.2·2¹⁴ on that loss. Rays are uniform over the
//! conditioning views' pixels whose ray crosses the cube, sampled uniformly (jittered) across
//! the cube.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::codes::{Code, CodeCache};
use super::diffusion::{ddim_step, ddim_timesteps, q_sample, v_target, CodeNorm, DiffusionLoss, Schedule};
use super::guidance::{guided_x0, render_loss, GuideRays};
use super::run::{latest_generator_checkpoint, read_generator_state, GeneratorState};
use super::unet::Unet;
use crate::camera::{Intrinsics, PixelRays};
use crate::dataset::files::write_atomic;
use crate::dataset::srn::{SrnError, SrnFolder};
use crate::eval::metrics::{psnr, ssim, Image, SsimSettings};
use crate::field::triplane_field::{LookupImpl, TriplaneDecoder, TriplaneField};
use crate::field::{sh4, to_vec, DeviceChoice, TensorField};
use crate::geom::{Aabb, Pose, Ray, Vec3};
use crate::render::{render_view_composites, OccupancyGrid, UniformSampling};
use crate::rng::{name_hash, Stream};
use crate::train::checkpoint::{read_record as load_record, read_record_file, record_from};
use crate::train::fit::{input, io, TrainError};

pub const RECONSTRUCTION_FORMAT: &str = "mesh2nerf-reconstruction/1";

/// The decoder a generator checkpoint is used with: its moving average.
const DECODER: &str = "decoder_ema.bpk";

/// How a code is found.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Guided,
    Fit,
    Mean,
    Nearest,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Guided => "guided",
            Method::Fit => "fit",
            Method::Mean => "mean",
            Method::Nearest => "nearest",
        }
    }
}

/// The code-only fine-tuning after the start: `outer` prior gradients, each held for `inner`
/// Adam steps at `lr`·`decay`^step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Finetune {
    pub outer: usize,
    pub inner: usize,
    pub lr: f64,
    pub decay: f64,
}

/// What a reconstruction does.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReconstructConfig {
    pub method: Method,
    /// DDIM steps of `guided` (SSDNeRF: 75).
    pub ddim_steps: usize,
    /// Rays per guided step and per fine-tuning step (SSDNeRF: 16,384).
    pub rays: usize,
    /// Rays per guided DDIM step, where they differ from the fine-tuning's `rays` (none: the
    /// same). The guidance gradient is the noisier of the two: on the validation cars more rays
    /// helped it and left the fine-tuning's result where it was.
    #[serde(default)]
    pub guidance_rays: Option<usize>,
    /// Uniform samples per ray across the cube.
    pub samples: usize,
    pub finetune: Finetune,
    /// The diffusion loss's c'_diff in fine-tuning (SSDNeRF: 1).
    pub prior_scale: f64,
    /// The guidance gain as a multiple of SSDNeRF's 3.2·2¹⁴ (none: [`area_scale`] of the
    /// generator's triplane).
    #[serde(default)]
    pub guidance_scale: Option<f64>,
    /// Guided DDIM runs from independent noise (SSDNeRF: 1); `pick` says which start the
    /// fine-tuning takes when there are more.
    #[serde(default = "one")]
    pub draws: usize,
    #[serde(default)]
    pub pick: Pick,
    pub seed: u64,
}

fn one() -> usize {
    1
}

/// The fine-tuning's start among several guided draws.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pick {
    /// The draw whose renders best match the conditioning views (the rendering loss on the
    /// fixed probe rays that `mse` reports): a sample of the posterior, chosen by the views.
    #[default]
    Best,
    /// The draws' planes averaged: an estimate of the posterior's mean, which is what a
    /// squared error (and so PSNR) on the unseen views rewards.
    Mean,
}

/// SSDNeRF's guidance gain is set for 128² planes. The rendering loss's gradient on one plane
/// element gathers the samples that fall on its cell, so it grows with the cell's area: at
/// R² it is (128/R)² times SSDNeRF's per element, and the gain that moves x̂₀ as far is
/// SSDNeRF's times (R/128)² (1/16 at the plan's 32²). That holds in SSDNeRF's space (the
/// planes); the step is taken in the prior's space, so with a `prior_space.scale` s the planes
/// move s² times as far (0.0064 times at `cars.json`'s 0.08), whatever the scale asked for.
pub fn area_scale(resolution: usize) -> f64 {
    (resolution as f64 / 128.0).powi(2)
}

impl ReconstructConfig {
    /// SSDNeRF's settings for `n` conditioning views (1: 25 × 4 steps at 0.005; 2: 50 × 4 at
    /// 0.01; 4 or more: 100 × 4 at 0.02). SSDNeRF has none for 3 views: they take the 2-view
    /// setting, the nearer in the number of views' information it fine-tunes against.
    pub fn ssdnerf(method: Method, n: usize) -> ReconstructConfig {
        let (outer, lr) = match n {
            0 | 1 => (25, 0.005),
            2 | 3 => (50, 0.01),
            _ => (100, 0.02),
        };
        ReconstructConfig {
            method,
            ddim_steps: 75,
            rays: 16_384,
            guidance_rays: None,
            samples: 64,
            finetune: Finetune {
                outer,
                inner: 4,
                lr,
                decay: 0.998,
            },
            prior_scale: 1.0,
            guidance_scale: None,
            draws: 1,
            pick: Pick::Best,
            seed: 0,
        }
    }
}

/// SSDNeRF's conditioning views of the 251-view SRN spiral: 1 → [64], 2 → [64, 104],
/// k ≥ 3 → round(linspace(0, 250, k)).
pub fn conditioning_views(k: usize) -> Vec<usize> {
    match k {
        0 => Vec::new(),
        1 => vec![64],
        2 => vec![64, 104],
        _ => (0..k)
            .map(|i| (250.0 * i as f64 / (k - 1) as f64).round() as usize)
            .collect(),
    }
}

/// A trained generator loaded for reconstruction: the moving averages of its decoder and U-Net
/// (SSDNeRF's test-time models; on a device that differentiates, for guidance; the U-Net
/// without dropout), the training codes (read only), its frame.
pub struct Generator {
    pub checkpoint: PathBuf,
    pub state: GeneratorState,
    pub decoder: TriplaneDecoder,
    pub unet: Option<Unet>,
    pub codes: CodeCache,
    /// The prior's space, centred on the training codes' mean.
    pub norm: CodeNorm,
    /// Where guidance and fine-tuning run (with autodiff).
    pub device: Device,
    /// The same device without autodiff: sampling, rendering, the prior's checks.
    pub infer: Device,
    /// The decoder's record file as it was read: a reconstruction copies it, and the run the
    /// checkpoint belongs to may have pruned the checkpoint by then.
    decoder_file: Vec<u8>,
}

impl Generator {
    /// The latest checkpoint of a `train-cars` run folder (or one checkpoint folder), its
    /// tensors on `device`.
    pub fn load(path: &Path, device: DeviceChoice) -> Result<Generator, TrainError> {
        let ck = latest_generator_checkpoint(path).ok_or_else(|| {
            input(
                path,
                "no generator checkpoint here (no state.json, no checkpoints/latest)",
            )
        })?;
        let state = read_generator_state(&ck)?;
        let (infer, device) = (device.inference(), device.training());
        let tri = state.manifest.model.triplane;
        let dp = ck.join(DECODER);
        let decoder_file = read_record_file(&dp)?;
        let decoder = TriplaneDecoder::new(tri, 0, &device).load_record(record_from(decoder_file.clone(), &dp)?);
        let unet = if state.manifest.training.prior_weight > 0.0 {
            let u = Unet::new(state.manifest.model.unet.clone(), 0, &device);
            Some(u.load_record(load_record(&ck.join("unet_ema.bpk"))?).without_dropout())
        } else {
            None
        };
        let keys: Vec<u64> = state.scenes.iter().map(|s| name_hash(s)).collect();
        // Codes on disk live beside the checkpoints: RUN/codes for RUN/checkpoints/step_N. They
        // are read as the checkpoint left them and never touched: the run may be going on, or
        // be resumed later, and needs every version it keeps.
        let run_dir = ck.parent().and_then(Path::parent).unwrap_or(Path::new("."));
        let codes = CodeCache::at(
            state.autodecode.codes,
            &run_dir.join("codes"),
            &keys,
            tri.scene_len(),
            state.manifest.training.seed,
            &ck,
            state.autodecode.iteration,
        )?;
        let shape = [tri.n_features(), tri.resolution, tri.resolution];
        let norm = CodeNorm::new(state.manifest.model.prior_space, &codes.mean_planes(), shape);
        Ok(Generator {
            checkpoint: ck,
            state,
            decoder,
            unet,
            codes,
            norm,
            device,
            infer,
            decoder_file,
        })
    }

    fn diffusion_loss(&self, scale: f64) -> DiffusionLoss {
        DiffusionLoss {
            weight_scale: scale,
            norm: self.state.autodecode.diffusion_norm.unwrap_or(1.0),
            ..DiffusionLoss::default()
        }
    }
}

/// The conditioning views: cameras and pixels.
pub struct Views {
    pub k: Intrinsics,
    pub poses: Vec<Pose>,
    pub rgb: Vec<Vec<f32>>,
}

impl Views {
    /// Views `views` of an SRN folder (only their files are read).
    pub fn read(dir: &Path, views: &[usize]) -> Result<Views, TrainError> {
        let srn = SrnFolder::open(dir).map_err(srn_error)?;
        let mut poses = Vec::new();
        let mut rgb = Vec::new();
        for &v in views {
            if !srn.views.contains(&v) {
                return Err(input(dir, format!("view {v} has no rgb/{v:06}.png")));
            }
            poses.push(srn.pose(v).map_err(srn_error)?);
            rgb.push(srn.image(v).map_err(srn_error)?.rgb);
        }
        Ok(Views {
            k: srn.intrinsics,
            poses,
            rgb,
        })
    }

    /// `n` rays drawn from (seed, step), uniform over the views' pixels whose ray crosses the
    /// cube of half-extent `bound`, with `samples` jittered uniform samples each.
    pub fn rays(&self, n: usize, samples: usize, bound: f32, background: [f32; 3], seed: u64, step: u64) -> GuideRays {
        let s = Stream::new(seed, 0x7265_636f, step, 0);
        let cube = Aabb::cube(bound);
        let px: Vec<PixelRays> = self.poses.iter().map(|p| PixelRays::new(&self.k, p)).collect();
        let per_view = self.k.n_pixels();
        let total = per_view * self.poses.len();
        let mut out = GuideRays {
            points: Vec::with_capacity(n * samples),
            sh: Vec::with_capacity(n * samples * 16),
            delta: Vec::with_capacity(n * samples),
            rgb: Vec::with_capacity(3 * n),
            rays: 0,
            samples,
            background,
        };
        let mut draw = 0u64;
        while out.rays < n && draw < 64 * n as u64 + 1024 {
            let i = ((s.uniform_f64(draw) * total as f64) as usize).min(total - 1);
            let jitter = s.uniform(1 << 40 | draw);
            draw += 1;
            let (v, p) = (i / per_view, i % per_view);
            let (x, y) = ((p % self.k.width as usize) as u32, (p / self.k.width as usize) as u32);
            let ray: Ray = px[v].ray(x, y);
            let Some((t0, t1)) = cube.intersect(&ray) else { continue };
            let t0 = t0.max(0.0);
            if t1 <= t0 {
                continue;
            }
            let dt = (t1 - t0) / samples as f32;
            let d = ray.dir.normalize();
            let sh = sh4(d.to_array());
            for j in 0..samples {
                let t = t0 + (j as f32 + jitter) * dt;
                let q: Vec3 = (ray.origin + ray.dir * t) / bound;
                out.points.push(q.to_array());
                out.sh.extend_from_slice(&sh);
                out.delta.push(dt * ray.dir.length());
            }
            out.rgb.extend_from_slice(&self.rgb[v][3 * p..3 * p + 3]);
            out.rays += 1;
        }
        out
    }
}

fn srn_error(e: SrnError) -> TrainError {
    match e {
        SrnError::Invalid { path, message } => TrainError::Input { path, message },
        SrnError::File(f) => TrainError::Dataset(f.into()),
    }
}

/// What a reconstruction folder records (`reconstruction.json`); its code is `code.code` and
/// the generator's decoder (its moving average) `decoder.bpk` beside it.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReconstructionState {
    pub format: String,
    pub generator: PathBuf,
    pub srn: PathBuf,
    pub views: Vec<usize>,
    pub config: ReconstructConfig,
    pub triplane: crate::field::triplane::Triplane,
    pub bound: f32,
    pub background: [f32; 3],
    /// For `nearest`: the training scene chosen.
    pub nearest: Option<String>,
    /// The rendering loss (MSE) on one fixed draw of the views' rays before and after the
    /// fine-tuning.
    pub mse: [f64; 2],
    /// With several guided draws: each draw's rendering loss on those rays, before fine-tuning.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub draw_mse: Vec<f64>,
    pub seconds: f64,
}

/// Reconstructs the car of SRN folder `srn` from `views` into `out`.
pub fn reconstruct(
    generator: &Generator,
    srn: &Path,
    views: &[usize],
    config: &ReconstructConfig,
    out: &Path,
) -> Result<ReconstructionState, TrainError> {
    let start = Instant::now();
    if views.is_empty()
        || config.rays == 0
        || config.samples == 0
        || config.guidance_rays == Some(0)
        || config.draws == 0
    {
        return Err(input(out, "a reconstruction needs views, rays, samples and draws"));
    }
    if let Some(s) = config.guidance_scale.filter(|s| !(s.is_finite() && *s >= 0.0)) {
        return Err(input(out, format!("a guidance scale of {s}: finite and not negative")));
    }
    let cond = Views::read(srn, views)?;
    let g = generator;
    let tri = g.state.manifest.model.triplane;
    let (bound, background) = (g.state.bound, g.state.background);
    let device = &g.device;
    // SSDNeRF's rendering-loss weight 20·3·(1 − exp(−0.1·N/16384)): N is every conditioning
    // pixel in the fine-tuning (`inverse_code`), and the rays of a guidance step, all those
    // pixels up to 16,384 (`grad_guide_fn`), in both whatever number of rays is drawn here.
    let pixels = (cond.k.n_pixels() * views.len()) as f64;
    let weight = |n: f64| 60.0 * (1.0 - (-0.1 * n / 16384.0).exp());
    let render_weight = weight(pixels);
    let guide_weight = weight(pixels.min(16384.0));
    let shape = [1, tri.n_features(), tri.resolution, tri.resolution];
    let len = tri.scene_len();
    // The rendering loss before and after fine-tuning (and of each guided draw), on one fixed
    // draw of rays.
    let probe = cond.rays(
        config.rays,
        config.samples,
        bound,
        background,
        config.seed,
        u64::MAX - 1,
    );
    let planes_mse = |planes: Vec<f32>| {
        render_loss(&g.decoder, t2(planes, [1, len], device), &probe, device).into_scalar::<f32>() as f64
    };
    let probe_mse = |code: &Code| planes_mse(code.planes());
    let mut nearest = None;
    let mut draw_mse = Vec::new();
    let use_prior = config.method != Method::Fit && g.unet.is_some();
    let planes: Vec<f32> = match config.method {
        Method::Fit => Code::new(len, config.seed, 0).planes(),
        Method::Mean => g.codes.mean_planes(),
        Method::Nearest => {
            let rays = cond.rays(
                config.rays.min(4096),
                config.samples,
                bound,
                background,
                config.seed,
                u64::MAX,
            );
            let mut best = (f32::INFINITY, 0usize);
            for i in 0..g.codes.len() {
                let p = g.codes.get(i)?.planes();
                let l = render_loss(&g.decoder, t2(p, [1, len], device), &rays, device).into_scalar::<f32>();
                if l < best.0 {
                    best = (l, i);
                }
            }
            nearest = Some(g.state.scenes[best.1].clone());
            g.codes.get(best.1)?.planes()
        }
        Method::Guided => {
            let unet = g.unet.as_ref().ok_or_else(|| {
                input(
                    &g.checkpoint,
                    "guided reconstruction needs a generator trained with a prior",
                )
            })?;
            let schedule = Schedule::ssdnerf();
            let n: usize = shape.iter().product();
            let ts = ddim_timesteps(schedule.steps(), config.ddim_steps);
            let scale = config.guidance_scale.unwrap_or_else(|| area_scale(tri.resolution));
            let gain = 3.2 * 16384.0 * guide_weight * scale;
            let guide_rays = config.guidance_rays.unwrap_or(config.rays);
            // Draw d's noise and guidance rays are its own streams; draw 0's are the one-draw
            // reconstruction's. (One batch of D codes through the U-Net was no faster a draw on
            // one thread, and changes draw 0's bits.)
            let d = config.draws;
            let draw = |draw: u64| {
                let noise = Stream::new(config.seed, 0x6e6f_6973_65, draw, 1);
                let mut xt = Tensor::<4>::from_data(
                    TensorData::new((0..n).map(|i| noise.normal(i as u64)).collect::<Vec<f32>>(), shape),
                    device,
                );
                for (j, &t) in ts.iter().enumerate() {
                    let step = draw << 48 | j as u64;
                    let rays = cond.rays(guide_rays, config.samples, bound, background, config.seed, step);
                    let x0 = guided_x0(
                        unet,
                        &g.decoder,
                        &schedule,
                        &g.norm,
                        xt.clone(),
                        t,
                        &rays,
                        gain,
                        0.5,
                        2.0,
                    );
                    xt = ddim_step(&schedule, xt, x0, t, ts.get(j + 1).copied()).detach();
                }
                to_vec(g.norm.planes_of(xt, 2.0))
            };
            let planes: Vec<f32> = (0..d as u64).flat_map(draw).collect();
            if d == 1 {
                planes
            } else {
                let all: Vec<&[f32]> = planes.chunks_exact(len).collect();
                draw_mse = all.iter().map(|p| planes_mse(p.to_vec())).collect();
                match config.pick {
                    Pick::Best => {
                        let best = (0..d)
                            .min_by(|&a, &b| draw_mse[a].total_cmp(&draw_mse[b]))
                            .expect("at least one draw");
                        all[best].to_vec()
                    }
                    Pick::Mean => (0..len)
                        .map(|i| all.iter().map(|p| p[i]).sum::<f32>() / d as f32)
                        .collect(),
                }
            }
        }
    };
    // The raw code whose planes these are (2·tanh(raw) = planes, inside the open range).
    let raw: Vec<f32> = planes
        .iter()
        .map(|p| (p / 2.0).clamp(-0.9999, 0.9999).atanh())
        .collect();
    let mut code = Code::from_raw(raw);
    let diffusion = g.diffusion_loss(config.prior_scale);
    let schedule = Schedule::ssdnerf();
    let code_l2 = g.state.manifest.training.code_l2;
    let ft = &config.finetune;
    let mut mse = [probe_mse(&code), f64::NAN];
    let mut step = 0u64;
    for outer in 0..ft.outer {
        // The prior's gradient at this code, held for the inner steps.
        let prior: Option<Vec<f32>> = if use_prior {
            let unet = g.unet.as_ref().expect("a prior");
            let raw_t = t2(code.raw.clone(), [1, len], device).require_grad();
            let x0 = g.norm.to_prior((raw_t.clone().tanh() * 2.0).reshape(shape));
            let s = Stream::new(config.seed, 0x6674_7072, outer as u64, 0);
            let t = [((s.uniform_f64(0) * schedule.steps() as f64) as usize).min(schedule.steps() - 1)];
            let n: usize = shape.iter().product();
            let eps = Tensor::<4>::from_data(
                TensorData::new((0..n).map(|i| s.normal(1 + i as u64)).collect::<Vec<f32>>(), shape),
                device,
            );
            let xt = q_sample(&schedule, x0.clone(), eps.clone(), &t);
            let v = v_target(&schedule, x0, eps, &t);
            let loss = diffusion.loss(&schedule, unet.forward(xt, &t), v, &t);
            let grads = loss.backward();
            Some(to_vec(raw_t.grad(&grads).expect("the code is differentiated")))
        } else {
            None
        };
        for _ in 0..ft.inner {
            let rays = cond.rays(
                config.rays,
                config.samples,
                bound,
                background,
                config.seed,
                1 << 32 | step,
            );
            let raw_t = t2(code.raw.clone(), [1, len], device).require_grad();
            let planes = raw_t.clone().tanh() * 2.0;
            let l = render_loss(&g.decoder, planes.clone(), &rays, device);
            let loss = l * render_weight as f32 + planes.powi_scalar(2).mean() * code_l2;
            let grads = loss.backward();
            let mut grad: Vec<f32> = to_vec(raw_t.grad(&grads).expect("the code is differentiated"));
            if let Some(p) = &prior {
                for (a, b) in grad.iter_mut().zip(p) {
                    *a += b;
                }
            }
            code.adam(&grad, ft.lr * ft.decay.powi(step as i32));
            step += 1;
        }
    }
    mse[1] = probe_mse(&code);
    if !code.raw.iter().all(|x| x.is_finite()) {
        return Err(TrainError::Diverged {
            step,
            loss: mse[1] as f32,
            why: "the reconstructed code is not finite".into(),
            checkpoint: None,
        });
    }
    // The folder is written beside its place and renamed into it: a reconstruction is there
    // whole or not at all (a killed one leaves a dot-temporary, which the next one replaces).
    let name = out
        .file_name()
        .ok_or_else(|| input(out, "the output must name a folder"))?
        .to_string_lossy()
        .into_owned();
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(io(&parent))?;
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir(&tmp).map_err(io(&tmp))?;
    let cp = tmp.join("code.code");
    write_atomic(&cp, &Code::from_raw(code.raw.clone()).encode()).map_err(io(&cp))?;
    let dp = tmp.join("decoder.bpk");
    write_atomic(&dp, &g.decoder_file).map_err(io(&dp))?;
    let state = ReconstructionState {
        format: RECONSTRUCTION_FORMAT.into(),
        generator: g.checkpoint.clone(),
        srn: srn.to_path_buf(),
        views: views.to_vec(),
        config: config.clone(),
        triplane: tri,
        bound,
        background,
        nearest,
        mse,
        draw_mse,
        seconds: start.elapsed().as_secs_f64(),
    };
    let sp = tmp.join("reconstruction.json");
    write_atomic(&sp, &serde_json::to_vec_pretty(&state).expect("serialises")).map_err(io(&sp))?;
    replace_dir(&tmp, out)?;
    Ok(state)
}

/// Puts the complete folder `tmp` at `out`, replacing what was there (moved aside first, then
/// removed, so that `out` is always either the old folder or the new one).
fn replace_dir(tmp: &Path, out: &Path) -> Result<(), TrainError> {
    if out.exists() && !out.join("reconstruction.json").is_file() {
        let _ = std::fs::remove_dir_all(tmp);
        return Err(input(out, "exists and is not a reconstruction folder: not replaced"));
    }
    let old = tmp.with_extension("old");
    let _ = std::fs::remove_dir_all(&old);
    match crate::dataset::files::swap_folder(tmp, out, &old) {
        // The new reconstruction is in place; only the old one's removal failed.
        Err((p, _)) if p == old => Ok(()),
        Err((p, e)) => {
            let _ = std::fs::remove_dir_all(tmp);
            Err(io(&p)(e))
        }
        Ok(()) => Ok(()),
    }
}

fn t2(v: Vec<f32>, shape: [usize; 2], device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// A reconstruction folder loaded for rendering: its decoder and planes, on the inference
/// device.
pub struct Reconstruction {
    pub state: ReconstructionState,
    pub decoder: TriplaneDecoder,
    pub planes: Tensor<2>,
    pub device: Device,
}

impl Reconstruction {
    pub fn load(dir: &Path, device: DeviceChoice) -> Result<Reconstruction, TrainError> {
        let sp = dir.join("reconstruction.json");
        let text = crate::fsio::read_text(&sp, crate::fsio::MAX_JSON_BYTES).map_err(io(&sp))?;
        let state: ReconstructionState = serde_json::from_str(&text).map_err(|source| TrainError::State {
            path: sp.clone(),
            source,
        })?;
        if state.format != RECONSTRUCTION_FORMAT {
            return Err(input(
                &sp,
                format!("format {} is not {RECONSTRUCTION_FORMAT}", state.format),
            ));
        }
        super::run::check_bound(state.bound, &sp)?;
        let device = device.inference();
        let decoder =
            TriplaneDecoder::new(state.triplane, 0, &device).load_record(load_record(&dir.join("decoder.bpk"))?);
        let len = state.triplane.scene_len();
        let cp = dir.join("code.code");
        let bytes = crate::fsio::read_regular(&cp, (16 + 12 * len + 64) as u64).map_err(io(&cp))?;
        let code = Code::decode(&bytes, len, &cp)?;
        Ok(Reconstruction {
            planes: t2(code.planes(), [1, len], &device),
            state,
            decoder,
            device,
        })
    }

    /// The field this reconstruction renders.
    pub fn field(&self) -> TriplaneField<'_> {
        TriplaneField {
            decoder: &self.decoder,
            planes: self.planes.clone(),
            bound: self.state.bound,
            lookup: LookupImpl::Fused,
        }
    }
}

/// The grid a generator's fields render in (`eval --srn`, `render`, `sample`): every cell of
/// the cube, since the generator's training samples whole chords, at 32³.
pub fn whole_cube(bound: f32) -> OccupancyGrid {
    OccupancyGrid::everywhere(32, bound)
}

/// The score of a reconstruction on SRN views.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SrnScore {
    pub psnr: f64,
    /// scikit-image defaults (SSDNeRF's setting).
    pub ssim: f64,
    pub views: usize,
    pub seconds: f64,
}

/// Renders `field` on views `views` of SRN folder `srn` and scores the renders against its
/// images, both 8-bit quantised (SSDNeRF's protocol).
pub fn score_srn_views(
    field: &TriplaneField<'_>,
    background: [f32; 3],
    srn: &Path,
    views: &[usize],
    samples: usize,
) -> Result<SrnScore, TrainError> {
    let start = Instant::now();
    let folder = SrnFolder::open(srn).map_err(srn_error)?;
    let k = folder.intrinsics;
    let grid = whole_cube(field.bound);
    let sampling = UniformSampling {
        n_samples: samples,
        bound: field.bound,
        background,
        chunk_samples: 1 << 18,
    };
    let q = |x: f32| ((x.clamp(0.0, 1.0) * 255.0).round() / 255.0) as f64;
    let (mut p, mut s) = (0.0, 0.0);
    for &v in views {
        if !folder.views.contains(&v) {
            return Err(input(srn, format!("view {v} has no rgb/{v:06}.png")));
        }
        let pose = folder.pose(v).map_err(srn_error)?;
        let gt = folder.image(v).map_err(srn_error)?;
        let (comps, _) = render_view_composites(&TensorField { field }, Some(&grid), &k, &pose, &sampling);
        let (w, h) = (k.width as usize, k.height as usize);
        let pred = Image::new(w, h, 3, comps.iter().flat_map(|c| c.color).map(q).collect());
        let gt = Image::new(w, h, 3, gt.rgb.iter().map(|&x| q(x)).collect());
        p += psnr(&pred, &gt, 1.0);
        s += ssim(&pred, &gt, 1.0, SsimSettings::Uniform7);
    }
    let n = views.len().max(1) as f64;
    Ok(SrnScore {
        psnr: p / n,
        ssim: s / n,
        views: views.len(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The views of an SRN folder but `exclude`, every `every`-th of them (1: all).
pub fn other_views(srn: &Path, exclude: &[usize], every: usize) -> Result<Vec<usize>, TrainError> {
    let folder = SrnFolder::open(srn).map_err(srn_error)?;
    Ok(folder
        .views
        .into_iter()
        .filter(|v| !exclude.contains(v))
        .step_by(every.max(1))
        .collect())
}
