//! One dataset index over an output folder that several bake workers wrote (`mesh2nerf index`).
//!
//! After a partitioned bake, one step reads every committed scene record of the folder and
//! writes `index.json` (scenes, their generations, shards with checksums, ray counts, bytes)
//! and `index-report.json`, what changed since the previous index: scenes added, rebaked (and
//! why: an input, the configuration, or the baker's version), unchanged, removed, failed (with
//! the reason the worker left) and missing (in the manifest, but neither baked nor failed: a
//! worker that died before it reached them).
//!
//! The step is idempotent: run again over an unchanged folder it writes the same `index.json`
//! and leaves the report of the run that saw the changes. Both files are written atomically.
//!
//! A worker records a failed scene as `OUT/.mesh2nerf-failed/<scene>.json` (the reason, host,
//! job and process) and removes that file when the scene next bakes or is found up to date.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::files::write_atomic;
use super::{DatasetError, SceneRecord};

pub const INDEX_FORMAT: &str = "mesh2nerf-index/1";
pub const INDEX_FILE: &str = "index.json";
pub const REPORT_FILE: &str = "index-report.json";
/// Where workers leave the reasons of failed scenes.
pub const FAILED_DIR: &str = ".mesh2nerf-failed";

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// `index.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Index {
    pub format: String,
    pub scenes: Vec<IndexedScene>,
    pub totals: Totals,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Totals {
    pub scenes: usize,
    pub shards: usize,
    pub rays: u64,
    pub bytes: u64,
}

/// One committed scene. Its generation is the hash of everything that decides its output
/// (the configuration hash and every input's hash): two bakes of one generation wrote the same
/// files.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IndexedScene {
    pub name: String,
    /// The scene's folder, relative to the index.
    pub dir: String,
    pub generation: String,
    pub config_sha256: String,
    pub bake_version: u32,
    pub mesh: String,
    pub inputs: BTreeMap<String, String>,
    pub rays: u64,
    pub views: usize,
    /// Files of the scene, scene.json included (an object store's PUTs for one bake; 0 in
    /// indexes written before it was kept).
    #[serde(default)]
    pub files: usize,
    /// Every file of the scene (scene.json excluded), with its size.
    pub bytes: u64,
    pub shards: Vec<IndexedShard>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IndexedShard {
    pub file: String,
    pub rays: u64,
    pub bytes: u64,
    pub data_blake3: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub header_blake3: Option<String>,
}

/// Why a worker failed a scene (`.mesh2nerf-failed/<scene>.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Failure {
    pub scene: String,
    pub reason: String,
    pub host: String,
    pub job: String,
    pub pid: u32,
    /// Seconds since the Unix epoch.
    pub at: u64,
}

impl Failure {
    /// Scene `scene`'s failure, by this process of `host` and `job`, now.
    pub fn now(scene: &str, reason: &str, host: &str, job: &str) -> Failure {
        Failure {
            scene: scene.to_string(),
            reason: reason.to_string(),
            host: host.to_string(),
            job: job.to_string(),
            pid: std::process::id(),
            at: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
        }
    }

    /// The record's file contents.
    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec_pretty(self).expect("a failure serialises")
    }
}

/// `index-report.json`: the changes since the previous index.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub format: String,
    pub added: Vec<String>,
    /// Scene → why (`input changed: KEY, ...`, `configuration changed`, `baker version V → W`,
    /// `rebaked, same generation` where a forced rebake wrote other bytes).
    pub rebaked: BTreeMap<String, String>,
    pub unchanged: Vec<String>,
    pub removed: Vec<String>,
    /// Scene → the worker's reason; the scene's older generation, if any, is still indexed.
    pub failed: BTreeMap<String, String>,
    /// In the manifest but neither committed nor failed.
    pub missing: Vec<String>,
}

impl Report {
    /// Whether the nightly job should be called a failure.
    pub fn has_failures(&self) -> bool {
        !self.failed.is_empty() || !self.missing.is_empty()
    }
}

/// Records why scene `name` failed, for the index (written atomically; a worker that cannot
/// write it still reports the failure on its own output).
pub fn record_failure(out: &Path, name: &str, reason: &str, host: &str, job: &str) -> std::io::Result<()> {
    let dir = out.join(FAILED_DIR);
    std::fs::create_dir_all(&dir)?;
    write_atomic(
        &dir.join(format!("{name}.json")),
        &Failure::now(name, reason, host, job).to_json(),
    )
}

/// Where scene `name`'s failure record lies in the folder `out`.
pub fn failure_path(out: &Path, name: &str) -> PathBuf {
    out.join(FAILED_DIR).join(format!("{name}.json"))
}

