//! Mesh supervision where the training rays are sparse and the test cameras new (issue 28), in
//! a small form of the sweep's worst cell: a shared Kenney car baked at 32×32 from 24 views,
//! tested on 8 views of another rig (closer, other directions) that no run sees.
//!
//! With the per-ray losses alone, mesh supervision lost this cell to image supervision (the field
//! was a cloud of points along the training rays); with the surface points it wins. Both are
//! trained here for the same number of steps (an image step costs more, so equal steps favour
//! image supervision), and the assertions say which way each gap goes. `make sparse-rays` runs
//! the full case (64×64, 48 views, 240 s each).

use std::path::{Path, PathBuf};

use crate::common::*;

/// Bakes the sedan into `dir/out/sedan` with `n_views` views at `radius`, 32×32.
fn bake_sedan(dir: &Path, n_views: usize, radius: f64) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let sedan = shared_meshes().join("kenney-car-kit/obj/sedan.obj");
    let manifest = write_manifest(
        dir,
        "sedan",
        &[("sedan", &sedan)],
        &format!(
            r#"{{"cameras": {{"rig": "sphere", "n_views": {n_views}, "radius": {radius}}},
                "intrinsics": {{"width": 32, "height": 32, "fov_deg": 60}},
                "shading": {{"model": "phong", "preset": "abo"}},
                "background": [1, 1, 1]}}"#
        ),
    );
    bake_ok(&manifest, None, &[]);
    dir.join("out/sedan")
}

/// Trains `config` (a JSON object's fields) on `scene` and evaluates it on `rig`:
/// (PSNR, silhouette IoU).
fn train_and_test(tmp: &Path, name: &str, scene: &Path, rig: &Path, config: &str) -> (f64, f64) {
    let cfg = tmp.join(format!("{name}.json"));
    std::fs::write(
        &cfg,
        format!(r#"{{"steps": 200, "eval_samples": 400, "eval_views": 2, "batch_rays": 512, {config}}}"#),
    )
    .unwrap();
    let out = tmp.join(name);
    let o = train_scene(scene, &cfg, &out, &[]);
    assert!(o.status.success(), "{name}: {}", stderr(&o));
    let o = run(&[
        "eval",
        "--checkpoint",
        out.to_str().unwrap(),
        "--scene",
        rig.to_str().unwrap(),
        "--other-rig",
    ]);
    assert!(o.status.success(), "{name}: eval: {}", stderr(&o));
    let e: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(e["views"], 8, "{name}: every view of the other rig is evaluated");
    (
        e["psnr"].as_f64().unwrap(),
        e["geometry"]["silhouette_iou"].as_f64().unwrap(),
    )
}

#[test]
fn mesh_supervision_beats_image_supervision_on_a_new_rig_from_sparse_rays() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = bake_sedan(&tmp.path().join("train"), 24, 2.7);
    let rig = bake_sedan(&tmp.path().join("rig"), 8, 2.4);
    let mesh = train_and_test(tmp.path(), "mesh", &scene, &rig, r#""supervision": "mesh""#);
    let rays = train_and_test(
        tmp.path(),
        "rays",
        &scene,
        &rig,
        r#""supervision": "mesh", "surface_points": 0, "surface_grid": false"#,
    );
    let image = train_and_test(tmp.path(), "image", &scene, &rig, r#""supervision": "image""#);
    let gaps = format!("PSNR / IoU on the other rig: mesh {mesh:?}, mesh rays only {rays:?}, image {image:?}");
    eprintln!("{gaps}");
    // The surface points are what closes the gap: without them the mesh loses.
    assert!(mesh.0 > rays.0 + 1.0, "{gaps}");
    assert!(mesh.0 > image.0 + 0.5 && mesh.1 >= image.1, "{gaps}");
}

#[test]
fn a_scene_without_or_with_broken_surface_samples_is_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    let sedan = shared_meshes().join("kenney-car-kit/obj/sedan.obj");
    let defaults = r#"{"cameras": {"rig": "sphere", "n_views": 10, "radius": 2.7},
                       "intrinsics": {"width": 16, "height": 16, "fov_deg": 60}}"#;
    let manifest = write_manifest(tmp.path(), "plain", &[("sedan", &sedan)], defaults);
    bake_ok(&manifest, None, &[]);
    let scene = tmp.path().join("out/sedan");
    let surface = scene.join("surface.safetensors");
    assert!(surface.is_file(), "a bake writes the surface samples by default");
    let cfg = tmp.path().join("few.json");
    std::fs::write(&cfg, r#"{"steps": 2, "eval_samples": 32, "batch_rays": 64}"#).unwrap();
    let train = |out: &str, cfg: &Path| train_scene(&scene, cfg, &tmp.path().join(out), &[]);
    assert!(train("ok", &cfg).status.success());

    // A flipped byte in the samples: refused before anything trains, naming the file.
    let good = std::fs::read(&surface).unwrap();
    let mut bad = good.clone();
    *bad.last_mut().unwrap() ^= 0x40;
    std::fs::write(&surface, &bad).unwrap();
    let o = train("corrupt", &cfg);
    assert!(
        !o.status.success() && stderr(&o).contains("surface.safetensors"),
        "{}",
        stderr(&o)
    );
    assert!(!tmp.path().join("corrupt/checkpoints").exists());
    std::fs::write(&surface, &good).unwrap();

    // A scene baked without them (samples.surface 0, as scenes baked before they existed): the
    // error says what to do; the per-ray losses alone still train.
    let manifest = write_manifest(
        tmp.path(),
        "none",
        &[("sedan", &sedan)],
        &defaults.replace("}}", r#"}, "samples": {"surface": 0}}"#),
    );
    bake_ok(&manifest, None, &[]);
    assert!(!surface.exists(), "samples.surface 0 writes no surface file");
    let o = train("missing", &cfg);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("no surface samples") && e.contains("rebake"),
        "{e}"
    );
    let rays_only = tmp.path().join("rays.json");
    std::fs::write(
        &rays_only,
        r#"{"steps": 2, "eval_samples": 32, "batch_rays": 64, "surface_points": 0, "surface_grid": false}"#,
    )
    .unwrap();
    let o = train("rays", &rays_only);
    assert!(o.status.success(), "{}", stderr(&o));
}
