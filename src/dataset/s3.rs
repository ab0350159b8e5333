//! Scenes in an S3-compatible object store (`bake --out s3://bucket/prefix`), through the
//! `object_store` crate: the endpoint and credentials come from the usual `AWS_*` variables
//! (`AWS_ENDPOINT` and `AWS_ALLOW_HTTP=true` for a local server).
//!
//! The same atomicity as a folder, without renames:
//! - a scene's files go under `PREFIX/<scene>/<generation>.<attempt>/`: the generation is the
//!   hash of the scene's configuration and inputs ([`super::index::generation_of`]), the
//!   attempt this upload's host, job, process and time. No upload writes where another one
//!   does, or where a committed record points;
//! - the commit is one conditional PUT of `PREFIX/<scene>/scene.json`, which names the prefix
//!   (`objects`): create-only when the scene was new at its check, ETag-conditional when it
//!   replaces a record. A record that changed between the check and the commit (another worker
//!   won) fails this scene, overwrites nothing, and this upload's files are deleted;
//! - the replaced prefix is removed after the commit; until the commit, readers see the old
//!   record and its files whole. A bake killed mid-upload leaves a prefix no record names
//!   (`index --gc` removes it once it is old enough not to be an upload in flight).
//!
//! Files are staged in a local temporary folder named by host, job and process (the baker's
//! writers are the folder store's), then uploaded at the commit, several at a time.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use futures::{StreamExt, TryStreamExt};
use object_store::aws::AmazonS3Builder;
use object_store::path::Path as Key;
use object_store::{ObjectStore, PutMode, PutOptions, PutPayload, UpdateVersion};

use super::index::Failure;
use super::shard::{TensorSource, Written};
use super::store::{FolderWriter, Owner, SceneLock, Stage, Store, StoreError};
use super::{SceneRecord, SCENE_FORMAT};

/// Uploads (and deletes) in flight at once.
const CONCURRENCY: usize = 16;

/// What the commit needs to know of a scene's record as its check saw it.
#[derive(Clone, Debug)]
enum Seen {
    Absent,
    Record {
        e_tag: Option<String>,
        version: Option<String>,
        record: Box<SceneRecord>,
    },
}

/// Whether `dir` is a prefix an upload of ours writes: 64 hex digits of a generation, a dot,
/// an attempt.
fn is_objects_prefix(dir: &str) -> bool {
    dir.len() > 65 && dir.as_bytes()[64] == b'.' && dir[..64].bytes().all(|b| b.is_ascii_hexdigit())
}

/// Stores opened by this process (their staging folders must differ).
static OPENED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// A committed record as one GET read it.
struct Fetched {
    record: SceneRecord,
    e_tag: Option<String>,
    version: Option<String>,
}

/// An object store's bucket and prefix, holding scenes as `PREFIX/<scene>/...`.
pub struct S3Store {
    store: Arc<dyn ObjectStore>,
    /// `s3://bucket/prefix`, for messages.
    pub url: String,
    bucket: String,
    prefix: String,
    rt: tokio::runtime::Runtime,
    seen: Mutex<HashMap<String, Seen>>,
    /// The committed generation's files and sizes, listed once per scene.
    listed: Mutex<HashMap<String, BTreeMap<String, u64>>>,
    staging: PathBuf,
    owner: Owner,
    /// The scenes with a failure record, listed at the first clear (one LIST, not one DELETE
    /// per scene baked or found up to date).
    failed: std::sync::OnceLock<Mutex<std::collections::HashSet<String>>>,
}

fn err(url: &str, what: &str, e: impl std::fmt::Display) -> StoreError {
    StoreError::Remote {
        url: url.to_string(),
        message: format!("{what}: {e}"),
    }
}

/// Whether `out` names an object store (`s3://`).
pub fn is_url(out: &str) -> bool {
    out.starts_with("s3://")
}

