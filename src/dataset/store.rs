//! Where a scene's outputs go: a [`Store`] stages a scene, takes its files one by one, and
//! commits them whole. Until the commit nothing of the scene is visible; a failed or killed bake
//! leaves at most a temporary that the next bake of the scene removes. [`LocalDir`] is the store
//! of a folder on a local or shared file system; an object store implements the same seam.
//!
//! [`LocalDir`] writes a scene into `OUT/.tmp-<scene>@<host>-<job>-<pid>` and renames it to
//! `OUT/<scene>` when complete. Its rules keep a user's files safe:
//! - a folder at `OUT/<scene>` is replaced only when it holds a scene record of ours (a
//!   `scene.json` of format [`super::SCENE_FORMAT`]); anything else there is refused, named;
//! - leftovers of interrupted runs are removed only by their full name (`.tmp-` or `.old-`, the
//!   scene, then this host's `@<host>-<job>-<pid>`, or the `-<pid>` of earlier versions), only when
//!   they are folders, and only while holding that scene's lock, so no live bake can own them;
//!   on a shared file system each host removes only its own;
//! - a scene whose input lies inside its own output folder is refused before anything is written.
//!
//! Each scene is baked under a lock (`OUT/.mesh2nerf-locks/<scene>.lock`, a POSIX record lock
//! that the kernel drops when the process dies), so two bakes into one folder take turns on a
//! scene instead of renaming each other's folders away.

use std::collections::BTreeMap;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use super::shard::{self, TensorSource, Written};
use super::{SceneRecord, SCENE_FORMAT};

/// What can go wrong storing a scene.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: cannot lock the scene")]
    Lock {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{path} already exists and is not a scene baked by mesh2nerf (it is {what} without a mesh2nerf \
         scene.json); refusing to replace it: move it away or bake into another --out"
    )]
    NotOurs { path: PathBuf, what: &'static str },
    #[error(
        "the input {input} lies inside {folder}, the folder this scene's output would replace; \
         bake into another --out"
    )]
    InputInside { input: PathBuf, folder: PathBuf },
    #[error("{url}: {message}")]
    Remote { url: String, message: String },
    #[error(
        "{url} changed between this bake's check and its commit (another worker committed the scene): \
         nothing of this bake was kept; rerun it to check the scene again"
    )]
    Raced { url: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A place scenes are stored in.
pub trait Store: Sync {
    type Stage<'a>: Stage
    where
        Self: 'a;

    /// Takes scene `name`'s lock, calling `waiting(holder pid)` first when another process holds
    /// it (and then waiting for it), and removes the scene's stale temporaries.
    fn lock(&self, name: &str, waiting: &dyn Fn(Option<u32>)) -> Result<SceneLock, StoreError>;
    /// Refuses to go on when something that is not a scene of ours is where scene `name` goes.
    fn check_replaceable(&self, name: &str) -> Result<(), StoreError>;
    /// Refuses a scene whose inputs lie where its output would go.
    fn check_inputs_outside(&self, name: &str, inputs: &[PathBuf]) -> Result<(), StoreError>;
    /// The stored record of scene `name`, if there is one.
    fn record(&self, name: &str) -> Option<SceneRecord>;
    /// The size of file `rel` of the stored scene `name`, if it is there as a file.
    fn file_size(&self, name: &str, rel: &str) -> Option<u64>;
    /// Starts writing scene `name`'s `generation` (the hash of its configuration and inputs,
    /// [`super::index::generation_of`]; an object store keeps each generation under its own
    /// prefix). Hold the scene's lock.
    fn stage(&self, name: &str, generation: &str) -> Result<Self::Stage<'_>, StoreError>;
    /// Records why scene `name` failed, for the index step ([`super::index`]).
    fn record_failure(&self, name: &str, reason: &str) -> Result<(), StoreError>;
    /// Removes scene `name`'s failure record (it baked, or is up to date).
    fn clear_failure(&self, name: &str) -> Result<(), StoreError>;
}

/// A scene being written: files go in one by one (from several threads at once) and become
/// visible together at [`Stage::commit`]; dropped uncommitted, the stage removes what it wrote.
pub trait Stage: Sync {
    /// Writes file `rel` (a path with `/` separators inside the scene).
    fn put(&self, rel: &str, bytes: &[u8]) -> Result<(), StoreError>;
    /// Writes the shard `rel` from streamed tensors ([`shard::write_streamed`]).
    fn put_shard(
        &self,
        rel: &str,
        tensors: &[TensorSource],
        metadata: BTreeMap<String, String>,
    ) -> Result<Written, StoreError>;
    /// Every file written so far with its size.
    fn files(&self) -> BTreeMap<String, u64>;
    /// Makes the scene visible, replacing an older bake of it.
    fn commit(self) -> Result<(), StoreError>;
}

/// The scenes of one output folder.
pub struct LocalDir {
    pub root: PathBuf,
    /// Stale temporaries found when the folder was opened, by scene: one listing for the whole
    /// plan (listing it once per scene was quadratic in the number of scenes).
    stale: BTreeMap<String, Vec<PathBuf>>,
    owner: Owner,
}

impl LocalDir {
    /// Opens (creating it) the output folder `root` for the scenes `names`.
    pub fn open<'a>(root: &Path, names: impl IntoIterator<Item = &'a str>) -> Result<LocalDir, StoreError> {
        std::fs::create_dir_all(root).map_err(io(root))?;
        let owner = Owner::this_process();
        let names: std::collections::HashSet<&str> = names.into_iter().collect();
        let mut stale: BTreeMap<String, Vec<PathBuf>> = BTreeMap::new();
        for entry in std::fs::read_dir(root).map_err(io(root))? {
            let entry = entry.map_err(io(root))?;
            let Some(file_name) = entry.file_name().to_str().map(str::to_string) else {
                continue;
            };
            if let Some(scene) = owner.stale_temporary(&file_name, &names) {
                stale.entry(scene.to_string()).or_default().push(entry.path());
            }
        }
        Ok(LocalDir {
            root: root.to_path_buf(),
            stale,
            owner,
        })
    }

    /// The folder scene `name` is published to.
    pub fn scene_dir(&self, name: &str) -> PathBuf {
        self.root.join(name)
    }
}

