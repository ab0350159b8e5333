//! The hash-grid encoding kernel alone (Instant-NGP's 16 levels x 2 features, 2^19 entries,
//! base 16, finest 2048): forward and backward throughput on 262,144 random points, 1 and 2
//! threads, and the memory traffic it implies. Run with `make bench-hashgrid`.

use std::time::Instant;

use mesh2nerf::field::hashgrid::{HashGrid, HashGridConfig};
use mesh2nerf::rng::Stream;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    let g = HashGrid::new(HashGridConfig::ngp(2048.0));
    let n = 262_144;
    let s = Stream::new(1, 2, 3, 4);
    let pts: Vec<[f32; 3]> = (0..n)
        .map(|i| {
            [
                s.uniform(3 * i as u64),
                s.uniform(3 * i as u64 + 1),
                s.uniform(3 * i as u64 + 2),
            ]
        })
        .collect();
    let table: Vec<f32> = (0..g.n_params())
        .map(|i| s.uniform(1 << 40 | i as u64) * 1e-4)
        .collect();
    let mut out = vec![0.0f32; n * g.n_output_dims()];
    let grad_out = vec![1e-3f32; n * g.n_output_dims()];
    let mut grad = vec![0.0f32; g.n_params()];
    // Each point reads (forward) or updates (backward) 8 corners x 16 levels x 2 f32.
    let bytes_per_point = 8.0 * 16.0 * 2.0 * 4.0;
    println!(
        "table: {} entries, {:.1} MB; batch {n}",
        g.n_entries,
        g.n_params() as f64 * 4.0 / 1e6
    );
    println!("| threads | forward ms | backward ms | M points/s (fwd+bwd) | forward GB/s of table reads |");
    println!("|---|---|---|---|---|");
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        let (mut fwd, mut bwd) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..5 {
            let t = Instant::now();
            pool.install(|| g.forward(&pts, &table, &mut out));
            fwd = fwd.min(t.elapsed().as_secs_f64());
            grad.iter_mut().for_each(|x| *x = 0.0);
            let t = Instant::now();
            pool.install(|| g.backward(&pts, &grad_out, &mut grad));
            bwd = bwd.min(t.elapsed().as_secs_f64());
        }
        println!(
            "| {threads} | {:.1} | {:.1} | {:.2} | {:.2} |",
            1e3 * fwd,
            1e3 * bwd,
            n as f64 / (fwd + bwd) / 1e6,
            n as f64 * bytes_per_point / fwd / 1e9
        );
    }
}
