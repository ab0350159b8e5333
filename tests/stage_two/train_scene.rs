//! `train-scene`, `eval` and `render` end to end on a small baked scene: both supervisions
//! train (the loss falls, the held-out PSNR beats the untrained model), `eval` reproduces the
//! run's own evaluation, a NaN stops the run and keeps the last good checkpoint, and resuming
//! from it gives exactly the uninterrupted run.

use std::path::{Path, PathBuf};

use crate::common::*;
use mesh2nerf::field::to_vec;
use mesh2nerf::train::checkpoint::load_checkpoint;

/// Bakes the generated checker cube: 20 views at 32×32 (the test scene of this file).
fn baked_scene(dir: &Path) -> PathBuf {
    baked_cube(dir, 3)
}

/// [`baked_scene`] in shard format `format`, into `out_f<format>/cube`.
fn baked_cube(dir: &Path, format: u32) -> PathBuf {
    let data = dir.join("data");
    if !data.exists() {
        let o = run(&["generate", "--out", data.to_str().unwrap()]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let manifest = write_manifest(
        dir,
        &format!("small{format}"),
        &[("cube", &data.join("primitives/checker_cube.obj"))],
        &format!(
            r#"{{"cameras": {{"rig": "sphere", "n_views": 20, "radius": 2.7}},
                "intrinsics": {{"width": 32, "height": 32, "fov_deg": 50}},
                "background": [1, 1, 1], "shard_format": {format}}}"#
        ),
    );
    let out = dir.join(format!("out_f{format}"));
    bake_ok(&manifest, Some(&out), &[]);
    out.join("cube")
}

/// Format 3 recomputes the rays format 2 stored, to the bit: both supervisions trained on
/// either bake give the same losses at every logged step and the same held-out PSNR and SSIM,
/// digit for digit.
#[test]
fn format_2_and_format_3_bakes_train_to_the_same_digits() {
    let tmp = tempfile::tempdir().unwrap();
    let scenes = [baked_cube(tmp.path(), 2), baked_cube(tmp.path(), 3)];
    for sup in ["mesh", "image"] {
        let cfg = write_config(tmp.path(), sup, &format!("{{{SMALL}, \"steps\": 40}}"));
        let [a, b] = [0, 1].map(|i| {
            let out = tmp.path().join(format!("run_{sup}_{i}"));
            let o = train(&scenes[i], &out, sup, &cfg, &[]);
            assert!(o.status.success(), "{sup}: {}", stderr(&o));
            let mut r = report(&out);
            // Everything but the wall-clock times.
            r["eval"].as_object_mut().unwrap().remove("seconds");
            r
        });
        for key in ["eval", "final_loss"] {
            assert_eq!(a[key].to_string(), b[key].to_string(), "{sup}: {key}");
        }
        let losses = |r: &serde_json::Value| -> Vec<String> {
            r["history"]
                .as_array()
                .unwrap()
                .iter()
                .map(|h| h["loss"].to_string())
                .collect()
        };
        assert_eq!(losses(&a), losses(&b), "{sup}: loss history");
        assert!(a["eval"]["psnr"].as_f64().unwrap() > 10.0, "{sup}: {}", a["eval"]);
    }
}

fn write_config(dir: &Path, name: &str, json: &str) -> PathBuf {
    let p = dir.join(format!("{name}.json"));
    std::fs::write(&p, json).unwrap();
    p
}

/// A small model and short schedule that train in seconds.
const SMALL: &str = r#""model": {"explicit": {"finest_resolution": 64, "log2_table": 14}},
    "batch_rays": 256, "n_strat": 32, "n_shell": 32, "image_samples": 64, "eval_samples": 128,
    "test_every": 5, "occupancy": {"warmup_steps": 20, "update_every": 10, "resolution": 32}"#;

fn train(scene: &Path, out: &Path, supervision: &str, config: &Path, extra: &[&str]) -> std::process::Output {
    train_scene(scene, config, out, &[&["--supervision", supervision], extra].concat())
}