impl Store for LocalDir {
    type Stage<'a> = LocalStage<'a>;

    fn lock(&self, name: &str, waiting: &dyn Fn(Option<u32>)) -> Result<SceneLock, StoreError> {
        let lock_error = |source| StoreError::Lock {
            path: self.root.join(LOCK_DIR).join(format!("{name}.lock")),
            source,
        };
        let lock = match SceneLock::acquire(&self.root, name).map_err(lock_error)? {
            Acquired::Free(lock) => lock,
            Acquired::Busy { holder, waiter } => {
                waiting(holder);
                waiter.wait().map_err(lock_error)?
            }
        };
        for path in self.stale.get(name).map_or(&[][..], Vec::as_slice) {
            match std::fs::symlink_metadata(path) {
                Ok(m) if m.is_dir() => std::fs::remove_dir_all(path).map_err(io(path))?,
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(io(path)(e)),
            }
        }
        Ok(lock)
    }

    fn check_replaceable(&self, name: &str) -> Result<(), StoreError> {
        check_replaceable(&self.scene_dir(name))
    }

    fn check_inputs_outside(&self, name: &str, inputs: &[PathBuf]) -> Result<(), StoreError> {
        check_inputs_outside(&self.scene_dir(name), inputs)
    }

    fn record(&self, name: &str) -> Option<SceneRecord> {
        SceneRecord::read(&self.scene_dir(name)).ok()
    }

    fn file_size(&self, name: &str, rel: &str) -> Option<u64> {
        let path = SceneRecord::file_in(&self.scene_dir(name), rel).ok()?;
        std::fs::symlink_metadata(path)
            .ok()
            .filter(|m| m.is_file())
            .map(|m| m.len())
    }

    fn stage(&self, name: &str, _generation: &str) -> Result<LocalStage<'_>, StoreError> {
        // Any folder of this name is a stale temporary of this process's host, swept by `lock`.
        let tmp = self.root.join(self.owner.temporary_name(".tmp-", name));
        Ok(LocalStage {
            store: self,
            name: name.to_string(),
            folder: FolderWriter::create(tmp)?,
            committed: false,
        })
    }

    fn record_failure(&self, name: &str, reason: &str) -> Result<(), StoreError> {
        let path = super::index::failure_path(&self.root, name);
        super::index::record_failure(&self.root, name, reason, &self.owner.host, &self.owner.job).map_err(io(&path))
    }

    fn clear_failure(&self, name: &str) -> Result<(), StoreError> {
        let path = super::index::failure_path(&self.root, name);
        super::index::clear_failure(&self.root, name).map_err(io(&path))
    }
}

