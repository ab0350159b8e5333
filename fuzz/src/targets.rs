//! The bodies of the fuzz targets: each takes one input's bytes, lays them out as the files a
//! user would hand the project (a mesh with its MTL and texture, a manifest, a camera list, a
//! shard...) in a scratch folder, and runs the code that reads them. An error is the right
//! answer to a bad input; a panic, a hang or an allocation past AFL's memory limit is a finding.
//!
//! Shared by the AFL binaries (`fuzz/src/bin/fuzz.rs`, built with `cargo afl`) and by the
//! regression test that replays every input in `tests/fuzz-regressions/` in `make test`
//! (`tests/stage_one/fuzz_regressions.rs`), so a crash found once stays fixed.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use mesh2nerf::camera::{check_views, CameraList};
use mesh2nerf::dataset::shard::{RayBatch, ShardReader};
#[cfg(feature = "learn")]
use mesh2nerf::manifest::train::{JobOverrides, TrainManifest};
use mesh2nerf::manifest::{resolve_file, CliOverrides};
use mesh2nerf::mesh::Mesh;

/// Separates the files of one input: an OBJ, then its MTL, then its texture (or a glTF, its
/// buffer, its image). Chosen so that no text file of the seeds contains it.
pub const SEP: &[u8] = b"\n\x00--8<--\x00\n";

/// What a target's readers answered, step by step (`obj: ok`, `shard: ...: corrupt shard: ...`):
/// the regression test checks it against what each finding must now give.
pub type Outcome = Vec<String>;

/// Every target by name.
pub const TARGETS: &[(&str, fn(&[u8]) -> Outcome)] = &[
    ("obj", obj),
    ("gltf", gltf),
    ("glb", glb),
    ("manifest", manifest),
    ("cameras", cameras),
    #[cfg(feature = "learn")]
    ("train_manifest", train_manifest),
    ("shard", shard),
];

/// The target called `name`.
pub fn target(name: &str) -> Option<fn(&[u8]) -> Outcome> {
    TARGETS.iter().find(|(n, _)| *n == name).map(|(_, f)| *f)
}

/// Records what a reader answered, with the error's sources, in `out`; with
/// `MESH2NERF_FUZZ_VERBOSE` set, also prints it (to check that the seeds load, and what a
/// finding does once fixed).
fn report<T, E: std::error::Error + 'static>(out: &mut Outcome, what: &str, r: Result<T, E>) -> Option<T> {
    let line = match &r {
        Ok(_) => format!("{what}: ok"),
        Err(e) => format!("{what}: {}", mesh2nerf::error::chain(e)),
    };
    if std::env::var_os("MESH2NERF_FUZZ_VERBOSE").is_some() {
        eprintln!("{line}");
    }
    out.push(line);
    r.ok()
}

/// This process's scratch folder (in memory where /dev/shm exists), made once: the AFL binary
/// makes it before the fork server starts, so that every forked run shares it.
pub fn scratch() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        // fuzz/run.sh gives each campaign its own base (and removes it); else memory or temp.
        let base = match std::env::var_os("MESH2NERF_FUZZ_SCRATCH") {
            Some(dir) => PathBuf::from(dir),
            None if Path::new("/dev/shm").is_dir() => PathBuf::from("/dev/shm"),
            None => std::env::temp_dir(),
        };
        let dir = base.join(format!("mesh2nerf-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("a scratch folder");
        // A mesh for manifests to name.
        std::fs::write(dir.join("cube.obj"), CUBE).expect("the scratch cube");
        dir
    })
}

const CUBE: &str = "v -1 -1 -1\nv 1 -1 -1\nv 1 1 -1\nv -1 1 -1\nv -1 -1 1\nv 1 -1 1\nv 1 1 1\nv -1 1 1\n\
f 1 4 3 2\nf 5 6 7 8\nf 1 2 6 5\nf 2 3 7 6\nf 3 4 8 7\nf 4 1 5 8\n";

/// Removes the scratch folder (at the end of a replay; the AFL binary leaves it to fuzz/run.sh).
#[allow(dead_code)]
pub fn remove_scratch() {
    let _ = std::fs::remove_dir_all(scratch());
}

