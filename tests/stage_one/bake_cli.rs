//! The `bake`, `inspect` and `lock` commands end to end on temporary folders: outputs, the
//! depth-renderer and SRN layouts, determinism across thread counts, incremental reruns,
//! atomicity under `kill -9`, and a clear message for every kind of bad input.

use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::common::*;
use mesh2nerf::dataset::files::read_depth_exr;
use mesh2nerf::dataset::shard::{RayBatch, ShardReader};

fn generated(dir: &Path) -> std::path::PathBuf {
    let data = dir.join("data");
    let o = run(&["generate", "--out", data.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    data
}

#[test]
fn default_manifest_bakes_every_scene_with_consistent_files() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let manifest = repo().join("manifests/default.json");
    // The real default manifest, generated data included, into a temporary output folder.
    bake_ok(&manifest, Some(&out), &[]);
    for scene in [
        "car_000",
        "car_001",
        "car_002",
        "car_003",
        "checker_cube",
        "uv_sphere",
        "plain_torus",
    ] {
        let s = out.join(scene);
        let rec: serde_json::Value = serde_json::from_slice(&std::fs::read(s.join("scene.json")).unwrap()).unwrap();
        assert_eq!(rec["counts"]["views"], 50);
        assert_eq!(rec["counts"]["rays"], 50 * 128 * 128);
        assert!(
            rec["counts"]["hit_rays"].as_u64().unwrap() > 50 * 1000,
            "{scene} hardly hits"
        );
        assert!(!rec["inputs"].as_object().unwrap().is_empty());
        for v in [0, 49] {
            for f in [
                format!("color_{v:03}.png"),
                format!("depth_{v:03}.exr"),
                format!("cam_RT_{v:03}.txt"),
                format!("rgb/{v:06}.png"),
                format!("pose/{v:06}.txt"),
            ] {
                assert!(s.join(&f).is_file(), "{scene}/{f} missing");
            }
        }
        assert!(
            s.join("cam_K.txt").is_file() && s.join("intrinsics.txt").is_file() && s.join("cameras.json").is_file()
        );
    }
    // Per-view files agree with the shard: depth EXR = hit_t[:, 0], PNG = clamped hit_rgb.
    let s = out.join("car_000");
    let mut shard = ShardReader::open(&s.join("shards/shard_0000.safetensors")).unwrap();
    shard.verify().unwrap();
    let mesh_sha = mesh2nerf::fsio::sha256_file(&repo().join("data/default/cars/car_000.obj")).unwrap();
    assert_eq!(
        shard.metadata["mesh_sha256"], mesh_sha,
        "the shard names the mesh file it was baked from"
    );
    let hit_t = shard.read_f32("hit_t").unwrap();
    let rgb = shard.read_f32("hit_rgb").unwrap();
    let mut rays = RayBatch::default();
    shard.read_geometry(0, 128 * 128, &mut rays).unwrap();
    let pixel: Vec<u32> = rays.pixel.iter().flatten().copied().collect();
    let k = shard.info("hit_t").unwrap().shape[1];
    let (w, h, depth) = read_depth_exr(&s.join("depth_000.exr")).unwrap();
    assert_eq!((w, h), (128, 128));
    let png = image::open(s.join("color_000.png")).unwrap().to_rgb16();
    for i in 0..(128 * 128) {
        assert_eq!(pixel[3 * i], 0);
        let (x, y) = (pixel[3 * i + 1], pixel[3 * i + 2]);
        assert_eq!((y * 128 + x) as usize, i, "rays are in row-major pixel order");
        assert_eq!(depth[i].to_bits(), hit_t[k * i].to_bits(), "depth pixel {i}");
        let p = png.get_pixel(x, y).0;
        for c in 0..3 {
            // hit_rgb is f16 in the shard; the PNG was quantised from the f32 colour.
            let v = p[c] as f32 / 65535.0;
            assert!(
                (v - rgb[3 * i + c].clamp(0.0, 1.0)).abs() < 2e-3,
                "pixel {i} channel {c}: {v} vs {}",
                rgb[3 * i + c]
            );
        }
    }
    // The background of the SRN+depth-renderer default is white, as the manifest says.
    let miss = (0..128 * 128)
        .find(|&i| hit_t[k * i].is_infinite())
        .expect("some background");
    assert_eq!(png.get_pixel(pixel[3 * miss + 1], pixel[3 * miss + 2]).0, [65535; 3]);
    // `inspect` summarises the folder and verifies every checksum.
    let o = run(&["inspect", s.to_str().unwrap()]);
    assert!(
        o.status.success() && stdout(&o).contains("all shard checksums ok"),
        "{}",
        stdout(&o)
    );
    // The shard is readable by safetensors + numpy alone, and self-consistent.
    let r = python_json(
        "read_shard.py",
        &[s.join("shards/shard_0000.safetensors").to_str().unwrap()],
    );
    assert_eq!(r["rays"], 16 * 128 * 128, "16 views of 128² fill a 2^18-ray shard");
    assert_eq!(r["failed"], serde_json::json!([]));
    // So are the surface samples, and they lie on the surface the rays hit.
    let r = python_json("read_surface.py", &[s.to_str().unwrap()]);
    assert_eq!(r["points"], 65536);
    assert_eq!(r["failed"], serde_json::json!([]));
}

/// Format 3 drops the per-ray origins, directions and pixels of format 2 and recomputes them
/// from each view's camera: the Rust reader and the numpy reader users get must give format 2's
/// stored values to the bit (both hit kernels made them), every other tensor is unchanged, and
/// the shard is 36 bytes a ray at K = 4, S = 64 against 72.
#[test]
fn format_3_recomputes_the_rays_format_2_stored_to_the_bit() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path());
    let mesh = data.join("cars/car_001.glb");
    let shard_of = |format: u32, hits: &str| {
        let name = format!("f{format}{hits}");
        let defaults = format!(
            r#"{{"shard_format": {format}, "cameras": {{"rig": "sphere", "n_views": 5, "radius": 2.7}},
                "intrinsics": {{"width": 48, "height": 40, "fx": 61.37, "fy": 58.123, "cx": 23.1, "cy": 21.7}},
                "shard_max_rays": 4000}}"#
        );
        let m = write_manifest(dir.path(), &name, &[("car", &mesh)], &defaults);
        let out = dir.path().join(&name);
        bake_ok(&m, Some(&out), &["--hits", hits]);
        let rec: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("car/scene.json")).unwrap()).unwrap();
        let o = run(&["inspect", out.join("car").to_str().unwrap()]);
        assert!(
            o.status.success() && stdout(&o).contains(&format!("shards of format mesh2nerf-shard/{format}")),
            "{}",
            stdout(&o)
        );
        (out.join("car/shards"), rec)
    };
    for hits in ["camera", "bvh"] {
        let (f2, rec2) = shard_of(2, hits);
        let (f3, rec3) = shard_of(3, hits);
        // Two views of 48x40 a shard: the second shard starts at view 2, so the view index is
        // the scene's, not the shard's.
        assert_eq!(rec3["shards"].as_array().unwrap().len(), 3);
        for i in 0..3 {
            let file = format!("shard_{i:04}.safetensors");
            let (mut a, mut b) = (
                ShardReader::open(&f2.join(&file)).unwrap(),
                ShardReader::open(&f3.join(&file)).unwrap(),
            );
            assert_eq!((a.format(), b.format()), ("mesh2nerf-shard/2", "mesh2nerf-shard/3"));
            assert!(!b.tensors.contains_key("dirs") && !b.tensors.contains_key("pixel"));
            b.check_ray_layout(4).unwrap();
            let n = a.n_rows();
            assert_eq!(n, b.n_rows());
            let (mut ra, mut rb) = (RayBatch::default(), RayBatch::default());
            a.read_rays(0, n, 4, &mut ra).unwrap();
            b.read_rays(0, n, 4, &mut rb).unwrap();
            let bits = |v: &[[f32; 3]]| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<u32>>();
            assert_eq!(bits(&ra.dirs), bits(&rb.dirs), "{hits} shard {i}: directions");
            assert_eq!(bits(&ra.origins), bits(&rb.origins), "{hits} shard {i}: origins");
            assert_eq!(ra.pixel, rb.pixel, "{hits} shard {i}: pixels");
            assert_eq!(ra.pixel[0][0], 2 * i as u32);
            // A range that starts mid-view reads the same rays as the whole.
            let mut part = RayBatch::default();
            b.read_rays(1000, n - 1100, 4, &mut part).unwrap();
            assert_eq!(part.dirs[..], rb.dirs[1000..n - 100]);
            assert_eq!(part.pixel[..], rb.pixel[1000..n - 100]);
            for t in ["hit_t", "hit_rgb", "hit_normal", "sample_alpha"] {
                assert_eq!(a.read_raw(t).unwrap(), b.read_raw(t).unwrap(), "{hits} shard {i}: {t}");
            }
            let r = python_json(
                "read_shard.py",
                &[f3.join(&file).to_str().unwrap(), f2.join(&file).to_str().unwrap()],
            );
            assert_eq!(r["failed"], serde_json::json!([]), "{r}");
            // The scene record holds the same cameras as the shard.
            let cams = b.cameras.as_ref().unwrap();
            for (v, pose) in cams.poses.iter().enumerate() {
                let rows: [[f64; 4]; 4] =
                    serde_json::from_value(rec3["cam2world"][cams.first_view + v].clone()).unwrap();
                assert_eq!(rows, pose.rows(), "{hits} shard {i} view {v}");
            }
            for same in ["same_origins", "same_dirs", "same_pixel", "same_hit_t", "cameras"] {
                assert!(r["checked"].as_array().unwrap().contains(&same.into()), "{r}");
            }
        }
        let per_ray = |rec: &serde_json::Value| rec["bytes"]["per_ray"].as_f64().unwrap();
        // 36 bytes a ray plus each shard's header and its two views' cameras (256 bytes).
        assert!(per_ray(&rec2) > 72.0 && per_ray(&rec2) < 74.5, "{}", per_ray(&rec2));
        assert!(per_ray(&rec3) > 36.0 && per_ray(&rec3) < 38.5, "{}", per_ray(&rec3));
    }
}