/// Files written into a temporary folder from several threads at once, with their sizes: what
/// a stage holds until its commit.
pub struct FolderWriter {
    pub dir: PathBuf,
    files: Mutex<BTreeMap<String, u64>>,
}

impl FolderWriter {
    pub fn create(dir: PathBuf) -> Result<FolderWriter, StoreError> {
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        Ok(FolderWriter {
            dir,
            files: Mutex::new(BTreeMap::new()),
        })
    }

    fn path(&self, rel: &str) -> Result<PathBuf, StoreError> {
        let path = self.dir.join(rel);
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(io(dir))?;
        }
        Ok(path)
    }

    fn record_file(&self, rel: &str, size: u64) {
        self.files
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(rel.to_string(), size);
    }

    /// Not synced one by one (a local stage flushes the file system once before its rename).
    pub fn put(&self, rel: &str, bytes: &[u8]) -> Result<(), StoreError> {
        let path = self.path(rel)?;
        std::fs::write(&path, bytes).map_err(io(&path))?;
        self.record_file(rel, bytes.len() as u64);
        Ok(())
    }

    pub fn put_shard(
        &self,
        rel: &str,
        tensors: &[TensorSource],
        metadata: BTreeMap<String, String>,
    ) -> Result<Written, StoreError> {
        let path = self.path(rel)?;
        let written = shard::write_streamed(&path, tensors, metadata).map_err(io(&path))?;
        start_writeback(&path);
        self.record_file(rel, written.bytes);
        Ok(written)
    }

    pub fn files(&self) -> BTreeMap<String, u64> {
        self.files.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
}

/// A scene being written into its temporary folder.
pub struct LocalStage<'a> {
    store: &'a LocalDir,
    name: String,
    folder: FolderWriter,
    committed: bool,
}

impl Stage for LocalStage<'_> {
    /// Not synced one by one: [`Stage::commit`] flushes the whole file system once (`syncfs`)
    /// before the folder is renamed into place, one flush per scene instead of one per file.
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

    fn commit(mut self) -> Result<(), StoreError> {
        let final_dir = self.store.scene_dir(&self.name);
        let old = self
            .store
            .root
            .join(self.store.owner.temporary_name(".old-", &self.name));
        publish(&self.folder.dir, &final_dir, &old, &self.store.root)?;
        self.committed = true;
        Ok(())
    }
}

impl Drop for LocalStage<'_> {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.folder.dir);
        }
    }
}

/// Asks the kernel to start writing `path`'s dirty pages to disk now, without waiting for them
/// (Linux `sync_file_range` with `SYNC_FILE_RANGE_WRITE`). A shard written while the next one is
/// traced is then mostly on disk when [`Stage::commit`]'s flush comes, which waited about 200 ms
/// for a 32-view bunny bake's 40 MB without it. Only a hint: the flush before the rename still
/// guarantees durability and reports any error, so a failure here is ignored.
fn start_writeback(path: &Path) {
    if let Ok(f) = std::fs::File::open(path) {
        // SAFETY: a valid, open file descriptor for the duration of the call.
        unsafe { libc::sync_file_range(f.as_raw_fd(), 0, 0, libc::SYNC_FILE_RANGE_WRITE) };
    }
}

/// Flushes every dirty page of the file system that holds `dir` (Linux `syncfs`).
fn sync_file_system(dir: &Path) -> std::io::Result<()> {
    let f = std::fs::File::open(dir)?;
    // SAFETY: a valid, open file descriptor for the duration of the call.
    if unsafe { libc::syncfs(f.as_raw_fd()) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    f.sync_all()
}

/// Who writes a temporary: this host, the batch job (Slurm's or Kubernetes', `0` outside one)
/// and this process. Temporaries carry all three, so that on a shared folder each host knows its
/// own.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Owner {
    pub(crate) host: String,
    pub(crate) job: String,
    pub(crate) pid: u32,
}