fn report(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

#[test]
fn both_supervisions_train_and_eval_reproduces_the_runs_numbers() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = baked_scene(tmp.path());
    for sup in ["mesh", "image"] {
        let cfg = write_config(tmp.path(), sup, &format!("{{{SMALL}, \"steps\": 150}}"));
        let untrained_cfg = write_config(tmp.path(), &format!("{sup}0"), &format!("{{{SMALL}, \"steps\": 1}}"));
        let out = tmp.path().join(format!("run_{sup}"));
        let o = train(&scene, &out, sup, &cfg, &[]);
        assert!(o.status.success(), "{sup}: {}", stderr(&o));
        let r = report(&out);
        let hist = r["history"].as_array().unwrap();
        let first = hist.first().unwrap()["loss"]["total"].as_f64().unwrap();
        let last = r["final_loss"]["total"].as_f64().unwrap();
        assert!(last < 0.5 * first, "{sup}: the loss must fall: {first} -> {last}");
        // One step of training is the untrained model's score; 150 must beat it clearly.
        let out0 = tmp.path().join(format!("run_{sup}0"));
        assert!(train(&scene, &out0, sup, &untrained_cfg, &[]).status.success());
        let (p, p0) = (
            r["eval"]["psnr"].as_f64().unwrap(),
            report(&out0)["eval"]["psnr"].as_f64().unwrap(),
        );
        assert!(p > p0 + 2.0, "{sup}: held-out PSNR {p0} -> {p}");
        // The JSON line on stdout, and `eval` on the checkpoint gives the same numbers.
        let line: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
        assert_eq!(line["psnr"], r["eval"]["psnr"]);
        let eval = || {
            run(&[
                "eval",
                "--checkpoint",
                out.to_str().unwrap(),
                "--scene",
                scene.to_str().unwrap(),
            ])
        };
        let e = eval();
        assert!(e.status.success(), "{}", stderr(&e));
        let ej: serde_json::Value = serde_json::from_str(stdout(&e).trim()).unwrap();
        assert_eq!(ej["views"], 4);
        assert!((ej["psnr"].as_f64().unwrap() - p).abs() < 1e-9, "{ej} vs {p}");
        assert!((ej["ssim"].as_f64().unwrap() - r["eval"]["ssim"].as_f64().unwrap()).abs() < 1e-9);
        // The same folder under another scene's name: eval refuses to compare the two.
        let record = scene.join("scene.json");
        let text = std::fs::read_to_string(&record).unwrap();
        let mut other: serde_json::Value = serde_json::from_str(&text).unwrap();
        let name = other["scene"].as_str().unwrap().to_string();
        other["scene"] = format!("not_{name}").into();
        std::fs::write(&record, other.to_string()).unwrap();
        let e = eval();
        std::fs::write(&record, text).unwrap();
        assert!(!e.status.success());
        assert!(
            stderr(&e).contains(&format!("the checkpoint is of scene {name}"))
                && stderr(&e).contains(&format!("not_{name}")),
            "{}",
            stderr(&e)
        );
        // The baked depth maps give the geometry metrics; training moves the silhouette onto
        // the mesh's.
        assert_eq!(ej["geometry"], r["eval"]["geometry"]);
        let iou = |r: &serde_json::Value| r["eval"]["geometry"]["silhouette_iou"].as_f64().unwrap();
        assert!(
            iou(&r) > iou(&report(&out0)) && iou(&r) <= 1.0,
            "{sup}: IoU {} -> {}",
            iou(&report(&out0)),
            iou(&r)
        );
        // Rendering at another resolution writes one PNG per camera.
        let renders = tmp.path().join(format!("renders_{sup}"));
        let g = run(&[
            "render",
            "--checkpoint",
            out.to_str().unwrap(),
            "--cameras",
            scene.join("cameras.json").to_str().unwrap(),
            "--out",
            renders.to_str().unwrap(),
            "--res",
            "48",
            "--samples",
            "64",
        ]);
        assert!(g.status.success(), "{}", stderr(&g));
        let img = image::open(renders.join("render_019.png")).unwrap();
        assert_eq!((img.width(), img.height()), (48, 48));
        // No samples, or an image no camera list may have, is refused with the argument named.
        let cameras = scene.join("cameras.json");
        for (args, needle) in [
            (vec!["render", "--res", "0"], "--res 0: image size 0x"),
            (vec!["render", "--res", "70000"], "larger than 65535 pixels"),
            (vec!["render", "--samples", "0"], "--samples must be at least 1"),
            (vec!["eval", "--samples", "0"], "--samples must be at least 1"),
        ] {
            let mut cmd = args.clone();
            cmd.extend(["--checkpoint", out.to_str().unwrap()]);
            match args[0] {
                "render" => cmd.extend([
                    "--cameras",
                    cameras.to_str().unwrap(),
                    "--out",
                    renders.to_str().unwrap(),
                ]),
                _ => cmd.extend(["--scene", scene.to_str().unwrap()]),
            }
            let g = run(&cmd);
            assert!(!g.status.success(), "{args:?} succeeded");
            assert!(stderr(&g).contains(needle), "{args:?}: {}", stderr(&g));
        }
    }
}

