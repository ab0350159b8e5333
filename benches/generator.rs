//! What one iteration of the car generator costs on this CPU, part by part, before anything is
//! sized (issue 24, docs/generator.md): the 2-core plan's U-Net (forward alone, and a training
//! step on 16 and on 4 codes: forward, v-loss, backward, Adam; through the convolution kernel of
//! `generator::conv` and through burn's `Conv2d`, its twin), cars.json's smaller one on 4 codes
//! (the plan at base 16), their rate against this CPU's matmul rate
//! on a convolution's shapes, one rendering pass (16 scenes' triplanes through the decoder,
//! forward and backward, with the fused field kernel and with its plain burn twin), and one
//! guided DDIM step (the U-Net and a 2^14-ray rendering loss differentiated back to x_t).
//! Medians of a few repetitions after a warm-up. The U-Net's multiply-adds come from `benches/generator_sizing.py`.
//! Run with `make bench-generator`; the numbers go to BENCHMARKS.md.

use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use mesh2nerf::field::triplane::Triplane;
use mesh2nerf::field::triplane_field::{LookupImpl, TriplaneDecoder};
use mesh2nerf::generator::conv::ConvImpl;
use mesh2nerf::generator::diffusion::{q_sample, v_target, x0_from_v, DiffusionLoss, Schedule};
use mesh2nerf::generator::unet::{Unet, UnetConfig};
use mesh2nerf::rng::Stream;

mod common;
use common::median;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const CODES: usize = 16;
const SAMPLES_PER_RAY: usize = 64;

fn random(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
    let s = Stream::new(seed, 9, 9, 9);
    (0..n).map(|i| lo + (hi - lo) * s.uniform(i as u64)).collect()
}

fn normal(n: usize, seed: u64) -> Vec<f32> {
    let s = Stream::new(seed, 8, 8, 8);
    (0..n).map(|i| s.normal(i as u64)).collect()
}

/// burn-flex's matmul rate on a 3×3 convolution's im2col shapes at the plan's widths
/// ([16·32², 9·64] × [9·64, 64]), FLOP/s.
fn matmul_rate() -> f64 {
    let device = Device::flex();
    let (m, k, n) = (CODES * 32 * 32, 9 * 64, 64);
    let a = Tensor::<2>::from_data(TensorData::new(random(m * k, 1, -1.0, 1.0), [m, k]), &device);
    let b = Tensor::<2>::from_data(TensorData::new(random(k * n, 2, -1.0, 1.0), [k, n]), &device);
    let t = median(5, || {
        let c = a.clone().matmul(b.clone());
        let _ = c.slice([0..1, 0..1]).into_scalar::<f32>();
    });
    2.0 * (m * k * n) as f64 / t
}

/// Each U-Net's multiply-adds per forward pass and sample, by generator_sizing.py's row name
/// (the script run once; empty where it cannot run).
fn unet_macs() -> std::collections::HashMap<String, f64> {
    let rows = || -> Option<std::collections::HashMap<String, f64>> {
        let out = std::process::Command::new("python3")
            .args(["benches/generator_sizing.py", "--json"])
            .output()
            .ok()?;
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).ok()?;
        Some(
            v["unets"]
                .as_array()?
                .iter()
                .filter_map(|u| {
                    Some((
                        u["unet"].as_str()?.to_string(),
                        u["gmac_forward_per_sample"].as_f64()? * 1e9,
                    ))
                })
                .collect(),
        )
    };
    rows().unwrap_or_default()
}

fn codes(c: &UnetConfig, device: &Device, seed: u64, n_codes: usize) -> Tensor<4> {
    let shape = [n_codes, c.in_channels, c.side, c.side];
    let n = shape.iter().product();
    Tensor::from_data(TensorData::new(random(n, seed, -1.0, 1.0), shape), device)
}