/// This machine's host name (the kernel's; empty where it cannot be read).
pub fn this_host() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_default()
}

/// The batch job this process runs in: Slurm's array job or job ID, a Kubernetes job index, or
/// `0` outside one.
pub fn this_job() -> String {
    ["SLURM_ARRAY_JOB_ID", "SLURM_JOB_ID", "JOB_COMPLETION_INDEX"]
        .iter()
        .find_map(|v| std::env::var(v).ok())
        .unwrap_or_else(|| "0".into())
}

impl Owner {
    pub(crate) fn this_process() -> Owner {
        Owner::new(&this_host(), &this_job(), std::process::id())
    }

    /// Host and job reduced to the characters a name of ours allows (letters, digits, `.`,
    /// `_`; `-` in a host becomes `_`, so that `-` separates the three parts).
    fn new(host: &str, job: &str, pid: u32) -> Owner {
        let clean = |s: &str| -> String {
            let c: String = s
                .chars()
                .map(|c| if c.is_ascii_alphanumeric() || c == '.' { c } else { '_' })
                .collect();
            if c.is_empty() {
                "_".into()
            } else {
                c
            }
        };
        Owner {
            host: clean(host),
            job: clean(job),
            pid,
        }
    }

    /// `<prefix><scene>@<host>-<job>-<pid>`.
    pub(crate) fn temporary_name(&self, prefix: &str, scene: &str) -> String {
        format!("{prefix}{scene}@{}-{}-{}", self.host, self.job, self.pid)
    }

    /// The scene (one of `scenes`) whose stale temporary `file_name` is, when this host may
    /// remove it: `.tmp-`/`.old-` + scene + `@<our host>-<job>-<digits>`, or the earlier
    /// versions' `-<digits>` with no host.
    fn stale_temporary<'s>(&self, file_name: &str, scenes: &std::collections::HashSet<&'s str>) -> Option<&'s str> {
        let rest = file_name
            .strip_prefix(".tmp-")
            .or_else(|| file_name.strip_prefix(".old-"))?;
        let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
        if let Some((scene, owner)) = rest.split_once('@') {
            let mut parts = owner.rsplitn(3, '-');
            let (pid, job, host) = (parts.next()?, parts.next()?, parts.next()?);
            let ours = host == self.host && digits(pid) && !job.is_empty();
            return scenes.get(scene).copied().filter(|_| ours);
        }
        let (scene, pid) = rest.rsplit_once('-')?;
        scenes.get(scene).copied().filter(|_| digits(pid))
    }
}

/// The folder that holds the scenes' lock files, inside the output folder.
pub const LOCK_DIR: &str = ".mesh2nerf-locks";

/// An exclusive lock on one scene of one output folder, released when dropped (or when the
/// process dies).
pub struct SceneLock {
    _file: Option<std::fs::File>,
}

impl SceneLock {
    /// No lock: for a store whose commit is itself the guard (an object store's conditional
    /// write), and whose partitions keep workers apart.
    pub fn none() -> SceneLock {
        SceneLock { _file: None }
    }
}

/// What [`SceneLock::acquire`] found: the lock at once, or after waiting for another process.
pub enum Acquired {
    Free(SceneLock),
    /// Another process (its pid, where the kernel says) held it; `wait` blocks until it is free.
    Busy {
        holder: Option<u32>,
        waiter: Waiter,
    },
}

/// A lock file that another process holds; [`Waiter::wait`] blocks until it is ours.
pub struct Waiter {
    file: std::fs::File,
}

impl Waiter {
    pub fn wait(self) -> std::io::Result<SceneLock> {
        loop {
            match set_lock(&self.file, libc::F_SETLKW) {
                Ok(()) => return Ok(SceneLock { _file: Some(self.file) }),
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(e),
            }
        }
    }
}

fn flock_struct(kind: libc::c_short) -> libc::flock {
    // SAFETY: `flock` is a plain C struct; all-zero is a valid value (whole file from offset 0).
    let mut fl: libc::flock = unsafe { std::mem::zeroed() };
    fl.l_type = kind;
    fl.l_whence = libc::SEEK_SET as libc::c_short;
    fl
}

