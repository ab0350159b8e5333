//! The partitioned bake as a cluster runs it, on one machine: `bake --partition I/N` workers
//! sharing one output folder (one after another and at once) write what one process writes,
//! `index` reports what changed and why, and records name meshes so that a folder moved (a node
//! that mounts the data elsewhere) stays up to date. The Slurm job array itself is
//! `tests/cluster/slurm.sh`, run by `make test`.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::common::*;
use mesh2nerf::bake::partition::partition_of;

/// A project folder as users lay one out: `meshes/` (the embedded dataset's seven meshes and a
/// cube, as eight scenes), `manifests/m.json` naming them by relative paths, output `out/`.
pub(crate) fn project(root: &Path, extra: &[(&str, &str)]) -> PathBuf {
    let data = root.join("meshes");
    let o = run(&["generate", "--out", data.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    std::fs::write(data.join("cube.obj"), CUBE_OBJ).unwrap();
    let mut scenes = vec![
        ("car_000", "cars/car_000.obj"),
        ("car_001", "cars/car_001.glb"),
        ("car_002", "cars/car_002.obj"),
        ("car_003", "cars/car_003.glb"),
        ("checker_cube", "primitives/checker_cube.obj"),
        ("uv_sphere", "primitives/uv_sphere.glb"),
        ("plain_torus", "primitives/plain_torus.obj"),
        ("cube", "cube.obj"),
    ];
    scenes.extend_from_slice(extra);
    let list: Vec<serde_json::Value> = scenes
        .iter()
        .map(|(n, m)| serde_json::json!({"name": n, "mesh": format!("../meshes/{m}")}))
        .collect();
    let m = serde_json::json!({
        "name": "cluster",
        "out": "../out",
        "defaults": {
            "cameras": {"rig": "sphere", "n_views": 3, "radius": 2.7},
            "intrinsics": {"width": 32, "height": 24, "fov_deg": 50}
        },
        "scenes": list,
    });
    std::fs::create_dir_all(root.join("manifests")).unwrap();
    let p = root.join("manifests/m.json");
    std::fs::write(&p, serde_json::to_string_pretty(&m).unwrap()).unwrap();
    p
}

/// A successful bake's log (not `--quiet`: the per-scene lines are what the tests read).
pub(crate) fn bake(manifest: &Path, out: &Path, extra: &[&str]) -> String {
    let o = bake_in(manifest, out, extra, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    stderr(&o)
}

/// A Slurm array task's variables: ID, COUNT, MIN, MAX, STEP.
fn array_task(v: [&'static str; 5]) -> [(&'static str, &'static str); 5] {
    [
        ("SLURM_ARRAY_TASK_ID", v[0]),
        ("SLURM_ARRAY_TASK_COUNT", v[1]),
        ("SLURM_ARRAY_TASK_MIN", v[2]),
        ("SLURM_ARRAY_TASK_MAX", v[3]),
        ("SLURM_ARRAY_TASK_STEP", v[4]),
    ]
}

fn index(manifest: &Path, out: &Path) -> (bool, String, serde_json::Value) {
    let o = run(&[
        "index",
        "--manifest",
        manifest.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let report = std::fs::read(out.join("index-report.json"))
        .map_or(serde_json::Value::Null, |b| serde_json::from_slice(&b).unwrap());
    (o.status.success(), stderr(&o), report)
}

pub(crate) fn baked_names(log: &str) -> Vec<String> {
    let mut v: Vec<String> = log
        .lines()
        .filter_map(|l| l.strip_prefix("baked "))
        .map(|l| l.split(':').next().unwrap().to_string())
        .collect();
    v.sort();
    v
}

#[test]
fn four_partitions_bake_what_one_process_bakes_each_scene_once() {
    let dir = tempfile::tempdir().unwrap();
    let m = project(dir.path(), &[]);
    let whole = dir.path().join("whole");
    bake(&m, &whole, &[]);
    let parts = dir.path().join("parts");
    let mut seen = Vec::new();
    for i in 0..4u32 {
        let log = bake(&m, &parts, &["--partition", &format!("{i}/4")]);
        let names = baked_names(&log);
        for n in &names {
            assert_eq!(partition_of(n, 4), i, "{n} baked by partition {i}");
        }
        seen.extend(names);
    }
    seen.sort();
    let mut all: Vec<String> = baked_names(&bake(&m, &dir.path().join("again"), &[]));
    all.sort();
    assert_eq!(seen, all, "each scene baked exactly once");
    assert_eq!(seen.len(), 8);
    assert_same_output(&whole, &parts);

    // Two workers at once into one folder.
    let both = dir.path().join("both");
    let children: Vec<_> = (0..2)
        .map(|i| {
            Command::new(bin())
                .args([
                    "bake",
                    "--manifest",
                    m.to_str().unwrap(),
                    "--out",
                    both.to_str().unwrap(),
                ])
                .args(["--partition", &format!("{i}/2"), "--threads", "1", "--quiet"])
                .spawn()
                .unwrap()
        })
        .collect();
    for mut c in children {
        assert!(c.wait().unwrap().success());
    }
    assert_same_output(&whole, &both);

    // Inside an array job, `auto` takes the task's share; without --partition, everything.
    let auto = dir.path().join("auto");
    // --array=0-6:2, task 6: partition 3 of 4.
    let o = bake_in(
        &m,
        &auto,
        &["--partition", "auto"],
        &array_task(["6", "4", "0", "6", "2"]),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let names = baked_names(&stderr(&o));
    assert!(
        !names.is_empty() && names.iter().all(|n| partition_of(n, 4) == 3),
        "{names:?}"
    );
    // --array=1-4,9 cannot number 0..4.
    let o = bake_in(
        &m,
        &auto,
        &["--partition", "auto"],
        &array_task(["9", "5", "1", "9", "1"]),
    );
    assert!(!o.status.success() && stderr(&o).contains("1-4,9"), "{}", stderr(&o));
    let o = bake_in(&m, &auto, &[], &[("SLURM_ARRAY_TASK_ID", "1")]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("without --partition: baking every scene"),
        "{}",
        stderr(&o)
    );
    assert_same_output(&whole, &auto);
}

#[test]
fn the_index_reports_what_changed_and_why() {
    let dir = tempfile::tempdir().unwrap();
    let m = project(dir.path(), &[("broken", "broken.obj")]);
    std::fs::write(dir.path().join("meshes/broken.obj"), "v 0 0 0\nf 1 2 3\n").unwrap();
    let out = dir.path().join("out");
    // Only partition 0 of 2 has baked: the rest are missing; the broken mesh failed or is missing.
    let o = run(&[
        "bake",
        "--manifest",
        m.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--partition",
        "0/2",
    ]);
    let broken_in_0 = partition_of("broken", 2) == 0;
    assert_eq!(o.status.success(), !broken_in_0, "{}", stderr(&o));
    let (ok, log, r) = index(&m, &out);
    assert!(!ok, "missing scenes fail the index: {log}");
    assert!(!r["missing"].as_array().unwrap().is_empty(), "{r}");
    // Every worker done: the broken mesh is the one failure, named with its reason.
    let o = run(&[
        "bake",
        "--manifest",
        m.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--partition",
        "1/2",
    ]);
    assert_eq!(o.status.success(), broken_in_0, "{}", stderr(&o));
    let (ok, log, r) = index(&m, &out);
    assert!(!ok, "{log}");
    assert_eq!(r["missing"], serde_json::json!([]), "{r}");
    let why = r["failed"]["broken"].as_str().unwrap();
    assert!(why.contains("broken.obj") && why.contains("host "), "{why}");
    assert!(log.contains("failed broken"), "{log}");
    let idx: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("index.json")).unwrap()).unwrap();
    assert_eq!(idx["totals"]["scenes"], 8);
    assert_eq!(idx["totals"]["rays"], 8 * 3 * 32 * 24);
    assert!(idx["scenes"]
        .as_array()
        .unwrap()
        .iter()
        .all(|s| !s["shards"].as_array().unwrap().is_empty() && s["generation"].as_str().unwrap().len() == 64));

    // Mended: the failure record goes, and a second index over the same folder is a no-op.
    std::fs::write(dir.path().join("meshes/broken.obj"), CUBE_OBJ).unwrap();
    bake(&m, &out, &[]);
    let (ok, log, r) = index(&m, &out);
    assert!(ok, "{log}");
    assert_eq!(r["added"], serde_json::json!(["broken"]), "{r}");
    assert_eq!(r["unchanged"].as_array().unwrap().len(), 8, "{r}");
    let before = (
        std::fs::read(out.join("index.json")).unwrap(),
        std::fs::read(out.join("index-report.json")).unwrap(),
    );
    let (ok, log, _) = index(&m, &out);
    assert!(ok && log.contains("(unchanged)"), "{log}");
    let after = (
        std::fs::read(out.join("index.json")).unwrap(),
        std::fs::read(out.join("index-report.json")).unwrap(),
    );
    assert!(before == after, "a second index changed the files");

    // A training manifest may name the index: its scenes, each the generation indexed.
    let tm_path = dir.path().join("manifests/train.json");
    std::fs::write(
        &tm_path,
        r#"{"name": "t", "scenes": ["../out/index.json"], "out": "../runs", "runs": [{"name": "a", "config": {}}]}"#,
    )
    .unwrap();
    let tm = mesh2nerf::manifest::train::TrainManifest::load(&tm_path).unwrap();
    let jobs = tm.jobs(&tm_path, &Default::default()).unwrap();
    let mut names: Vec<&str> = jobs.iter().map(|j| j.scene_name.as_str()).collect();
    names.sort();
    assert_eq!(names.len(), 9);
    assert!(
        jobs.iter().all(|j| j.scene.join("scene.json").is_file()),
        "{:?}",
        jobs[0].scene
    );

    // So may a generator manifest's split.
    let cars = repo().join("manifests/generator/cars.json");
    let mut g: serde_json::Value = serde_json::from_slice(&std::fs::read(&cars).unwrap()).unwrap();
    g["splits"]["train"] = out.join("index.json").display().to_string().into();
    for split in ["val", "test"] {
        let bake = repo().join(format!("manifests/generator/bake/{split}.json"));
        g["splits"][split] = bake.display().to_string().into();
    }
    let gp = dir.path().join("manifests/cars.json");
    std::fs::write(&gp, g.to_string()).unwrap();
    let splits = mesh2nerf::generator::manifest::GeneratorManifest::load(&gp)
        .unwrap()
        .resolve(&gp)
        .unwrap();
    assert_eq!(splits.train.0.len(), 9);
    assert!(splits.train.1.iter().all(|d| d.join("scene.json").is_file()));

    // A changed input and a changed configuration, each named.
    let mut cube = CUBE_OBJ.to_string();
    cube.push_str("# edited\n");
    std::fs::write(dir.path().join("meshes/cube.obj"), cube).unwrap();
    let text = std::fs::read_to_string(&m)
        .unwrap()
        .replace("\"n_views\": 3", "\"n_views\": 4");
    let m2 = dir.path().join("manifests/m4.json");
    std::fs::write(&m2, text).unwrap();
    bake(&m, &out, &[]);
    // Rebaked after the index: a trainer reading the old index is told which scene changed.
    let err = tm.jobs(&tm_path, &Default::default()).unwrap_err().to_string();
    assert!(err.contains("scene cube was rebaked since"), "{err}");
    let (ok, _, r) = index(&m, &out);
    assert!(ok);
    assert!(tm.jobs(&tm_path, &Default::default()).is_ok());
    assert_eq!(r["rebaked"]["cube"], "input changed: meshes/cube.obj", "{r}");
    assert_eq!(r["unchanged"].as_array().unwrap().len(), 8, "{r}");
    bake(&m2, &out, &[]);
    let (ok, _, r) = index(&m2, &out);
    assert!(ok);
    assert_eq!(r["rebaked"]["car_000"], "configuration changed", "{r}");
}

#[test]
fn a_moved_project_is_up_to_date() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("mount-a");
    let m = project(&a, &[]);
    bake(&m, &a.join("out"), &[]);
    let rec: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("out/cube/scene.json")).unwrap()).unwrap();
    assert_eq!(
        rec["mesh"], "meshes/cube.obj",
        "records name meshes relative to the project"
    );
    // The same data mounted elsewhere (another node's path): nothing is rebaked.
    let b = dir.path().join("elsewhere/mount-b");
    std::fs::create_dir_all(b.parent().unwrap()).unwrap();
    std::fs::rename(&a, &b).unwrap();
    let log = bake(&b.join("manifests/m.json"), &b.join("out"), &[]);
    assert!(baked_names(&log).is_empty(), "{log}");
    assert_eq!(log.matches("up to date ").count(), 8, "{log}");
}
