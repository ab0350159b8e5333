//! `datasets.lock`: every input file of every manifest pinned by sha256 (generated files also by
//! their generator's version and seed), its keys (relative to the lock's folder, or under
//! `$DATA_ROOT/`), and pinning itself: which files a manifest reads, compared with the lock or
//! rewritten into it.

use std::collections::BTreeMap;
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{normalize_lexically, resolve_file, CliOverrides, ManifestError, Plan};
use crate::mesh::Mesh;

/// `datasets.lock`: every input file of every manifest with its sha256.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Lock {
    pub version: u32,
    /// Keyed by manifest path (relative to the lock's folder), then by file key.
    pub manifests: BTreeMap<String, BTreeMap<String, LockEntry>>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LockEntry {
    pub sha256: String,
    /// For generated files: the generator that made them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub generator: Option<GeneratorStamp>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GeneratorStamp {
    pub name: String,
    pub version: u32,
    pub seed: u64,
}

impl Lock {
    pub fn load(path: &Path) -> Result<Lock, ManifestError> {
        super::load_json(path)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("lock serialises") + "\n"
    }
}

impl Lock {
    /// Checks every input's sha256 (by lock key) against what this lock, at `lock_path`, pins for
    /// the manifest whose key is `manifest`: a bake refuses an input that changed, or one the lock
    /// does not know, naming it and how to pin it.
    pub fn check_inputs(
        &self,
        inputs: &BTreeMap<String, String>,
        lock_path: &Path,
        manifest: &str,
    ) -> Result<(), PinError> {
        let pinned = self.manifests.get(manifest);
        for (file, sha) in inputs {
            match pinned.and_then(|m| m.get(file)) {
                Some(e) if &e.sha256 == sha => {}
                Some(e) => {
                    return Err(PinError::Changed {
                        file: file.clone(),
                        sha256: sha.clone(),
                        lock: lock_path.to_path_buf(),
                        pinned: e.sha256.clone(),
                    })
                }
                None => {
                    return Err(PinError::Unpinned {
                        file: file.clone(),
                        lock: lock_path.to_path_buf(),
                        manifest: manifest.to_string(),
                    })
                }
            }
        }
        Ok(())
    }
}

/// An input that the lock does not pin as it is.
#[derive(Debug, thiserror::Error)]
pub enum PinError {
    #[error(
        "input {file} has sha256 {sha256}, but {lock} pins {pinned}; if the change is intended, run \
         `mesh2nerf lock --update`"
    )]
    Changed {
        file: String,
        sha256: String,
        lock: PathBuf,
        pinned: String,
    },
    #[error("input {file} is not pinned in {lock} (manifest {manifest}); run `mesh2nerf lock --update`")]
    Unpinned {
        file: String,
        lock: PathBuf,
        manifest: String,
    },
}

/// The lock key of a file: `$DATA_ROOT/...` for files under the data root, else the path relative
/// to the lock's folder (with `..` where needed, as for `../shared/meshes/...`).
pub fn lock_key(file: &Path, lock_dir: &Path, data_root: Option<&Path>) -> String {
    let abs = |p: &Path| {
        normalize_lexically(
            &std::env::current_dir()
                .map(|d| d.join(p))
                .unwrap_or_else(|_| p.to_path_buf()),
        )
    };
    let file = abs(file);
    if let Some(root) = data_root {
        if let Ok(rest) = file.strip_prefix(abs(root)) {
            return format!("$DATA_ROOT/{}", path_text(rest));
        }
    }
    path_text(&relative_path(&file, &abs(lock_dir)))
}

/// A path as key text that [`text_path`] turns back into the same path: UTF-8 as it is, and
/// each byte that is not UTF-8 as NUL and two hex digits (no path holds a NUL). `display()`
/// replaced such bytes, so a scene in a folder whose name is not UTF-8 re-found none of its
/// inputs and was rebaked on every run.
pub fn path_text(p: &Path) -> String {
    use std::os::unix::ffi::OsStrExt;
    let mut out = String::new();
    for chunk in p.as_os_str().as_bytes().utf8_chunks() {
        out.push_str(chunk.valid());
        for b in chunk.invalid() {
            out.push_str(&format!("\0{b:02x}"));
        }
    }
    out
}