impl S3Store {
    /// Opens `s3://bucket/prefix` (the prefix may be empty), configured from `AWS_*`.
    pub fn open(url: &str) -> Result<S3Store, StoreError> {
        S3Store::open_with(url, &[])
    }

    /// [`S3Store::open`] with settings over those of the environment (`object_store`'s
    /// configuration keys, such as `aws_endpoint`, `aws_allow_http`, `aws_access_key_id`).
    pub fn open_with(url: &str, options: &[(&str, &str)]) -> Result<S3Store, StoreError> {
        let rest = url
            .strip_prefix("s3://")
            .ok_or_else(|| err(url, "not an s3:// address", "expected s3://bucket/prefix"))?;
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(err(url, "no bucket", "expected s3://bucket/prefix"));
        }
        let prefix = prefix.trim_matches('/').to_string();
        let mut builder = AmazonS3Builder::from_env().with_bucket_name(bucket);
        for (k, v) in options {
            let key = k
                .parse::<object_store::aws::AmazonS3ConfigKey>()
                .map_err(|e| err(url, "unknown object store setting", e))?;
            builder = builder.with_config(key, *v);
        }
        let store = builder
            .build()
            .map_err(|e| err(url, "cannot configure the object store (AWS_* variables)", e))?;
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .map_err(|e| err(url, "cannot start the I/O runtime", e))?;
        let owner = Owner::this_process();
        let n = OPENED.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let staging = std::env::temp_dir().join(format!("mesh2nerf-s3@{}-{}-{}-{n}", owner.host, owner.job, owner.pid));
        Ok(S3Store {
            store: Arc::new(store),
            url: format!("s3://{bucket}/{prefix}"),
            bucket: bucket.to_string(),
            prefix,
            rt,
            seen: Mutex::new(HashMap::new()),
            listed: Mutex::new(HashMap::new()),
            staging,
            owner,
            failed: std::sync::OnceLock::new(),
        })
    }

    fn key(&self, rel: &str) -> Key {
        if self.prefix.is_empty() {
            Key::from(rel)
        } else {
            Key::from(format!("{}/{rel}", self.prefix))
        }
    }

    /// The address of object `rel` (relative to the prefix), for messages.
    pub fn at(&self, rel: &str) -> String {
        self.at_key(&self.key(rel))
    }

    fn at_key(&self, key: &Key) -> String {
        format!("s3://{}/{key}", self.bucket)
    }

    /// One object's bytes, `None` when there is none.
    pub fn get(&self, rel: &str) -> Result<Option<(Vec<u8>, Option<String>, Option<String>)>, StoreError> {
        let key = self.key(rel);
        self.rt.block_on(async {
            match self.store.get(&key).await {
                Ok(r) => {
                    let (e_tag, version) = (r.meta.e_tag.clone(), r.meta.version.clone());
                    let bytes = r.bytes().await.map_err(|e| err(&self.at(rel), "cannot read", e))?;
                    Ok(Some((bytes.to_vec(), e_tag, version)))
                }
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(err(&self.at(rel), "cannot read", e)),
            }
        })
    }

    /// Writes one object unconditionally.
    pub fn put(&self, rel: &str, bytes: Vec<u8>) -> Result<(), StoreError> {
        let key = self.key(rel);
        self.rt
            .block_on(self.store.put(&key, PutPayload::from(bytes)))
            .map(|_| ())
            .map_err(|e| err(&self.at(rel), "cannot write", e))
    }

    /// Every object under `rel/` with its size and age (seconds since it was written).
    pub fn list(&self, rel: &str) -> Result<Vec<(String, u64, i64)>, StoreError> {
        let key = self.key(rel);
        let base = format!("{}/", key.as_ref());
        let now = chrono_now();
        self.rt.block_on(async {
            let metas: Vec<_> = self
                .store
                .list(Some(&key))
                .try_collect()
                .await
                .map_err(|e| err(&self.at(rel), "cannot list", e))?;
            Ok(metas
                .into_iter()
                .map(|m| {
                    let full = m.location.as_ref().to_string();
                    let rest = full.strip_prefix(&base).unwrap_or(&full).to_string();
                    (rest, m.size, now - m.last_modified.timestamp())
                })
                .collect())
        })
    }

    /// The scene folders under the prefix (one level, by delimiter).
    pub fn scene_names(&self) -> Result<Vec<String>, StoreError> {
        let key = if self.prefix.is_empty() {
            None
        } else {
            Some(Key::from(self.prefix.as_str()))
        };
        let r = self
            .rt
            .block_on(self.store.list_with_delimiter(key.as_ref()))
            .map_err(|e| err(&self.url, "cannot list", e))?;
        let mut names: Vec<String> = r
            .common_prefixes
            .iter()
            .filter_map(|p| p.filename().map(str::to_string))
            .filter(|n| !n.starts_with('.'))
            .collect();
        names.sort();
        Ok(names)
    }

    /// Deletes the objects `rels` (relative to the prefix), several at a time.
    pub fn delete_all(&self, rels: &[String]) -> Result<(), StoreError> {
        let keys: Vec<Key> = rels.iter().map(|r| self.key(r)).collect();
        self.rt.block_on(async {
            futures::stream::iter(keys.iter())
                .map(|k| async move {
                    match self.store.delete(k).await {
                        Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
                        Err(e) => Err(err(&self.at_key(k), "cannot delete", e)),
                    }
                })
                .buffer_unordered(CONCURRENCY)
                .try_collect::<Vec<()>>()
                .await
                .map(|_| ())
        })
    }

    /// Scene `name`'s committed record with the ETag and version it was read at (one GET);
    /// `None` when there is none, an error naming the object when it is not a record of ours.
    fn fetch(&self, name: &str) -> Result<Option<Fetched>, StoreError> {
        let rel = format!("{name}/scene.json");
        let Some((bytes, e_tag, version)) = self.get(&rel)? else {
            return Ok(None);
        };
        let record: SceneRecord = serde_json::from_slice(&bytes).map_err(|e| StoreError::NotOurs {
            path: PathBuf::from(self.at(&rel)),
            what: if e.is_syntax() {
                "an object that is not JSON"
            } else {
                "a JSON object"
            },
        })?;
        if record.format != SCENE_FORMAT {
            return Err(StoreError::NotOurs {
                path: PathBuf::from(self.at(&rel)),
                what: "another format's record",
            });
        }
        Ok(Some(Fetched { record, e_tag, version }))
    }

    /// The committed record of scene `name` (one GET), remembered for the commit's condition.
    fn read_record(&self, name: &str) -> Result<Option<SceneRecord>, StoreError> {
        let fetched = self.fetch(name)?;
        let seen = match &fetched {
            None => Seen::Absent,
            Some(f) => Seen::Record {
                e_tag: f.e_tag.clone(),
                version: f.version.clone(),
                record: Box::new(f.record.clone()),
            },
        };
        self.seen
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(name.to_string(), seen);
        Ok(fetched.map(|f| f.record))
    }

    /// The committed record of scene `name`, read now (no condition is remembered).
    pub fn committed(&self, name: &str) -> Result<Option<SceneRecord>, StoreError> {
        Ok(self.fetch(name)?.map(|f| f.record))
    }

    /// Downloads scene `name` into the folder `dest` (replaced whole if it holds a scene of
    /// ours), checking every file's size and every shard's and the surface samples' checksums
    /// before it is published.
    pub fn pull(&self, name: &str, dest: &Path) -> Result<SceneRecord, super::DatasetError> {
        let rel = format!("{name}/scene.json");
        let rec = self.committed(name)?.ok_or_else(|| super::DatasetError::Invalid {
            path: PathBuf::from(self.at(&rel)),
            message: "no committed scene here".into(),
        })?;
        if !is_objects_prefix(&rec.objects) {
            return Err(super::DatasetError::Invalid {
                path: PathBuf::from(self.at(&rel)),
                message: format!("the record names no prefix of its files (objects {:?})", rec.objects),
            });
        }
        let parent = match dest.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).map_err(|source| super::DatasetError::Io {
            path: parent.clone(),
            source,
        })?;
        let leaf = dest
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let tmp = parent.join(self.owner.temporary_name(".pull-", &leaf));
        let _ = std::fs::remove_dir_all(&tmp);
        let result = (|| {
            // Every path checked to stay inside the folder before anything is fetched.
            let files: Vec<(String, u64, PathBuf)> = rec
                .files
                .iter()
                .map(|(f, &n)| Ok((f.clone(), n, SceneRecord::file_in(&tmp, f)?)))
                .collect::<Result<_, super::DatasetError>>()?;
            self.rt.block_on(async {
                futures::stream::iter(files.iter())
                    .map(|(f, n, path)| {
                        let key = self.key(&format!("{name}/{}/{f}", rec.objects));
                        async move {
                            let at = self.at_key(&key);
                            let b = self
                                .store
                                .get(&key)
                                .await
                                .map_err(|e| err(&at, "cannot read", e))?
                                .bytes()
                                .await
                                .map_err(|e| err(&at, "cannot read", e))?;
                            if b.len() as u64 != *n {
                                return Err(err(
                                    &at,
                                    "wrong size",
                                    format!("{} bytes, the record says {n}", b.len()),
                                ));
                            }
                            let local = |e| err(&path.display().to_string(), "cannot write", e);
                            if let Some(d) = path.parent() {
                                std::fs::create_dir_all(d).map_err(local)?;
                            }
                            std::fs::write(path, &b).map_err(local)
                        }
                    })
                    .buffer_unordered(CONCURRENCY)
                    .try_collect::<Vec<()>>()
                    .await
            })?;
            for s in &rec.shards {
                let file = SceneRecord::file_in(&tmp, &s.file)?;
                super::shard::verify_file(&file, &s.expected(rec.counts.max_hits))?;
            }
            if let Some(r) = &rec.surface {
                super::surface::SurfaceSamples::read(&SceneRecord::file_in(&tmp, &r.file)?, r)?;
            }
            // The folder's record is the bake's own: the store's prefix is not part of it.
            let mut local = rec.clone();
            local.objects.clear();
            let json = serde_json::to_string_pretty(&local).expect("a record serialises") + "\n";
            super::files::write_atomic(&tmp.join("scene.json"), json.as_bytes()).map_err(|source| {
                super::DatasetError::Io {
                    path: tmp.join("scene.json"),
                    source,
                }
            })?;
            if std::fs::symlink_metadata(dest).is_ok() && !super::store::is_our_scene_folder(dest) {
                return Err(super::DatasetError::Store(StoreError::NotOurs {
                    path: dest.to_path_buf(),
                    what: "something",
                }));
            }
            let aside = parent.join(self.owner.temporary_name(".old-pull-", &leaf));
            super::files::swap_folder(&tmp, dest, &aside)
                .map_err(|(path, source)| super::DatasetError::Io { path, source })?;
            Ok(())
        })();
        if result.is_err() {
            let _ = std::fs::remove_dir_all(&tmp);
        }
        result.map(|()| rec)
    }

    /// The failure records left by workers, by scene.
    pub fn failures(&self) -> Result<BTreeMap<String, Failure>, StoreError> {
        let mut out = BTreeMap::new();
        for (rel, ..) in self.list(super::index::FAILED_DIR)? {
            let full = format!("{}/{rel}", super::index::FAILED_DIR);
            if let Some((bytes, ..)) = self.get(&full)? {
                let f: Failure =
                    serde_json::from_slice(&bytes).map_err(|e| err(&self.at(&full), "not a failure record", e))?;
                out.insert(f.scene.clone(), f);
            }
        }
        Ok(out)
    }

    /// Prefixes of our uploads (`<generation>.<attempt>/`, [`is_objects_prefix`]) that no
    /// committed record names, written at least `min_age_s` ago (a younger one may be an upload
    /// in flight): a replaced prefix not removed, a killed upload, a lost race's leftovers.
    /// Nothing else is touched: objects of other shapes, folders starting with a dot. Each
    /// scene's record is read again just before its objects are deleted. Deleted unless
    /// `dry_run`; returns (objects, bytes).
    pub fn gc(&self, min_age_s: i64, dry_run: bool) -> Result<(usize, u64), StoreError> {
        let (mut count, mut bytes) = (0usize, 0u64);
        for name in S3Store::scene_names(self)? {
            // A prefix goes whole or not at all, and only when its newest object is old enough
            // (an upload in flight has young objects, whatever its first ones' age).
            let mut prefixes: BTreeMap<String, (i64, Vec<(String, u64)>)> = BTreeMap::new();
            for (rel, size, age) in self.list(&name)? {
                let Some((dir, _)) = rel.split_once('/') else { continue };
                if is_objects_prefix(dir) {
                    let e = prefixes.entry(dir.to_string()).or_insert((i64::MAX, Vec::new()));
                    e.0 = e.0.min(age);
                    e.1.push((format!("{name}/{rel}"), size));
                }
            }
            prefixes.retain(|_, (youngest, _)| *youngest >= min_age_s);
            if prefixes.is_empty() {
                continue;
            }
            let keep = self.committed(&name)?.map(|r| r.objects).unwrap_or_default();
            prefixes.remove(&keep);
            let mut doomed: Vec<(String, String, u64)> = Vec::new();
            for (dir, (_, objects)) in prefixes {
                doomed.extend(objects.into_iter().map(|(rel, n)| (dir.clone(), rel, n)));
            }
            count += doomed.len();
            bytes += doomed.iter().map(|(.., n)| n).sum::<u64>();
            if !dry_run {
                let rels: Vec<String> = doomed.into_iter().map(|(_, rel, _)| rel).collect();
                self.delete_all(&rels)?;
            }
        }
        Ok((count, bytes))
    }
}

