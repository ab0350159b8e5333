//! Unconditional samples of a trained generator (`sample`): codes drawn by DDIM (η = 0, 50
//! steps, SSDNeRF's unconditional setting) from seeded noise with the U-Net's moving average,
//! rendered as turntables, and each one's nearest training car by silhouette IoU on the same
//! views, so that a sample that copies a training code shows (IoU near 1 and the same colours).

use std::path::Path;
use std::time::Instant;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use glam::DVec3;
use serde::{Deserialize, Serialize};

use super::diffusion::{ddim_step, ddim_timesteps, x0_from_v, CodeNorm, Schedule};
use super::reconstruct::Generator;
use crate::camera::Intrinsics;
use crate::dataset::files::{png16, write_atomic};
use crate::field::triplane_field::{LookupImpl, TriplaneField};
use crate::field::{to_vec, TensorField};
use crate::geom::Pose;
use crate::render::{render_view_composites, UniformSampling};
use crate::rng::Stream;
use crate::train::fit::{input, io, TrainError};

/// One sample's record.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SampleRecord {
    pub index: usize,
    pub seed: u64,
    /// The training car whose silhouettes overlap this sample's most (at 32² on the turntable's
    /// cameras), and by how much.
    pub nearest: String,
    pub nearest_iou: f64,
    /// The fraction of the silhouettes' pixels that this sample and that car cover: an IoU
    /// near 1 between two renders that fill the frame says nothing about copying.
    pub coverage: f64,
    pub nearest_coverage: f64,
    /// The frames, `sample_II/frame_FF.png`.
    pub frames: usize,
}

/// How samples are drawn and shown.
#[derive(Clone, Debug)]
pub struct SampleConfig {
    pub n: usize,
    pub seed: u64,
    pub ddim_steps: usize,
    /// Turntable frames at `radius`, `elevation_deg` above the ground plane.
    pub frames: usize,
    pub radius: f64,
    pub elevation_deg: f64,
    pub size: u32,
    pub samples: usize,
}

impl Default for SampleConfig {
    fn default() -> SampleConfig {
        SampleConfig {
            n: 8,
            seed: 0,
            ddim_steps: 50,
            frames: 8,
            radius: 2.6,
            elevation_deg: 20.0,
            size: 128,
            samples: 64,
        }
    }
}

/// The turntable's cameras (Y up), looking at the origin.
pub fn turntable(frames: usize, radius: f64, elevation_deg: f64) -> Vec<Pose> {
    let el = elevation_deg.to_radians();
    (0..frames)
        .map(|i| {
            let az = std::f64::consts::TAU * i as f64 / frames as f64;
            let eye = DVec3::new(el.cos() * az.sin(), el.sin(), el.cos() * az.cos()) * radius;
            Pose::look_at(eye, DVec3::ZERO, DVec3::Y)
        })
        .collect()
}