/// The path that [`path_text`] wrote as `text`.
pub fn text_path(text: &str) -> PathBuf {
    use std::os::unix::ffi::OsStringExt;
    if !text.contains('\0') {
        return PathBuf::from(text);
    }
    let mut bytes = Vec::with_capacity(text.len());
    let mut parts = text.split('\0');
    bytes.extend_from_slice(parts.next().unwrap_or_default().as_bytes());
    for part in parts {
        match part.get(..2).and_then(|h| u8::from_str_radix(h, 16).ok()) {
            Some(b) => {
                bytes.push(b);
                bytes.extend_from_slice(part[2..].as_bytes());
            }
            None => bytes.extend_from_slice(part.as_bytes()),
        }
    }
    PathBuf::from(std::ffi::OsString::from_vec(bytes))
}

fn relative_path(target: &Path, base: &Path) -> PathBuf {
    let t: Vec<_> = target.components().collect();
    let b: Vec<_> = base.components().collect();
    let common = t.iter().zip(&b).take_while(|(x, y)| x == y).count();
    let mut out = PathBuf::new();
    for _ in common..b.len() {
        out.push("..");
    }
    for c in &t[common..] {
        out.push(c);
    }
    out
}

/// Finds `datasets.lock` in the manifest's folder or a parent of it.
pub fn find_lock(manifest: &Path) -> Option<PathBuf> {
    let abs = std::env::current_dir().ok()?.join(manifest);
    let mut dir = abs.parent();
    while let Some(d) = dir {
        let candidate = d.join("datasets.lock");
        if candidate.is_file() {
            return Some(candidate);
        }
        dir = d.parent();
    }
    None
}

/// Lock entries for the files a plan reads (used by `mesh2nerf lock`). Scenes whose mesh fails
/// to load are returned as errors so the caller can name them. With `relocate` = (from, to),
/// files under `from` are pinned as if they lay under `to` (`lock --check` reads the generated
/// dataset from a scratch copy, never writing into the user's tree).
pub fn plan_inputs(
    plan: &Plan,
    lock_dir: &Path,
    relocate: Option<(&Path, &Path)>,
) -> (BTreeMap<String, LockEntry>, Vec<String>) {
    let mut entries = BTreeMap::new();
    let mut errors = Vec::new();
    let gen_dir = plan.generate.as_ref().map(|(d, s)| (normalize_lexically(d), s.clone()));
    let pinned_as = |f: &Path| match relocate.and_then(|(from, to)| f.strip_prefix(from).ok().map(|r| to.join(r))) {
        Some(p) => p,
        None => f.to_path_buf(),
    };
    for scene in &plan.scenes {
        let mesh = match std::panic::catch_unwind(AssertUnwindSafe(|| Mesh::load_with(&scene.mesh, &scene.references)))
        {
            Ok(Ok(m)) => m,
            Ok(Err(e)) => {
                errors.push(format!("scene {}: {e}", scene.name));
                continue;
            }
            Err(_) => {
                errors.push(format!("scene {}: the loader crashed", scene.name));
                continue;
            }
        };
        for f in mesh.inputs.iter().chain(&scene.extra_inputs) {
            let sha = match crate::fsio::sha256_file(f) {
                Ok(s) => s,
                Err(e) => {
                    errors.push(format!("{}: {e}", f.display()));
                    continue;
                }
            };
            let as_pinned = pinned_as(f);
            let generator = gen_dir.as_ref().and_then(|(d, s)| {
                normalize_lexically(&as_pinned).starts_with(d).then(|| GeneratorStamp {
                    name: "mesh2nerf datagen".into(),
                    version: crate::datagen::GENERATOR_VERSION,
                    seed: s.seed,
                })
            });
            entries.insert(
                lock_key(&as_pinned, lock_dir, plan.data_root.as_deref()),
                LockEntry { sha256: sha, generator },
            );
        }
    }
    (entries, errors)
}

/// What [`pin`] found: the pins of every manifest it could resolve, and the problems to report.
pub struct Pins {
    pub lock: Lock,
    /// Inputs that could not be pinned (a mesh that fails to load, a file that cannot be read,
    /// a generated file that was modified), one line each.
    pub problems: Vec<String>,
    /// Manifests left as the old lock had them (they need a data root that is not set): key and
    /// why.
    pub skipped: Vec<(String, String)>,
}

/// Whether [`pin`] may write the generated dataset.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PinMode {
    /// `lock --check`: writes nothing. A manifest's generated files are compared with what the
    /// generator writes (a modified one is a problem) and pinned from a scratch copy in the
    /// system's temporary folder.
    Check,
    /// `lock --update`: generates the dataset where the manifest says, then pins it.
    Update,
}