/// (forward alone, training step) seconds of the U-Net `config` on `n_codes` codes, with the
/// convolutions `how` says.
fn unet_seconds(config: &UnetConfig, n_codes: usize, how: ConvImpl) -> (f64, f64) {
    let schedule = Schedule::ssdnerf();
    let infer = Device::flex();
    let unet = Unet::new(config.clone(), 0, &infer);
    let x = codes(config, &infer, 3, n_codes);
    let t: Vec<usize> = (0..n_codes).map(|i| 37 + 61 * i).collect();
    let reps = if n_codes < CODES { 7 } else { 3 };
    let forward = median(reps, || {
        let v = unet.forward_traced(x.clone(), &t, how, &mut |_, _| {});
        let _ = v.slice([0..1, 0..1, 0..1, 0..1]).into_scalar::<f32>();
    });
    let device = Device::flex().autodiff();
    let mut unet = Unet::new(config.clone(), 0, &device);
    let mut optim = AdamConfig::new().with_epsilon(1e-8).init();
    let x0 = codes(config, &device, 4, n_codes);
    let shape = x0.dims();
    let eps = Tensor::<4>::from_data(TensorData::new(normal(shape.iter().product(), 5), shape), &device);
    let loss_fn = DiffusionLoss::default();
    let step = median(reps, || {
        let xt = q_sample(&schedule, x0.clone(), eps.clone(), &t);
        let v = v_target(&schedule, x0.clone(), eps.clone(), &t);
        let loss = loss_fn.loss(&schedule, unet.forward_traced(xt, &t, how, &mut |_, _| {}), v, &t);
        let grads = GradientsParams::from_grads(loss.backward(), &unet);
        unet = optim.step(1e-4, unet.clone(), grads);
        let _ = unet
            .conv_out
            .weight
            .val()
            .slice([0..1, 0..1, 0..1, 0..1])
            .into_scalar::<f32>();
    });
    (forward, step)
}

/// Sample points drawn uniformly in the cube (not along rays: the kernel's cost does not depend on
/// where they lie) and random unit view directions' SH.
fn points_and_sh(n: usize, device: &Device) -> (Tensor<2>, Tensor<2>) {
    let pts = Tensor::<2>::from_data(TensorData::new(random(3 * n, 6, -1.0, 1.0), [n, 3]), device);
    let dirs: Vec<[f32; 3]> = random(3 * n, 7, -1.0, 1.0)
        .chunks_exact(3)
        .map(|d| {
            let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-3);
            [d[0] / l, d[1] / l, d[2] / l]
        })
        .collect();
    (pts, mesh2nerf::field::sh_tensor(&dirs, device))
}

/// Seconds of one rendering pass over 16 scenes × `rays` rays × 64 samples: lookup, decoder,
/// a colour and density loss, backward into the planes and the decoder.
fn render_seconds(rays: usize, how: LookupImpl) -> f64 {
    let device = Device::flex().autodiff();
    let tri = Triplane {
        channels: 6,
        resolution: 32,
    };
    let decoder = TriplaneDecoder::new(tri, 0, &device);
    let planes = Tensor::<2>::from_data(
        TensorData::new(random(CODES * tri.scene_len(), 8, -1.0, 1.0), [CODES, tri.scene_len()]),
        &device,
    )
    .require_grad();
    let n = CODES * rays * SAMPLES_PER_RAY;
    let (pts, sh) = points_and_sh(n, &device);
    median(3, || {
        let out = decoder.decode(pts.clone(), sh.clone(), planes.clone(), how);
        let loss = out.rgb.mean() + out.sigma.mean();
        let grads = loss.backward();
        let g = planes.grad(&grads).expect("planes are differentiated");
        let _ = g.slice([0..1, 0..1]).into_scalar::<f32>();
    })
}

