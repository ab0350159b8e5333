//! `train-scene`, `eval` and `render` with `--device wgpu` (feature `gpu-train`: burn's wgpu
//! backend), on any adapter, Mesa's lavapipe included (see tests/stage_one/gpu.rs for how
//! `make test` provides one). On the GPU the fused CPU kernels give way to their plain burn
//! twins, so the run is checked against the CPU's run of the plain twin: the same function in
//! another backend's float arithmetic, close but not equal.

use std::path::Path;

use crate::common::*;

fn report(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

#[test]
fn train_scene_on_the_gpu_follows_the_cpus_plain_twin() {
    if gpu_or_skip("train_scene_on_the_gpu_follows_the_cpus_plain_twin").is_none() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    assert!(run(&["generate", "--out", data.to_str().unwrap()]).status.success());
    let manifest = write_manifest(
        tmp.path(),
        "cube",
        &[("cube", &data.join("primitives/checker_cube.obj"))],
        r#"{"cameras": {"rig": "sphere", "n_views": 10, "radius": 2.7},
            "intrinsics": {"width": 24, "height": 24, "fov_deg": 50}, "background": [1, 1, 1]}"#,
    );
    bake_ok(&manifest, Some(&tmp.path().join("out")), &[]);
    let scene = tmp.path().join("out/cube");
    let cfg = tmp.path().join("small.json");
    std::fs::write(
        &cfg,
        r#"{"model": {"explicit": {"finest_resolution": 32, "log2_table": 12}}, "encoding": "plain",
            "batch_rays": 128, "n_strat": 16, "n_shell": 16, "n_front": 8, "surface_points": 512,
            "image_samples": 32, "eval_samples": 64, "test_every": 5, "steps": 10,
            "occupancy": {"warmup_steps": 10, "update_every": 10, "resolution": 16}}"#,
    )
    .unwrap();
    for sup in ["mesh", "image"] {
        let run_on = |device: &str| {
            let out = tmp.path().join(format!("{sup}_{device}"));
            let o = train_scene(&scene, &cfg, &out, &["--supervision", sup, "--device", device]);
            assert!(o.status.success(), "{sup} on {device}: {}", stderr(&o));
            (out, report(&tmp.path().join(format!("{sup}_{device}"))))
        };
        let (_, cpu) = run_on("cpu");
        let (gpu_out, gpu) = run_on("wgpu");
        let loss = |r: &serde_json::Value| r["final_loss"]["total"].as_f64().unwrap();
        let psnr = |r: &serde_json::Value| r["eval"]["psnr"].as_f64().unwrap();
        let first = gpu["history"][0]["loss"]["total"].as_f64().unwrap();
        eprintln!(
            "{sup}: loss cpu {} gpu {} (first {first}); PSNR cpu {} gpu {}",
            loss(&cpu),
            loss(&gpu),
            psnr(&cpu),
            psnr(&gpu)
        );
        assert!(
            loss(&gpu) < first,
            "{sup}: the GPU run's loss must fall: {first} -> {}",
            loss(&gpu)
        );
        // On lavapipe the two agree to 1e-5 of the loss and 1e-5 dB; a GPU's float arithmetic
        // (fused multiply-adds, other reduction orders) may move them more.
        assert!(
            (loss(&gpu) - loss(&cpu)).abs() <= 0.01 * loss(&cpu),
            "{sup}: final loss {} on the GPU, {} on the CPU",
            loss(&gpu),
            loss(&cpu)
        );
        assert!(
            (psnr(&gpu) - psnr(&cpu)).abs() <= 0.1,
            "{sup}: PSNR {} against {}",
            psnr(&gpu),
            psnr(&cpu)
        );
        // The checkpoint is backend-independent: `eval` on the CPU scores the GPU's model as the
        // run did on the GPU.
        for device in ["cpu", "wgpu"] {
            let e = run(&[
                "eval",
                "--checkpoint",
                gpu_out.to_str().unwrap(),
                "--scene",
                scene.to_str().unwrap(),
                "--device",
                device,
            ]);
            assert!(e.status.success(), "eval on {device}: {}", stderr(&e));
            let ej: serde_json::Value = serde_json::from_str(stdout(&e).trim()).unwrap();
            let p = ej["psnr"].as_f64().unwrap();
            assert!(
                (p - psnr(&gpu)).abs() <= 0.05,
                "{sup}: eval on {device} {p} against the run's {}",
                psnr(&gpu)
            );
        }
    }
}