/// Pins every input of the manifests `files` (keys relative to `lock_dir`), keeping `old`'s pins
/// of the manifests that cannot be resolved here for want of a data root.
pub fn pin(
    files: &[PathBuf],
    lock_dir: &Path,
    data_root: Option<&Path>,
    old: &Lock,
    mode: PinMode,
) -> Result<Pins, LockError> {
    let mut pins = Pins {
        lock: Lock {
            version: 1,
            manifests: Default::default(),
        },
        problems: Vec::new(),
        skipped: Vec::new(),
    };
    for m in files {
        let key = lock_key(m, lock_dir, None);
        let cli = CliOverrides {
            out: None,
            data_root: data_root.map(Path::to_path_buf),
            trust_references: false,
        };
        let mut plan = match resolve_file(m, &cli) {
            Ok(p) => p,
            Err(e @ ManifestError::NoDataRoot { .. }) => {
                pins.skipped.push((key.clone(), e.to_string()));
                if let Some(prev) = old.manifests.get(&key) {
                    pins.lock.manifests.insert(key, prev.clone());
                }
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        let mut scratch = None;
        if let Some((gdir, spec)) = plan.generate.clone() {
            let spec = crate::datagen::DatasetSpec {
                seed: spec.seed,
                n_cars: spec.n_cars,
                family: spec.family,
            };
            match mode {
                PinMode::Update => crate::datagen::generate(&gdir, &spec)?,
                PinMode::Check => {
                    for f in crate::datagen::modified_files(&gdir, &spec)? {
                        pins.problems.push(format!(
                            "{key}: {} differs from what the generator writes (seed {}, version {}): it was \
                             modified; `mesh2nerf generate` or `make bake` restores it",
                            f.display(),
                            spec.seed,
                            crate::datagen::GENERATOR_VERSION
                        ));
                    }
                    let s = crate::datagen::Scratch::generate(&spec)?;
                    let gdir = normalize_lexically(&gdir);
                    for scene in &mut plan.scenes {
                        if let Ok(rest) = normalize_lexically(&scene.mesh).strip_prefix(&gdir) {
                            scene.mesh = s.dir.join(rest);
                        }
                    }
                    scratch = Some((s, gdir));
                    Vec::new()
                }
            };
        }
        let relocate = scratch.as_ref().map(|(s, gdir)| (s.dir.as_path(), gdir.as_path()));
        let (entries, errors) = plan_inputs(&plan, lock_dir, relocate);
        pins.problems.extend(errors.into_iter().map(|e| format!("{key}: {e}")));
        pins.lock.manifests.insert(key, entries);
    }
    Ok(pins)
}

/// Where `new` (the inputs as they are) differs from `pinned` (the lock), one line each.
pub fn differences(pinned: &Lock, new: &Lock) -> Vec<String> {
    let mut diffs = Vec::new();
    for (m, entries) in &new.manifests {
        let pinned = pinned.manifests.get(m);
        for (file, e) in entries {
            match pinned.and_then(|p| p.get(file)) {
                Some(p) if p.sha256 == e.sha256 => {}
                Some(p) => diffs.push(format!(
                    "{m}: {file} has sha256 {} but the lock pins {}",
                    e.sha256, p.sha256
                )),
                None => diffs.push(format!("{m}: {file} is not in the lock")),
            }
        }
        if let Some(p) = pinned {
            for file in p.keys().filter(|f| !entries.contains_key(*f)) {
                diffs.push(format!("{m}: the lock pins {file}, which the manifest no longer reads"));
            }
        }
    }
    diffs
}

/// What stops `mesh2nerf lock`.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    #[error(transparent)]
    Generate(#[from] crate::datagen::DatagenError),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lock_keys_are_relative_or_data_root() {
        assert_eq!(
            lock_key(Path::new("/r/a/b.obj"), Path::new("/r/repo"), None),
            "../a/b.obj"
        );
        assert_eq!(
            lock_key(Path::new("/d/x/b.obj"), Path::new("/r"), Some(Path::new("/d"))),
            "$DATA_ROOT/x/b.obj"
        );
        // Keys of paths that are not UTF-8 turn back into the same paths.
        use std::os::unix::ffi::OsStrExt;
        let odd = Path::new(std::ffi::OsStr::from_bytes(b"/d/caf\xe9/x\xff\xfe.obj"));
        let key = lock_key(odd, Path::new("/d"), None);
        assert_eq!(key, "caf\u{0}e9/x\u{0}ff\u{0}fe.obj");
        assert_eq!(
            text_path(&key),
            Path::new(std::ffi::OsStr::from_bytes(b"caf\xe9/x\xff\xfe.obj"))
        );
        assert_eq!(text_path("plain/é.obj"), PathBuf::from("plain/é.obj"));
    }
}