fn chrono_now() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs() as i64)
}

impl Store for S3Store {
    type Stage<'a> = S3Stage<'a>;

    /// No lock: partitions keep workers apart, and the conditional commit catches the rest.
    fn lock(&self, _name: &str, _waiting: &dyn Fn(Option<u32>)) -> Result<SceneLock, StoreError> {
        Ok(SceneLock::none())
    }

    fn check_replaceable(&self, name: &str) -> Result<(), StoreError> {
        self.read_record(name).map(|_| ())
    }

    fn check_inputs_outside(&self, _name: &str, _inputs: &[PathBuf]) -> Result<(), StoreError> {
        Ok(())
    }

    /// The record the check read (one GET per scene).
    fn record(&self, name: &str) -> Option<SceneRecord> {
        match self.seen.lock().unwrap_or_else(|e| e.into_inner()).get(name) {
            Some(Seen::Record { record, .. }) => return Some((**record).clone()),
            Some(Seen::Absent) => return None,
            None => {}
        }
        self.read_record(name).ok().flatten()
    }

    /// From one listing of the committed prefix per scene.
    fn file_size(&self, name: &str, rel: &str) -> Option<u64> {
        let objects = match self.seen.lock().unwrap_or_else(|e| e.into_inner()).get(name) {
            Some(Seen::Record { record, .. }) if is_objects_prefix(&record.objects) => record.objects.clone(),
            _ => return None,
        };
        let mut listed = self.listed.lock().unwrap_or_else(|e| e.into_inner());
        if !listed.contains_key(name) {
            let files: BTreeMap<String, u64> = self
                .list(&format!("{name}/{objects}"))
                .ok()?
                .into_iter()
                .map(|(r, n, _)| (r, n))
                .collect();
            listed.insert(name.to_string(), files);
        }
        listed[name].get(rel).copied()
    }