/// Splits `data` at [`SEP`] into `names.len()` files in the scratch folder (missing parts
/// remove the file, so one input's files never outlive it) and returns the first file's path.
fn lay_out(data: &[u8], names: &[&str]) -> PathBuf {
    let dir = scratch();
    let mut parts = Vec::new();
    let mut rest = data;
    while parts.len() + 1 < names.len() {
        match rest.windows(SEP.len()).position(|w| w == SEP) {
            Some(i) => {
                parts.push(&rest[..i]);
                rest = &rest[i + SEP.len()..];
            }
            None => break,
        }
    }
    parts.push(rest);
    for (i, name) in names.iter().enumerate() {
        let path = dir.join(name);
        match parts.get(i) {
            Some(bytes) => std::fs::write(&path, bytes).expect("scratch write"),
            None => {
                let _ = std::fs::remove_file(&path);
            }
        }
    }
    dir.join(names[0])
}

/// An OBJ with its MTL (`mtllib m.mtl`) and texture (`map_Kd t.png`).
pub fn obj(data: &[u8]) -> Outcome {
    let mut out = Outcome::new();
    report(
        &mut out,
        "obj",
        Mesh::load(&lay_out(data, &["mesh.obj", "m.mtl", "t.png"])),
    );
    out
}

/// A glTF with its buffer (`b.bin`) and image (`t.png`).
pub fn gltf(data: &[u8]) -> Outcome {
    let mut out = Outcome::new();
    report(
        &mut out,
        "gltf",
        Mesh::load(&lay_out(data, &["mesh.gltf", "b.bin", "t.png"])),
    );
    out
}

/// A GLB, buffers and images inside.
pub fn glb(data: &[u8]) -> Outcome {
    let mut out = Outcome::new();
    report(&mut out, "glb", Mesh::load(&lay_out(data, &["mesh.glb"])));
    out
}

/// A bake manifest, resolved as `bake` does (its camera list in `cams.json`; `cube.obj` exists).
pub fn manifest(data: &[u8]) -> Outcome {
    let mut out = Outcome::new();
    let path = lay_out(data, &["manifest.json", "cams.json"]);
    report(&mut out, "manifest", resolve_file(&path, &CliOverrides::default()));
    out
}

/// A camera list, read and checked as `bake --cameras` does.
pub fn cameras(data: &[u8]) -> Outcome {
    let mut out = Outcome::new();
    let path = lay_out(data, &["cameras.json"]);
    if let Some(list) = report(&mut out, "camera list", CameraList::load(&path)) {
        if let Some(poses) = report(&mut out, "poses", list.poses()) {
            report(&mut out, "views", check_views(&list.intrinsics(), &poses));
        }
    }
    out
}

/// A training manifest, its jobs expanded as `train-scene --manifest` does (the training
/// manifest lives in the `learn` build: `cargo afl build --features learn`).
#[cfg(feature = "learn")]
pub fn train_manifest(data: &[u8]) -> Outcome {
    let mut out = Outcome::new();
    let path = lay_out(data, &["train.json"]);
    if let Some(m) = report(&mut out, "training manifest", TrainManifest::load(&path)) {
        report(&mut out, "jobs", m.jobs(&path, &JobOverrides::default()));
    }
    out
}

/// A shard, opened, checked and read as training reads it, then verified.
pub fn shard(data: &[u8]) -> Outcome {
    let mut out = Outcome::new();
    let path = lay_out(data, &["s.safetensors"]);
    let Some(mut r) = report(&mut out, "shard", ShardReader::open(&path)) else {
        return out;
    };
    let k = r.info("hit_t").ok().and_then(|t| t.shape.get(1).copied()).unwrap_or(4);
    if report(&mut out, "layout", r.check_ray_layout(k)).is_some() {
        let n = r.n_rows().min(4096);
        report(&mut out, "rays", r.read_rays(0, n, k, &mut RayBatch::default()));
    }
    report(&mut out, "checksum", r.verify());
    out
}