#[test]
fn image_supervision_with_depth_trains_its_depth_term() {
    // REFERENCE §7's depth-supervised baseline: the depth term is reported and falls.
    let tmp = tempfile::tempdir().unwrap();
    let scene = baked_scene(tmp.path());
    let cfg = write_config(
        tmp.path(),
        "d",
        &format!("{{{SMALL}, \"steps\": 80, \"depth_weight\": 0.1}}"),
    );
    let out = tmp.path().join("run");
    let o = train(&scene, &out, "image", &cfg, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r = report(&out);
    let first = r["history"][0]["loss"]["integral"].as_f64().unwrap();
    let last = r["final_loss"]["integral"].as_f64().unwrap();
    assert!(first > 0.0 && last < first, "depth loss {first} -> {last}");
}

#[test]
fn a_nan_stops_the_run_keeps_the_last_checkpoint_and_resume_matches_the_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = baked_scene(tmp.path());
    let cfg = write_config(
        tmp.path(),
        "c",
        &format!("{{{SMALL}, \"steps\": 40, \"checkpoint_every\": 20}}"),
    );
    let straight = tmp.path().join("straight");
    assert!(train(&scene, &straight, "mesh", &cfg, &[]).status.success());

    // A NaN injected into step 25's loss: the run stops, says where, keeps step 20.
    let crashed = tmp.path().join("crashed");
    let mut args = vec![
        "train-scene",
        "--scene",
        scene.to_str().unwrap(),
        "--supervision",
        "mesh",
    ];
    args.extend([
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        crashed.to_str().unwrap(),
        "--quiet",
        "--inject-nan-at-step",
        "25",
    ]);
    let o = no_panic(&args, std::process::Command::new(bin()).args(&args).output().unwrap());
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.contains("diverged at step 25") && err.contains("not finite"),
        "{err}"
    );
    assert!(
        err.contains("step_00000020"),
        "the message names the last good checkpoint: {err}"
    );
    assert!(!crashed.join("report.json").exists());
    let latest = std::fs::read_to_string(crashed.join("checkpoints/latest")).unwrap();
    assert_eq!(latest.trim(), "step_00000020");

    // A fresh run into the folder is refused (it would mix its checkpoints with these, or start
    // over where --resume was meant), and the run is left as it was.
    let o = train(&scene, &crashed, "mesh", &cfg, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("already holds a run") && stderr(&o).contains("step_00000020"),
        "{}",
        stderr(&o)
    );
    let latest = std::fs::read_to_string(crashed.join("checkpoints/latest")).unwrap();
    assert_eq!(latest.trim(), "step_00000020");
    // Resuming with other options is refused, each named, and leaves the run as it was.
    let o = train(&scene, &crashed, "image", &cfg, &["--resume", "--steps", "50"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(
        err.contains(r#"supervision: "mesh", asked "image""#) && err.contains("steps: 40, asked 50"),
        "{err}"
    );
    let latest = std::fs::read_to_string(crashed.join("checkpoints/latest")).unwrap();
    assert_eq!(latest.trim(), "step_00000020");
    // Resuming continues the same run: the final model is bit-identical to the straight run's.
    let o = train(&scene, &crashed, "mesh", &cfg, &["--resume"]);
    assert!(o.status.success(), "{}", stderr(&o));
    // (The record files hold random parameter ids, so the tensors are compared, not the bytes.)
    let device = burn::tensor::Device::flex();
    let params = |dir: &Path| {
        let ck = load_checkpoint(&dir.join("checkpoints/step_00000040"), &device).unwrap();
        let mut v = to_vec(ck.model.table.val());
        for l in ck.model.density.iter().chain(&ck.model.color) {
            v.extend(to_vec(l.weight.val()));
        }
        v
    };
    let (a, b) = (params(&straight), params(&crashed));
    assert_eq!(a.len(), b.len());
    assert!(a == b, "resumed model differs from the uninterrupted one");
    assert_eq!(report(&straight)["eval"]["psnr"], report(&crashed)["eval"]["psnr"]);

    // --force replaces a run: a shorter one leaves none of the old run's checkpoints behind.
    let short = write_config(
        tmp.path(),
        "short",
        &format!("{{{SMALL}, \"steps\": 10, \"checkpoint_every\": 5}}"),
    );
    let o = train(&scene, &straight, "mesh", &short, &["--force"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut left: Vec<String> = std::fs::read_dir(straight.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(left, ["latest", "step_00000005", "step_00000010"]);
    assert_eq!(report(&straight)["steps"], 10);
    // ... but only once the new run's options hold: a typo costs nothing.
    let bad = write_config(tmp.path(), "bad", r#"{"batch_rays": 0}"#);
    let o = train(&scene, &straight, "mesh", &bad, &["--force"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("batch_rays must be positive"), "{}", stderr(&o));
    assert_eq!(report(&straight)["steps"], 10, "the replaced run is still there");
}

#[test]
fn bad_training_inputs_get_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = baked_scene(tmp.path());
    let out = tmp.path().join("run");
    // An unknown option.
    let cfg = write_config(tmp.path(), "typo", r#"{"stepz": 10}"#);
    let o = train(&scene, &out, "mesh", &cfg, &[]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("typo.json") && stderr(&o).contains("unknown field `stepz`"),
        "{}",
        stderr(&o)
    );
    // An invalid value.
    let cfg = write_config(tmp.path(), "zero", r#"{"batch_rays": 0}"#);
    let o = train(&scene, &out, "mesh", &cfg, &[]);
    assert!(stderr(&o).contains("batch_rays must be positive"), "{}", stderr(&o));
    // A time limit that would never end the run, or end it before its first step.
    let cfg = write_config(tmp.path(), "no_time", r#"{"max_seconds": 0}"#);
    let o = train(&scene, &out, "mesh", &cfg, &[]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("max_seconds 0 must be a positive"),
        "{}",
        stderr(&o)
    );
    let o = train(&scene, &out, "mesh", &cfg, &["--seconds", "nan"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("max_seconds NaN must be a positive"),
        "{}",
        stderr(&o)
    );
    // A folder that is not a baked scene.
    let cfg = write_config(tmp.path(), "ok", &format!("{{{SMALL}, \"steps\": 2}}"));
    let o = train(tmp.path(), &out, "mesh", &cfg, &[]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("scene.json"), "{}", stderr(&o));
    // A shard with one flipped bit in its data (the same length, so every offset still fits)
    // is caught by its checksum before any step, for either supervision.
    let shard = scene.join("shards/shard_0000.safetensors");
    let good = std::fs::read(&shard).unwrap();
    let mut flipped = good.clone();
    let mid = flipped.len() / 2;
    flipped[mid] ^= 0x10;
    std::fs::write(&shard, &flipped).unwrap();
    for supervision in ["mesh", "image"] {
        let run_dir = tmp.path().join(format!("flipped_{supervision}"));
        let o = train(&scene, &run_dir, supervision, &cfg, &[]);
        assert!(!o.status.success(), "{supervision}: trained on a corrupt shard");
        let err = stderr(&o);
        assert!(
            err.contains("shard_0000.safetensors") && err.contains("checksum"),
            "{supervision}: {err}"
        );
        assert!(
            !run_dir.join("checkpoints").exists(),
            "{supervision}: wrote a checkpoint"
        );
    }
    std::fs::write(&shard, &good).unwrap();
    // A truncated shard is named.
    let mut bytes = good;
    bytes.truncate(bytes.len() / 2);
    std::fs::write(&shard, bytes).unwrap();
    let o = train(&scene, &out, "mesh", &cfg, &[]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("shard_0000.safetensors"), "{}", stderr(&o));
    // Training manifests whose runs would share a folder, or leave theirs, are refused whole.
    let scene_rel = scene.strip_prefix(tmp.path()).unwrap().to_str().unwrap();
    for (name, body, needle) in [
        (
            "twice",
            format!(
                r#""scenes": ["{scene_rel}"], "runs": [{{"name": "a", "config": {{}}}}, {{"name": "a", "config": {{}}}}]"#
            ),
            "runs[1].name: run name a is also used by runs[0]",
        ),
        (
            "escape",
            format!(r#""scenes": ["{scene_rel}"], "runs": [{{"name": "../a", "config": {{}}}}]"#),
            "runs[0].name: run name \"../a\" must be a folder name",
        ),
        (
            "same_folder",
            format!(
                r#""scenes": ["{scene_rel}", "elsewhere/{}"], "runs": [{{"name": "a", "config": {{}}}}]"#,
                scene.file_name().unwrap().to_str().unwrap()
            ),
            "scenes[1]",
        ),
    ] {
        let m = tmp.path().join(format!("{name}.json"));
        std::fs::write(&m, format!(r#"{{"name": "{name}", "out": "runs_{name}", {body}}}"#)).unwrap();
        let o = run(&["train-scene", "--manifest", m.to_str().unwrap(), "--quiet"]);
        assert!(!o.status.success(), "{name}");
        assert!(stderr(&o).contains(needle), "{name}: {}", stderr(&o));
        assert!(
            !tmp.path().join(format!("runs_{name}")).exists(),
            "{name} trained something"
        );
    }
    // The shipped training manifests pass those checks ('+' and '^' are fine in a run name):
    // with --steps 0 each run stops at the configuration check, not at the manifest's.
    for entry in std::fs::read_dir(repo().join("manifests/train")).unwrap() {
        let m = entry.unwrap().path();
        let o = run(&[
            "train-scene",
            "--manifest",
            m.to_str().unwrap(),
            "--steps",
            "0",
            "--out",
            tmp.path().join("shipped").to_str().unwrap(),
            "--quiet",
        ]);
        assert!(
            !stderr(&o).contains(".name:") && !stderr(&o).contains("scenes["),
            "{}: {}",
            m.display(),
            stderr(&o)
        );
    }
    // eval on a folder without a checkpoint.
    let o = run(&[
        "eval",
        "--checkpoint",
        tmp.path().to_str().unwrap(),
        "--scene",
        scene.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no checkpoint here"), "{}", stderr(&o));
}

#[test]
fn the_auto_model_is_as_fine_as_the_pixels() {
    // The checker cube's 32×32 views (fx 34.3) on a sphere of radius 2.7: the nearest camera
    // is about 0.97 from the cube, so a pixel covers 0.97 / 34.3 of the 2-wide cube and the
    // finest level rounds up from about 70 to 128, whatever the shell's thickness (a finer
    // level was tried and lost 0.9 dB at a 330 s budget on car_000; BENCHMARKS.md).
    let tmp = tempfile::tempdir().unwrap();
    let scene = baked_scene(tmp.path());
    for thickness in [None, Some(0.05)] {
        let extra = thickness.map(|t| format!(", \"thickness\": {t}")).unwrap_or_default();
        let cfg = write_config(
            tmp.path(),
            "auto",
            &format!(
                r#"{{"model": "auto", "steps": 1, "eval_samples": 16, "batch_rays": 64, "test_every": 5{extra}}}"#
            ),
        );
        let out = tmp.path().join(format!("auto_{thickness:?}"));
        let o = train(&scene, &out, "mesh", &cfg, &[]);
        assert!(o.status.success(), "{}", stderr(&o));
        let line: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
        assert_eq!(
            line["finest_resolution"].as_f64().unwrap().round(),
            128.0,
            "{thickness:?}: {line}"
        );
        assert_eq!(line["log2_table"].as_u64().unwrap(), 14, "{line}");
    }
}