    fn stage(&self, name: &str, generation: &str) -> Result<S3Stage<'_>, StoreError> {
        let dir = self.staging.join(name);
        let _ = std::fs::remove_dir_all(&dir);
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        Ok(S3Stage {
            store: self,
            name: name.to_string(),
            objects: format!(
                "{generation}.{}-{}-{}-{t}",
                self.owner.host, self.owner.job, self.owner.pid
            ),
            folder: FolderWriter::create(dir)?,
        })
    }

    fn record_failure(&self, name: &str, reason: &str) -> Result<(), StoreError> {
        self.put(
            &format!("{}/{name}.json", super::index::FAILED_DIR),
            Failure::now(name, reason, &self.owner.host, &self.owner.job).to_json(),
        )
    }

    fn clear_failure(&self, name: &str) -> Result<(), StoreError> {
        if self.failed.get().is_none() {
            let names = self
                .list(super::index::FAILED_DIR)?
                .into_iter()
                .filter_map(|(rel, ..)| rel.strip_suffix(".json").map(str::to_string))
                .collect();
            let _ = self.failed.set(Mutex::new(names));
        }
        let present = self
            .failed
            .get()
            .expect("set above")
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(name);
        if present {
            self.delete_all(&[format!("{}/{name}.json", super::index::FAILED_DIR)])?;
        }
        Ok(())
    }
}

