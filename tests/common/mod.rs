//! Helpers shared by the integration tests: run the real binary, find the shared meshes and the
//! Python oracles, write temporary inputs.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A unit cube of six quads, as OBJ text.
pub const CUBE_OBJ: &str = "v -1 -1 -1\nv 1 -1 -1\nv 1 1 -1\nv -1 1 -1\nv -1 -1 1\nv 1 -1 1\nv 1 1 1\nv -1 1 1\n\
f 1 4 3 2\nf 5 6 7 8\nf 1 2 6 5\nf 2 3 7 6\nf 3 4 8 7\nf 4 1 5 8\n";

pub fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_mesh2nerf"))
}

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The shared test meshes: `$MESH2NERF_SHARED_MESHES`, else `../shared/meshes` beside the
/// checkout; the tests that use them fail (not skip) without them, saying where they looked.
pub fn shared_meshes() -> PathBuf {
    let p = mesh2nerf::fsio::shared_meshes();
    assert!(
        p.is_dir(),
        "the shared test meshes are missing: expected {} (set MESH2NERF_SHARED_MESHES, or `make test SHARED_MESHES=...`)",
        p.display()
    );
    p
}

/// The Python with the oracles installed (`make venv`): $MESH2NERF_PYTHON or .venv/bin/python.
pub fn python() -> PathBuf {
    let p = std::env::var_os("MESH2NERF_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".venv/bin/python"));
    assert!(
        p.exists(),
        "no Python with the oracles at {}: run `make venv` (or use `make test`)",
        p.display()
    );
    p
}

pub fn run(args: &[&str]) -> Output {
    no_panic(args, Command::new(bin()).args(args).output().expect("the binary runs"))
}

pub fn run_in(dir: &Path, args: &[&str]) -> Output {
    no_panic(
        args,
        Command::new(bin())
            .current_dir(dir)
            .args(args)
            .output()
            .expect("the binary runs"),
    )
}

/// `mesh2nerf bake --manifest M --out OUT EXTRA...` with the variables `env` set, not asserted.
pub fn bake_in(manifest: &Path, out: &Path, extra: &[&str], env: &[(&str, &str)]) -> Output {
    let o = Command::new(bin())
        .args([
            "bake",
            "--manifest",
            manifest.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .args(extra)
        .envs(env.iter().copied())
        .output()
        .unwrap();
    no_panic(&["bake", "--manifest", manifest.to_str().unwrap()], o)
}

/// A command's output, after checking that nothing in it panicked: bad input gets an error,
/// never a panic, and a panic in a worker or device thread can hide behind a command that
/// still succeeds.
pub fn no_panic(args: &[&str], o: Output) -> Output {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !err.contains("panicked at"),
        "mesh2nerf {}: a panic\n{err}",
        args.join(" ")
    );
    o
}

/// The process's GPU (`mesh2nerf::gpu::context`), or `None`, said on stderr, where there is no
/// adapter and none is required. An adapter that fails is a failure, and so is a missing one
/// where MESH2NERF_REQUIRE_GPU is set (`make test` sets it where it installed lavapipe).
pub fn gpu_or_skip(test: &str) -> Option<&'static mesh2nerf::gpu::Gpu> {
    match mesh2nerf::gpu::context() {
        Ok(g) => {
            eprintln!("{test}: GPU {}", g.adapter());
            Some(g)
        }
        Err(e) => {
            let why = mesh2nerf::error::chain(&e);
            assert!(e.no_adapter(), "{test}: {why}");
            assert!(
                std::env::var_os("MESH2NERF_REQUIRE_GPU").is_none(),
                "{test}: MESH2NERF_REQUIRE_GPU is set, but {why}"
            );
            eprintln!("{test}: skipped: {why}");
            None
        }
    }
}

/// `mesh2nerf bake --manifest M [--out DIR] --quiet EXTRA...`, asserting success.
pub fn bake_ok(manifest: &Path, out: Option<&Path>, extra: &[&str]) -> Output {
    let mut args = vec!["bake", "--manifest", manifest.to_str().expect("utf-8 path")];
    if let Some(o) = out {
        args.extend(["--out", o.to_str().expect("utf-8 path")]);
    }
    args.push("--quiet");
    args.extend_from_slice(extra);
    let o = run(&args);
    assert!(o.status.success(), "bake {} failed: {}", manifest.display(), stderr(&o));
    o
}

/// `mesh2nerf train-scene --scene S --config C --out DIR --quiet EXTRA...` (not asserted).
pub fn train_scene(scene: &Path, config: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "train-scene",
        "--scene",
        scene.to_str().expect("utf-8 path"),
        "--config",
        config.to_str().expect("utf-8 path"),
        "--out",
        out.to_str().expect("utf-8 path"),
        "--quiet",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Runs a Python script from tests/crosscheck and parses its one JSON line.
pub fn python_json(script: &str, args: &[&str]) -> serde_json::Value {
    let out = Command::new(python())
        .arg(repo().join("tests/crosscheck").join(script))
        .args(args)
        .output()
        .expect("python runs");
    let text = stdout(&out);
    assert!(out.status.success(), "{script} failed:\n{}\n{}", text, stderr(&out));
    serde_json::from_str(text.trim().lines().last().unwrap_or(""))
        .unwrap_or_else(|e| panic!("{script} printed no JSON ({e}): {text}"))
}

/// Every file under a folder with its bytes, keyed by relative path.
pub fn tree(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(dir).unwrap().display().to_string(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

/// A scene.json with its run-dependent parts (timings, folder sizes that include them) removed.
pub fn scene_json_stable(bytes: &[u8]) -> serde_json::Value {
    let mut v: serde_json::Value = serde_json::from_slice(bytes).unwrap();
    v.as_object_mut().unwrap().remove("timings");
    v["bytes"].as_object_mut().unwrap().remove("scene_total");
    v
}

/// Asserts two bake outputs are identical, byte for byte except scene.json's timings.
pub fn assert_same_output(a: &Path, b: &Path) {
    let (ta, tb) = (tree(a), tree(b));
    assert_eq!(
        ta.keys().collect::<Vec<_>>(),
        tb.keys().collect::<Vec<_>>(),
        "different file sets"
    );
    for (k, va) in &ta {
        if k.ends_with("scene.json") {
            assert_eq!(scene_json_stable(va), scene_json_stable(&tb[k]), "{k} differs");
        } else {
            assert!(va == &tb[k], "{k} differs");
        }
    }
}

/// Writes a small manifest baking `scenes` (name, mesh path): 3 views of 32x24 unless
/// `defaults` (a JSON object) overrides those or adds settings.
pub fn write_manifest(dir: &Path, name: &str, scenes: &[(&str, &Path)], defaults: &str) -> PathBuf {
    let mut d = serde_json::json!({
        "cameras": {"rig": "sphere", "n_views": 3, "radius": 2.7},
        "intrinsics": {"width": 32, "height": 24, "fov_deg": 50},
    });
    if !defaults.is_empty() {
        let extra: serde_json::Value = serde_json::from_str(defaults).expect("test defaults are JSON");
        for (k, v) in extra.as_object().expect("an object") {
            d[k] = v.clone();
        }
    }
    let list: Vec<serde_json::Value> = scenes
        .iter()
        .map(|(n, m)| serde_json::json!({"name": n, "mesh": m.display().to_string()}))
        .collect();
    let m = serde_json::json!({"name": name, "out": "out", "defaults": d, "scenes": list});
    let p = dir.join(format!("{name}.json"));
    std::fs::write(&p, serde_json::to_string_pretty(&m).unwrap()).unwrap();
    p
}