/// Draws `config.n` samples into `out` (`sample_II/frame_FF.png`, all of them in one
/// `turntables.png`, `samples.json`).
pub fn sample(g: &Generator, config: &SampleConfig, out: &Path) -> Result<Vec<SampleRecord>, TrainError> {
    let unet = g.unet.as_ref().ok_or_else(|| {
        input(
            &g.checkpoint,
            "the generator was trained without a prior: nothing to sample from",
        )
    })?;
    if config.n == 0 || config.frames == 0 || config.size == 0 || config.samples == 0 {
        return Err(input(
            out,
            "samples, frames, an image size and samples per ray must be positive",
        ));
    }
    if !(1..=1000).contains(&config.ddim_steps) {
        return Err(input(out, format!("{} DDIM steps: 1 to 1000", config.ddim_steps)));
    }
    let start = Instant::now();
    let tri = g.state.manifest.model.triplane;
    let (bound, background) = (g.state.bound, g.state.background);
    let infer = g.infer.clone();
    let decoder = g.decoder.valid();
    let unet = unet.valid();
    let shape = [1, tri.n_features(), tri.resolution, tri.resolution];
    let len = tri.scene_len();
    let norm = &g.norm;
    let schedule = Schedule::ssdnerf();
    let ts = ddim_timesteps(schedule.steps(), config.ddim_steps);
    let k = Intrinsics::from_fov(config.size, config.size, 2.0 * (64.0f64 / 131.25).atan().to_degrees());
    let poses = turntable(config.frames, config.radius, config.elevation_deg);
    let grid = super::reconstruct::whole_cube(bound);
    let sampling = UniformSampling {
        n_samples: config.samples,
        bound,
        background,
        chunk_samples: 1 << 18,
    };
    // Silhouettes for the nearest training car at 32², enough for the IoU and 16× cheaper
    // than the frames (every training code is rendered on every frame's camera).
    let k_sil = Intrinsics::from_fov(32, 32, 2.0 * (64.0f64 / 131.25).atan().to_degrees());
    let render_at = |planes: &[f32], pose: &Pose, k: &Intrinsics| {
        let field = TriplaneField {
            decoder: &decoder,
            planes: Tensor::from_data(TensorData::new(planes.to_vec(), [1, len]), &infer),
            bound,
            lookup: LookupImpl::Fused,
        };
        render_view_composites(&TensorField { field: &field }, Some(&grid), k, pose, &sampling).0
    };
    let render = |planes: &[f32], pose: &Pose| render_at(planes, pose, &k);
    let silhouette = |planes: &[f32]| -> Vec<bool> {
        poses
            .iter()
            .flat_map(|p| render_at(planes, p, &k_sil))
            .map(|c| c.opacity > 0.5)
            .collect()
    };
    // The training cars' silhouettes on the same views, once.
    let mut train_sil: Vec<Vec<bool>> = Vec::new();
    for i in 0..g.codes.len() {
        let planes = g.codes.get(i)?.planes();
        train_sil.push(silhouette(&planes));
    }
    std::fs::create_dir_all(out).map_err(io(out))?;
    let mut records = Vec::new();
    let mut sheets: Vec<Vec<Vec<f32>>> = Vec::new();
    for s in 0..config.n {
        let seed = config.seed.wrapping_add(s as u64);
        let planes = ddim_draw(&unet, norm, &ts, seed, shape, &infer);
        let dir = out.join(format!("sample_{s:02}"));
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        let sil = silhouette(&planes);
        let mut row = Vec::new();
        for (f, pose) in poses.iter().enumerate() {
            let comps = render(&planes, pose);
            let rgb: Vec<f32> = comps.iter().flat_map(|c| c.color).collect();
            let p = dir.join(format!("frame_{f:02}.png"));
            let bytes = png16(k.width, k.height, &rgb).map_err(|e| input(&p, format!("cannot encode: {e}")))?;
            write_atomic(&p, &bytes).map_err(io(&p))?;
            row.push(rgb);
        }
        sheets.push(row);
        let (mut best, mut best_i) = (-1.0f64, 0usize);
        for (i, t) in train_sil.iter().enumerate() {
            let inter = sil.iter().zip(t).filter(|(a, b)| **a && **b).count();
            let union = sil.iter().zip(t).filter(|(a, b)| **a || **b).count();
            let iou = inter as f64 / union.max(1) as f64;
            if iou > best {
                (best, best_i) = (iou, i);
            }
        }
        let covered = |m: &[bool]| m.iter().filter(|&&x| x).count() as f64 / m.len().max(1) as f64;
        records.push(SampleRecord {
            index: s,
            seed,
            nearest: g.state.scenes[best_i].clone(),
            nearest_iou: best,
            coverage: covered(&sil),
            nearest_coverage: covered(&train_sil[best_i]),
            frames: config.frames,
        });
    }
    // One sheet of every sample's frames: a row per sample, 8-bit.
    let (w, h) = (k.width as usize, k.height as usize);
    let (cols, rows) = (config.frames, config.n);
    let mut sheet = vec![0u8; 3 * cols * w * rows * h];
    for (s, row) in sheets.iter().enumerate() {
        for (f, rgb) in row.iter().enumerate() {
            for y in 0..h {
                for x in 0..w {
                    let o = 3 * ((s * h + y) * cols * w + f * w + x);
                    for c in 0..3 {
                        sheet[o + c] = (rgb[3 * (y * w + x) + c].clamp(0.0, 1.0) * 255.0).round() as u8;
                    }
                }
            }
        }
    }
    let tp = out.join("turntables.png");
    let img = image::RgbImage::from_raw((cols * w) as u32, (rows * h) as u32, sheet).expect("sized");
    let mut png = std::io::Cursor::new(Vec::new());
    img.write_to(&mut png, image::ImageFormat::Png)
        .map_err(|e| input(&tp, format!("cannot encode: {e}")))?;
    write_atomic(&tp, &png.into_inner()).map_err(io(&tp))?;
    let summary = serde_json::json!({
        "generator": g.checkpoint,
        "ddim_steps": config.ddim_steps,
        "size": config.size,
        "seconds": start.elapsed().as_secs_f64(),
        "samples": records,
    });
    let sp = out.join("samples.json");
    write_atomic(&sp, &serde_json::to_vec_pretty(&summary).expect("serialises")).map_err(io(&sp))?;
    Ok(records)
}