#[test]
fn python_recomputes_the_baked_alphas_from_sample_t() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path());
    let m = write_manifest(
        dir.path(),
        "m",
        &[("car", &data.join("cars/car_000.obj"))],
        r#"{"samples": {"store_sample_t": true, "alpha": "first_hit"}}"#,
    );
    bake_ok(&m, None, &[]);
    let r = python_json(
        "read_shard.py",
        &[dir
            .path()
            .join("out/car/shards/shard_0000.safetensors")
            .to_str()
            .unwrap()],
    );
    assert!(r["checked"]
        .as_array()
        .unwrap()
        .contains(&serde_json::json!("alpha_recomputed")));
    assert_eq!(r["failed"], serde_json::json!([]));
    assert!(
        r["alpha_fraction"].as_f64().unwrap() > 0.05,
        "shell samples are opaque: {r}"
    );
}

#[test]
fn the_alpha_shortcut_bakes_the_same_bits_as_drawing_every_sample() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path());
    let mesh = data.join("cars/car_002.obj");
    let mut bits = Vec::new();
    for store in [false, true] {
        let name = format!("m{store}");
        let defaults = format!(
            r#"{{"samples": {{"store_sample_t": {store}}}, "intrinsics": {{"width": 64, "height": 64, "fov_deg": 50}}}}"#
        );
        let m = write_manifest(dir.path(), &name, &[("car", &mesh)], &defaults);
        let out = dir.path().join(&name);
        bake_ok(&m, Some(&out), &[]);
        let mut r = ShardReader::open(&out.join("car/shards/shard_0000.safetensors")).unwrap();
        bits.push(r.read_raw("sample_alpha").unwrap());
    }
    assert!(bits[0].iter().any(|&b| b != 0));
    assert_eq!(bits[0], bits[1]);
}

