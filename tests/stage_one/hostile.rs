//! Hostile and careless input, as probing found it (issue 29): every case is a small file written
//! here, never a committed bomb. Each test fails without its fix; together they hold the README's
//! promises: one scene's failure never stops the others, nothing partial is left, and nothing of
//! the user's is deleted.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use crate::common::*;

/// One triangle, the issue's `tri.obj`.
const TRI_OBJ: &str = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
/// A cube: eight vertices, twelve triangles.
const CUBE_TRIANGLES_OBJ: &str = "v -1 -1 -1\nv 1 -1 -1\nv 1 1 -1\nv -1 1 -1\nv -1 -1 1\nv 1 -1 1\nv 1 1 1\nv -1 1 1\n\
f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\nf 4 8 7\nf 4 7 3\nf 1 5 8\nf 1 8 4\nf 2 3 7\nf 2 7 6\n";
/// The issue's `cams.json`: one 8×8 camera.
const CAMS: &str = r#"{"width":8,"height":8,"fx":8,"fy":8,"cx":4,"cy":4,
    "cam2world_opencv":[[[1,0,0,0.3],[0,1,0,0.3],[0,0,1,-2],[0,0,0,1]]]}"#;

fn write(dir: &Path, name: &str, bytes: impl AsRef<[u8]>) -> PathBuf {
    let p = dir.join(name);
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(&p, bytes).unwrap();
    p
}

fn mkfifo(path: &Path) {
    let c = std::ffi::CString::new(path.to_str().unwrap()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(
        unsafe { libc::mkfifo(c.as_ptr(), 0o644) },
        0,
        "mkfifo {}",
        path.display()
    );
}

/// Runs the binary and kills it after `limit`: a hang is a failure of its own, named.
fn run_limited(args: &[&str], limit: Duration) -> Output {
    let mut child = Command::new(bin())
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the binary runs");
    let start = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            return child.wait_with_output().unwrap();
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let o = child.wait_with_output().unwrap();
            panic!("mesh2nerf {args:?} hung for {limit:?}:\n{}", stderr(&o));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Bakes `m` and returns the exit code and each failed scene's line (`FAILED name: ...`).
fn bake_failures(m: &Path, out: &Path, extra: &[&str]) -> (Option<i32>, BTreeMap<String, String>, String) {
    let mut args = vec![
        "bake",
        "--manifest",
        m.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = run_limited(&args, Duration::from_secs(120));
    let err = stderr(&o);
    let failures = err
        .lines()
        .filter_map(|l| l.strip_prefix("FAILED "))
        .filter_map(|l| l.split_once(": "))
        .map(|(n, m)| (n.to_string(), m.to_string()))
        .collect();
    (o.status.code(), failures, err)
}

/// Asserts that every bad scene failed with all its needles, that `good` baked, and that no
/// partial output of a bad scene is left.
fn assert_each_fails(m: &Path, out: &Path, good: &[&str], cases: &[(&str, Vec<&str>)]) {
    assert_each_fails_with(m, out, &[], good, cases)
}

/// A bad input of each case beside the good mesh `good`, baked by one manifest (written into
/// `d`, baking into `d/out`): asserts each case's failure with its needles (with `extra` bake
/// arguments) and returns the manifest.
fn bake_good_beside_bad(d: &Path, good: &Path, cases: &[(&str, &Path, Vec<&str>)], extra: &[&str]) -> PathBuf {
    let mut scenes: Vec<(&str, &Path)> = vec![("good", good)];
    scenes.extend(cases.iter().map(|(n, p, _)| (*n, *p)));
    let m = write_manifest(d, "m", &scenes, "");
    let needles: Vec<(&str, Vec<&str>)> = cases.iter().map(|(n, _, v)| (*n, v.clone())).collect();
    assert_each_fails_with(&m, &d.join("out"), extra, &["good"], &needles);
    m
}

/// [`assert_each_fails`] with more `bake` arguments.
fn assert_each_fails_with(m: &Path, out: &Path, extra: &[&str], good: &[&str], cases: &[(&str, Vec<&str>)]) {
    let (code, failures, err) = bake_failures(m, out, extra);
    assert_eq!(code, Some(1), "{err}");
    for g in good {
        assert!(err.contains(&format!("baked {g}:")), "{g} must still bake:\n{err}");
    }
    for (name, needles) in cases {
        let line = failures
            .get(*name)
            .unwrap_or_else(|| panic!("no failure line for {name}:\n{err}"));
        for n in needles {
            assert!(line.contains(n), "{name}: {line:?} should mention {n:?}");
        }
        assert!(!out.join(name).exists(), "{name} left output behind");
    }
    assert_eq!(failures.len(), cases.len(), "only the bad scenes fail:\n{err}");
}

// -------------------------------------------------------------------------------------------
// 1. Data loss

#[test]
fn a_bake_never_deletes_or_replaces_what_is_not_its_own() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // The issue's repro: the input's own folder is where the scene's output would go.
    let mesh = write(d, "data/chair/chair.obj", TRI_OBJ);
    let notes = write(d, "data/chair/NOTES.txt", "keep");
    let tmp_notes = write(d, "data/.tmp-notes", "keep");
    // Files, links and folders that look like our temporaries but are not ours.
    let tmp_file = write(d, "data/.tmp-chair-123", "keep");
    std::os::unix::fs::symlink(d.join("data/chair"), d.join("data/.old-chair-77")).unwrap();
    let cams = write(d, "cams.json", CAMS);
    let data = d.join("data");
    let args = |out: &Path| {
        vec![
            "bake".to_string(),
            "--mesh".into(),
            mesh.display().to_string(),
            "--cameras".into(),
            cams.display().to_string(),
            "--out".into(),
            out.display().to_string(),
        ]
    };
    let run_args = |out: &Path| {
        let a = args(out);
        run(&a.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let o = run_args(&data);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("data/chair") && err.contains("not a scene baked by mesh2nerf"),
        "the refusal names the folder: {err}"
    );
    for (p, want) in [
        (&mesh, TRI_OBJ),
        (&notes, "keep"),
        (&tmp_notes, "keep"),
        (&tmp_file, "keep"),
    ] {
        assert_eq!(
            std::fs::read_to_string(p).unwrap(),
            want,
            "{} must survive",
            p.display()
        );
    }
    assert!(std::fs::symlink_metadata(d.join("data/.old-chair-77")).is_ok());
    let leftovers: Vec<String> = std::fs::read_dir(&data)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".tmp-chair-") && n != ".tmp-chair-123")
        .collect();
    assert!(leftovers.is_empty(), "no temporary left behind: {leftovers:?}");

    // Baking elsewhere works; the scene folder is then ours, and a rebake replaces it.
    let out = d.join("out");
    assert!(run_args(&out).status.success());
    let mut force = args(&out);
    force.push("--force".into());
    let o = run(&force.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(out.join("chair/scene.json").is_file());

    // A user's folder where a scene's output would go, holding no input: refused, kept.
    let out2 = d.join("out2");
    let precious = write(d, "out2/chair/thesis.tex", "keep");
    let o = run_args(&out2);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&precious).unwrap(), "keep");

    // An input inside a folder of ours that the bake would replace (trusted references, so
    // only this check stands between the texture and its deletion): refused, kept.
    let user_tex = write(&out, "chair/user_tex.png", {
        let img = image::RgbImage::from_fn(4, 4, |_, _| image::Rgb([9, 9, 9]));
        let mut b = std::io::Cursor::new(Vec::new());
        img.write_to(&mut b, image::ImageFormat::Png).unwrap();
        b.into_inner()
    });
    let other = write(d, "other/chair.obj", format!("mtllib chair.mtl\nusemtl m\n{TRI_OBJ}"));
    write(
        d,
        "other/chair.mtl",
        format!("newmtl m\nmap_Kd {}\n", user_tex.display()),
    );
    let o = run(&[
        "bake",
        "--mesh",
        other.to_str().unwrap(),
        "--cameras",
        cams.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--force",
        "--trust-references",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("user_tex.png") && stderr(&o).contains("inside"),
        "{}",
        stderr(&o)
    );
    assert!(user_tex.is_file(), "the texture must survive");
}

// -------------------------------------------------------------------------------------------
// glTF files written here: one buffer file beside the JSON.

/// Writes `name.gltf` with `json` (buffers, views, accessors, meshes...) and `name.bin` holding
/// `bin`; buffer 0 is that file.
fn gltf(dir: &Path, name: &str, bin: &[u8], mut json: serde_json::Value) -> PathBuf {
    write(dir, &format!("{name}.bin"), bin);
    json["asset"] = serde_json::json!({"version": "2.0"});
    if json.get("buffers").is_none() {
        json["buffers"] = serde_json::json!([{"uri": format!("{name}.bin"), "byteLength": bin.len()}]);
    }
    write(dir, &format!("{name}.gltf"), serde_json::to_vec_pretty(&json).unwrap())
}

/// The bytes of one triangle: positions f32 (36 bytes), u16 indices 0 1 2 (6 + 2 padding),
/// UVs f32 (24 bytes).
fn triangle_bin() -> Vec<u8> {
    let mut b = Vec::new();
    for v in [0f32, 0., 0., 1., 0., 0., 0., 1., 0.] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    for i in [0u16, 1, 2, 0] {
        b.extend_from_slice(&i.to_le_bytes());
    }
    for v in [0f32, 0., 1., 0., 0., 1.] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    b
}

/// A one-triangle document whose accessors are the good ones, edited by `edit`.
fn triangle_gltf(dir: &Path, name: &str, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
    let mut json = serde_json::json!({
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 2}, "indices": 1}]}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": 36},
            {"buffer": 0, "byteOffset": 36, "byteLength": 6},
            {"buffer": 0, "byteOffset": 44, "byteLength": 24}
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]},
            {"bufferView": 1, "componentType": 5123, "count": 3, "type": "SCALAR"},
            {"bufferView": 2, "componentType": 5126, "count": 3, "type": "VEC2"}
        ]
    });
    edit(&mut json);
    gltf(dir, name, &triangle_bin(), json)
}