/// How well a prior denoises its own training codes at one timestep.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DenoiseRow {
    pub t: usize,
    /// mean((x̂₀ − x₀)²) of the U-Net's average, over the training codes and seeded noise.
    pub unet_mse: f64,
    /// The same with x̂₀ = the mean training code, whatever x_t is: what a prior that learned
    /// nothing but the mean would score (at t = 999, where x_t says almost nothing about x₀,
    /// no prior can do much better).
    pub mean_mse: f64,
    /// unet_mse / mean_mse: above 1, the prior is worse than the mean code.
    pub ratio: f64,
}

/// The timesteps [`prior_check`] denoises at.
pub const CHECK_TIMESTEPS: [usize; 6] = [50, 200, 400, 600, 800, 999];

/// What `prior-check` reports.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PriorCheck {
    pub denoising: Vec<DenoiseRow>,
    pub draws: DrawCheck,
}

/// Whether a generator's prior has learned its training codes, without rendering: at each of
/// [`CHECK_TIMESTEPS`], every training code is noised (seeded by `seed`, the code and t) and
/// denoised in one step by the U-Net's average, and x̂₀'s error is set against the mean code's;
/// then `draws` codes drawn by DDIM (η = 0, `ddim_steps`, x̂₀ clamped to ±2, seeds `seed`…)
/// are set against the training codes.
pub fn prior_check(g: &Generator, seed: u64, draws: usize, ddim_steps: usize) -> Result<PriorCheck, TrainError> {
    if !(1..=1000).contains(&ddim_steps) {
        return Err(input(&g.checkpoint, format!("{ddim_steps} DDIM steps: 1 to 1000")));
    }
    let unet = g
        .unet
        .as_ref()
        .ok_or_else(|| {
            input(
                &g.checkpoint,
                "the generator was trained without a prior: nothing to check",
            )
        })?
        .valid();
    let codes: Vec<Vec<f32>> = (0..g.codes.len())
        .map(|i| Ok(g.codes.get(i)?.planes()))
        .collect::<Result<_, TrainError>>()?;
    let mean = g.codes.mean_planes();
    Ok(PriorCheck {
        denoising: denoising(g, &unet, &codes, &mean, seed),
        draws: draw_check(g, &unet, &codes, &mean, draws, ddim_steps, seed),
    })
}

