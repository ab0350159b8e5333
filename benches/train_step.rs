//! Training throughput of the NGP model: one optimiser step (hash-grid encoding + both MLPs,
//! forward + backward + Adam) on a batch of random samples, with the fused hash-grid kernel and
//! with its plain burn-tensor twin, side by side in one run; and how close the fused step comes
//! to this CPU's limits (matrix-multiply rate and memory bandwidth, both measured here).
//! Run with `make bench-train`; the numbers go to BENCHMARKS.md.

use std::time::Instant;

use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use mesh2nerf::field::hashgrid::HashGrid;
use mesh2nerf::field::ngp::{EncodingImpl, Ngp, NgpConfig, SH_COEFFS};
use mesh2nerf::rng::Stream;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn random(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
    let s = Stream::new(seed, 9, 9, 9);
    (0..n).map(|i| lo + (hi - lo) * s.uniform(i as u64)).collect()
}

/// Median seconds of `reps` train steps (after one warm-up) with the given encoding.
fn step_seconds(config: &NgpConfig, n: usize, reps: usize) -> f64 {
    let device = Device::flex().autodiff();
    let mut model = Ngp::new(config.clone(), 1, &device);
    let mut optim = AdamConfig::new().with_beta_2(0.99).with_epsilon(1e-15).init();
    let pts = Tensor::<2>::from_data(TensorData::new(random(3 * n, 1, -1.0, 1.0), [n, 3]), &device);
    let sh = Tensor::<2>::from_data(
        TensorData::new(random(SH_COEFFS * n, 2, -0.5, 0.5), [n, SH_COEFFS]),
        &device,
    );
    let target = Tensor::<2>::from_data(TensorData::new(random(3 * n, 3, 0.0, 1.0), [n, 3]), &device);
    let mut times = Vec::new();
    for r in 0..=reps {
        let t = Instant::now();
        let out = model.forward(pts.clone(), sh.clone());
        let loss = (out.rgb - target.clone()).powi_scalar(2).mean() + out.sigma.mean() * 1e-3;
        let _ = loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(1e-3, model, grads);
        // Force the update to complete before the clock stops.
        let _ = model.table.val().slice([0..1, 0..1]).into_scalar::<f32>();
        if r > 0 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

/// Matrix-multiply rate of burn-flex on the MLP's shapes ([n, 64] × [64, 64]), FLOP/s.
fn matmul_rate(n: usize) -> f64 {
    let device = Device::flex();
    let a = Tensor::<2>::from_data(TensorData::new(random(64 * n, 4, -1.0, 1.0), [n, 64]), &device);
    let b = Tensor::<2>::from_data(TensorData::new(random(64 * 64, 5, -1.0, 1.0), [64, 64]), &device);
    let mut best = f64::INFINITY;
    for _ in 0..7 {
        let t = Instant::now();
        let c = a.clone().matmul(b.clone());
        let _ = c.slice([0..1, 0..1]).into_scalar::<f32>();
        best = best.min(t.elapsed().as_secs_f64());
    }
    2.0 * n as f64 * 64.0 * 64.0 / best
}

/// Memory bandwidth: the best of a few passes summing a 512 MB buffer on all threads, bytes/s.
fn bandwidth() -> f64 {
    use rayon::prelude::*;
    let v = vec![1.0f32; 128 << 20];
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        // Sixteen independent lanes per chunk, so the sum vectorises and memory is the limit.
        let s: f32 = v
            .par_chunks(1 << 16)
            .map(|c| {
                let mut acc = [0.0f32; 16];
                for b in c.chunks_exact(16) {
                    for k in 0..16 {
                        acc[k] += b[k];
                    }
                }
                acc.iter().sum::<f32>()
            })
            .sum();
        std::hint::black_box(s);
        best = best.min(t.elapsed().as_secs_f64());
    }
    (v.len() * 4) as f64 / best
}

fn main() {
    let n: usize = std::env::var("BENCH_SAMPLES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(65_536);
    let reps = 5;
    let flops_rate = matmul_rate(n);
    let bw = bandwidth();
    println!(
        "batch {n} samples; flex matmul [n,64]x[64,64]: {:.1} GFLOP/s; memory read bandwidth {:.1} GB/s",
        flops_rate / 1e9,
        bw / 1e9
    );
    println!("| model | table MB | plain ms/step | fused ms/step | plain samples/s | fused samples/s | fused / plain | MLP FLOP share of limit | grid bytes share of limit |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for (name, finest, log2) in [
        ("auto-sized (finest 256, 2^17)", 256.0, 17),
        ("default (finest 2048, 2^19)", 2048.0, 19),
    ] {
        let mut c = NgpConfig::ngp(finest, log2, 1.0);
        let grid = HashGrid::new(c.grid);
        c.encoding = EncodingImpl::Plain;
        let plain = step_seconds(&c, n, reps);
        c.encoding = EncodingImpl::Fused;
        let fused = step_seconds(&c, n, reps);
        // MLP FLOPs per sample: 2·Σ in·out forward, about 3× that with the backward pass.
        let d = grid.n_output_dims();
        let mlp: f64 = 2.0 * (d * 64 + 64 * 16 + (15 + SH_COEFFS) * 64 + 64 * 64 + 64 * 3) as f64 * 3.0;
        // Grid bytes per sample: 8 corners × levels × features × 4 B read forward and scattered
        // backward; Adam reads and writes the whole table and its two moments once per step.
        let grid_bytes = 2.0 * 8.0 * d as f64 * 4.0 * n as f64 + 7.0 * grid.n_params() as f64 * 4.0;
        println!(
            "| {name} | {:.1} | {:.0} | {:.0} | {:.0} | {:.0} | {:.2}x | {:.0}% | {:.0}% |",
            grid.n_params() as f64 * 4.0 / 1e6,
            plain * 1e3,
            fused * 1e3,
            n as f64 / plain,
            n as f64 / fused,
            plain / fused,
            100.0 * (mlp * n as f64 / flops_rate) / fused,
            100.0 * (grid_bytes / bw) / fused,
        );
    }
}