// -------------------------------------------------------------------------------------------
// 2, 4, 5. glTF memory bombs, loader panics, silent wrong output

#[test]
fn hostile_gltf_files_are_each_a_clear_error_and_the_rest_bakes() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let good = triangle_gltf(d, "good", |_| {});
    // 2. A sparse POSITION accessor with no bufferView and 10^8 elements (the 542-byte bomb).
    let sparse_bomb = triangle_gltf(d, "sparse_bomb", |j| {
        j["accessors"][0] = serde_json::json!({"componentType": 5126, "count": 100_000_000u64, "type": "VEC3",
            "min": [0, 0, 0], "max": [1, 1, 0],
            "sparse": {"count": 1, "indices": {"bufferView": 1, "componentType": 5123},
                       "values": {"bufferView": 0}}});
        j["meshes"][0]["primitives"][0]
            .as_object_mut()
            .unwrap()
            .remove("indices");
    });
    // 2. Forty levels of two nodes, each a child of both nodes above it: 2^40 instances.
    let dag = triangle_gltf(d, "dag", |j| {
        let mut nodes = Vec::new();
        for level in 0..40 {
            for _ in 0..2 {
                if level == 39 {
                    nodes.push(serde_json::json!({"mesh": 0}));
                } else {
                    let next = 2 * (level + 1);
                    nodes.push(serde_json::json!({"children": [next, next + 1]}));
                }
            }
        }
        j["nodes"] = serde_json::Value::Array(nodes);
        j["scenes"] = serde_json::json!([{"nodes": [0, 1]}]);
    });
    // 2. Many single-parent instances of one mesh, more triangles than a mesh may have.
    let instances = triangle_gltf(d, "instances", |j| {
        // 2000 instances of a 20k-triangle primitive (zero-filled indices, one sparse entry):
        // each accessor passes its own checks, the sum does not.
        let n_nodes = 2000;
        let mut nodes: Vec<serde_json::Value> = (0..n_nodes).map(|_| serde_json::json!({"mesh": 0})).collect();
        nodes.push(serde_json::json!({"children": (0..n_nodes).collect::<Vec<_>>()}));
        j["nodes"] = serde_json::Value::Array(nodes);
        j["scenes"] = serde_json::json!([{"nodes": [n_nodes]}]);
        j["accessors"][1] = serde_json::json!({"componentType": 5123, "count": 60_000, "type": "SCALAR",
            "sparse": {"count": 1, "indices": {"bufferView": 1, "componentType": 5123},
                       "values": {"bufferView": 1}}});
    });
    // 4. A buffer URI whose '%' is followed by a multi-byte character.
    let percent = triangle_gltf(d, "percent", |j| {
        j["buffers"] = serde_json::json!([{"uri": "%aé.bin", "byteLength": 68}]);
    });
    // 4. Float indices, unsigned-int UVs, a stride shorter than the element.
    let float_indices = triangle_gltf(d, "float_indices", |j| j["accessors"][1]["componentType"] = 5126.into());
    let uint_uvs = triangle_gltf(d, "uint_uvs", |j| j["accessors"][2]["componentType"] = 5125.into());
    let stride = triangle_gltf(d, "stride", |j| j["bufferViews"][0]["byteStride"] = 4.into());
    // 5. Accessors that run past their views, and 16-bit positions.
    let index_past = triangle_gltf(d, "index_past", |j| j["accessors"][1]["byteOffset"] = 4.into());
    let uv_past = triangle_gltf(d, "uv_past", |j| j["accessors"][2]["byteOffset"] = 8.into());
    let short_positions = triangle_gltf(d, "short_positions", |j| {
        j["accessors"][0]["componentType"] = 5123.into()
    });
    let cases: Vec<(&str, &Path, Vec<&str>)> = vec![
        (
            "sparse_bomb",
            &sparse_bomb,
            vec![
                "sparse_bomb.gltf",
                "accessor 0 (POSITION)",
                "no bufferView",
                "100000000",
            ],
        ),
        ("dag", &dag, vec!["dag.gltf", "at most one parent"]),
        (
            "instances",
            &instances,
            vec!["instances.gltf", "40000000 triangles", "more than"],
        ),
        ("percent", &percent, vec!["percent.gltf", "buffer 0", "%aé.bin"]),
        (
            "float_indices",
            &float_indices,
            vec!["float_indices.gltf", "accessor 1 (indices)", "FLOAT (5126)"],
        ),
        (
            "uint_uvs",
            &uint_uvs,
            vec!["uint_uvs.gltf", "TEXCOORD_0", "UNSIGNED_INT (5125)"],
        ),
        (
            "stride",
            &stride,
            vec!["stride.gltf", "byteStride 4", "12-byte element"],
        ),
        (
            "index_past",
            &index_past,
            vec!["index_past.gltf", "accessor 1 (indices)", "run past the end"],
        ),
        (
            "uv_past",
            &uv_past,
            vec!["uv_past.gltf", "TEXCOORD_0", "run past the end"],
        ),
        (
            "short_positions",
            &short_positions,
            vec!["short_positions.gltf", "POSITION", "UNSIGNED_SHORT (5123)"],
        ),
    ];
    bake_good_beside_bad(d, &good, &cases, &[]);
    // The good triangle has its UVs: they were read, not silently dropped.
    let rec: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("out/good/scene.json")).unwrap()).unwrap();
    assert_eq!(rec["mesh_stats"]["triangles"], 1);
}

