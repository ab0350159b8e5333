//! Unconditional samples of a trained generator (`sample`): codes drawn by DDIM (η = 0, 50
//! steps, SSDNeRF's unconditional setting) from seeded noise with the U-Net's moving average,
//! rendered as turntables, and each one's nearest training car by silhouette IoU on the same
//! views, so that a sample that copies a training code shows (IoU near 1 and the same colours).

use std::path::Path;
use std::time::Instant;

use burn::module::Module;
use burn::tensor::{Tensor, TensorData};
use glam::DVec3;
use serde::{Deserialize, Serialize};

use super::diffusion::{ddim_step, ddim_timesteps, x0_from_v, Schedule};
use super::reconstruct::Generator;
use crate::camera::Intrinsics;
use crate::dataset::files::{png16, write_atomic};
use crate::field::triplane_field::{LookupImpl, TriplaneField};
use crate::field::{to_vec, DeviceChoice, TensorField};
use crate::geom::Pose;
use crate::render::{render_view_composites, OccupancyGrid, UniformSampling};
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
    let infer = DeviceChoice::Cpu.inference();
    let decoder = g.decoder.valid();
    let unet = unet.valid();
    let shape = [1, tri.n_features(), tri.resolution, tri.resolution];
    let len = tri.scene_len();
    let schedule = Schedule::ssdnerf();
    let ts = ddim_timesteps(schedule.steps(), config.ddim_steps);
    let k = Intrinsics::from_fov(config.size, config.size, 2.0 * (64.0f64 / 131.25).atan().to_degrees());
    let poses = turntable(config.frames, config.radius, config.elevation_deg);
    let r = 32;
    let grid = OccupancyGrid::from_cells(r, bound, vec![true; r * r * r]).expect("sized");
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
        let noise = Stream::new(seed, 0x7361_6d70, 0, 0);
        let n: usize = shape.iter().product();
        let mut xt = Tensor::<4>::from_data(
            TensorData::new((0..n).map(|i| noise.normal(i as u64)).collect::<Vec<f32>>(), shape),
            &infer,
        );
        for (j, &t) in ts.iter().enumerate() {
            let x0 = x0_from_v(&schedule, xt.clone(), unet.forward(xt.clone(), &[t]), &[t]).clamp(-2.0, 2.0);
            xt = ddim_step(&schedule, xt, x0, t, ts.get(j + 1).copied()).detach();
        }
        let planes: Vec<f32> = to_vec(xt.clamp(-2.0, 2.0));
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