/// Removes the failure record of scene `name` (it baked, or was up to date).
pub fn clear_failure(out: &Path, name: &str) -> std::io::Result<()> {
    match std::fs::remove_file(failure_path(out, name)) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
        _ => Ok(()),
    }
}

/// The generation of a record: [`generation_of`] its configuration hash and input hashes.
pub fn generation(rec: &SceneRecord) -> String {
    generation_of(&rec.config_sha256, &rec.inputs)
}

/// A scene's generation: the SHA-256 of its configuration hash and its inputs' hashes, the
/// whole of what decides its output (two bakes of one generation write the same files).
pub fn generation_of(config_sha256: &str, inputs: &BTreeMap<String, String>) -> String {
    use sha2::Digest;
    let key = serde_json::json!({"config": config_sha256, "inputs": inputs});
    crate::fsio::hex(&sha2::Sha256::digest(key.to_string().as_bytes()))
}

fn indexed(name: &str, rec: &SceneRecord) -> IndexedScene {
    IndexedScene {
        name: name.to_string(),
        dir: name.to_string(),
        generation: generation(rec),
        config_sha256: rec.config_sha256.clone(),
        bake_version: rec.bake_version,
        mesh: rec.mesh.clone(),
        inputs: rec.inputs.clone(),
        rays: rec.counts.rays,
        views: rec.counts.views,
        files: rec.files.len() + 1,
        bytes: rec.files.values().sum(),
        shards: rec
            .shards
            .iter()
            .map(|s| IndexedShard {
                file: s.file.clone(),
                rays: s.rays,
                bytes: s.bytes,
                data_blake3: s.data_blake3.clone(),
                header_blake3: s.header_blake3.clone(),
            })
            .collect(),
    }
}

/// What [`build`] did.
pub struct Built {
    pub index: Index,
    pub report: Report,
    /// Whether `index.json` changed (and so the report was rewritten).
    pub changed: bool,
}

/// Where an index is built: a folder of scenes, or an object store's prefix.
pub trait Catalog {
    /// The committed scenes that `wanted` takes, with their records, sorted by name: each
    /// record read once. A record that cannot be read is an error that names it.
    fn records(&self, wanted: &dyn Fn(&str) -> bool) -> Result<Vec<(String, SceneRecord)>, DatasetError>;
    fn failures(&self) -> Result<BTreeMap<String, Failure>, DatasetError>;
    /// A file beside the scenes (`index.json`), `None` when absent.
    fn read_file(&self, file: &str) -> Result<Option<Vec<u8>>, DatasetError>;
    /// Writes a file beside the scenes whole (readers see the old one or the new one).
    fn write_file(&self, file: &str, bytes: &[u8]) -> Result<(), DatasetError>;
    /// The address of such a file, for messages.
    fn location(&self, file: &str) -> String;
}

/// A folder of scenes.
pub struct Folder<'a>(pub &'a Path);

impl Catalog for Folder<'_> {
    fn records(&self, wanted: &dyn Fn(&str) -> bool) -> Result<Vec<(String, SceneRecord)>, DatasetError> {
        let out = self.0;
        let mut names: Vec<String> = Vec::new();
        for entry in std::fs::read_dir(out).map_err(io(out))? {
            let entry = entry.map_err(io(out))?;
            let Some(name) = entry.file_name().to_str().map(str::to_string) else {
                continue;
            };
            if name.starts_with('.') || !wanted(&name) || !super::store::is_our_scene_folder(&entry.path()) {
                continue;
            }
            names.push(name);
        }
        names.sort();
        names
            .into_iter()
            .map(|n| SceneRecord::read(&out.join(&n)).map(|r| (n, r)))
            .collect()
    }

    fn failures(&self) -> Result<BTreeMap<String, Failure>, DatasetError> {
        read_failures(self.0)
    }

    fn read_file(&self, file: &str) -> Result<Option<Vec<u8>>, DatasetError> {
        let path = self.0.join(file);
        match crate::fsio::read_regular(&path, crate::fsio::MAX_JSON_BYTES) {
            Ok(b) => Ok(Some(b)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(io(&path)(e)),
        }
    }

    fn write_file(&self, file: &str, bytes: &[u8]) -> Result<(), DatasetError> {
        let path = self.0.join(file);
        write_atomic(&path, bytes).map_err(io(&path))
    }

    fn location(&self, file: &str) -> String {
        self.0.join(file).display().to_string()
    }
}