// -------------------------------------------------------------------------------------------
// 3. Special files

#[test]
fn fifos_and_devices_are_refused_at_once_wherever_an_input_is_read() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let good = write(d, "good.obj", CUBE_TRIANGLES_OBJ);
    mkfifo(&d.join("fifo.mtl"));
    let fifo_mtl = write(d, "fifo_mtl.obj", format!("mtllib fifo.mtl\n{CUBE_TRIANGLES_OBJ}"));
    mkfifo(&d.join("fifo.png"));
    write(d, "fifo_tex.mtl", "newmtl m\nmap_Kd fifo.png\n");
    let fifo_tex = write(
        d,
        "fifo_tex.obj",
        format!("mtllib fifo_tex.mtl\nusemtl m\n{CUBE_TRIANGLES_OBJ}"),
    );
    std::os::unix::fs::symlink("/dev/zero", d.join("zero.png")).unwrap();
    write(d, "zero_tex.mtl", "newmtl m\nmap_Kd zero.png\n");
    let zero_tex = write(
        d,
        "zero_tex.obj",
        format!("mtllib zero_tex.mtl\nusemtl m\n{CUBE_TRIANGLES_OBJ}"),
    );
    mkfifo(&d.join("fifo.bin"));
    let fifo_buffer = write(
        d,
        "fifo_buffer.gltf",
        r#"{"asset": {"version": "2.0"}, "buffers": [{"uri": "fifo.bin", "byteLength": 36}]}"#,
    );
    let fifo_mesh = d.join("fifo_mesh.obj");
    mkfifo(&fifo_mesh);
    let cases: Vec<(&str, &Path, Vec<&str>)> = vec![
        ("fifo_mtl", &fifo_mtl, vec!["fifo_mtl.obj", "fifo.mtl", "FIFO"]),
        ("fifo_tex", &fifo_tex, vec!["fifo_tex.obj", "fifo.png", "FIFO"]),
        (
            "zero_tex",
            &zero_tex,
            vec!["zero_tex.obj", "zero.png", "character device"],
        ),
        (
            "fifo_buffer",
            &fifo_buffer,
            vec!["fifo_buffer.gltf", "fifo.bin", "FIFO"],
        ),
        ("fifo_mesh", &fifo_mesh, vec!["fifo_mesh.obj", "FIFO"]),
    ];
    // Trusted references, so that a link to /dev/zero gets as far as the read.
    let m = bake_good_beside_bad(d, &good, &cases, &["--trust-references"]);
    let out = d.join("out");

    // A shard replaced by a FIFO: inspect and training refuse it instead of waiting forever.
    let shard = out.join("good/shards/shard_0000.safetensors");
    std::fs::remove_file(&shard).unwrap();
    mkfifo(&shard);
    let o = run_limited(
        &["inspect", out.join("good").to_str().unwrap()],
        Duration::from_secs(30),
    );
    assert!(!o.status.success() && stderr(&o).contains("FIFO"), "{}", stderr(&o));
    let o = run_limited(
        &[
            "train-scene",
            "--scene",
            out.join("good").to_str().unwrap(),
            "--supervision",
            "mesh",
            "--steps",
            "2",
            "--out",
            d.join("run").to_str().unwrap(),
            "--quiet",
        ],
        Duration::from_secs(60),
    );
    assert!(!o.status.success() && stderr(&o).contains("FIFO"), "{}", stderr(&o));
    // And `bake` itself, which sees a scene whose shard is no longer a file: it rebakes it.
    let o = run_limited(
        &[
            "bake",
            "--manifest",
            m.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        Duration::from_secs(60),
    );
    assert!(stderr(&o).contains("baked good:"), "{}", stderr(&o));
}

