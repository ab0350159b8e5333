//! `train-cars` (issue 24) on three small baked scenes with a tiny generator (its prior on
//! centred codes, with U-Net steps of its own): a run killed with SIGKILL part-way resumes from
//! its latest checkpoint to the same decoder, U-Net, moving average and codes, bit for bit, as
//! a run that was never stopped (codes in memory, with mesh
//! supervision; codes on disk, with image supervision); a resumed run refuses another
//! manifest; a folder holding a run is refused without --resume or --force. `reconstruct`
//! works by every method from an SRN folder that holds only the conditioning view, and `eval
//! --srn` scores it on the other views, and `render` draws it; `sample` draws turntables of new ones; neither touches
//! the run's codes on disk, and a reconstruction replaces an earlier one whole.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crate::autodecode::baked;
use crate::common::*;
use mesh2nerf::generator::autodecode::AutoDecoder;
use mesh2nerf::generator::run::{latest_generator_checkpoint, read_generator_state};

/// A generator manifest over the three primitives (trained) and two others (named only).
pub fn manifest(dir: &Path, codes: &str, prior_weight: f32) -> PathBuf {
    let data = dir.join("data/primitives");
    let defaults = r#"{"cameras": {"rig": "sphere", "n_views": 8, "radius": 2.7},
        "intrinsics": {"width": 16, "height": 16, "fov_deg": 50}, "background": [1, 1, 1],
        "layouts": ["srn"]}"#;
    let val = write_manifest(dir, "val", &[("val-cube", &data.join("checker_cube.obj"))], defaults);
    let test = write_manifest(dir, "test", &[("test-sphere", &data.join("uv_sphere.glb"))], defaults);
    let m = serde_json::json!({
        "format": "mesh2nerf-generator/1",
        "splits": {"train": "pair.json", "val": val.file_name().unwrap().to_str().unwrap(),
                   "test": test.file_name().unwrap().to_str().unwrap()},
        "model": {
            "triplane": {"channels": 2, "resolution": 8},
            "unet": {"side": 8, "in_channels": 6, "base": 8, "widths": [1, 2], "res_blocks": 1,
                     "attention_sides": [4], "heads": 2, "groups": 4, "dropout": 0.0, "timesteps": 1000},
            "prior_space": {"centre": true, "scale": 0.5}
        },
        "training": {
            "scenes_per_iteration": 2, "rays_per_scene": 64, "code_lr": 1e-2, "decoder_lr": 1e-3,
            "unet_lr": 1e-4, "code_l2": 3e-3, "prior_weight": prior_weight, "inner_passes": [[0, 1], [30, 0]],
            "prior_passes": [[0, 1], [20, 2]],
            "seconds": 1e9, "checkpoint_every": 3, "eval_every": 1000, "eval_scenes": 1, "eval_views": 1,
            "seed": 5, "codes": codes
        },
        "train": {"test_every": 4, "eval_samples": 32, "surface_points": 0}
    });
    let p = dir.join(format!("gen-{codes}.json"));
    std::fs::write(&p, serde_json::to_string_pretty(&m).unwrap()).unwrap();
    p
}

