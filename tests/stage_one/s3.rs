//! The bake into an object store, against a real S3 server on loopback (moto, pinned in
//! tests/requirements.txt) with boto3 as the independent reader: an S3 bake pulled back equals
//! a local bake, a rerun is up to date, a changed texture rebakes only its scene (and its old
//! generation goes), a record changed between the check and the commit fails that scene and
//! overwrites nothing, a bake killed mid-upload commits nothing and a rerun completes it, and
//! the index works on the bucket. A server that does not start fails the tests.

use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use crate::cluster::{bake, baked_names, project};
use crate::common::*;
use mesh2nerf::dataset::s3::S3Store;
use mesh2nerf::dataset::store::{Stage, Store, StoreError};

/// A moto server on a free loopback port, stopped when dropped.
struct Moto {
    child: Child,
    endpoint: String,
}

impl Moto {
    fn start() -> Moto {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let server = python().parent().unwrap().join("moto_server");
        assert!(
            server.exists(),
            "no moto_server beside {}: run `make venv`",
            python().display()
        );
        let child = Command::new(&server)
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("moto_server starts");
        let t = Instant::now();
        while TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                t.elapsed() < Duration::from_secs(30),
                "moto did not answer on port {port} in 30 s"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        Moto {
            child,
            endpoint: format!("http://127.0.0.1:{port}"),
        }
    }

    fn tool(&self, args: &[&str]) -> serde_json::Value {
        let mut all = vec![self.endpoint.as_str()];
        all.extend_from_slice(args);
        python_json("s3_tool.py", &all)
    }

    fn bucket(&self, name: &str) -> String {
        self.tool(&["mkbucket", name]);
        format!("s3://{name}")
    }

    /// Every key under `prefix` with its size, as boto3 lists them.
    fn ls(&self, bucket: &str, prefix: &str) -> std::collections::BTreeMap<String, u64> {
        let v = self.tool(&["ls", bucket, prefix]);
        v.as_object()
            .unwrap()
            .iter()
            .map(|(k, n)| (k.clone(), n.as_u64().unwrap()))
            .collect()
    }

    fn env(&self) -> Vec<(&'static str, String)> {
        vec![
            ("AWS_ENDPOINT", self.endpoint.clone()),
            ("AWS_ALLOW_HTTP", "true".into()),
            ("AWS_ACCESS_KEY_ID", "test".into()),
            ("AWS_SECRET_ACCESS_KEY", "test".into()),
            ("AWS_DEFAULT_REGION", "us-east-1".into()),
        ]
    }

    fn run(&self, args: &[&str]) -> std::process::Output {
        no_panic(args, Command::new(bin()).args(args).envs(self.env()).output().unwrap())
    }

    fn store(&self, url: &str) -> S3Store {
        S3Store::open_with(
            url,
            &[
                ("aws_endpoint", &self.endpoint),
                ("aws_allow_http", "true"),
                ("aws_access_key_id", "test"),
                ("aws_secret_access_key", "test"),
                ("aws_region", "us-east-1"),
            ],
        )
        .unwrap()
    }
}