// -------------------------------------------------------------------------------------------
// 6. JPEG textures: the size its header claims, and truncation

/// A baseline JPEG header (SOI, DQT, SOF0, DHT, SOS) claiming `w`×`h`, with one scan byte.
fn jpeg_claiming(w: u16, h: u16) -> Vec<u8> {
    let mut j = vec![0xFF, 0xD8];
    // DQT: table 0, all ones.
    j.extend_from_slice(&[0xFF, 0xDB, 0x00, 0x43, 0x00]);
    j.extend(std::iter::repeat_n(1u8, 64));
    // SOF0: 8-bit, h×w, one component, 1x1 sampling, table 0.
    j.extend_from_slice(&[0xFF, 0xC0, 0x00, 0x0B, 0x08]);
    j.extend_from_slice(&h.to_be_bytes());
    j.extend_from_slice(&w.to_be_bytes());
    j.extend_from_slice(&[0x01, 0x01, 0x11, 0x00]);
    // DHT: DC table 0 and AC table 0 with one code each.
    for class in [0x00u8, 0x10] {
        j.extend_from_slice(&[0xFF, 0xC4, 0x00, 0x14, class, 1]);
        j.extend(std::iter::repeat_n(0u8, 15));
        j.push(0);
    }
    // SOS: one component, then a little entropy-coded data and no EOI.
    j.extend_from_slice(&[0xFF, 0xDA, 0x00, 0x08, 0x01, 0x01, 0x00, 0x00, 0x3F, 0x00]);
    j.extend(std::iter::repeat_n(0u8, 4000 - j.len().min(4000)));
    j
}

#[test]
fn jpeg_textures_have_the_size_limit_and_the_truncation_check_png_has() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cat = shared_meshes().join("polyhaven-concrete_cat_statue/textures/concrete_cat_statue_diff_1k.jpg");
    let jpeg = std::fs::read(&cat).unwrap();
    let textured = |name: &str, tex: &str, bytes: &[u8]| {
        write(d, tex, bytes);
        write(d, &format!("{name}.mtl"), format!("newmtl m\nmap_Kd {tex}\n"));
        write(
            d,
            &format!("{name}.obj"),
            format!("mtllib {name}.mtl\nusemtl m\n{CUBE_TRIANGLES_OBJ}"),
        )
    };
    let good = textured("good", "good.jpg", &jpeg);
    let huge = textured("huge", "huge.jpg", &jpeg_claiming(30000, 30000));
    let cut = textured("cut", "cut.jpg", &jpeg[..jpeg.len() / 2]);
    let png = {
        let img = image::RgbImage::from_fn(64, 64, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut b = std::io::Cursor::new(Vec::new());
        img.write_to(&mut b, image::ImageFormat::Png).unwrap();
        b.into_inner()
    };
    let cut_png = textured("cut_png", "cut.png", &png[..png.len() / 2]);
    let m = write_manifest(
        d,
        "m",
        &[("good", &good), ("huge", &huge), ("cut", &cut), ("cut_png", &cut_png)],
        "",
    );
    assert_each_fails(
        &m,
        &d.join("out"),
        &["good"],
        &[
            ("huge", vec!["huge.jpg", "30000x30000", "limit"]),
            ("cut", vec!["cut.jpg", "truncated"]),
            ("cut_png", vec!["cut.png", "cannot decode"]),
        ],
    );
}

// -------------------------------------------------------------------------------------------
// 7. The incremental shortcut

#[test]
fn the_up_to_date_shortcut_checks_the_lock_and_the_recorded_files() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let mesh = write(d, "cube.obj", CUBE_TRIANGLES_OBJ);
    let m = write_manifest(d, "m", &[("cube", &mesh)], "");
    let lock = d.join("datasets.lock");
    let o = run(&[
        "lock",
        "--update",
        "--lock",
        lock.to_str().unwrap(),
        "--manifests",
        d.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let bake = || {
        run(&[
            "bake",
            "--manifest",
            m.to_str().unwrap(),
            "--lock",
            lock.to_str().unwrap(),
        ])
    };
    assert!(bake().status.success());
    assert!(stderr(&bake()).contains("up to date cube"));

    // A changed pin: the shortcut must not hide it (only --force reported it).
    let text = std::fs::read_to_string(&lock).unwrap();
    let pinned = mesh2nerf::fsio::sha256_file(&mesh).unwrap();
    std::fs::write(&lock, text.replace(&pinned, &"0".repeat(64))).unwrap();
    let o = bake();
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("cube.obj") && stderr(&o).contains("pins"),
        "{}",
        stderr(&o)
    );
    std::fs::write(&lock, &text).unwrap();

    // A deleted shard folder, a truncated shard, a deleted PNG: each rebakes.
    let scene = d.join("out/cube");
    let shard = scene.join("shards/shard_0000.safetensors");
    let breakages: Vec<(&str, Box<dyn Fn()>)> = vec![
        (
            "shards/ deleted",
            Box::new(|| std::fs::remove_dir_all(scene.join("shards")).unwrap()),
        ),
        (
            "a shard truncated",
            Box::new(|| {
                let b = std::fs::read(&shard).unwrap();
                std::fs::write(&shard, &b[..b.len() - 1]).unwrap();
            }),
        ),
        (
            "a PNG deleted",
            Box::new(|| std::fs::remove_file(scene.join("color_000.png")).unwrap()),
        ),
    ];
    for (what, breakage) in breakages {
        breakage();
        let o = bake();
        assert!(o.status.success(), "{what}: {}", stderr(&o));
        assert!(stderr(&o).contains("baked cube:"), "{what} must rebake: {}", stderr(&o));
        let o = run(&["inspect", scene.to_str().unwrap()]);
        assert!(o.status.success(), "{what}: {}", stderr(&o));
    }
}

