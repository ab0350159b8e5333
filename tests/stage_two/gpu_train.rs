//! `train-scene`, `eval` and `render` with `--device wgpu` (feature `gpu-train`: burn's wgpu
//! backend), on any adapter, Mesa's lavapipe included (see tests/stage_one/gpu.rs for how
//! `make test` provides one). Each run is checked against the CPU's run of the same encoding:
//! the fused kernels (CubeCL's on the GPU, `field::cube`) and the plain burn twins, the same
//! function in another backend's float arithmetic, close but not equal.

use std::path::Path;

use crate::common::*;

fn report(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

#[test]
fn train_scene_on_the_gpu_follows_the_cpu() {
    if gpu_or_skip("train_scene_on_the_gpu_follows_the_cpu").is_none() {
        return;
    }
    follows_the_cpu("wgpu");
}

/// `--device cuda` (feature `gpu-cuda`): where the CUDA driver, NVRTC and a device are there,
/// the run follows the CPU's as wgpu's does; where not, it fails before anything is written and
/// says which part is missing.
#[cfg(feature = "gpu-cuda")]
#[test]
fn train_scene_on_cuda_follows_the_cpu_or_says_why_not() {
    match mesh2nerf::field::cuda::probe() {
        Ok(name) => {
            eprintln!("CUDA device: {name}");
            follows_the_cpu("cuda");
        }
        Err(why) => {
            // The device is asked for before the scene is read: no scene is needed to see it.
            let tmp = tempfile::tempdir().unwrap();
            let out = tmp.path().join("run");
            let scene = tmp.path().join("no-scene");
            let o = run(&[
                "train-scene",
                "--scene",
                scene.to_str().unwrap(),
                "--supervision",
                "mesh",
                "--steps",
                "1",
                "--out",
                out.to_str().unwrap(),
                "--device",
                "cuda",
            ]);
            assert!(!o.status.success());
            assert!(stderr(&o).contains(&why.to_string()), "{}", stderr(&o));
            assert!(!out.exists(), "nothing written");
        }
    }
}

/// 10 steps of each supervision on `device` against the CPU's run, with the fused hash grid
/// (both supervisions) and its plain twin (mesh supervision).
fn follows_the_cpu(device: &str) {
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
    for (encoding, sup) in [("fused", "mesh"), ("fused", "image"), ("plain", "mesh")] {
        let cfg = tmp.path().join(format!("small_{encoding}.json"));
        std::fs::write(
            &cfg,
            r#"{"model": {"explicit": {"finest_resolution": 32, "log2_table": 12}}, "encoding": "ENCODING",
                "batch_rays": 128, "n_strat": 16, "n_shell": 16, "n_front": 8, "surface_points": 512,
                "image_samples": 32, "eval_samples": 64, "test_every": 5, "steps": 10,
                "occupancy": {"warmup_steps": 10, "update_every": 10, "resolution": 16}}"#
                .replace("ENCODING", encoding),
        )
        .unwrap();
        let sup_name = format!("{sup} ({encoding})");
        let run_on = |device: &str| {
            let out = tmp.path().join(format!("{sup}_{encoding}_{device}"));
            let o = train_scene(&scene, &cfg, &out, &["--supervision", sup, "--device", device]);
            assert!(o.status.success(), "{sup_name} on {device}: {}", stderr(&o));
            (out, report(&tmp.path().join(format!("{sup}_{encoding}_{device}"))))
        };
        let (cpu_out, cpu) = run_on("cpu");
        let (gpu_out, gpu) = run_on(device);
        assert_eq!(
            (cpu["device"].as_str(), gpu["device"].as_str()),
            (Some("cpu"), Some(device))
        );
        // The hash tables the two runs trained, read back on the CPU: the encoding's gradient
        // is what moves them, so a wrong GPU gradient (an index, a weight) moves them elsewhere
        // by about their own size, where the same function in other roundings stays close.
        let table = |out: &Path| {
            let ck = mesh2nerf::train::checkpoint::load_checkpoint(out, &burn::tensor::Device::flex()).unwrap();
            mesh2nerf::field::to_vec(ck.model.table.val())
        };
        let tables = rel(&table(&cpu_out), &table(&gpu_out));
        eprintln!("{sup_name}: hash table, GPU from CPU (relative L2): {tables:.2e}");
        assert!(
            tables < 0.05,
            "{sup_name}: the GPU's table is {tables:.3e} (relative) from the CPU's"
        );
        let loss = |r: &serde_json::Value| r["final_loss"]["total"].as_f64().unwrap();
        let psnr = |r: &serde_json::Value| r["eval"]["psnr"].as_f64().unwrap();
        let first = gpu["history"][0]["loss"]["total"].as_f64().unwrap();
        eprintln!(
            "{sup_name}: loss cpu {} gpu {} (first {first}); PSNR cpu {} gpu {}",
            loss(&cpu),
            loss(&gpu),
            psnr(&cpu),
            psnr(&gpu)
        );
        assert!(
            loss(&gpu) < first,
            "{sup_name}: the GPU run's loss must fall: {first} -> {}",
            loss(&gpu)
        );
        // On lavapipe the two agree to 1e-5 of the loss and 1e-5 dB; a GPU's float arithmetic
        // (fused multiply-adds, other reduction orders) may move them more.
        assert!(
            (loss(&gpu) - loss(&cpu)).abs() <= 0.01 * loss(&cpu),
            "{sup_name}: final loss {} on the GPU, {} on the CPU",
            loss(&gpu),
            loss(&cpu)
        );
        assert!(
            (psnr(&gpu) - psnr(&cpu)).abs() <= 0.1,
            "{sup_name}: PSNR {} against {}",
            psnr(&gpu),
            psnr(&cpu)
        );
        // The checkpoint is backend-independent: `eval` on the CPU scores the GPU's model as the
        // run did on the GPU.
        for device in ["cpu", device] {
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
                "{sup_name}: eval on {device} {p} against the run's {}",
                psnr(&gpu)
            );
        }
    }
}