/// Seconds of one guided DDIM step for one code: the U-Net with x_t differentiated, x̂₀ as the
/// triplane, a rendering loss over 2^14 rays × 64 samples, the gradient back to x_t.
fn guided_seconds() -> f64 {
    let schedule = Schedule::ssdnerf();
    let device = Device::flex().autodiff();
    let c = UnetConfig::plan();
    let unet = Unet::new(c.clone(), 0, &device);
    let tri = Triplane {
        channels: 6,
        resolution: 32,
    };
    let decoder = TriplaneDecoder::new(tri, 0, &device);
    let shape = [1, c.in_channels, c.side, c.side];
    let xt = Tensor::<4>::from_data(TensorData::new(normal(shape.iter().product(), 9), shape), &device);
    let n = (1 << 14) * SAMPLES_PER_RAY;
    let (pts, sh) = points_and_sh(n, &device);
    median(3, || {
        let xt = xt.clone().require_grad();
        let x0 = x0_from_v(&schedule, xt.clone(), unet.forward(xt.clone(), &[500]), &[500]).clamp(-2.0, 2.0);
        let out = decoder.decode(
            pts.clone(),
            sh.clone(),
            x0.reshape([1, tri.scene_len()]),
            LookupImpl::Fused,
        );
        let loss = out.rgb.mean() + out.sigma.mean();
        let g = xt.grad(&loss.backward()).expect("x_t is differentiated");
        let _ = g.slice([0..1, 0..1, 0..1, 0..1]).into_scalar::<f32>();
    })
}

fn main() {
    let rate = matmul_rate();
    let macs = unet_macs();
    println!(
        "flex matmul on a 3x3 conv's im2col shapes [16384, 576] x [576, 64]: {:.1} GFLOP/s",
        rate / 1e9
    );
    println!("| part | seconds | rate | share of the matmul rate |");
    println!("|---|---:|---:|---:|");
    let share = |flops: f64, secs: f64| {
        format!(
            "{:.1} GFLOP/s | {:.0}%",
            flops / secs / 1e9,
            100.0 * flops / secs / rate
        )
    };
    // The plan's U-Net on 16 codes (SSDNeRF's batch) and 4 (cars.json's), then cars.json's
    // U-Net on 4, each through the conv kernel and through burn's Conv2d, alternated so the
    // machine's drift touches both.
    let runs = [
        ("2-core plan", UnetConfig::plan(), CODES),
        ("2-core plan", UnetConfig::plan(), 4),
        ("cars.json (the plan at base 16)", UnetConfig::cars(), 4),
    ];
    for (name, config, n_codes) in runs {
        let (forward, step) = unet_seconds(&config, n_codes, ConvImpl::Fused);
        let (forward_plain, step_plain) = unet_seconds(&config, n_codes, ConvImpl::Plain);
        let rows = [
            ("forward", forward, forward_plain, 1.0),
            // The backward pass costs about twice the forward's multiply-adds.
            ("training step (forward, v-loss, backward, Adam)", step, step_plain, 3.0),
        ];
        for (what, fused, plain, factor) in rows {
            let rate = match macs.get(name) {
                Some(m) => share(factor * 2.0 * m * n_codes as f64, fused),
                None => "(generator_sizing.py not run) |".into(),
            };
            let base = config.base;
            println!("| U-Net base {base} {what}, {n_codes} codes, conv kernel | {fused:.3} | {rate} |");
            println!(
                "| the same, burn's Conv2d | {plain:.3} | {:.2}x the kernel's time | |",
                plain / fused
            );
        }
    }
    for rays in [256, 1024] {
        let n = (CODES * rays * SAMPLES_PER_RAY) as f64;
        let fused = render_seconds(rays, LookupImpl::Fused);
        let plain = render_seconds(rays, LookupImpl::Plain);
        println!(
            "| rendering pass, 16 scenes x {rays} rays x 64 samples, fused field kernel | {fused:.3} | {:.2} M samples/s | |",
            n / fused / 1e6
        );
        println!(
            "| the same, plain twin (burn ops) | {plain:.3} | {:.2} M samples/s ({:.2}x the fused time) | |",
            n / plain / 1e6,
            plain / fused
        );
    }
    let guided = guided_seconds();
    println!(
        "| guided DDIM step, 1 code, 2^14 rays x 64 samples | {guided:.3} | 75 steps: {:.0} s | |",
        75.0 * guided
    );
}