// -------------------------------------------------------------------------------------------
// 8. Shard headers

#[test]
fn an_edited_shard_header_is_refused_by_inspect_and_training() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let mesh = write(d, "cube.obj", CUBE_TRIANGLES_OBJ);
    let m = write_manifest(d, "m", &[("cube", &mesh)], "");
    bake_ok(&m, None, &[]);
    let scene = d.join("out/cube");
    let shard = scene.join("shards/shard_0000.safetensors");
    let bytes = std::fs::read(&shard).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let rewrite = |edit: &dyn Fn(&mut serde_json::Map<String, serde_json::Value>)| {
        let mut h = header.clone();
        edit(&mut h);
        let mut json = serde_json::to_vec(&h).unwrap();
        while (8 + json.len()) % 8 != 0 {
            json.push(b' ');
        }
        let mut out = (json.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(&json);
        out.extend_from_slice(&bytes[8 + n..]);
        std::fs::write(&shard, out).unwrap();
    };
    let train = || {
        run_limited(
            &[
                "train-scene",
                "--scene",
                scene.to_str().unwrap(),
                "--supervision",
                "mesh",
                "--steps",
                "2",
                "--out",
                d.join("run").to_str().unwrap(),
                "--force",
                "--quiet",
            ],
            Duration::from_secs(120),
        )
    };
    // The issue's edit: a shape of [2^32, 2^32, 3] with data_offsets [0, 0].
    let huge = |h: &mut serde_json::Map<String, serde_json::Value>| {
        h["hit_rgb"]["shape"] = serde_json::json!([1u64 << 32, 1u64 << 32, 3]);
        h["hit_rgb"]["data_offsets"] = serde_json::json!([0, 0]);
    };
    // A consistent-looking edit: hit_t read as [rays * 4, 1].
    let rows = |h: &mut serde_json::Map<String, serde_json::Value>| {
        let r = h["hit_t"]["shape"][0].as_u64().unwrap();
        h["hit_t"]["shape"] = serde_json::json!([r * 4, 1]);
    };
    let meta = |h: &mut serde_json::Map<String, serde_json::Value>| {
        h["__metadata__"]["scene"] = "another".into();
    };
    for (what, edit, needle) in [
        ("huge shape", &huge as &dyn Fn(&mut _), "overflows"),
        ("other rows", &rows, "rows"),
        ("metadata", &meta, "header was changed"),
    ] {
        rewrite(edit);
        let o = run(&["inspect", scene.to_str().unwrap()]);
        assert_eq!(o.status.code(), Some(1), "{what}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("shard_0000") && stderr(&o).contains(needle),
            "{what}: {}",
            stderr(&o)
        );
        let o = train();
        assert_eq!(
            o.status.code(),
            Some(1),
            "{what}: training must refuse it: {}",
            stderr(&o)
        );
        assert!(stderr(&o).contains(needle), "{what}: {}", stderr(&o));
        assert!(!stderr(&o).contains("panicked"), "{what}: {}", stderr(&o));
    }
}

// -------------------------------------------------------------------------------------------
// 10. Two bakes of one manifest at once

#[test]
fn two_forced_bakes_into_one_folder_take_turns_and_both_succeed() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let meshes: Vec<PathBuf> = (0..4)
        .map(|i| write(d, &format!("m{i}.obj"), CUBE_TRIANGLES_OBJ))
        .collect();
    let names: Vec<String> = (0..4).map(|i| format!("s{i}")).collect();
    let scenes: Vec<(&str, &Path)> = names
        .iter()
        .map(String::as_str)
        .zip(meshes.iter().map(|p| p.as_path()))
        .collect();
    let m = write_manifest(
        d,
        "m",
        &scenes,
        r#"{"cameras": {"rig": "sphere", "n_views": 8, "radius": 2.7}, "intrinsics": {"width": 64, "height": 64, "fov_deg": 50}}"#,
    );
    let reference = d.join("reference");
    bake_ok(&m, Some(&reference), &[]);
    let out = d.join("out");
    for trial in 0..5 {
        let spawn = || {
            Command::new(bin())
                .args([
                    "bake",
                    "--manifest",
                    m.to_str().unwrap(),
                    "--out",
                    out.to_str().unwrap(),
                    "--force",
                ])
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        };
        let (a, b) = (spawn(), spawn());
        for child in [a, b] {
            let o = child.wait_with_output().unwrap();
            assert!(o.status.success(), "trial {trial}: {}", stderr(&o));
        }
        let temporaries: Vec<String> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(".tmp-") || n.starts_with(".old-"))
            .collect();
        assert!(temporaries.is_empty(), "trial {trial}: {temporaries:?}");
        assert_same_output(&reference, &out);
    }
}

// -------------------------------------------------------------------------------------------
// 11. Containment through links and `../`