/// Relative L2 distance of `b` from `a`.
fn rel(a: &[f32], b: &[f32]) -> f64 {
    let d: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    let n: f64 = a.iter().map(|&x| (x as f64).powi(2)).sum();
    (d / n.max(1e-30)).sqrt()
}

/// The 16-bit RGB pixels of a PNG.
fn png_pixels(p: &Path) -> Vec<u16> {
    image::open(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .into_rgb16()
        .into_raw()
}

/// `train-cars`, `reconstruct`, `sample`, and `eval --srn` and `render` of a reconstruction,
/// with `--device wgpu`: train_cars.rs's tiny generator (prior and U-Net steps of its own) is
/// trained on each device and the GPU's follows the CPU's; a reconstruction on the GPU scores
/// what the CPU's does; a GPU run resumes on the CPU (a checkpoint belongs to no device).
#[test]
fn the_generator_trains_reconstructs_and_samples_on_the_gpu() {
    use crate::autodecode::baked;
    use crate::train_cars::{eval_srn, final_state, manifest, prior_check, reconstruct, render, sample, train_cars};
    if gpu_or_skip("the_generator_trains_reconstructs_and_samples_on_the_gpu").is_none() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    baked(dir, &["cube", "sphere", "torus"]);
    let m = manifest(dir, "memory", 1.0);
    for device in ["cpu", "wgpu"] {
        let o = train_cars(
            &m,
            &dir.join(device),
            "mesh",
            &["--iterations", "8", "--device", device],
        );
        assert!(o.status.success(), "train-cars on {device}: {}", stderr(&o));
    }
    let (cpu, gpu) = (final_state(&dir.join("cpu/mesh")), final_state(&dir.join("wgpu/mesh")));
    assert_eq!((cpu.0, gpu.0), (8, 8));
    let (decoder, average) = (rel(&cpu.1 .0, &gpu.1 .0), rel(&cpu.1 .1, &gpu.1 .1));
    let (cu, gu) = (cpu.2.unwrap(), gpu.2.unwrap());
    let unet = rel(&cu.0, &gu.0);
    let codes = rel(&cpu.3.concat(), &gpu.3.concat());
    eprintln!("relative distance GPU to CPU after 8 iterations: decoder {decoder:.2e}, its average {average:.2e}, U-Net {unet:.2e}, codes {codes:.2e}");
    // The GPU runs CubeCL's triplane lookup with burn's decoder where the CPU runs one fused
    // kernel of both: the same function, other roundings (atomic sums in any order), which
    // Adam's normalised steps carry along.
    for (what, d) in [
        ("decoder", decoder),
        ("decoder average", average),
        ("U-Net", unet),
        ("codes", codes),
    ] {
        assert!(d < 0.05, "{what}: the GPU run is {d:.3e} (relative) from the CPU's");
    }
    // Reconstruction from view 2 of the validation cube's SRN folder, on each device, from
    // the GPU-trained generator.
    bake_ok(&dir.join("val.json"), None, &[]);
    let srn = dir.join("out/val-cube");
    let generator = dir.join("wgpu/mesh");
    let mut mse = Vec::new();
    for device in ["cpu", "wgpu"] {
        let out = dir.join(format!("recon-{device}"));
        let o = reconstruct(&generator, &srn, &out, "guided", &["--device", device]);
        assert!(o.status.success(), "reconstruct on {device}: {}", stderr(&o));
        let r: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
        mse.push([0, 1].map(|i| r["mse"][i].as_f64().unwrap()));
    }
    eprintln!(
        "reconstruction MSE before and after fine-tuning: CPU {:?}, GPU {:?}",
        mse[0], mse[1]
    );
    for i in 0..2 {
        assert!(
            (mse[0][i] - mse[1][i]).abs() <= 0.01 * mse[0][i],
            "reconstruction MSE {i}: {:?} on the CPU, {:?} on the GPU",
            mse[0],
            mse[1]
        );
    }
    // The GPU's reconstruction scored and rendered on either device.
    let mut psnr = Vec::new();
    let mut renders = Vec::new();
    for device in ["cpu", "wgpu"] {
        let recon = dir.join("recon-wgpu");
        let o = eval_srn(&recon, &srn, &["--device", device]);
        assert!(o.status.success(), "eval --srn on {device}: {}", stderr(&o));
        let e: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
        psnr.push(e["psnr"].as_f64().unwrap());
        let out = dir.join(format!("render-{device}"));
        let o = render(
            &recon,
            &srn.join("cameras.json"),
            &out,
            &["--samples", "16", "--device", device],
        );
        assert!(o.status.success(), "render on {device}: {}", stderr(&o));
        renders.push(png_pixels(&out.join("render_002.png")));
    }
    assert!(
        (psnr[0] - psnr[1]).abs() <= 0.05,
        "eval --srn: {psnr:?} on the CPU and the GPU"
    );
    let worst = renders[0]
        .iter()
        .zip(&renders[1])
        .map(|(a, b)| a.abs_diff(*b))
        .max()
        .unwrap();
    assert!(
        worst <= 256,
        "render: a pixel differs by {worst}/65535 between the CPU and the GPU"
    );
    // Unconditional samples on the GPU.
    let samples = dir.join("samples");
    let o = sample(&generator, &samples, &["--device", "wgpu"]);
    assert!(o.status.success(), "sample on the GPU: {}", stderr(&o));
    assert!(samples.join("sample_01/frame_01.png").is_file() && samples.join("turntables.png").is_file());
    let o = prior_check(&generator, &["--device", "wgpu"]);
    assert!(o.status.success(), "prior-check on the GPU: {}", stderr(&o));
    // The GPU's run goes on on the CPU.
    let o = train_cars(
        &m,
        &dir.join("wgpu"),
        "mesh",
        &["--iterations", "10", "--resume", "--device", "cpu"],
    );
    assert!(o.status.success(), "resumed on the CPU: {}", stderr(&o));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(generator.join("report.json")).unwrap()).unwrap();
    assert_eq!(
        (r["device"].as_str(), r["resumed_from"].as_u64()),
        (Some("cpu"), Some(8)),
        "{r}"
    );
    assert_eq!(final_state(&generator).0, 10);
}
