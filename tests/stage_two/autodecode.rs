//! The generator's auto-decoding (issue 24, step 3) on two small baked scenes: one code per
//! scene and the shared decoder fitted from the shards. The codes converge (each scene's
//! held-out PSNR rises well above its untrained value), the scenes' codes part ways, every
//! epoch visits every scene, and a run repeats bit for bit from its seed.
//!
//! The pair is hard on purpose (20 views of 32², 4 held out): measured on 2026-12-22, 150
//! iterations take the held-out PSNR from 5.1 / 6.9 dB to 10.3 / 14.5 (cube / sphere);
//! `train-scene`'s NGP reaches 9.3 / 14.5 in 600 steps of 256 rays on the same bake
//! (docs/bench/log/2026-12-22.md#autodecode-probe).

use std::path::{Path, PathBuf};

use crate::common::*;
use mesh2nerf::generator::autodecode::{AutoDecodeConfig, AutoDecoder};
use mesh2nerf::train::config::TrainConfig;

/// Bakes the generated checker cube and UV sphere: 20 views at 32×32.
fn baked_scenes(dir: &Path) -> Vec<PathBuf> {
    baked(dir, &["cube", "sphere"])
}

/// Bakes the named primitives of the generated dataset (cube, sphere, torus).
pub(crate) fn baked(dir: &Path, names: &[&str]) -> Vec<PathBuf> {
    let data = dir.join("data");
    let o = run(&["generate", "--out", data.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let file = |n: &str| match n {
        "cube" => data.join("primitives/checker_cube.obj"),
        "sphere" => data.join("primitives/uv_sphere.glb"),
        _ => data.join("primitives/plain_torus.obj"),
    };
    let files: Vec<PathBuf> = names.iter().map(|n| file(n)).collect();
    let scenes: Vec<(&str, &Path)> = names.iter().zip(&files).map(|(n, f)| (*n, f.as_path())).collect();
    let manifest = write_manifest(
        dir,
        "pair",
        &scenes,
        r#"{"cameras": {"rig": "sphere", "n_views": 20, "radius": 2.7},
            "intrinsics": {"width": 32, "height": 32, "fov_deg": 50},
            "background": [1, 1, 1]}"#,
    );
    bake_ok(&manifest, None, &[]);
    names.iter().map(|n| dir.join("out").join(n)).collect()
}

fn config() -> AutoDecodeConfig {
    let mut c = AutoDecodeConfig::plan();
    c.scenes_per_iteration = 2;
    c.train = TrainConfig {
        test_every: 5,
        eval_samples: 96,
        ..TrainConfig::default()
    };
    c
}

#[test]
fn codes_and_decoder_fit_two_scenes_from_their_shards() {
    let tmp = tempfile::tempdir().unwrap();
    let scenes = baked_scenes(tmp.path());
    let mut run = AutoDecoder::new(&scenes, config()).unwrap();
    assert_eq!(run.n_scenes(), 2);
    let before: Vec<f64> = (0..2).map(|i| run.evaluate(i).unwrap().psnr).collect();
    let mut losses = Vec::new();
    for _ in 0..150 {
        losses.push(run.step().unwrap());
    }
    let after: Vec<f64> = (0..2).map(|i| run.evaluate(i).unwrap().psnr).collect();
    eprintln!("held-out PSNR before {before:.2?}, after 150 iterations {after:.2?}");
    for i in 0..2 {
        assert!(
            after[i] > before[i] + 4.0,
            "scene {i}: held-out PSNR {:.2} dB after 150 iterations, {:.2} before",
            after[i],
            before[i]
        );
    }
    let first: f32 = losses[..10].iter().sum::<f32>() / 10.0;
    let last: f32 = losses[losses.len() - 10..].iter().sum::<f32>() / 10.0;
    eprintln!("loss, mean of the first and the last 10 iterations: {first} → {last}");
    assert!(last < 0.67 * first, "the loss falls by a third: {first} → {last}");
    // The two scenes' codes differ by far more than their ±1e-4 starts.
    let d: f32 = run
        .code(0)
        .unwrap()
        .raw
        .iter()
        .zip(&run.code(1).unwrap().raw)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(d > 0.05, "the codes part ways: {d}");
}

#[test]
fn a_run_repeats_bit_for_bit_and_its_scenes_take_turns() {
    let tmp = tempfile::tempdir().unwrap();
    let scenes = baked_scenes(tmp.path());
    let mut c = config();
    c.scenes_per_iteration = 1;
    let go = || {
        let mut run = AutoDecoder::new(&scenes, c.clone()).unwrap();
        let losses: Vec<f32> = (0..6).map(|_| run.step().unwrap()).collect();
        (losses, run.decoder_params(), run.code(1).unwrap().raw.clone())
    };
    let (a, b) = (go(), go());
    assert_eq!(a, b, "the same seed, the same run");
    // One scene an iteration: every epoch of two iterations visits both scenes.
    let run = AutoDecoder::new(&scenes, c).unwrap();
    for epoch in 0..5u64 {
        let mut seen: Vec<usize> = (0..2).flat_map(|j| run.scenes_of(2 * epoch + j)).collect();
        seen.sort();
        assert_eq!(seen, [0, 1]);
    }
}

#[test]
fn an_iterations_scenes_differ_and_its_rays_come_from_training_views() {
    let tmp = tempfile::tempdir().unwrap();
    let scenes = baked(tmp.path(), &["cube", "sphere", "torus"]);
    let mut c = config();
    c.scenes_per_iteration = 2;
    let run = AutoDecoder::new(&scenes, c).unwrap();
    // Three scenes, two an iteration: an epoch is two iterations, every scene in each, never a
    // scene twice in one iteration.
    for epoch in 0..6u64 {
        let (a, b) = (run.scenes_of(2 * epoch), run.scenes_of(2 * epoch + 1));
        assert!(a[0] != a[1] && b[0] != b[1], "epoch {epoch}: {a:?} {b:?}");
        let mut all: Vec<usize> = a.iter().chain(&b).copied().collect();
        all.sort();
        all.dedup();
        assert_eq!(all, [0, 1, 2], "epoch {epoch}");
    }
    for i in 0..3 {
        let train = run.train_views(i);
        let rays = run.rays_of(i, 7).unwrap();
        assert_eq!(rays.len(), 256);
        assert!(
            rays.pixel.iter().all(|p| train.contains(&(p[0] as usize))),
            "scene {i}: a held-out view's ray"
        );
        // Pure in (seed, scene, iteration).
        assert_eq!(rays.pixel, run.rays_of(i, 7).unwrap().pixel);
        assert_ne!(rays.pixel, run.rays_of(i, 8).unwrap().pixel);
    }
}

#[test]
fn the_prior_trains_beside_the_codes_and_pulls_on_them() {
    use mesh2nerf::generator::autodecode::PriorConfig;
    let tmp = tempfile::tempdir().unwrap();
    let scenes = baked_scenes(tmp.path());
    let with_from = |prior: Option<PriorConfig>, from: u64| {
        let mut c = config();
        c.prior = prior;
        c.prior_from = from;
        let mut run = AutoDecoder::new(&scenes, c).unwrap();
        let losses: Vec<f32> = (0..4).map(|_| run.step().unwrap()).collect();
        (losses, run.code(0).unwrap().raw.clone(), run.unet_params())
    };
    let with = |prior: Option<PriorConfig>| with_from(prior, 0);
    let (plain_losses, plain_code, none) = with(None);
    assert!(none.is_none());
    let (losses, code, unet) = with(Some(PriorConfig::plan()));
    let (unet_now, ema) = unet.expect("a prior");
    assert!(losses.iter().all(|l| l.is_finite()));
    // The diffusion loss adds to the rendering loss, and its gradient moves the codes.
    assert!(losses[0] > plain_losses[0], "{} vs {}", losses[0], plain_losses[0]);
    assert_ne!(code, plain_code, "the prior's gradient reaches the codes");
    // The U-Net's output layer leaves its zero start; the average trails it.
    assert!(unet_now.iter().any(|w| *w != 0.0));
    assert_ne!(unet_now, ema);
    assert!(ema.iter().any(|w| *w != 0.0));
    // And the run repeats bit for bit.
    let again = with(Some(PriorConfig::plan()));
    assert_eq!((losses, code), (again.0, again.1));
    // A prior that starts at iteration 2 leaves the first two iterations as the plain run's,
    // to the bit, and then pulls; one that starts after the run never trains.
    let (late, late_code, late_unet) = with_from(Some(PriorConfig::plan()), 2);
    assert_eq!(late[..2], plain_losses[..2]);
    assert!(late[2] > plain_losses[2], "{} vs {}", late[2], plain_losses[2]);
    assert_ne!(late_code, plain_code);
    assert!(late_unet.expect("a prior").0.iter().any(|w| *w != 0.0));
    let (never, never_code, never_unet) = with_from(Some(PriorConfig::plan()), 4);
    assert_eq!((never, never_code), (plain_losses, plain_code));
    assert!(never_unet.expect("a prior").0.iter().all(|w| *w == 0.0));
}