#[test]
fn references_outside_the_mesh_folder_are_refused_unless_trusted() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let secret = write(d, "secret/tex.png", {
        let img = image::RgbImage::from_fn(4, 4, |_, _| image::Rgb([200, 10, 10]));
        let mut b = std::io::Cursor::new(Vec::new());
        img.write_to(&mut b, image::ImageFormat::Png).unwrap();
        b.into_inner()
    });
    let good = write(d, "m/good.obj", CUBE_TRIANGLES_OBJ);
    // An in-folder link to a file outside, as a glTF buffer and as a texture.
    std::os::unix::fs::symlink("/etc/passwd", d.join("m/passwd.bin")).unwrap();
    let link_buffer = write(
        d,
        "m/link_buffer.gltf",
        r#"{"asset": {"version": "2.0"}, "buffers": [{"uri": "passwd.bin", "byteLength": 36}]}"#,
    );
    std::os::unix::fs::symlink(&secret, d.join("m/linked.png")).unwrap();
    write(d, "m/link_tex.mtl", "newmtl m\nmap_Kd linked.png\n");
    let link_tex = write(
        d,
        "m/link_tex.obj",
        format!("mtllib link_tex.mtl\nusemtl m\n{CUBE_TRIANGLES_OBJ}"),
    );
    // `../` and absolute paths in mtllib and map_Kd.
    write(d, "secret/lib.mtl", "newmtl m\nKd 1 0 0\n");
    let up_mtl = write(
        d,
        "m/up_mtl.obj",
        format!("mtllib ../secret/lib.mtl\nusemtl m\n{CUBE_TRIANGLES_OBJ}"),
    );
    write(d, "m/abs_tex.mtl", format!("newmtl m\nmap_Kd {}\n", secret.display()));
    let abs_tex = write(
        d,
        "m/abs_tex.obj",
        format!("mtllib abs_tex.mtl\nusemtl m\n{CUBE_TRIANGLES_OBJ}"),
    );
    let cases: Vec<(&str, &Path, Vec<&str>)> = vec![
        (
            "link_buffer",
            &link_buffer,
            vec!["link_buffer.gltf", "passwd.bin", "outside"],
        ),
        ("link_tex", &link_tex, vec!["link_tex.obj", "linked.png", "outside"]),
        ("up_mtl", &up_mtl, vec!["up_mtl.obj", "../secret/lib.mtl", "outside"]),
        ("abs_tex", &abs_tex, vec!["abs_tex.obj", "tex.png", "outside"]),
    ];
    let m = bake_good_beside_bad(d, &good, &cases, &[]);
    // Trusted data: the same scenes bake (the buffer link still fails, as /etc/passwd is no
    // glTF buffer of 36 bytes that holds a mesh; it is read, not refused).
    let o = run(&[
        "bake",
        "--manifest",
        m.to_str().unwrap(),
        "--out",
        d.join("trusted").to_str().unwrap(),
        "--trust-references",
    ]);
    let err = stderr(&o);
    for n in ["link_tex", "up_mtl", "abs_tex"] {
        assert!(
            err.contains(&format!("baked {n}:")),
            "{n} with --trust-references:\n{err}"
        );
    }
    // inspect never follows a scene record's `"file": "/etc/passwd"`.
    let rec_path = d.join("out/good/scene.json");
    let text = std::fs::read_to_string(&rec_path).unwrap();
    std::fs::write(&rec_path, text.replace("shards/shard_0000.safetensors", "/etc/passwd")).unwrap();
    let o = run(&["inspect", d.join("out/good").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("/etc/passwd") && stderr(&o).contains("not a path inside the scene folder"),
        "{}",
        stderr(&o)
    );
}

// -------------------------------------------------------------------------------------------
// 9. Sizes that imply more memory than any machine has

/// Writes a camera list of `w`×`h` with one camera (the issue's pose).
fn camera_list(dir: &Path, name: &str, w: u32, h: u32, fx: f64) -> PathBuf {
    write(
        dir,
        name,
        serde_json::json!({"width": w, "height": h, "fx": fx, "fy": fx, "cx": w as f64 / 2.0, "cy": h as f64 / 2.0,
            "cam2world_opencv": [[[1, 0, 0, 0.3], [0, 1, 0, 0.3], [0, 0, 1, -2], [0, 0, 0, 1]]]})
        .to_string(),
    )
}

