//! Probe: auto-decoding (issue 24, step 3) on the baked car set, timed. Fits codes and the
//! decoder to the training split's scenes for a number of iterations and prints, as JSON lines,
//! the seconds per iteration and, every `--every` iterations, the held-out PSNR of a few scenes
//! (their own every-tenth views). A measurement for docs/generator.md's sizing, not a command:
//! it unwraps instead of reporting errors.
//!
//!     make bake-cars
//!     cargo run --release --example autodecode_cars -- out/generator-cars/train 600 150 4 256 [prior]
//!
//! Arguments: the training split's folder, iterations, evaluation interval, scenes and rays an
//! iteration, and `prior` to train the plan's U-Net beside the codes.
use std::path::PathBuf;
use std::time::Instant;

use mesh2nerf::generator::autodecode::{AutoDecodeConfig, AutoDecoder, PriorConfig};
use mesh2nerf::train::config::TrainConfig;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let mut scenes: Vec<PathBuf> = std::fs::read_dir(&args[1])
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("scene.json").is_file())
        .collect();
    scenes.sort();
    let iterations: u64 = args[2].parse().unwrap();
    let every: u64 = args[3].parse().unwrap();
    let mut c = AutoDecodeConfig::plan();
    c.scenes_per_iteration = args[4].parse().unwrap();
    c.rays_per_scene = args[5].parse().unwrap();
    c.prior = (args.get(6).map(String::as_str) == Some("prior")).then(PriorConfig::plan);
    c.train = TrainConfig {
        test_every: 10,
        eval_samples: 128,
        ..TrainConfig::default()
    };
    let t = Instant::now();
    let mut run = AutoDecoder::new(&scenes, c).unwrap();
    println!(
        "{{\"scenes\": {}, \"open_seconds\": {:.2}}}",
        run.n_scenes(),
        t.elapsed().as_secs_f64()
    );
    // Four scenes watched: the first two procedural cars and two Kenney cars (sorted names).
    let watched: Vec<usize> = vec![0, 1, run.n_scenes() - 2, run.n_scenes() - 1];
    let eval = |run: &AutoDecoder| -> Vec<f64> { watched.iter().map(|&i| run.evaluate(i).unwrap().psnr).collect() };
    println!("{{\"iteration\": 0, \"psnr\": {:?}}}", eval(&run));
    let mut train_seconds = 0.0;
    for it in 1..=iterations {
        let t = Instant::now();
        let loss = run.step().unwrap();
        train_seconds += t.elapsed().as_secs_f64();
        if it % every == 0 {
            println!(
                "{{\"iteration\": {it}, \"loss\": {loss:.4}, \"train_seconds\": {train_seconds:.1}, \"seconds_per_iteration\": {:.3}, \"psnr\": {:?}}}",
                train_seconds / it as f64,
                eval(&run)
            );
        }
    }
}
