//! A scene's input files: their sha256 (by lock key), the check against `datasets.lock`, and
//! the incremental shortcut that keeps a stored scene whose inputs and configuration are
//! unchanged.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::{config_hash, SceneError};
use crate::dataset::store::Store;
use crate::fsio::sha256_file;
use crate::manifest::{lock_key, text_path, ScenePlan};

/// Where the lock's keys are relative to, and the data root `$DATA_ROOT/` keys name.
pub(super) struct KeyBase<'a> {
    pub lock_dir: &'a Path,
    pub data_root: Option<&'a Path>,
}

impl KeyBase<'_> {
    pub fn key(&self, file: &Path) -> String {
        lock_key(file, self.lock_dir, self.data_root)
    }

    /// The file a key names.
    pub fn path(&self, key: &str) -> PathBuf {
        match (key.strip_prefix("$DATA_ROOT/"), self.data_root) {
            (Some(rest), Some(root)) => root.join(text_path(rest)),
            _ => self.lock_dir.join(text_path(key)),
        }
    }
}

/// The sha256 of every file, by lock key; `known` is a file already hashed, with its result.
pub(super) fn hash_inputs(
    files: &[PathBuf],
    base: &KeyBase,
    known: Option<(&Path, &std::io::Result<String>)>,
) -> Result<BTreeMap<String, String>, SceneError> {
    let mut out = BTreeMap::new();
    for f in files {
        let hash = match known {
            Some((path, hash)) if path == f.as_path() => match hash {
                Ok(h) => Ok(h.clone()),
                Err(e) => Err(std::io::Error::new(e.kind(), e.to_string())),
            },
            _ => sha256_file(f),
        };
        let h = hash.map_err(|source| SceneError::Hash {
            path: f.clone(),
            source,
        })?;
        out.insert(base.key(f), h);
    }
    Ok(out)
}

/// Whether the stored scene may be kept as it is: its record has this scene's configuration
/// hash, every input hashes as recorded, and every file it records is there with its recorded
/// size (a deleted or truncated shard rebakes; records from before file sizes were kept check
/// their shards). An input that the lock pins otherwise is an error, as it is when the scene is
/// rebaked: the shortcut never hides it.
pub(super) fn is_up_to_date(
    store: &impl Store,
    scene: &ScenePlan,
    base: &KeyBase,
    check_lock: impl Fn(&BTreeMap<String, String>) -> Result<(), SceneError>,
) -> Result<bool, SceneError> {
    let Some(rec) = store.record(&scene.name) else {
        return Ok(false);
    };
    if rec.config_sha256 != config_hash(scene, &base.key(&scene.mesh)) {
        return Ok(false);
    }
    let mut sizes: Vec<(String, u64)> = rec.files.iter().map(|(f, &n)| (f.clone(), n)).collect();
    if sizes.is_empty() {
        sizes = rec.shards.iter().map(|s| (s.file.clone(), s.bytes)).collect();
    }
    if sizes
        .iter()
        .any(|(file, size)| store.file_size(&scene.name, file) != Some(*size))
    {
        return Ok(false);
    }
    // Every recorded input must still hash the same (keys are lock keys, files re-found by them).
    let files: Vec<PathBuf> = rec.inputs.keys().map(|k| base.path(k)).collect();
    match hash_inputs(&files, base, None) {
        Ok(now) if now == rec.inputs => {}
        _ => return Ok(false),
    }
    check_lock(&rec.inputs)?;
    Ok(true)
}