impl Drop for Moto {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn s3_bake(moto: &Moto, manifest: &Path, url: &str, extra: &[&str]) -> String {
    let mut args = vec!["bake", "--manifest", manifest.to_str().unwrap(), "--out", url];
    args.extend_from_slice(extra);
    let o = moto.run(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    stderr(&o)
}

fn pull(moto: &Moto, from: &str, dir: &Path) {
    let o = moto.run(&["pull", from, dir.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
}

const SCENES: [&str; 8] = [
    "car_000",
    "car_001",
    "car_002",
    "car_003",
    "checker_cube",
    "uv_sphere",
    "plain_torus",
    "cube",
];

#[test]
fn an_s3_bake_equals_a_local_one_and_reruns_only_what_changed() {
    let moto = Moto::start();
    let dir = tempfile::tempdir().unwrap();
    let m = project(dir.path(), &[]);
    let whole = dir.path().join("whole");
    bake(&m, &whole, &[]);
    let url = format!("{}/nightly", moto.bucket("bake"));
    let log = s3_bake(&moto, &m, &url, &["--partition", "0/2"]);
    let log2 = s3_bake(&moto, &m, &url, &["--partition", "1/2"]);
    let mut names = baked_names(&log);
    names.extend(baked_names(&log2));
    names.sort();
    let mut want: Vec<String> = SCENES.iter().map(|s| s.to_string()).collect();
    want.sort();
    assert_eq!(names, want);
    // Pulled back, every scene equals the local bake; boto3 sees the record and the files of
    // one generation per scene, nothing else.
    let keys = moto.ls("bake", "nightly/");
    for scene in SCENES {
        let dest = dir.path().join("pulled").join(scene);
        pull(&moto, &format!("{url}/{scene}"), &dest);
        assert_same_output(&whole.join(scene), &dest);
        let rec = moto.store(&url).committed(scene).unwrap().unwrap();
        assert!(
            rec.objects.starts_with(&format!("{}.", rec.generation)),
            "{}",
            rec.objects
        );
        let mine: Vec<&String> = keys
            .keys()
            .filter(|k| k.starts_with(&format!("nightly/{scene}/")))
            .collect();
        assert_eq!(mine.len(), rec.files.len() + 1, "{scene}: {mine:?}");
        for (f, n) in &rec.files {
            assert_eq!(keys[&format!("nightly/{scene}/{}/{f}", rec.objects)], *n);
        }
    }
    // A rerun is all up to date.
    let again = s3_bake(&moto, &m, &url, &[]);
    assert_eq!(again.matches("up to date ").count(), 8, "{again}");
    // A changed texture rebakes only its scene, and its old generation is removed.
    let old_objects = moto.store(&url).committed("car_000").unwrap().unwrap().objects;
    let png = dir.path().join("meshes/cars/car_000_palette.png");
    let mut img = image::open(&png).unwrap().to_rgb8();
    img.pixels_mut().for_each(|p| p.0 = [255 - p.0[0], p.0[1], p.0[2]]);
    img.save(&png).unwrap();
    let third = s3_bake(&moto, &m, &url, &[]);
    assert_eq!(baked_names(&third), ["car_000"], "{third}");
    assert_eq!(third.matches("up to date ").count(), 7, "{third}");
    let keys = moto.ls("bake", "nightly/car_000/");
    assert!(
        !keys.keys().any(|k| k.contains(&old_objects)),
        "the old prefix stays: {keys:?}"
    );
    // The index on the bucket: every scene, then a no-op.
    let o = moto.run(&["index", "--manifest", m.to_str().unwrap(), "--out", &url]);
    assert!(o.status.success(), "{}", stderr(&o));
    // --gc removes an upload's prefix that no record names, and nothing that is not ours.
    let junk = dir.path().join("junk");
    std::fs::write(&junk, b"x").unwrap();
    let orphan = format!(
        "nightly/cube/{}.a-killed-upload/shards/shard_0000.safetensors",
        "0".repeat(64)
    );
    let foreign = [
        "nightly/cube/notes/readme.txt",
        "nightly/unrelated/data.bin",
        "elsewhere/x",
    ];
    for key in std::iter::once(orphan.as_str()).chain(foreign) {
        moto.tool(&["put", "bake", key, junk.to_str().unwrap()]);
    }
    let (m_s, url_s) = (m.to_str().unwrap(), url.as_str());
    let o = moto.run(&["index", "--manifest", m_s, "--out", url_s, "--gc", "--gc-min-age", "0"]);
    assert!(
        o.status.success() && stderr(&o).contains("(unchanged)"),
        "{}",
        stderr(&o)
    );
    assert!(stderr(&o).contains("deleted 1 objects"), "{}", stderr(&o));
    let left = moto.ls("bake", "");
    assert!(!left.contains_key(&orphan));
    for key in foreign {
        assert!(left.contains_key(key), "gc deleted {key}");
    }
    let again = dir.path().join("pulled-again");
    pull(&moto, &format!("{url}/cube"), &again);
    assert_same_output(&whole.join("cube"), &again);
    let idx = moto.tool(&[
        "get",
        "bake",
        "nightly/index.json",
        dir.path().join("index.json").to_str().unwrap(),
    ]);
    assert_eq!(idx["key"], "nightly/index.json");
    let idx: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("index.json")).unwrap()).unwrap();
    assert_eq!(idx["totals"]["scenes"], 8);
}

#[test]
fn a_record_changed_between_check_and_commit_fails_the_scene_and_overwrites_nothing() {
    let moto = Moto::start();
    let dir = tempfile::tempdir().unwrap();
    let m = project(dir.path(), &[]);
    let url = format!("{}/p", moto.bucket("race"));
    s3_bake(&moto, &m, &url, &[]);
    let store = moto.store(&url);
    // A bake of `cube` checks the record, stages a new generation...
    store.check_replaceable("cube").unwrap();
    let before = store.committed("cube").unwrap().unwrap();
    let stage = store.stage("cube", "g-race").unwrap();
    stage.put("extra.txt", b"mine").unwrap();
    let mut rec = before.clone();
    rec.generation = "g-race".into();
    stage.put("scene.json", &serde_json::to_vec(&rec).unwrap()).unwrap();
    // ...another worker commits first (boto3, unconditionally)...
    let theirs = dir.path().join("theirs.json");
    let mut other = before.clone();
    other.tool = "another worker".into();
    std::fs::write(&theirs, serde_json::to_vec(&other).unwrap()).unwrap();
    moto.tool(&["put", "race", "p/cube/scene.json", theirs.to_str().unwrap()]);
    // ...and the commit fails, leaving their record and none of our files.
    match stage.commit() {
        Err(StoreError::Raced { url }) => assert!(url.ends_with("p/cube/scene.json"), "{url}"),
        other => panic!("expected a lost race, got {other:?}"),
    }
    let got = dir.path().join("got.json");
    moto.tool(&["get", "race", "p/cube/scene.json", got.to_str().unwrap()]);
    assert_eq!(std::fs::read(&got).unwrap(), std::fs::read(&theirs).unwrap());
    assert!(
        !moto.ls("race", "p/cube/").keys().any(|k| k.contains("/g-race.")),
        "the losing upload's files stay"
    );
    // A new scene's create-only commit loses the same way.
    let s2 = moto.store(&url);
    s2.check_replaceable("newcomer").unwrap();
    let stage = s2.stage("newcomer", "g1").unwrap();
    stage.put("extra.txt", b"mine").unwrap();
    stage.put("scene.json", &serde_json::to_vec(&rec).unwrap()).unwrap();
    moto.tool(&["put", "race", "p/newcomer/scene.json", theirs.to_str().unwrap()]);
    assert!(matches!(stage.commit(), Err(StoreError::Raced { .. })));
    assert_eq!(moto.ls("race", "p/newcomer/").len(), 1, "only their record");
}

#[test]
fn a_bake_killed_mid_upload_commits_nothing_and_a_rerun_completes_it() {
    let moto = Moto::start();
    let dir = tempfile::tempdir().unwrap();
    let m = project(dir.path(), &[]);
    // One scene with many files: 120 views (about 740 objects).
    let text = std::fs::read_to_string(&m)
        .unwrap()
        .replace("\"n_views\": 3", "\"n_views\": 120");
    let big = dir.path().join("manifests/big.json");
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["scenes"] = serde_json::json!([{"name": "cube", "mesh": "../meshes/cube.obj"}]);
    std::fs::write(&big, serde_json::to_string(&v).unwrap()).unwrap();
    let url = format!("{}/k", moto.bucket("kill"));
    let store = moto.store(&url);
    let mut caught = false;
    for _attempt in 0..5 {
        let mut child = Command::new(bin())
            .args([
                "bake",
                "--manifest",
                big.to_str().unwrap(),
                "--out",
                &url,
                "--quiet",
                "--force",
            ])
            .envs(moto.env())
            .spawn()
            .unwrap();
        // Kill it once objects are arriving but before the record.
        let t = Instant::now();
        loop {
            let n = store.list("cube").unwrap().len();
            let committed = store.committed("cube").unwrap().is_some();
            if committed || child.try_wait().unwrap().is_some() {
                let _ = child.kill();
                let _ = child.wait();
                break;
            }
            if n > 0 {
                child.kill().unwrap();
                child.wait().unwrap();
                caught = true;
                break;
            }
            assert!(t.elapsed() < Duration::from_secs(120));
            std::thread::sleep(Duration::from_millis(5));
        }
        if caught {
            break;
        }
        // Committed before the kill: start over in an empty prefix.
        let all: Vec<String> = store
            .list("cube")
            .unwrap()
            .into_iter()
            .map(|(r, ..)| format!("cube/{r}"))
            .collect();
        store.delete_all(&all).unwrap();
    }
    assert!(caught, "never caught the upload in flight");
    assert!(
        store.committed("cube").unwrap().is_none(),
        "a killed bake committed its record"
    );
    let partial = moto.ls("kill", "k/cube/").len();
    assert!(partial > 0);
    // The rerun completes it, and what it committed equals a local bake.
    s3_bake(&moto, &big, &url, &[]);
    let whole = dir.path().join("whole");
    bake(&big, &whole, &[]);
    let pulled = dir.path().join("pulled");
    pull(&moto, &format!("{url}/cube"), &pulled);
    assert_same_output(&whole.join("cube"), &pulled);
}

#[test]
fn pull_refuses_a_corrupt_shard_and_leaves_the_folder_alone() {
    let moto = Moto::start();
    let dir = tempfile::tempdir().unwrap();
    let m = project(dir.path(), &[]);
    let url = format!("{}/c", moto.bucket("corrupt"));
    s3_bake(&moto, &m, &url, &[]);
    let rec = moto.store(&url).committed("cube").unwrap().unwrap();
    let key = format!("c/cube/{}/{}", rec.objects, rec.shards[0].file);
    let local = dir.path().join("shard");
    moto.tool(&["get", "corrupt", &key, local.to_str().unwrap()]);
    let mut bytes = std::fs::read(&local).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0xff;
    std::fs::write(&local, bytes).unwrap();
    moto.tool(&["put", "corrupt", &key, local.to_str().unwrap()]);
    let dest: PathBuf = dir.path().join("pulled");
    let o = moto.run(&["pull", &format!("{url}/cube"), dest.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("shard_0000"), "{}", stderr(&o));
    assert!(!dest.exists(), "a failed pull left {}", dest.display());
    // Over a scene folder of ours, a failed pull leaves it as it was.
    let ours = dir.path().join("ours");
    pull(&moto, &format!("{url}/uv_sphere"), &ours);
    let before = tree(&ours);
    let o = moto.run(&["pull", &format!("{url}/cube"), ours.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(tree(&ours) == before, "a failed pull changed {}", ours.display());
    // A folder that is not a scene of ours is refused, untouched.
    let theirs = dir.path().join("theirs");
    std::fs::create_dir(&theirs).unwrap();
    std::fs::write(theirs.join("thesis.tex"), b"keep me").unwrap();
    let o = moto.run(&["pull", &format!("{url}/uv_sphere"), theirs.to_str().unwrap()]);
    assert!(
        !o.status.success() && stderr(&o).contains("not a scene baked by mesh2nerf"),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read(theirs.join("thesis.tex")).unwrap(), b"keep me");
    assert_eq!(std::fs::read_dir(&theirs).unwrap().count(), 1);
}