impl Drop for S3Store {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.staging);
    }
}

/// A scene staged locally, uploaded and committed at [`Stage::commit`].
pub struct S3Stage<'a> {
    store: &'a S3Store,
    name: String,
    /// `<generation>.<attempt>`: this upload's own prefix under the scene.
    objects: String,
    folder: FolderWriter,
}

impl Stage for S3Stage<'_> {
    fn put(&self, rel: &str, bytes: &[u8]) -> Result<(), StoreError> {
        self.folder.put(rel, bytes)
    }

    fn put_shard(
        &self,
        rel: &str,
        tensors: &[TensorSource],
        metadata: BTreeMap<String, String>,
    ) -> Result<Written, StoreError> {
        self.folder.put_shard(rel, tensors, metadata)
    }

    fn files(&self) -> BTreeMap<String, u64> {
        self.folder.files()
    }

    fn commit(self) -> Result<(), StoreError> {
        let s = self.store;
        let name = &self.name;
        let record_rel = format!("{name}/scene.json");
        let staged = std::fs::read(self.folder.dir.join("scene.json"))
            .map_err(|e| err(&s.at(&record_rel), "no record staged", e))?;
        let mut record: SceneRecord =
            serde_json::from_slice(&staged).map_err(|e| err(&s.at(&record_rel), "the staged record", e))?;
        record.objects = self.objects.clone();
        let record = serde_json::to_string_pretty(&record).expect("a record serialises") + "\n";
        let files: Vec<String> = self.folder.files().into_keys().filter(|f| f != "scene.json").collect();
        let ours: Vec<String> = files.iter().map(|f| format!("{name}/{}/{f}", self.objects)).collect();
        // 1. Every file under this upload's prefix.
        let uploaded = s.rt.block_on(async {
            futures::stream::iter(files.iter().zip(&ours))
                .map(|(f, rel)| {
                    let key = s.key(rel);
                    let path = self.folder.dir.join(f);
                    async move {
                        let at = s.at_key(&key);
                        let bytes = tokio::task::spawn_blocking(move || std::fs::read(path))
                            .await
                            .map_err(|e| err(&at, "cannot read the staged file", e))?
                            .map_err(|e| err(&at, "cannot read the staged file", e))?;
                        s.store
                            .put(&key, PutPayload::from(bytes))
                            .await
                            .map(|_| ())
                            .map_err(|e| err(&at, "cannot upload", e))
                    }
                })
                .buffer_unordered(CONCURRENCY)
                .try_collect::<Vec<()>>()
                .await
        });
        if let Err(e) = uploaded {
            // Nothing names this prefix: remove what arrived (or leave it to `index --gc`).
            let _ = s.delete_all(&ours);
            return Err(e);
        }
        // 2. The record, on the condition its check saw.
        let seen = s.seen.lock().unwrap_or_else(|e| e.into_inner()).get(name).cloned();
        let (mode, old_objects) = match &seen {
            None => {
                return Err(err(
                    &s.at(&record_rel),
                    "cannot commit",
                    "the scene was not checked first",
                ))
            }
            Some(Seen::Absent) => (PutMode::Create, None),
            Some(Seen::Record { e_tag, version, record }) => (
                PutMode::Update(UpdateVersion {
                    e_tag: e_tag.clone(),
                    version: version.clone(),
                }),
                Some(record.objects.clone()),
            ),
        };
        let put = s.rt.block_on(s.store.put_opts(
            &s.key(&record_rel),
            PutPayload::from(record.into_bytes()),
            PutOptions::from(mode),
        ));
        if let Err(e) = put {
            // The PUT may have landed all the same (a retried request whose first try was
            // applied answers 412; a lost response is an error): what is committed decides.
            // Our prefix goes only when a record is read that names another one; when nothing
            // can be read it stays, for `index --gc`.
            let raced = matches!(
                e,
                object_store::Error::Precondition { .. } | object_store::Error::AlreadyExists { .. }
            );
            match s.committed(name) {
                Ok(Some(r)) if r.objects == self.objects => {}
                Ok(_) => {
                    let _ = s.delete_all(&ours);
                    return Err(if raced {
                        StoreError::Raced { url: s.at(&record_rel) }
                    } else {
                        err(&s.at(&record_rel), "cannot commit", e)
                    });
                }
                Err(_) => return Err(err(&s.at(&record_rel), "cannot commit", e)),
            }
        }
        // 3. The replaced prefix, now that no record names it (a failure here leaves garbage
        // for `index --gc`, never a broken scene).
        if let Some(old) = old_objects.filter(|o| is_objects_prefix(o) && *o != self.objects) {
            if let Ok(objects) = s.list(&format!("{name}/{old}")) {
                let rels: Vec<String> = objects.into_iter().map(|(r, ..)| format!("{name}/{old}/{r}")).collect();
                let _ = s.delete_all(&rels);
            }
        }
        s.listed.lock().unwrap_or_else(|e| e.into_inner()).remove(name);
        s.seen.lock().unwrap_or_else(|e| e.into_inner()).remove(name);
        Ok(())
    }
}

impl Drop for S3Stage<'_> {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.folder.dir);
    }
}

impl super::index::Catalog for S3Store {
    /// One GET per scene folder under the prefix; folders without a record are not scenes.
    fn records(&self, wanted: &dyn Fn(&str) -> bool) -> Result<Vec<(String, SceneRecord)>, super::DatasetError> {
        let mut out = Vec::new();
        for name in S3Store::scene_names(self)?.into_iter().filter(|n| wanted(n)) {
            if let Some(f) = self.fetch(&name)? {
                out.push((name, f.record));
            }
        }
        Ok(out)
    }

    fn failures(&self) -> Result<BTreeMap<String, Failure>, super::DatasetError> {
        Ok(S3Store::failures(self)?)
    }

    fn read_file(&self, file: &str) -> Result<Option<Vec<u8>>, super::DatasetError> {
        Ok(self.get(file)?.map(|(b, ..)| b))
    }

    fn write_file(&self, file: &str, bytes: &[u8]) -> Result<(), super::DatasetError> {
        Ok(self.put(file, bytes.to_vec())?)
    }

    fn location(&self, file: &str) -> String {
        self.at(file)
    }
}