fn set_lock(file: &std::fs::File, cmd: libc::c_int) -> std::io::Result<()> {
    let fl = flock_struct(libc::F_WRLCK as libc::c_short);
    // SAFETY: a valid open descriptor and a valid flock struct for the duration of the call.
    if unsafe { libc::fcntl(file.as_raw_fd(), cmd, &fl) } == -1 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// The pid of the process that holds a write lock on `file`, where the kernel reports one.
fn holder(file: &std::fs::File) -> Option<u32> {
    let mut fl = flock_struct(libc::F_WRLCK as libc::c_short);
    // SAFETY: as in `set_lock`; F_GETLK writes the conflicting lock into `fl`.
    let r = unsafe { libc::fcntl(file.as_raw_fd(), libc::F_GETLK, &mut fl) };
    (r != -1 && fl.l_type != libc::F_UNLCK as libc::c_short && fl.l_pid > 0).then_some(fl.l_pid as u32)
}

impl SceneLock {
    /// Tries to lock scene `name` of output folder `out` without waiting.
    pub fn acquire(out: &Path, name: &str) -> std::io::Result<Acquired> {
        let dir = out.join(LOCK_DIR);
        std::fs::create_dir_all(&dir)?;
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(dir.join(format!("{name}.lock")))?;
        match set_lock(&file, libc::F_SETLK) {
            Ok(()) => Ok(Acquired::Free(SceneLock { _file: Some(file) })),
            Err(e) if matches!(e.raw_os_error(), Some(libc::EACCES) | Some(libc::EAGAIN)) => Ok(Acquired::Busy {
                holder: holder(&file),
                waiter: Waiter { file },
            }),
            Err(e) => Err(e),
        }
    }
}

/// Whether `dir` is a baked scene folder of ours: a real folder (not a link) with a
/// `scene.json` whose `format` is [`SCENE_FORMAT`].
pub fn is_our_scene_folder(dir: &Path) -> bool {
    std::fs::symlink_metadata(dir).is_ok_and(|m| m.is_dir())
        && SceneRecord::format_of(dir).is_some_and(|f| f == SCENE_FORMAT)
}

/// Refuses to bake into `final_dir` when something that is not a scene of ours is there.
fn check_replaceable(final_dir: &Path) -> Result<(), StoreError> {
    match std::fs::symlink_metadata(final_dir) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(io(final_dir)(e)),
        Ok(_) if is_our_scene_folder(final_dir) => Ok(()),
        Ok(m) => Err(StoreError::NotOurs {
            path: final_dir.to_path_buf(),
            what: if m.is_dir() {
                "a folder"
            } else if m.file_type().is_symlink() {
                "a symbolic link"
            } else {
                "a file"
            },
        }),
    }
}

/// Refuses a scene whose input files lie inside the folder its output would replace.
fn check_inputs_outside(final_dir: &Path, inputs: &[PathBuf]) -> Result<(), StoreError> {
    let Some(dir) = absolute(final_dir) else {
        return Ok(());
    };
    match inputs.iter().find(|i| absolute(i).is_some_and(|p| p.starts_with(&dir))) {
        Some(input) => Err(StoreError::InputInside {
            input: input.clone(),
            folder: final_dir.to_path_buf(),
        }),
        None => Ok(()),
    }
}

/// `p` with symbolic links resolved as far as it exists, the rest appended and normalised
/// lexically.
fn absolute(p: &Path) -> Option<PathBuf> {
    let p = std::path::absolute(p).ok()?;
    let (base, canonical) = p.ancestors().find_map(|a| a.canonicalize().ok().map(|c| (a, c)))?;
    let rest = p.strip_prefix(base).ok()?;
    Some(crate::manifest::normalize_lexically(&canonical.join(rest)))
}