pub fn train_cars(manifest: &Path, out: &Path, supervision: &str, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "train-cars",
        "--manifest",
        manifest.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--supervision",
        supervision,
        "--quiet",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

/// The run's decoder and its average, U-Net and average (its last layer), and every code, from
/// its latest checkpoint.
pub type Pair = (Vec<f32>, Vec<f32>);

pub fn final_state(run_dir: &Path) -> (u64, Pair, Option<Pair>, Vec<Vec<f32>>) {
    let ck = latest_generator_checkpoint(run_dir).expect("a checkpoint");
    let state = read_generator_state(&ck).unwrap();
    let config = state.manifest.autodecode(state.supervision, Default::default());
    let mut ad = AutoDecoder::new(&state.scene_dirs, config).unwrap();
    if state.autodecode.codes == mesh2nerf::generator::codes::CodeStorage::Disk {
        ad.store_codes_on_disk(&run_dir.join("codes")).unwrap();
    }
    ad.restore(&ck, &state.autodecode).unwrap();
    let codes = (0..ad.n_scenes()).map(|i| ad.code(i).unwrap().raw).collect();
    (ad.iteration, ad.decoder_params(), ad.unet_params(), codes)
}

/// Runs `supervision` to `iterations` twice, once straight and once killed with SIGKILL after
/// its second checkpoint and resumed, and compares the two.
fn killed_and_resumed(dir: &Path, manifest: &Path, supervision: &str, iterations: u64) {
    let n = iterations.to_string();
    let straight = dir.join(format!("straight-{supervision}"));
    let o = train_cars(manifest, &straight, supervision, &["--iterations", &n]);
    assert!(o.status.success(), "{}", stderr(&o));
    let killed = dir.join(format!("killed-{supervision}"));
    let mut child = Command::new(bin())
        .args([
            "train-cars",
            "--manifest",
            manifest.to_str().unwrap(),
            "--out",
            killed.to_str().unwrap(),
            "--supervision",
            supervision,
            "--quiet",
            "--iterations",
            &n,
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let latest = killed.join(supervision).join("checkpoints/latest");
    let start = Instant::now();
    loop {
        let step = std::fs::read_to_string(&latest)
            .ok()
            .and_then(|s| s.trim().strip_prefix("step_")?.parse::<u64>().ok());
        if step.is_some_and(|s| s >= 6) {
            break;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before it was killed"
        );
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "no second checkpoint in 300 s"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        child.try_wait().unwrap().is_none(),
        "the run finished before it could be killed: give it more iterations"
    );
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let o = train_cars(manifest, &killed, supervision, &["--iterations", &n, "--resume"]);
    assert!(o.status.success(), "{}", stderr(&o));
    // It went on from the killed run's checkpoint, not from the start.
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(killed.join(supervision).join("report.json")).unwrap()).unwrap();
    let from = report["resumed_from"].as_u64().expect("a resumed run");
    assert!((6..iterations).contains(&from), "resumed from {from}");
    // The curve's last point averages the same U-Net steps' diffusion losses either way.
    let straight_report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(straight.join(supervision).join("report.json")).unwrap()).unwrap();
    let d = &report["final_eval"]["diffusion"];
    assert!(d.as_f64().is_some_and(f64::is_finite), "{d}");
    assert_eq!(d, &straight_report["final_eval"]["diffusion"]);
    let (a, b) = (
        final_state(&straight.join(supervision)),
        final_state(&killed.join(supervision)),
    );
    assert_eq!(a.0, iterations);
    assert_eq!(a.0, b.0, "iterations");
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a.1 .0), bits(&b.1 .0), "the decoder");
    assert_eq!(bits(&a.1 .1), bits(&b.1 .1), "the decoder's moving average");
    assert_ne!(bits(&a.1 .0), bits(&a.1 .1), "the average lags the decoder");
    match (&a.2, &b.2) {
        (Some(x), Some(y)) => {
            assert_eq!(bits(&x.0), bits(&y.0), "the U-Net");
            assert_eq!(bits(&x.1), bits(&y.1), "the U-Net's moving average");
        }
        (None, None) => {}
        _ => panic!("one run has a prior and the other none"),
    }
    for (i, (x, y)) in a.3.iter().zip(&b.3).enumerate() {
        assert_eq!(bits(x), bits(y), "scene {i}'s code");
    }
}