#[test]
fn output_is_identical_for_one_and_two_threads() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path());
    let scenes = [
        ("car", data.join("cars/car_001.glb")),
        ("cube", data.join("primitives/checker_cube.obj")),
    ];
    let refs: Vec<(&str, &Path)> = scenes.iter().map(|(n, p)| (*n, p.as_path())).collect();
    let m = write_manifest(
        dir.path(),
        "m",
        &refs,
        r#"{"layouts": ["depth_renderer", "srn"], "shard_max_rays": 1000, "samples": {"store_sample_t": true}}"#,
    );
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    for (out, threads) in [(&a, "1"), (&b, "2")] {
        bake_ok(&m, Some(out), &["--threads", threads]);
    }
    // Several shards per scene (1000 rays each: one 32x24 view per shard).
    assert!(a.join("car/shards/shard_0002.safetensors").is_file());
    assert_same_output(&a, &b);
}

#[test]
fn reruns_skip_unchanged_scenes_and_rebake_changed_ones() {
    let dir = tempfile::tempdir().unwrap();
    let obj = dir.path().join("cube.obj");
    std::fs::write(&obj, CUBE_OBJ).unwrap();
    let tex_obj = dir.path().join("tex.obj");
    std::fs::write(&tex_obj, format!("mtllib tex.mtl\nusemtl m\n{CUBE_OBJ}")).unwrap();
    std::fs::write(dir.path().join("tex.mtl"), "newmtl m\nKd 0.5 0.5 0.5\n").unwrap();
    let m = write_manifest(dir.path(), "m", &[("a", &obj), ("b", &tex_obj)], "");
    let bake = |extra: &[&str]| {
        let mut args = vec!["bake", "--manifest", m.to_str().unwrap()];
        args.extend_from_slice(extra);
        let o = run(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        stderr(&o)
    };
    let first = bake(&[]);
    assert!(first.contains("baked a") && first.contains("baked b"), "{first}");
    let second = bake(&[]);
    assert!(
        second.contains("up to date a") && second.contains("up to date b"),
        "{second}"
    );
    // A changed MTL (an input the mesh pulled in) rebakes only its scene.
    std::fs::write(dir.path().join("tex.mtl"), "newmtl m\nKd 0.25 0.5 0.5\n").unwrap();
    let third = bake(&[]);
    assert!(third.contains("up to date a") && third.contains("baked b"), "{third}");
    let forced = bake(&["--force"]);
    assert!(forced.contains("baked a") && forced.contains("baked b"), "{forced}");
    // --quiet prints nothing at all.
    let o = run(&["bake", "--manifest", m.to_str().unwrap(), "--quiet"]);
    assert!(o.status.success() && o.stderr.is_empty() && o.stdout.is_empty());
}

#[test]
fn killed_bakes_leave_no_partial_scene_and_a_rerun_completes_it_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path());
    let names: Vec<String> = (0..4).map(|i| format!("car_{i:03}")).collect();
    let files: Vec<std::path::PathBuf> = (0..4)
        .map(|i| data.join(format!("cars/car_{i:03}.{}", if i % 2 == 0 { "obj" } else { "glb" })))
        .collect();
    let scenes: Vec<(&str, &Path)> = names
        .iter()
        .map(String::as_str)
        .zip(files.iter().map(|p| p.as_path()))
        .collect();
    let m = write_manifest(
        dir.path(),
        "m",
        &scenes,
        r#"{"cameras": {"rig": "sphere", "n_views": 12, "radius": 2.7}, "intrinsics": {"width": 96, "height": 96, "fov_deg": 50}}"#,
    );
    let reference = dir.path().join("reference");
    bake_ok(&m, Some(&reference), &[]);
    let target = dir.path().join("killed");
    for delay_ms in [30u64, 120, 250, 400, 600, 900] {
        let mut child = std::process::Command::new(bin())
            .args([
                "bake",
                "--manifest",
                m.to_str().unwrap(),
                "--out",
                target.to_str().unwrap(),
                "--quiet",
                "--force",
            ])
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(delay_ms));
        let _ = child.kill(); // SIGKILL
        let _ = child.wait();
        // Whatever is there is complete: every scene folder has its scene.json and every shard
        // it lists, with the recorded checksum.
        for entry in std::fs::read_dir(&target).into_iter().flatten().flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') {
                continue; // temporaries are never read and are swept by the next run
            }
            let rec: mesh2nerf::dataset::SceneRecord =
                serde_json::from_slice(&std::fs::read(entry.path().join("scene.json")).unwrap()).unwrap();
            for s in &rec.shards {
                let mut r = ShardReader::open(&entry.path().join(&s.file)).unwrap();
                assert_eq!(r.metadata["data_blake3"], s.data_blake3);
                r.verify().unwrap();
            }
        }
    }
    bake_ok(&m, Some(&target), &[]);
    assert_same_output(&reference, &target);
}