/// Moves a complete temporary folder into place, replacing an older bake of the scene (checked
/// to be ours before the bake began, and again here), by way of `old`.
fn publish(tmp: &Path, final_dir: &Path, old: &Path, out: &Path) -> Result<(), StoreError> {
    sync_file_system(tmp).map_err(io(tmp))?;
    check_replaceable(final_dir)?;
    super::files::swap_folder(tmp, final_dir, old).map_err(|(p, e)| io(&p)(e))?;
    std::fs::File::open(out).and_then(|f| f.sync_all()).map_err(io(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenes<'a>(names: &[&'a str]) -> std::collections::HashSet<&'a str> {
        names.iter().copied().collect()
    }

    #[test]
    fn temporaries_are_known_by_their_full_name_and_host() {
        let me = Owner::new("node-7.cluster", "4242_3", 99);
        assert_eq!(
            me.temporary_name(".tmp-", "chair"),
            ".tmp-chair@node_7.cluster-4242_3-99"
        );
        let chair = scenes(&["chair", "chair-2"]);
        let stale = |n: &str| me.stale_temporary(n, &chair);
        // Ours (any pid and job of this host), and the earlier versions' `-<pid>` names.
        for ours in [
            ".tmp-chair@node_7.cluster-4242_3-99",
            ".old-chair@node_7.cluster-0-12",
            ".tmp-chair-123",
            ".old-chair-9",
        ] {
            assert_eq!(stale(ours), Some("chair"), "{ours}");
        }
        assert_eq!(stale(".tmp-chair-2@node_7.cluster-1-5"), Some("chair-2"));
        assert_eq!(stale(".tmp-chair-2-5"), Some("chair-2"));
        // Another host's, another scene's, and anything that only looks like one.
        for other in [
            ".tmp-chair@node_8-4242-99",
            ".tmp-table@node_7.cluster-0-1",
            ".tmp-notes",
            ".tmp-chair",
            ".tmp-chair-",
            ".tmp-chair-12a",
            ".tmp-chair-x-12",
            ".tmp-chairs-12",
            "tmp-chair-12",
            ".tmp-chair@node_7.cluster-0-",
            ".tmp-chair@node_7.cluster",
        ] {
            assert_eq!(stale(other), None, "{other}");
        }
    }

    #[test]
    fn only_our_temporary_folders_are_swept_under_the_lock() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let owner = Owner::this_process();
        let stale = d.join(".tmp-chair-4000000000");
        let old = d.join(".old-chair-17");
        let this_host = d.join(
            owner
                .temporary_name(".tmp-", "chair")
                .replace(&format!("-{}", owner.pid), "-123"),
        );
        let other_host = d.join(".tmp-chair@some_other_host-0-17");
        let other_scene = d.join(".tmp-table-17");
        let user_file = d.join(".tmp-chair-18");
        let user_notes = d.join(".tmp-notes");
        for p in [&stale, &old, &this_host, &other_host, &other_scene] {
            std::fs::create_dir(p).unwrap();
            std::fs::write(p.join("x"), b"x").unwrap();
        }
        std::fs::write(&user_file, b"keep").unwrap();
        std::fs::write(&user_notes, b"keep").unwrap();
        // A link of a temporary's name to a folder of the user's: neither is followed nor removed.
        let precious = d.join("precious");
        std::fs::create_dir(&precious).unwrap();
        std::fs::write(precious.join("f"), b"keep").unwrap();
        let link = d.join(".tmp-chair-19");
        std::os::unix::fs::symlink(&precious, &link).unwrap();
        let store = LocalDir::open(d, ["chair"]).unwrap();
        let _lock = store.lock("chair", &|_| panic!("nobody else holds it")).unwrap();
        assert!(!stale.exists() && !old.exists() && !this_host.exists());
        assert!(other_host.exists(), "another host's temporaries are its own to remove");
        assert!(
            other_scene.exists(),
            "another scene's temporaries are its own bake's business"
        );
        assert_eq!(std::fs::read(&user_file).unwrap(), b"keep");
        assert_eq!(std::fs::read(&user_notes).unwrap(), b"keep");
        assert!(std::fs::symlink_metadata(&link).is_ok());
        assert_eq!(std::fs::read(precious.join("f")).unwrap(), b"keep");
    }

    #[test]
    fn a_stage_is_invisible_until_committed_and_gone_when_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let store = LocalDir::open(dir.path(), ["s"]).unwrap();
        let _lock = store.lock("s", &|_| {}).unwrap();
        {
            let stage = store.stage("s", "g").unwrap();
            stage.put("a/b.txt", b"abc").unwrap();
            assert!(!store.scene_dir("s").exists());
        }
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(
            names,
            vec![std::ffi::OsString::from(LOCK_DIR)],
            "a dropped stage leaves nothing"
        );
        let stage = store.stage("s", "g").unwrap();
        stage.put("a/b.txt", b"abc").unwrap();
        stage
            .put("scene.json", format!(r#"{{"format": "{SCENE_FORMAT}"}}"#).as_bytes())
            .unwrap();
        assert_eq!(stage.files().get("a/b.txt"), Some(&3));
        stage.commit().unwrap();
        assert_eq!(std::fs::read(store.scene_dir("s").join("a/b.txt")).unwrap(), b"abc");
        assert_eq!(store.file_size("s", "a/b.txt"), Some(3));
        // A second commit replaces the first, which is ours.
        let stage = store.stage("s", "g").unwrap();
        stage
            .put("scene.json", format!(r#"{{"format": "{SCENE_FORMAT}"}}"#).as_bytes())
            .unwrap();
        stage.commit().unwrap();
        assert!(!store.scene_dir("s").join("a").exists());
    }

    #[test]
    fn only_a_scene_of_ours_is_replaceable() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        assert!(check_replaceable(&d.join("absent")).is_ok());
        let user = d.join("chair");
        std::fs::create_dir(&user).unwrap();
        std::fs::write(user.join("chair.obj"), b"v 0 0 0").unwrap();
        let e = check_replaceable(&user).unwrap_err().to_string();
        assert!(
            e.contains("chair") && e.contains("not a scene baked by mesh2nerf"),
            "{e}"
        );
        // Someone else's scene.json is not ours either.
        std::fs::write(user.join("scene.json"), br#"{"format": "blender"}"#).unwrap();
        assert!(check_replaceable(&user).is_err());
        std::fs::write(user.join("scene.json"), format!(r#"{{"format": "{SCENE_FORMAT}"}}"#)).unwrap();
        assert!(check_replaceable(&user).is_ok());
        let file = d.join("file");
        std::fs::write(&file, b"x").unwrap();
        assert!(check_replaceable(&file).unwrap_err().to_string().contains("a file"));
        let link = d.join("link");
        std::os::unix::fs::symlink(&user, &link).unwrap();
        assert!(check_replaceable(&link)
            .unwrap_err()
            .to_string()
            .contains("symbolic link"));
    }

    #[test]
    fn inputs_inside_the_output_folder_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::create_dir_all(d.join("data/chair")).unwrap();
        let mesh = d.join("data/chair/chair.obj");
        std::fs::write(&mesh, b"v 0 0 0").unwrap();
        let e = check_inputs_outside(&d.join("data/chair"), std::slice::from_ref(&mesh))
            .unwrap_err()
            .to_string();
        assert!(e.contains("chair.obj") && e.contains("inside"), "{e}");
        // Through `..` and through a link to the folder, it is the same folder.
        std::os::unix::fs::symlink(d.join("data"), d.join("alias")).unwrap();
        assert!(check_inputs_outside(&d.join("alias/chair"), std::slice::from_ref(&mesh)).is_err());
        assert!(check_inputs_outside(&d.join("data/x/../chair"), std::slice::from_ref(&mesh)).is_err());
        assert!(check_inputs_outside(&d.join("data/chair2"), std::slice::from_ref(&mesh)).is_ok());
        assert!(check_inputs_outside(&d.join("out/chair"), &[mesh]).is_ok());
    }

    #[test]
    fn a_scene_lock_is_exclusive_between_processes_and_names_its_holder() {
        // POSIX record locks belong to a process: a child process must find the lock busy.
        let dir = tempfile::tempdir().unwrap();
        let Acquired::Free(lock) = SceneLock::acquire(dir.path(), "s").unwrap() else {
            panic!("a fresh lock is free")
        };
        let script = format!(
            "import fcntl, struct, sys\nf = open({:?}, 'r+')\ntry:\n    fcntl.lockf(f, fcntl.LOCK_EX | fcntl.LOCK_NB)\n    print('free')\nexcept OSError:\n    print('busy')\n",
            dir.path().join(LOCK_DIR).join("s.lock")
        );
        let run = || {
            let o = std::process::Command::new("python3")
                .arg("-c")
                .arg(&script)
                .output()
                .unwrap();
            String::from_utf8_lossy(&o.stdout).trim().to_string()
        };
        assert_eq!(run(), "busy");
        drop(lock);
        assert_eq!(run(), "free");
    }
}