/// Indexes the committed scenes of `out` (only `expected`'s, and those missing named, when a
/// manifest's scene names are given), compares with the previous `index.json`, and writes both
/// files. A record that cannot be read is an error that names it: the index never leaves a
/// scene out silently.
pub fn build(out: &dyn Catalog, expected: Option<&[String]>) -> Result<Built, DatasetError> {
    let wanted: Option<BTreeSet<&str>> = expected.map(|e| e.iter().map(String::as_str).collect());
    let scenes: Vec<IndexedScene> = out
        .records(&|n| wanted.as_ref().is_none_or(|w| w.contains(n)))?
        .iter()
        .map(|(name, rec)| indexed(name, rec))
        .collect();
    let totals = Totals {
        scenes: scenes.len(),
        shards: scenes.iter().map(|s| s.shards.len()).sum(),
        rays: scenes.iter().map(|s| s.rays).sum(),
        bytes: scenes.iter().map(|s| s.bytes).sum(),
    };
    let index = Index {
        format: INDEX_FORMAT.into(),
        scenes,
        totals,
    };
    let failures = out.failures()?;

    let previous: Option<Index> = match out.read_file(INDEX_FILE)? {
        Some(bytes) => Some(serde_json::from_slice(&bytes).map_err(|e| DatasetError::Invalid {
            path: PathBuf::from(out.location(INDEX_FILE)),
            message: format!("not an index of ours ({e}); move it away to start a new one"),
        })?),
        None => None,
    };
    let mut report = compare(previous.as_ref(), &index);
    for (name, f) in &failures {
        if wanted.as_ref().is_none_or(|w| w.contains(name.as_str())) {
            report
                .failed
                .insert(name.clone(), format!("{} (host {}, job {})", f.reason, f.host, f.job));
        }
    }
    if let Some(e) = expected {
        let have: BTreeSet<&str> = index.scenes.iter().map(|s| s.name.as_str()).collect();
        report.missing = e
            .iter()
            .filter(|n| !have.contains(n.as_str()) && !report.failed.contains_key(*n))
            .cloned()
            .collect();
        report.missing.sort();
    }
    let changed = previous.as_ref() != Some(&index);
    // Unchanged: the report of the run that saw the changes stays, unless failures changed.
    let old_report: Option<Report> = out
        .read_file(REPORT_FILE)
        .ok()
        .flatten()
        .and_then(|b| serde_json::from_slice(&b).ok());
    let keep_old = !changed
        && old_report
            .as_ref()
            .is_some_and(|r| r.failed == report.failed && r.missing == report.missing);
    if keep_old {
        report = old_report.expect("checked");
    } else {
        out.write_file(
            REPORT_FILE,
            &serde_json::to_vec_pretty(&report).expect("a report serialises"),
        )?;
    }
    if changed {
        out.write_file(
            INDEX_FILE,
            &serde_json::to_vec_pretty(&index).expect("an index serialises"),
        )?;
    }
    Ok(Built { index, report, changed })
}

/// Whether `path` is an index of ours (a JSON file whose `format` is [`INDEX_FORMAT`]).
pub fn is_index_file(path: &Path) -> bool {
    #[derive(Deserialize)]
    struct Format {
        format: String,
    }
    path.is_file()
        && crate::fsio::read_regular(path, crate::fsio::MAX_JSON_BYTES)
            .ok()
            .and_then(|b| serde_json::from_slice::<Format>(&b).ok())
            .is_some_and(|f| f.format == INDEX_FORMAT)
}

/// The scene folders an `index.json` lists (beside it), each checked to hold the generation
/// the index recorded: a trainer reads the scenes the index step saw, or is told which one
/// changed since.
pub fn scene_dirs(index_path: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let bytes = crate::fsio::read_regular(index_path, crate::fsio::MAX_JSON_BYTES).map_err(io(index_path))?;
    let index: Index = serde_json::from_slice(&bytes).map_err(|e| DatasetError::Invalid {
        path: index_path.to_path_buf(),
        message: format!("not a mesh2nerf index ({e})"),
    })?;
    if index.format != INDEX_FORMAT {
        return Err(DatasetError::Invalid {
            path: index_path.to_path_buf(),
            message: format!("index format {:?}, expected {INDEX_FORMAT:?}", index.format),
        });
    }
    let base = index_path.parent().unwrap_or(Path::new("."));
    let mut dirs = Vec::with_capacity(index.scenes.len());
    for s in &index.scenes {
        let dir = SceneRecord::file_in(base, &s.dir)?;
        let rec = SceneRecord::read(&dir)?;
        if generation(&rec) != s.generation {
            return Err(DatasetError::Invalid {
                path: dir.join("scene.json"),
                message: format!(
                    "scene {} was rebaked since {} was written (another generation): run mesh2nerf index again",
                    s.name,
                    index_path.display()
                ),
            });
        }
        dirs.push(dir);
    }
    Ok(dirs)
}