#[test]
fn single_mesh_bake_with_a_camera_list() {
    let dir = tempfile::tempdir().unwrap();
    let obj = dir.path().join("cube.obj");
    std::fs::write(&obj, CUBE_OBJ).unwrap();
    // Two cameras on +z and +x looking at the origin, OpenCV axes (y down).
    let cams = r#"{"width": 16, "height": 16, "fx": 20, "fy": 20, "cx": 8, "cy": 8, "cam2world_opencv": [
        [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 3], [0, 0, 0, 1]],
        [[0, 0, -1, 3], [0, -1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]]]}"#;
    std::fs::write(dir.path().join("cams.json"), cams).unwrap();
    let out = dir.path().join("out");
    let o = run(&[
        "bake",
        "--mesh",
        obj.to_str().unwrap(),
        "--cameras",
        dir.path().join("cams.json").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--shading",
        "unlit",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // The cube normalises to [-1, 1]^3; the camera at distance 3 sees its face at distance 2.
    let (_, _, depth) = read_depth_exr(&out.join("cube/depth_000.exr")).unwrap();
    let centre = depth[8 * 16 + 8];
    let d = mesh2nerf::camera::Intrinsics {
        width: 16,
        height: 16,
        fx: 20.0,
        fy: 20.0,
        cx: 8.0,
        cy: 8.0,
    };
    let ray = mesh2nerf::camera::pixel_ray(
        &d,
        &mesh2nerf::geom::Pose::from_rows([
            [1.0, 0.0, 0.0, 0.0],
            [0.0, -1.0, 0.0, 0.0],
            [0.0, 0.0, -1.0, 3.0],
            [0.0, 0.0, 0.0, 1.0],
        ])
        .unwrap(),
        8,
        8,
    );
    assert!((centre - 2.0 / ray.dir.z.abs()).abs() < 1e-5, "{centre}");
    let rt = std::fs::read_to_string(out.join("cube/cam_RT_001.txt")).unwrap();
    assert_eq!(rt.lines().count(), 3);
    // Unlit with no material: white where it hits.
    let png = image::open(out.join("cube/color_000.png")).unwrap().to_rgb16();
    assert_eq!(png.get_pixel(8, 8).0, [65535; 3]);
    // A camera list with a non-rigid matrix is refused with a message naming it.
    std::fs::write(
        dir.path().join("bad.json"),
        cams.replace("[1, 0, 0, 0], [0, -1", "[2, 0, 0, 0], [0, -1"),
    )
    .unwrap();
    let o = run(&[
        "bake",
        "--mesh",
        obj.to_str().unwrap(),
        "--cameras",
        dir.path().join("bad.json").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("bad.json")
            && stderr(&o).contains("cam2world_opencv[0]")
            && stderr(&o).contains("rotation"),
        "{}",
        stderr(&o)
    );
}

/// One bad input of each kind beside a good scene: each bad scene fails with a message naming
/// its file and problem, the good one bakes, the exit code is 1, and no partial output remains.
#[test]
fn every_kind_of_bad_input_gets_a_clear_error_and_the_rest_bakes() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let w = |name: &str, bytes: &[u8]| {
        let p = d.join(name);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(&p, bytes).unwrap();
        p
    };
    let good = w("good.obj", CUBE_OBJ.as_bytes());
    let out_of_range = w("out_of_range.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n");
    let garbage = w("garbage.obj", b"v 0 0 0\nv 1 0 zz\nf 1 2 3\n");
    let nan = w("nan.obj", b"v 0 0 0\nv 1 0 0\nv 0 NaN 0\nf 1 2 3\n");
    let inf = w("inf.obj", b"v 0 0 0\nv 1 0 0\nv 0 inf 0\nf 1 2 3\n");
    let empty = w("empty.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n");
    // Files cut off mid-vertex and mid-face, as a truncated download would be.
    let cut_vertex = w("cut_vertex.obj", b"v 0 0 0\nv 1 0 0\nv 0 1");
    let cut_face = w("cut_face.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2");
    let no_mtl = w("no_mtl.obj", format!("mtllib missing.mtl\n{CUBE_OBJ}").as_bytes());
    w("missing_tex.mtl", b"newmtl m\nmap_Kd textures/nothere.png\n");
    let missing_tex = w(
        "missing_tex.obj",
        format!("mtllib missing_tex.mtl\nusemtl m\n{CUBE_OBJ}").as_bytes(),
    );
    w("corrupt_tex.mtl", b"newmtl m\nmap_Kd corrupt.png\n");
    w("corrupt.png", b"\x89PNG\r\n\x1a\nthis is not really a png");
    let corrupt_tex = w(
        "corrupt_tex.obj",
        format!("mtllib corrupt_tex.mtl\nusemtl m\n{CUBE_OBJ}").as_bytes(),
    );
    let unreadable = d.join("a_folder.obj");
    std::fs::create_dir_all(&unreadable).unwrap();
    let missing = d.join("does_not_exist.obj");
    // glTF: a URI escaping the folder, a truncated GLB, a broken JSON, a short buffer.
    w("secret.bin", &[0u8; 36]);
    let escape = w(
        "gltf/escape.gltf",
        br#"{"asset": {"version": "2.0"}, "buffers": [{"uri": "../secret.bin", "byteLength": 36}]}"#,
    );
    let glb = std::fs::read(shared_meshes().join("khronos-BoxTextured/glTF-Binary/BoxTextured.glb")).unwrap();
    let truncated = w("truncated.glb", &glb[..glb.len() / 2]);
    let broken_json = w("broken.gltf", br#"{"asset": {"version": "2.0"}, "meshes": [ "#);
    w("short.bin", &[0u8; 10]);
    let short = w(
        "short.gltf",
        br#"{"asset": {"version": "2.0"}, "buffers": [{"uri": "short.bin", "byteLength": 36}]}"#,
    );
    let unknown_ext = w("model.ply", b"ply\n");

    let cases: Vec<(&str, &Path, Vec<&str>)> = vec![
        ("out_of_range", &out_of_range, vec!["out_of_range.obj"]),
        ("garbage", &garbage, vec!["garbage.obj", "not a valid OBJ"]),
        ("nan", &nan, vec!["nan.obj", "vertex 2", "non-finite"]),
        ("inf", &inf, vec!["inf.obj", "vertex 2", "non-finite"]),
        ("empty", &empty, vec!["empty.obj", "no triangles"]),
        (
            "cut_vertex",
            &cut_vertex,
            vec!["cut_vertex.obj", "not a valid OBJ", "position"],
        ),
        ("cut_face", &cut_face, vec!["cut_face.obj", "no triangles"]),
        ("no_mtl", &no_mtl, vec!["no_mtl.obj", "missing.mtl", "cannot be loaded"]),
        (
            "missing_tex",
            &missing_tex,
            vec!["missing_tex.obj", "nothere.png", "cannot read"],
        ),
        (
            "corrupt_tex",
            &corrupt_tex,
            vec!["corrupt_tex.obj", "corrupt.png", "cannot decode"],
        ),
        ("unreadable", &unreadable, vec!["a_folder.obj", "cannot read"]),
        ("missing", &missing, vec!["does_not_exist.obj", "No such file"]),
        ("escape", &escape, vec!["escape.gltf", "../secret.bin", "escapes"]),
        ("truncated", &truncated, vec!["truncated.glb", "not a valid glTF"]),
        ("broken_json", &broken_json, vec!["broken.gltf", "not a valid glTF"]),
        ("short", &short, vec!["short.gltf", "truncated"]),
        (
            "unknown_ext",
            &unknown_ext,
            vec!["model.ply", "unsupported mesh format"],
        ),
    ];
    let mut scenes: Vec<(&str, &Path)> = vec![("good", good.as_path())];
    scenes.extend(cases.iter().map(|(n, p, _)| (*n, *p)));
    let m = write_manifest(d, "m", &scenes, "");
    let o = run(&["bake", "--manifest", m.to_str().unwrap()]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("baked good"), "{err}");
    assert!(
        err.contains(&format!("1 baked, 0 up to date, {} failed", cases.len())),
        "{err}"
    );
    for (name, _, needles) in &cases {
        let line = err
            .lines()
            .find(|l| l.starts_with(&format!("FAILED {name}:")))
            .unwrap_or_else(|| panic!("no failure line for {name}:\n{err}"));
        for n in needles {
            assert!(line.contains(n), "{name}: {line:?} should mention {n:?}");
        }
        assert!(!d.join("out").join(name).exists(), "{name} left output behind");
    }
    // The scenes' lock files (OUT/.mesh2nerf-locks/) and the failed scenes' reasons for the
    // index (OUT/.mesh2nerf-failed/, one per failed scene) are the only other entries.
    let leftovers: Vec<_> = std::fs::read_dir(d.join("out"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name())
        .filter(|n| n != mesh2nerf::dataset::store::LOCK_DIR && n != mesh2nerf::dataset::index::FAILED_DIR)
        .collect();
    assert_eq!(leftovers.len(), 1, "only the good scene's folder: {leftovers:?}");
    for (name, _, _) in &cases {
        let f = mesh2nerf::dataset::index::failure_path(&d.join("out"), name);
        assert!(f.is_file(), "no failure record for {name}");
    }

    // --quiet drops the progress and per-scene lines, not the failures: each still gets its line.
    let o = run(&["bake", "--manifest", m.to_str().unwrap(), "--quiet"]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert_eq!(err.lines().count(), cases.len(), "one line per failed scene:\n{err}");
    for (name, _, needles) in &cases {
        let line = err
            .lines()
            .find(|l| l.starts_with(&format!("failed {name}:")))
            .unwrap_or_else(|| panic!("--quiet: no failure line for {name}:\n{err}"));
        for n in needles {
            assert!(line.contains(n), "--quiet, {name}: {line:?} should mention {n:?}");
        }
    }
}

#[test]
fn a_top_level_error_names_its_cause_once() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("does_not_exist.obj");
    let rays = dir.path().join("rays.npy");
    std::fs::write(&rays, b"").unwrap();
    let out = dir.path().join("out");
    let o = run(&[
        "raycast",
        "--mesh",
        missing.to_str().unwrap(),
        "--rays",
        rays.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("does_not_exist.obj"), "{err}");
    assert_eq!(err.matches("No such file").count(), 1, "{err}");
    // A file where the output folder should be: the folder's name, and the cause once.
    let blocker = dir.path().join("blocker");
    std::fs::write(&blocker, b"x").unwrap();
    let cube = dir.path().join("cube.obj");
    std::fs::write(&cube, CUBE_OBJ).unwrap();
    let m = write_manifest(dir.path(), "m", &[("c", &cube)], "");
    let o = run(&[
        "bake",
        "--manifest",
        m.to_str().unwrap(),
        "--out",
        blocker.to_str().unwrap(),
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("blocker"), "{err}");
    assert_eq!(err.matches("File exists").count(), 1, "{err}");
}

#[test]
fn thread_counts_outside_1_to_4096_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let cube = dir.path().join("cube.obj");
    std::fs::write(&cube, CUBE_OBJ).unwrap();
    let m = write_manifest(dir.path(), "m", &[("c", &cube)], "");
    for (n, needle) in [
        ("0", "--threads must be at least 1"),
        ("100000000", "--threads 100000000 is more than 4096"),
    ] {
        let o = run(&["bake", "--manifest", m.to_str().unwrap(), "--threads", n]);
        assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
        assert!(stderr(&o).contains(needle), "{}", stderr(&o));
        assert!(!dir.path().join("out").exists(), "--threads {n} baked something");
    }
}

#[test]
fn manifest_errors_exit_2_and_name_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let obj = dir.path().join("c.obj");
    std::fs::write(&obj, CUBE_OBJ).unwrap();
    let m = write_manifest(
        dir.path(),
        "m",
        &[("c", &obj)],
        r#"{"samples": {"thickness": 0.01, "tickness": 2}}"#,
    );
    let o = run(&["bake", "--manifest", m.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("m.json") && stderr(&o).contains("unknown field `tickness`"),
        "{}",
        stderr(&o)
    );
    let m = write_manifest(dir.path(), "n", &[("c", &obj)], r#"{"samples": {"thickness": -1}}"#);
    let o = run(&["bake", "--manifest", m.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("n.json") && stderr(&o).contains("samples.thickness"),
        "{}",
        stderr(&o)
    );
    // An external-dataset manifest without its data root says how to give one.
    let o = run(&[
        "bake",
        "--manifest",
        repo().join("manifests/shapenet-cars-srn.json").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("--data-root") && stderr(&o).contains("MESH2NERF_DATA_ROOT"),
        "{}",
        stderr(&o)
    );
    // Usage errors are exit code 2 too.
    assert_eq!(run(&["bake"]).status.code(), Some(2));
    assert_eq!(run(&["bake", "--mesh", obj.to_str().unwrap()]).status.code(), Some(2));
}

#[test]
fn the_lock_pins_inputs_and_bake_refuses_a_changed_one() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::create_dir_all(d.join("manifests")).unwrap();
    std::fs::write(d.join("cube.obj"), format!("mtllib cube.mtl\nusemtl m\n{CUBE_OBJ}")).unwrap();
    std::fs::write(d.join("cube.mtl"), "newmtl m\nKd 1 0 0\n").unwrap();
    write_manifest(&d.join("manifests"), "m", &[("cube", &d.join("cube.obj"))], "");
    let lock = d.join("datasets.lock");
    let o = run_in(d, &["lock", "--update"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&lock).unwrap();
    assert!(text.contains("cube.obj") && text.contains("cube.mtl"), "{text}");
    assert!(run_in(d, &["lock", "--check"]).status.success());
    let o = run_in(d, &["bake", "--manifest", "manifests/m.json", "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    // Change the MTL: the check names it, and bake refuses the scene.
    std::fs::write(d.join("cube.mtl"), "newmtl m\nKd 0 1 0\n").unwrap();
    let o = run_in(d, &["lock", "--check"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("cube.mtl"), "{}", stderr(&o));
    let o = run_in(d, &["bake", "--manifest", "manifests/m.json"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("cube.mtl") && stderr(&o).contains("pins"),
        "{}",
        stderr(&o)
    );
    // `lock` needs one of its two modes, and says so.
    let o = run_in(d, &["lock"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("<--check|--update>"), "{}", stderr(&o));
    // A lock that is no longer JSON: both modes stop, name it and say how to start anew.
    std::fs::write(&lock, "{").unwrap();
    for mode in ["--check", "--update"] {
        let o = run_in(d, &["lock", mode]);
        assert_eq!(o.status.code(), Some(2), "{mode}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("datasets.lock cannot be read") && stderr(&o).contains("delete it"),
            "{mode}: {}",
            stderr(&o)
        );
        assert_eq!(
            std::fs::read_to_string(&lock).unwrap(),
            "{",
            "{mode} left the lock as it was"
        );
    }
}

#[test]
fn inspect_reports_a_corrupt_shard() {
    let dir = tempfile::tempdir().unwrap();
    let obj = dir.path().join("c.obj");
    std::fs::write(&obj, CUBE_OBJ).unwrap();
    let m = write_manifest(dir.path(), "m", &[("c", &obj)], "");
    bake_ok(&m, None, &[]);
    let shard = dir.path().join("out/c/shards/shard_0000.safetensors");
    let o = run(&["inspect", shard.to_str().unwrap()]);
    assert!(
        o.status.success() && stdout(&o).contains("checksum ok"),
        "{}",
        stdout(&o)
    );
    let mut bytes = std::fs::read(&shard).unwrap();
    let n = bytes.len();
    bytes[n - 3] ^= 0xff;
    std::fs::write(&shard, bytes).unwrap();
    let o = run(&["inspect", shard.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("shard_0000.safetensors") && stderr(&o).contains("checksum"),
        "{}",
        stderr(&o)
    );
}

/// `--hits camera` (the default: each triangle tests the pixels it projects onto) and `--hits
/// bvh` (a K-hit query per ray) bake the same files, byte for byte, on real textured meshes with
/// the Blender fixtures' cameras (2 threads, so tiles of several views interleave).
#[test]
fn both_hit_kernels_bake_identical_files() {
    let dir = tempfile::tempdir().unwrap();
    for (name, rel) in [
        (
            "milk-truck-glb",
            "khronos-CesiumMilkTruck/glTF-Binary/CesiumMilkTruck.glb",
        ),
        ("kenney-sedan", "kenney-car-kit/obj/sedan.obj"),
    ] {
        let mesh = shared_meshes().join(rel);
        let cams = repo().join("tests/fixtures/blender").join(name).join("cameras.json");
        let outs: Vec<PathBuf> = ["camera", "bvh"]
            .iter()
            .map(|kernel| {
                let out = dir.path().join(format!("{name}-{kernel}"));
                let o = run(&[
                    "bake",
                    "--mesh",
                    mesh.to_str().unwrap(),
                    "--cameras",
                    cams.to_str().unwrap(),
                    "--out",
                    out.to_str().unwrap(),
                    "--threads",
                    "2",
                    "--quiet",
                    "--hits",
                    kernel,
                ]);
                assert!(o.status.success(), "{name} --hits {kernel}: {}", stderr(&o));
                out
            })
            .collect();
        assert_same_output(&outs[0], &outs[1]);
    }
}

/// A scene baked in format 2 (committed: `tests/fixtures/format2/`, written by the format-2
/// writer with `"shard_format": 2`, its record without the `shard_format` field that records
/// before format 3 lack) still reads: `inspect` verifies it and names its format, and its rays
/// are those of a fresh format-3 bake of the same manifest, to the bit.
#[test]
fn a_committed_format_2_scene_still_reads_and_matches_a_format_3_bake() {
    let fixture = repo().join("tests/fixtures/format2");
    let o = run(&["inspect", fixture.join("cube").to_str().unwrap()]);
    assert!(
        o.status.success()
            && stdout(&o).contains("shards of format mesh2nerf-shard/2")
            && stdout(&o).contains("all shard checksums ok"),
        "{}{}",
        stdout(&o),
        stderr(&o)
    );
    let old = mesh2nerf::dataset::SceneRecord::read(&fixture.join("cube")).unwrap();
    assert_eq!(old.config.shard_format, 2, "a record without the field is format 2");
    // The same manifest in format 3, baked outside the repository (no lock there).
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(fixture.join("cube.obj"), dir.path().join("cube.obj")).unwrap();
    let text = std::fs::read_to_string(fixture.join("manifest.json")).unwrap();
    let mut manifest: serde_json::Value = serde_json::from_str(&text).unwrap();
    manifest["defaults"]["shard_format"] = 3.into();
    let m = dir.path().join("manifest.json");
    std::fs::write(&m, manifest.to_string()).unwrap();
    bake_ok(&m, None, &[]);
    let new = mesh2nerf::dataset::SceneRecord::read(&dir.path().join("out/cube")).unwrap();
    assert_eq!(new.config.shard_format, 3);
    assert_eq!(old.shards.len(), new.shards.len());
    for (a, b) in old.shards.iter().zip(&new.shards) {
        let mut ra = ShardReader::open(&fixture.join("cube").join(&a.file)).unwrap();
        let mut rb = ShardReader::open(&dir.path().join("out/cube").join(&b.file)).unwrap();
        let n = ra.n_rows();
        let (mut x, mut y) = (RayBatch::default(), RayBatch::default());
        ra.read_rays(0, n, 4, &mut x).unwrap();
        rb.read_rays(0, n, 4, &mut y).unwrap();
        assert!(x.hit_t.iter().any(|t| t.is_infinite()), "the fixture has misses");
        assert_eq!(x, y, "{}", a.file);
        assert_eq!(
            ra.read_raw("sample_alpha").unwrap(),
            rb.read_raw("sample_alpha").unwrap()
        );
    }
    assert!(
        new.bytes.per_ray < 0.6 * old.bytes.per_ray,
        "{} vs {}",
        new.bytes.per_ray,
        old.bytes.per_ray
    );
}