fn denoising(g: &Generator, unet: &super::unet::Unet, codes: &[Vec<f32>], mean: &[f32], seed: u64) -> Vec<DenoiseRow> {
    let infer = g.infer.clone();
    let tri = g.state.manifest.model.triplane;
    let len = tri.scene_len();
    let n = codes.len();
    let norm = &g.norm;
    let schedule = Schedule::ssdnerf();
    let batch = 8;
    let mut rows = Vec::new();
    for &t in &CHECK_TIMESTEPS {
        let (mut unet_se, mut mean_se) = (0.0f64, 0.0f64);
        for (b, chunk) in codes.chunks(batch).enumerate() {
            let m = chunk.len();
            let x0: Vec<f32> = chunk.concat();
            let noise = Stream::new(seed, 0x6368_6563_6b, t as u64, b as u64);
            let eps: Vec<f32> = (0..m * len).map(|i| noise.normal(i as u64)).collect();
            let shape = [m, tri.n_features(), tri.resolution, tri.resolution];
            let x0_t = norm.to_prior(Tensor::<4>::from_data(TensorData::new(x0.clone(), shape), &infer));
            let eps_t = Tensor::<4>::from_data(TensorData::new(eps, shape), &infer);
            let ts = vec![t; m];
            let xt = super::diffusion::q_sample(&schedule, x0_t, eps_t, &ts);
            let x0_hat = x0_from_v(&schedule, xt.clone(), unet.forward(xt, &ts), &ts);
            let pred: Vec<f32> = to_vec(norm.planes_of(x0_hat, 2.0));
            for (i, (&p, &x)) in pred.iter().zip(&x0).enumerate() {
                unet_se += ((p - x) as f64).powi(2);
                mean_se += ((mean[i % len] - x) as f64).powi(2);
            }
        }
        let count = (n * len) as f64;
        let (unet_mse, mean_mse) = (unet_se / count, mean_se / count);
        rows.push(DenoiseRow {
            t,
            unet_mse,
            mean_mse,
            ratio: unet_mse / mean_mse.max(f64::MIN_POSITIVE),
        });
    }
    rows
}

/// Codes drawn by DDIM from seeded noise, set against the training codes: their root mean
/// square (the training codes': `train_rms`) and the mean squared distance to the nearest
/// training code (the training codes' own spread about their mean: `train_spread`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DrawCheck {
    pub ddim_steps: usize,
    pub train_rms: f64,
    pub train_spread: f64,
    /// Per draw: its root mean square and its distance to the nearest training code.
    pub rms: Vec<f64>,
    pub nearest_mse: Vec<f64>,
}

fn draw_check(
    g: &Generator,
    unet: &super::unet::Unet,
    codes: &[Vec<f32>],
    mean: &[f32],
    n: usize,
    ddim_steps: usize,
    seed: u64,
) -> DrawCheck {
    let tri = g.state.manifest.model.triplane;
    let len = tri.scene_len();
    let mse = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>() / len as f64;
    let rms = |a: &[f32]| (a.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / len as f64).sqrt();
    let norm = &g.norm;
    let schedule = Schedule::ssdnerf();
    let ts = ddim_timesteps(schedule.steps(), ddim_steps);
    let shape = [1, tri.n_features(), tri.resolution, tri.resolution];
    let (mut out_rms, mut nearest) = (Vec::new(), Vec::new());
    for s in 0..n {
        let planes = ddim_draw(unet, norm, &ts, seed.wrapping_add(s as u64), shape, &g.infer);
        out_rms.push(rms(&planes));
        nearest.push(codes.iter().map(|c| mse(&planes, c)).fold(f64::INFINITY, f64::min));
    }
    DrawCheck {
        ddim_steps,
        train_rms: (codes.iter().map(|c| rms(c).powi(2)).sum::<f64>() / codes.len().max(1) as f64).sqrt(),
        train_spread: codes.iter().map(|c| mse(c, mean)).sum::<f64>() / codes.len().max(1) as f64,
        rms: out_rms,
        nearest_mse: nearest,
    }
}

/// One unconditional DDIM draw (η = 0, at timesteps `ts`) from the noise of `seed`: the
/// planes, flat. x̂₀ is clamped where its planes leave ±2, as SSDNeRF clamps it.
fn ddim_draw(
    unet: &super::unet::Unet,
    norm: &CodeNorm,
    ts: &[usize],
    seed: u64,
    shape: [usize; 4],
    device: &Device,
) -> Vec<f32> {
    let schedule = Schedule::ssdnerf();
    let noise = Stream::new(seed, 0x7361_6d70, 0, 0);
    let n: usize = shape.iter().product();
    let mut xt = Tensor::<4>::from_data(
        TensorData::new((0..n).map(|i| noise.normal(i as u64)).collect::<Vec<f32>>(), shape),
        device,
    );
    for (j, &t) in ts.iter().enumerate() {
        let x0 = norm.clamp(
            x0_from_v(&schedule, xt.clone(), unet.forward(xt.clone(), &[t]), &[t]),
            2.0,
        );
        xt = ddim_step(&schedule, xt, x0, t, ts.get(j + 1).copied()).detach();
    }
    to_vec(norm.planes_of(xt, 2.0))
}