/// The failure records of `out`, by scene.
fn read_failures(out: &Path) -> Result<BTreeMap<String, Failure>, DatasetError> {
    let dir = out.join(FAILED_DIR);
    let mut failures = BTreeMap::new();
    let rd = match std::fs::read_dir(&dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(failures),
        Err(e) => return Err(io(&dir)(e)),
    };
    for entry in rd {
        let entry = entry.map_err(io(&dir))?;
        let path: PathBuf = entry.path();
        if path.extension().is_none_or(|e| e != "json") {
            continue;
        }
        let bytes = crate::fsio::read_regular(&path, crate::fsio::MAX_JSON_BYTES).map_err(io(&path))?;
        let f: Failure = serde_json::from_slice(&bytes).map_err(|e| DatasetError::Invalid {
            path: path.clone(),
            message: format!("not a failure record ({e})"),
        })?;
        failures.insert(f.scene.clone(), f);
    }
    Ok(failures)
}

/// The changes from `previous` to `index`.
pub fn compare(previous: Option<&Index>, index: &Index) -> Report {
    let mut r = Report {
        format: "mesh2nerf-index-report/1".into(),
        ..Default::default()
    };
    let old: BTreeMap<&str, &IndexedScene> = previous
        .map(|p| p.scenes.iter().map(|s| (s.name.as_str(), s)).collect())
        .unwrap_or_default();
    for s in &index.scenes {
        match old.get(s.name.as_str()) {
            None => r.added.push(s.name.clone()),
            Some(o) if *o == s => r.unchanged.push(s.name.clone()),
            Some(o) => {
                r.rebaked.insert(s.name.clone(), why_rebaked(o, s));
            }
        }
    }
    let now: BTreeSet<&str> = index.scenes.iter().map(|s| s.name.as_str()).collect();
    r.removed = old
        .keys()
        .filter(|n| !now.contains(*n))
        .map(|n| n.to_string())
        .collect();
    r
}

fn why_rebaked(old: &IndexedScene, new: &IndexedScene) -> String {
    if old.bake_version != new.bake_version {
        return format!("baker version {} → {}", old.bake_version, new.bake_version);
    }
    let mut changed: Vec<&str> = new
        .inputs
        .iter()
        .filter(|(k, v)| old.inputs.get(*k) != Some(*v))
        .map(|(k, _)| k.as_str())
        .collect();
    changed.extend(
        old.inputs
            .keys()
            .filter(|k| !new.inputs.contains_key(*k))
            .map(String::as_str),
    );
    if old.config_sha256 != new.config_sha256 {
        if old.mesh != new.mesh {
            return format!("configuration changed (mesh {} → {})", old.mesh, new.mesh);
        }
        return "configuration changed".into();
    }
    if !changed.is_empty() {
        return format!("input changed: {}", changed.join(", "));
    }
    "rebaked, same generation (forced), other bytes".into()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(name: &str, cfg: &str, input: &str, v: u32) -> IndexedScene {
        IndexedScene {
            name: name.into(),
            dir: name.into(),
            generation: format!("{cfg}{input}"),
            config_sha256: cfg.into(),
            bake_version: v,
            mesh: format!("{name}.obj"),
            inputs: [(format!("{name}.obj"), input.to_string())].into(),
            rays: 10,
            views: 1,
            files: 2,
            bytes: 100,
            shards: vec![],
        }
    }

    fn index(scenes: Vec<IndexedScene>) -> Index {
        Index {
            format: INDEX_FORMAT.into(),
            totals: Totals {
                scenes: scenes.len(),
                shards: 0,
                rays: 0,
                bytes: 0,
            },
            scenes,
        }
    }

    #[test]
    fn change_report_says_why() {
        let old = index(vec![
            scene("a", "c1", "i1", 3),
            scene("b", "c1", "i1", 3),
            scene("c", "c1", "i1", 3),
            scene("d", "c1", "i1", 3),
            scene("gone", "c1", "i1", 3),
        ]);
        let new = index(vec![
            scene("a", "c1", "i1", 3),
            scene("b", "c1", "i2", 3),
            scene("c", "c2", "i1", 3),
            scene("d", "c3", "i1", 4),
            scene("new", "c1", "i1", 3),
        ]);
        let r = compare(Some(&old), &new);
        assert_eq!(r.added, ["new"]);
        assert_eq!(r.unchanged, ["a"]);
        assert_eq!(r.removed, ["gone"]);
        assert_eq!(r.rebaked["b"], "input changed: b.obj");
        assert_eq!(r.rebaked["c"], "configuration changed");
        assert_eq!(r.rebaked["d"], "baker version 3 → 4");
        let first = compare(None, &new);
        assert_eq!(first.added.len(), 5);
        assert!(first.rebaked.is_empty() && first.removed.is_empty());
    }
}