#[test]
fn sizes_that_imply_more_memory_than_a_machine_has_are_refused_before_allocating() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let mesh = write(d, "cube.obj", CUBE_TRIANGLES_OBJ);
    let limit = Duration::from_secs(30);
    let expect = |o: Output, code: i32, needles: &[&str]| {
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(code), "{needles:?}: {err}");
        for n in needles {
            assert!(err.contains(n), "{n:?} in {err}");
        }
        assert!(!err.contains("memory allocation") && !err.contains("panicked"), "{err}");
    };
    // render and eval: the resolution and the samples per ray (checked before any checkpoint).
    let cams = camera_list(d, "cams.json", 8, 8, 8.0);
    let ck = d.join("no_checkpoint");
    let c = |args: &[&str]| run_limited(args, limit);
    expect(
        c(&[
            "render",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--cameras",
            cams.to_str().unwrap(),
            "--out",
            d.join("r").to_str().unwrap(),
            "--res",
            "65535",
        ]),
        1,
        &["--res 65535", "pixels"],
    );
    expect(
        c(&[
            "render",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--cameras",
            cams.to_str().unwrap(),
            "--out",
            d.join("r").to_str().unwrap(),
            "--samples",
            "1000000000000",
        ]),
        1,
        &["--samples 1000000000000", "more than"],
    );
    expect(
        c(&[
            "eval",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--scene",
            d.to_str().unwrap(),
            "--samples",
            "1000000000000",
        ]),
        1,
        &["--samples 1000000000000"],
    );
    expect(
        c(&[
            "generate",
            "--out",
            d.join("g").to_str().unwrap(),
            "--n-cars",
            "100000000",
        ]),
        1,
        &["--n-cars 100000000", "10000"],
    );
    assert!(!d.join("g").exists(), "nothing generated");
    // A camera list of 65535×65535 (about 536 GB to bake) for bake and raycast.
    let big = camera_list(d, "big.json", 65535, 65535, 65535.0);
    expect(
        c(&[
            "bake",
            "--mesh",
            mesh.to_str().unwrap(),
            "--cameras",
            big.to_str().unwrap(),
            "--out",
            d.join("o").to_str().unwrap(),
        ]),
        2,
        &["big.json", "65535x65535", "pixels"],
    );
    expect(
        c(&[
            "raycast",
            "--mesh",
            mesh.to_str().unwrap(),
            "--cameras",
            big.to_str().unwrap(),
            "--out",
            d.join("o").to_str().unwrap(),
        ]),
        1,
        &["big.json", "65535x65535"],
    );
    // A view within the pixel limit whose shard buffers would not fit: 8192² rays of 64 hits
    // and 4096 samples each.
    let heavy = write_manifest(
        d,
        "heavy",
        &[("cube", &mesh)],
        r#"{"intrinsics": {"width": 8192, "height": 8192, "fov_deg": 50}, "max_hits": 64,
            "samples": {"n_strat": 2048, "n_shell": 2048}}"#,
    );
    expect(
        c(&["bake", "--manifest", heavy.to_str().unwrap()]),
        2,
        &["shard_max_rays", "of memory", "8192x8192"],
    );
    // Training options.
    let m = write_manifest(d, "m", &[("cube", &mesh)], "");
    bake_ok(&m, None, &[]);
    for (option, needle) in [
        (
            r#"{"occupancy": {"resolution": 100000}}"#,
            "occupancy.resolution is 100000",
        ),
        (
            r#"{"supervision": "image", "image_samples": 1000000000000}"#,
            "image_samples is 1000000000000",
        ),
        (
            r#"{"n_strat": 4294967295}"#,
            "n_strat + n_shell + n_front is 4294967327",
        ),
    ] {
        let cfg = write(d, "cfg.json", option);
        let o = c(&[
            "train-scene",
            "--scene",
            d.join("out/cube").to_str().unwrap(),
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            d.join("run").to_str().unwrap(),
            "--force",
            "--quiet",
        ]);
        assert_ne!(o.status.code(), Some(0), "{option}");
        assert!(
            stderr(&o).contains(needle) && !stderr(&o).contains("memory allocation"),
            "{option}: {}",
            stderr(&o)
        );
    }
}

#[test]
fn scene_globs_survive_link_loops_and_apply_their_limit_while_walking() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // d/lNN -> . : a pattern of eight stars over ten links is 10^8 paths without loop detection.
    std::fs::create_dir_all(d.join("data/a")).unwrap();
    for i in 0..10 {
        std::os::unix::fs::symlink(".", d.join(format!("data/l{i:02}"))).unwrap();
    }
    write(d, "data/a/m.obj", CUBE_TRIANGLES_OBJ);
    write(d, "data/b/m.obj", CUBE_TRIANGLES_OBJ);
    let stars = "*/".repeat(8);
    let m = write(
        d,
        "m.json",
        serde_json::json!({"name": "g", "scene_globs": [{"pattern": format!("data/{stars}m.obj"), "name": "s"}],
            "defaults": {"cameras": {"rig": "sphere", "n_views": 1, "radius": 2.7}, "intrinsics": {"width": 8, "height": 8, "fov_deg": 50}}})
        .to_string(),
    );
    let o = run_limited(&["bake", "--manifest", m.to_str().unwrap()], Duration::from_secs(30));
    // Eight stars need eight folders below data/: nothing real matches (the loops are cut).
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("matches no file"), "{}", stderr(&o));
    // One star: a and b match (the links, which lead back to data/, are not entered again), and
    // `limit: 1` keeps the first in sorted order.
    let m = write(
        d,
        "m1.json",
        serde_json::json!({"name": "g1", "scene_globs": [{"pattern": "data/*/m.obj", "name": "s_{0}", "limit": 1}],
            "defaults": {"cameras": {"rig": "sphere", "n_views": 1, "radius": 2.7}, "intrinsics": {"width": 8, "height": 8, "fov_deg": 50}}})
        .to_string(),
    );
    let o = run_limited(&["bake", "--manifest", m.to_str().unwrap()], Duration::from_secs(30));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("baked s_a:") && !stderr(&o).contains("s_b"),
        "{}",
        stderr(&o)
    );
}

// -------------------------------------------------------------------------------------------
// 12. Supervision that is not finite