#[test]
fn a_killed_generator_run_resumes_bit_exact() {
    let tmp = tempfile::tempdir().unwrap();
    baked(tmp.path(), &["cube", "sphere", "torus"]);
    let m = manifest(tmp.path(), "memory", 1.0);
    killed_and_resumed(tmp.path(), &m, "mesh", 60);
    let m = manifest(tmp.path(), "disk", 1.0);
    killed_and_resumed(tmp.path(), &m, "image", 60);
    let codes = tmp.path().join("killed-image/image/codes");
    // The disk cache keeps, per scene, what its two kept checkpoints need: the newest version
    // at or before the older one, and the later ones.
    let kept: Vec<u64> = std::fs::read_dir(tmp.path().join("killed-image/image/checkpoints"))
        .unwrap()
        .filter_map(|e| e.unwrap().file_name().to_str()?.strip_prefix("step_")?.parse().ok())
        .collect();
    assert_eq!(kept.len(), 2, "{kept:?}");
    let older = *kept.iter().min().unwrap();
    for scene in std::fs::read_dir(&codes).unwrap() {
        let versions: Vec<u64> = std::fs::read_dir(scene.unwrap().path())
            .unwrap()
            .filter_map(|e| e.unwrap().file_name().to_str()?.strip_suffix(".code")?.parse().ok())
            .collect();
        let before = versions.iter().filter(|&&v| v <= older).count();
        assert_eq!(before, 1, "versions {versions:?}, older checkpoint {older}");
    }
    // Resuming with another manifest is refused, and names what differs.
    let other = manifest(tmp.path(), "memory", 2.0);
    let o = train_cars(&other, &tmp.path().join("killed-mesh"), "mesh", &["--resume"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("training.prior_weight"), "{}", stderr(&o));
    // A folder with a run is refused without --resume or --force; --force replaces it.
    let o = train_cars(&m, &tmp.path().join("killed-image"), "image", &["--iterations", "2"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--resume it, or --force"), "{}", stderr(&o));
    let o = train_cars(
        &m,
        &tmp.path().join("killed-image"),
        "image",
        &["--iterations", "2", "--force"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(tmp.path().join("killed-image/image/report.json")).unwrap()).unwrap();
    assert_eq!(report["iterations"], 2);
}

/// Runs `reconstruct` with small settings.
pub fn reconstruct(generator: &Path, srn: &Path, out: &Path, method: &str, extra: &[&str]) -> std::process::Output {
    reconstruct_env(generator, srn, out, method, extra, &[])
}

/// [`reconstruct`] with the variables `env` set.
pub fn reconstruct_env(
    generator: &Path,
    srn: &Path,
    out: &Path,
    method: &str,
    extra: &[&str],
    env: &[(&str, &str)],
) -> std::process::Output {
    let mut args = vec![
        "reconstruct",
        "--generator",
        generator.to_str().unwrap(),
        "--srn",
        srn.to_str().unwrap(),
        "--views",
        "2",
        "--out",
        out.to_str().unwrap(),
        "--method",
        method,
        "--ddim-steps",
        "4",
        "--rays",
        "128",
        "--samples",
        "16",
        "--finetune-outer",
        "3",
    ];
    args.extend_from_slice(extra);
    no_panic(
        &args,
        Command::new(bin())
            .args(&args)
            .envs(env.iter().copied())
            .output()
            .unwrap(),
    )
}

/// `eval --srn` of reconstruction `recon` on the views of `srn` but the conditioning view 2, at
/// 16 samples a ray.
pub fn eval_srn(recon: &Path, srn: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "eval",
        "--checkpoint",
        recon.to_str().unwrap(),
        "--srn",
        srn.to_str().unwrap(),
        "--exclude",
        "2",
        "--samples",
        "16",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

/// `render --checkpoint CHECKPOINT --cameras CAMERAS --out OUT EXTRA...`.
pub fn render(checkpoint: &Path, cameras: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "render",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--cameras",
        cameras.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run(&args)
}

/// `sample`: two turntables of two 16² frames, 5 DDIM steps, into `out`.
pub fn sample(generator: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "sample",
        "--generator",
        generator.to_str().unwrap(),
        "--n",
        "2",
        "--frames",
        "2",
        "--size",
        "16",
        "--ddim-steps",
        "5",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run(&args)
}

/// `prior-check` with 2 draws of 5 DDIM steps.
pub fn prior_check(generator: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "prior-check",
        "--generator",
        generator.to_str().unwrap(),
        "--draws",
        "2",
        "--ddim-steps",
        "5",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

#[test]
fn reconstruct_from_one_view_of_an_srn_folder_and_score_the_others() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    baked(dir, &["cube", "sphere", "torus"]);
    // Codes on disk: reconstruct and sample must read them without touching any version.
    let m = manifest(dir, "disk", 1.0);
    let o = train_cars(&m, &dir.join("gen"), "mesh", &["--iterations", "150"]);
    assert!(o.status.success(), "{}", stderr(&o));
    // Every code file, names and bytes.
    let listing = || tree(&dir.join("gen/mesh/codes"));
    let before = listing();
    // The validation cube, baked in the SRN layout; a folder with only view 2's files.
    bake_ok(&dir.join("val.json"), None, &[]);
    let full = dir.join("out/val-cube");
    let only = dir.join("only-view-2");
    for f in ["intrinsics.txt", "rgb/000002.png", "pose/000002.txt"] {
        std::fs::create_dir_all(only.join(f).parent().unwrap()).unwrap();
        std::fs::copy(full.join(f), only.join(f)).unwrap();
    }
    let generator = dir.join("gen/mesh");
    // From the older of the two kept checkpoints, whose codes are not the newest versions (a
    // read that rolled the cache back to it would delete what the run needs to go on).
    let mut kept: Vec<PathBuf> = std::fs::read_dir(generator.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_str().unwrap().starts_with("step_"))
        .collect();
    kept.sort();
    assert_eq!(kept.len(), 2, "{kept:?}");
    let o = reconstruct(&kept[0], &only, &dir.join("recon-older"), "mean", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(listing(), before, "reconstruct changed the run's codes");
    for method in ["guided", "fit", "mean", "nearest"] {
        let out = dir.join(format!("recon-{method}"));
        let o = reconstruct(&generator, &only, &out, method, &[]);
        assert!(o.status.success(), "{method}: {}", stderr(&o));
        let r: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
        let mse = r["mse"].as_array().unwrap();
        assert!(mse.iter().all(|v| v.as_f64().unwrap().is_finite()), "{method}: {r}");
        if method == "nearest" {
            // The validation cube is the training cube's mesh on other cameras.
            assert_eq!(r["nearest"], "cube", "{r}");
        }
        if method == "fit" {
            // Fine-tuning from SSDNeRF's start lowers the rendering loss.
            assert!(mse[1].as_f64() < mse[0].as_f64(), "{r}");
        }
        if method == "guided" {
            // `make train-cars` runs reconstructions one thread each: the code is the same to
            // the bit on one thread and on two. Guidance rays of their own change it.
            let code = |d: &Path| std::fs::read(d.join("code.code")).unwrap();
            for (name, threads, extra) in [
                ("1", "1", &[][..]),
                ("2", "2", &[][..]),
                ("gr", "2", &["--guidance-rays", "64"][..]),
            ] {
                let o2 = dir.join(format!("recon-guided-{name}"));
                let o = reconstruct_env(&generator, &only, &o2, method, extra, &[("RAYON_NUM_THREADS", threads)]);
                assert!(o.status.success(), "{name}: {}", stderr(&o));
                if name == "gr" {
                    assert_ne!(code(&o2), code(&out), "--guidance-rays is used");
                } else {
                    assert_eq!(code(&o2), code(&out), "{threads} thread(s)");
                }
            }
            // Several draws: draw 0 is the one-draw reconstruction's start, `best` starts the
            // fine-tuning from the draw of lowest loss, `mean` from none of them.
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * b.abs().max(1e-6);
            let mse0 = mse[0].as_f64().unwrap();
            let mut starts = Vec::new();
            for pick in ["best", "mean"] {
                let o2 = dir.join(format!("recon-guided-{pick}3"));
                let o = reconstruct(&generator, &only, &o2, method, &["--draws", "3", "--pick", pick]);
                assert!(o.status.success(), "{pick}: {}", stderr(&o));
                let r: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
                let draws: Vec<f64> = r["draw_mse"]
                    .as_array()
                    .unwrap_or_else(|| panic!("{r}"))
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect();
                assert_eq!(draws.len(), 3, "{r}");
                assert!(close(draws[0], mse0), "draw 0 {} against {mse0}", draws[0]);
                assert!(draws.iter().any(|&d| d != draws[0]), "the draws are one: {draws:?}");
                let start = r["mse"][0].as_f64().unwrap();
                if pick == "best" {
                    let best = draws.iter().copied().fold(f64::INFINITY, f64::min);
                    assert!(close(start, best), "best: {start} against {draws:?}");
                }
                starts.push(start);
            }
            assert_ne!(starts[0], starts[1], "best and mean start from one code");
            let o = reconstruct(
                &generator,
                &only,
                &dir.join("recon-guided-d0"),
                method,
                &["--draws", "0"],
            );
            assert!(!o.status.success() && stderr(&o).contains("--draws"), "{}", stderr(&o));
        }
        let o = eval_srn(&out, &full, &[]);
        assert!(o.status.success(), "{method}: {}", stderr(&o));
        let e: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
        assert_eq!(e["views"], 7, "{e}");
        assert!(e["psnr"].as_f64().unwrap() > 5.0, "{method}: {e}");
    }
    // `render` takes a reconstruction as it takes a train-scene run: every camera of the list.
    let renders = dir.join("renders");
    let o = render(
        &dir.join("recon-guided"),
        &full.join("cameras.json"),
        &renders,
        &["--samples", "16"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let frame = image::open(renders.join("render_007.png"))
        .unwrap()
        .into_rgb16()
        .into_raw();
    assert_eq!(frame.len(), 16 * 16 * 3);
    assert!(frame.iter().any(|&v| v != frame[0]), "a render of one colour");
    // A reconstruction whose cube is not a positive size is refused by name, not a panic.
    let broken = dir.join("recon-broken");
    std::fs::create_dir_all(&broken).unwrap();
    for f in ["code.code", "decoder.bpk"] {
        std::fs::copy(dir.join("recon-guided").join(f), broken.join(f)).unwrap();
    }
    let mut state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("recon-guided/reconstruction.json")).unwrap()).unwrap();
    state["bound"] = serde_json::json!(0.0);
    std::fs::write(broken.join("reconstruction.json"), state.to_string()).unwrap();
    let o = render(&broken, &full.join("cameras.json"), &dir.join("renders-broken"), &[]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("reconstruction.json") && stderr(&o).contains("bound 0"),
        "{}",
        stderr(&o)
    );
    // Unconditional samples: turntable frames and each one's nearest training scene.
    let samples = dir.join("samples");
    let o = sample(&generator, &samples, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s: serde_json::Value = serde_json::from_slice(&std::fs::read(samples.join("samples.json")).unwrap()).unwrap();
    let records = s["samples"].as_array().unwrap();
    assert_eq!(records.len(), 2);
    for r in records {
        let iou = r["nearest_iou"].as_f64().unwrap();
        let (a, b) = (r["coverage"].as_f64().unwrap(), r["nearest_coverage"].as_f64().unwrap());
        assert!((0.0..=1.0).contains(&a) && (0.0..=1.0).contains(&b), "{r}");
        // The overlap of two silhouettes is at most the smaller over the larger.
        assert!(iou <= a.min(b) / a.max(b).max(1e-12) + 1e-9, "{r}");
        assert!((0.0..=1.0).contains(&iou), "{r}");
    }
    assert!(samples.join("sample_01/frame_01.png").is_file() && samples.join("turntables.png").is_file());
    // The prior's check: one-step denoising of the training codes against their mean, and draws
    // against the training codes.
    let o = prior_check(&generator, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let c: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    let rows = c["denoising"].as_array().unwrap();
    let ts: Vec<u64> = rows.iter().map(|r| r["t"].as_u64().unwrap()).collect();
    assert_eq!(ts, [50, 200, 400, 600, 800, 999]);
    let spread = c["draws"]["train_spread"].as_f64().unwrap();
    for r in rows {
        let (u, m) = (r["unet_mse"].as_f64().unwrap(), r["mean_mse"].as_f64().unwrap());
        // The mean code's error is the codes' spread about their mean, whatever t is.
        assert!(m > 0.0 && (m - spread).abs() <= 1e-6 * spread, "{r} against {spread}");
        assert!(
            u.is_finite() && (r["ratio"].as_f64().unwrap() - u / m).abs() <= 1e-9 * (u / m),
            "{r}"
        );
    }
    let draws = &c["draws"];
    assert_eq!(draws["rms"].as_array().unwrap().len(), 2, "{draws}");
    assert!(
        draws["nearest_mse"]
            .as_array()
            .unwrap()
            .iter()
            .all(|v| v.as_f64().unwrap() >= 0.0),
        "{draws}"
    );
    assert_eq!(
        listing(),
        before,
        "reconstruct, sample or prior-check changed the run's codes"
    );
    // A reconstruction replaces an earlier one whole, and leaves no temporary behind; a folder
    // that is not a reconstruction is not replaced.
    let o = reconstruct(&generator, &only, &dir.join("recon-fit"), "fit", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stray: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(stray.is_empty(), "{stray:?}");
    std::fs::create_dir_all(dir.join("notes")).unwrap();
    std::fs::write(dir.join("notes/todo.txt"), "mine").unwrap();
    let o = reconstruct(&generator, &only, &dir.join("notes"), "fit", &[]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("not a reconstruction folder"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(dir.join("notes/todo.txt")).unwrap(), "mine");
    // A view the folder does not have, and a broken intrinsics file, are named.
    let o = run(&[
        "reconstruct",
        "--generator",
        generator.to_str().unwrap(),
        "--srn",
        only.to_str().unwrap(),
        "--views",
        "3",
        "--out",
        dir.join("r3").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("view 3 has no rgb/000003.png"), "{}", stderr(&o));
    std::fs::write(only.join("intrinsics.txt"), "131.25 64 64\n").unwrap();
    let o = reconstruct(&generator, &only, &dir.join("r4"), "fit", &[]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("intrinsics.txt") && stderr(&o).contains("3 numbers"),
        "{}",
        stderr(&o)
    );
    assert!(!dir.join("r4").exists(), "no partial output");
}
