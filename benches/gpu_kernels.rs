//! The fused kernels against their plain burn twins on each device (issue 27): the hash grid
//! (Instant-NGP's 16 levels × 2 features, 2^19 entries, finest 2048) and the triplane lookup
//! (the plan's 6 × 32² and the paper's 6 × 128² planes, 8 scenes), forward and backward
//! through burn's autodiff as training calls them, on the CPU (the fused CPU kernels) and on
//! wgpu's adapter where there is one (CubeCL's kernels, `field::cube`). Each time is the median
//! of a few repetitions after a warm-up that compiles the kernels, and ends with the sum of the
//! gradient read back, so a GPU's queue is drained inside it.
//!
//! `make bench-gpu-kernels`; BENCH_GPU_KERNELS_POINTS sets the batch (default 65,536 points: the
//! plain twin's serial gradient takes about 14 s a step there on lavapipe);
//! `--json FILE` writes the rows.

use burn::tensor::{Device, DeviceKind, Tensor, TensorData};
use mesh2nerf::field::encoding::{encode, encode_plain};
use mesh2nerf::field::hashgrid::{HashGrid, HashGridConfig};
use mesh2nerf::field::to_vec;
use mesh2nerf::field::triplane::Triplane;
use mesh2nerf::field::triplane_ops::{lookup, lookup_plain};
use mesh2nerf::rng::Stream;

mod common;
use common::median;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn random(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
    let s = Stream::new(seed, 7, 7, 7);
    (0..n).map(|i| lo + (hi - lo) * s.uniform(i as u64)).collect()
}

type Encoding = dyn Fn(Tensor<2>, Tensor<2>) -> Tensor<2>;

/// Forward and backward of L = Σ out · g through `f`, the parameters' gradient summed and the
/// sum read back (which waits for the device; the gradient itself stays there, as in training).
fn step(f: &Encoding, points: &Tensor<2>, params: &Tensor<2>, g: &Tensor<2>) {
    let grads = (f(points.clone(), params.clone()) * g.clone()).sum().backward();
    let grad = params.grad(&grads).expect("differentiated");
    std::hint::black_box(to_vec(grad.sum()));
}

struct Case {
    name: String,
    /// Points [N, 3] and the parameter tensor's values and shape.
    points: Vec<f32>,
    params: Vec<f32>,
    shape: [usize; 2],
    out_dims: usize,
    fused: Box<Encoding>,
    plain: Box<Encoding>,
}

fn main() {
    let n: usize = std::env::var("BENCH_GPU_KERNELS_POINTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(65_536);
    let json = std::env::args().skip_while(|a| a != "--json").nth(1);
    let reps = 3;
    let mut devices = vec![("cpu", Device::flex())];
    match mesh2nerf::gpu::context() {
        Ok(g) => {
            println!("wgpu adapter: {}", g.adapter());
            devices.push(("wgpu", Device::wgpu(DeviceKind::DefaultDevice)));
        }
        Err(e) => println!("no wgpu adapter ({}): the CPU only", mesh2nerf::error::chain(&e)),
    }
    let grid = HashGridConfig::ngp(2048.0);
    let hg = HashGrid::new(grid);
    let mut cases = vec![Case {
        name: "hash grid 16 × 2, 2^19".into(),
        points: random(3 * n, 1, 0.0, 1.0),
        params: random(hg.n_params(), 2, -1e-4, 1e-4),
        shape: [hg.n_entries as usize, 2],
        out_dims: hg.n_output_dims(),
        fused: Box::new(move |p, t| encode(p, t, grid)),
        plain: Box::new(move |p, t| encode_plain(p, t, grid)),
    }];
    for resolution in [32, 128] {
        let tri = Triplane {
            channels: 6,
            resolution,
        };
        let scenes = 8;
        let m = n / scenes;
        cases.push(Case {
            name: format!("triplane lookup 6 × {resolution}², {scenes} scenes"),
            points: random(3 * m * scenes, 3, -1.0, 1.0),
            params: random(scenes * tri.scene_len(), 4, -1.0, 1.0),
            shape: [scenes, tri.scene_len()],
            out_dims: tri.n_features(),
            fused: Box::new(move |p, pl| lookup(p, pl, tri)),
            plain: Box::new(move |p, pl| lookup_plain(p, pl, tri)),
        });
    }
    println!("batch {n} points; median of {reps} after a warm-up; forward + backward, the gradient's sum read back");
    println!("| kernel | device | plain ms | fused ms | fused M points/s | plain / fused |");
    println!("|---|---|---:|---:|---:|---:|");
    let mut rows = Vec::new();
    for case in &cases {
        let pts = case.points.len() / 3;
        for (name, device) in &devices {
            let ad = device.clone().autodiff();
            let points = Tensor::<2>::from_data(TensorData::new(case.points.clone(), [pts, 3]), &ad);
            let g = Tensor::<2>::from_data(
                TensorData::new(random(pts * case.out_dims, 5, -1.0, 1.0), [pts, case.out_dims]),
                &ad,
            );
            let params = Tensor::<2>::from_data(TensorData::new(case.params.clone(), case.shape), &ad).require_grad();
            let time = |f: &Encoding| median(reps, || step(f, &points, &params, &g));
            let fused = time(&*case.fused);
            let plain = time(&*case.plain);
            println!(
                "| {} | {name} | {:.1} | {:.1} | {:.2} | {:.1} |",
                case.name,
                1e3 * plain,
                1e3 * fused,
                pts as f64 / fused / 1e6,
                plain / fused
            );
            rows.push(format!(
                r#"{{"kernel": "{}", "device": "{name}", "points": {pts}, "plain_s": {plain}, "fused_s": {fused}}}"#,
                case.name
            ));
        }
    }
    if let Some(path) = json {
        std::fs::write(&path, format!("[\n{}\n]\n", rows.join(",\n"))).expect("write the JSON");
        println!("wrote {path}");
    }
}