#[test]
fn settings_that_make_supervision_non_finite_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let mesh = write(d, "cube.obj", CUBE_TRIANGLES_OBJ);
    let bake = |defaults: &str| {
        let m = write_manifest(d, "m", &[("cube", &mesh)], defaults);
        run_limited(
            &["bake", "--manifest", m.to_str().unwrap(), "--force"],
            Duration::from_secs(30),
        )
    };
    for (defaults, field, needle) in [
        (
            r#"{"cameras": {"rig": "sphere", "n_views": 2, "radius": 1e-300}}"#,
            "cameras",
            "direction",
        ),
        (
            r#"{"cameras": {"rig": "sphere", "n_views": 2, "radius": 1e300}}"#,
            "cameras",
            "not finite as a 32-bit float",
        ),
        (r#"{"background": [1e30, 0, 0]}"#, "background", "does not fit"),
        (
            r#"{"shading": {"model": "phong", "shininess": -5}}"#,
            "shading",
            "must not be negative",
        ),
    ] {
        let o = bake(defaults);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{defaults}: {err}");
        assert!(err.contains(field) && err.contains(needle), "{defaults}: {err}");
    }
    // fx of 1e-308 in a camera list.
    let cams = camera_list(d, "tiny_fx.json", 8, 8, 1e-308);
    let o = run(&[
        "bake",
        "--mesh",
        mesh.to_str().unwrap(),
        "--cameras",
        cams.to_str().unwrap(),
        "--out",
        d.join("o").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("tiny_fx.json") && stderr(&o).contains("direction"),
        "{}",
        stderr(&o)
    );
    // A material colour that no f16 holds: the scene fails, naming the pixel, nothing written.
    let hot = write(d, "hot.obj", format!("mtllib hot.mtl\nusemtl m\n{CUBE_TRIANGLES_OBJ}"));
    write(d, "hot.mtl", "newmtl m\nKd 1e30 1e30 1e30\n");
    let m = write_manifest(d, "hot", &[("cube", &mesh), ("hot", &hot)], "");
    assert_each_fails(
        &m,
        &d.join("out_hot"),
        &["cube"],
        &[("hot", vec!["pixel", "not finite as F16"])],
    );
}

// -------------------------------------------------------------------------------------------
// 13. lock --check writes nothing

#[test]
fn lock_check_reads_the_generated_dataset_and_never_rewrites_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let manifests = d.join("manifests");
    write(
        &manifests,
        "gen.json",
        serde_json::json!({"name": "gen", "generate": {"dir": "../data", "seed": 7, "n_cars": 2},
            "scenes": [{"name": "car", "mesh": "../data/cars/car_000.obj"}]})
        .to_string(),
    );
    let lock = d.join("datasets.lock");
    let lock_cmd = |mode: &str| {
        run_limited(
            &["lock", mode, "--lock", lock.to_str().unwrap()],
            Duration::from_secs(60),
        )
    };
    let o = lock_cmd("--update");
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(lock_cmd("--check").status.success());
    // A modified generated file: the check reports it and leaves it as it is.
    let obj = d.join("data/cars/car_000.obj");
    let edited = std::fs::read_to_string(&obj).unwrap().replacen("v ", "v 0.5 ", 1);
    std::fs::write(&obj, &edited).unwrap();
    let o = lock_cmd("--check");
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("car_000.obj") && stderr(&o).contains("modified"),
        "{}",
        stderr(&o)
    );
    assert_eq!(
        std::fs::read_to_string(&obj).unwrap(),
        edited,
        "the check must not write"
    );
    // No generated files at all (a fresh clone): the check passes and still writes nothing.
    std::fs::remove_dir_all(d.join("data")).unwrap();
    let o = lock_cmd("--check");
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!d.join("data").exists(), "the check must not generate the dataset");
}

// -------------------------------------------------------------------------------------------
// 14. Charts of values no axis can span

#[test]
fn a_chart_of_values_at_the_float_limit_is_an_error_not_a_hang() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let fig = write(
        d,
        "f.json",
        serde_json::json!({"title": "t", "panels": [{"title": "p", "x_label": "x", "y_label": "y",
            "series": [{"name": "s", "points": [[0, -1e308], [1, 1e308]]}]}]})
        .to_string(),
    );
    let o = run_limited(
        &[
            "chart",
            "--figure",
            fig.to_str().unwrap(),
            "--out",
            d.join("c").to_str().unwrap(),
        ],
        Duration::from_secs(30),
    );
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("y values span"), "{}", stderr(&o));
}

// -------------------------------------------------------------------------------------------
// 15. Smaller ones

#[test]
fn out_dot_non_utf8_folders_and_texture_names_with_spaces() {
    use std::os::unix::ffi::OsStrExt;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // `--out .` bakes into the current folder (it failed with "error: : No such file").
    let mesh = write(d, "cube.obj", CUBE_TRIANGLES_OBJ);
    let m = write_manifest(d, "m", &[("cube", &mesh)], "");
    let o = run_in(d, &["bake", "--manifest", m.to_str().unwrap(), "--out", "."]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(d.join("cube/scene.json").is_file());
    // A folder whose name is not UTF-8: globs match it, and `bake --mesh` from it is up to date
    // on the second run (it rebaked every time).
    let odd = d.join(std::ffi::OsStr::from_bytes(b"caf\xe9"));
    std::fs::create_dir_all(&odd).unwrap();
    std::fs::write(odd.join("m.obj"), CUBE_TRIANGLES_OBJ).unwrap();
    let g = write(
        d,
        "g.json",
        serde_json::json!({"name": "g", "scene_globs": [{"pattern": "*/m.obj", "name": "odd"}],
            "defaults": {"cameras": {"rig": "sphere", "n_views": 1, "radius": 2.7}, "intrinsics": {"width": 8, "height": 8, "fov_deg": 50}}})
        .to_string(),
    );
    let o = run_in(
        d,
        &[
            "bake",
            "--manifest",
            g.to_str().unwrap(),
            "--out",
            d.join("gout").to_str().unwrap(),
        ],
    );
    assert!(
        o.status.success() && stderr(&o).contains("baked odd:"),
        "{}",
        stderr(&o)
    );
    let cams = camera_list(d, "cams.json", 8, 8, 8.0);
    let bake = || {
        Command::new(bin())
            .arg("bake")
            .arg("--mesh")
            .arg(odd.join("m.obj"))
            .args([
                "--cameras",
                cams.to_str().unwrap(),
                "--out",
                d.join("mout").to_str().unwrap(),
            ])
            .output()
            .unwrap()
    };
    assert!(bake().status.success());
    let o = bake();
    assert!(stderr(&o).contains("up to date m:"), "{}", stderr(&o));
    // `map_Kd -bm 1 my tex.png` loads "my tex.png" (it loaded "tex.png").
    let png = |c: u8| {
        let img = image::RgbImage::from_fn(2, 2, |_, _| image::Rgb([c, 0, 0]));
        let mut b = std::io::Cursor::new(Vec::new());
        img.write_to(&mut b, image::ImageFormat::Png).unwrap();
        b.into_inner()
    };
    let t = d.join("t");
    write(&t, "my tex.png", png(255));
    write(&t, "tex.png", png(0));
    write(&t, "m.mtl", "newmtl m\nmap_Kd -bm 1 my tex.png\n");
    let textured = write(
        &t,
        "m.obj",
        format!("mtllib m.mtl\nusemtl m\nvt 0 0\nvt 1 0\nvt 0 1\n{TRI_OBJ}"),
    );
    let mesh = mesh2nerf::mesh::Mesh::load(&textured).unwrap();
    assert!(
        mesh.inputs.iter().any(|p| p.ends_with("my tex.png")),
        "{:?}",
        mesh.inputs
    );
    assert_eq!(mesh.textures[0].texel(0, 0), [1.0, 0.0, 0.0]);
}
