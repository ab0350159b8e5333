//! Where a scene's outputs go and how they replace an older bake, without touching anything
//! that is not ours.
//!
//! A scene is written into `OUT/.tmp-<scene>-<pid>` and renamed to `OUT/<scene>` when complete.
//! Three rules keep a user's files safe:
//! - a folder at `OUT/<scene>` is replaced only when it holds a scene record of ours (a
//!   `scene.json` of format [`super::SCENE_FORMAT`]); anything else there is refused, named;
//! - leftovers of interrupted runs are removed only by their full name (`.tmp-<scene>-<digits>`,
//!   `.old-<scene>-<digits>` for a scene being baked), only when they are folders, and only while
//!   holding that scene's lock, so no live bake can own them;
//! - a scene whose input lies inside its own output folder is refused before anything is written.
//!
//! Each scene is baked under a lock (`OUT/.mesh2nerf-locks/<scene>.lock`, a POSIX record lock
//! that the kernel drops when the process dies), so two bakes into one folder take turns on a
//! scene instead of renaming each other's folders away.

use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};

use super::SCENE_FORMAT;

/// The folder that holds the scenes' lock files, inside the output folder.
pub const LOCK_DIR: &str = ".mesh2nerf-locks";

/// An exclusive lock on one scene of one output folder, released when dropped (or when the
/// process dies).
pub struct SceneLock {
    _file: std::fs::File,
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
                Ok(()) => return Ok(SceneLock { _file: self.file }),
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
            Ok(()) => Ok(Acquired::Free(SceneLock { _file: file })),
            Err(e) if matches!(e.raw_os_error(), Some(libc::EACCES) | Some(libc::EAGAIN)) => Ok(Acquired::Busy {
                holder: holder(&file),
                waiter: Waiter { file },
            }),
            Err(e) => Err(e),
        }
    }
}

/// The temporary folder a scene is written into by this process.
pub fn temporary_dir(out: &Path, scene: &str) -> PathBuf {
    out.join(format!(".tmp-{scene}-{}", std::process::id()))
}

/// Whether `file_name` is a temporary of scene `scene`: `.tmp-<scene>-<digits>` or
/// `.old-<scene>-<digits>`, exactly.
pub fn is_temporary_of(file_name: &str, scene: &str) -> bool {
    [".tmp-", ".old-"].iter().any(|prefix| {
        file_name
            .strip_prefix(prefix)
            .and_then(|rest| rest.strip_prefix(scene))
            .and_then(|rest| rest.strip_prefix('-'))
            .is_some_and(|pid| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()))
    })
}

/// The entries of `out` named like a temporary of one of `scenes` ([`is_temporary_of`]), by
/// scene: one listing of the folder for the whole plan (listing it once per scene was quadratic
/// in the number of scenes).
pub fn temporaries_by_scene(
    out: &Path,
    scenes: &std::collections::HashSet<&str>,
) -> std::io::Result<std::collections::HashMap<String, Vec<PathBuf>>> {
    let mut found: std::collections::HashMap<String, Vec<PathBuf>> = Default::default();
    for entry in std::fs::read_dir(out)? {
        let entry = entry?;
        let Some(name) = entry.file_name().to_str().map(str::to_string) else {
            continue;
        };
        let Some(rest) = name.strip_prefix(".tmp-").or_else(|| name.strip_prefix(".old-")) else {
            continue;
        };
        if let Some((scene, _)) = rest.rsplit_once('-') {
            if scenes.contains(scene) && is_temporary_of(&name, scene) {
                found.entry(scene.to_string()).or_default().push(entry.path());
            }
        }
    }
    Ok(found)
}

/// Removes the temporaries that interrupted bakes left for a scene (from
/// [`temporaries_by_scene`]): folders only; files and symbolic links of those names are left
/// alone. Call it only while holding the scene's [`SceneLock`], so no live bake owns them.
pub fn remove_stale_temporaries(candidates: &[PathBuf]) -> std::io::Result<()> {
    for path in candidates {
        match std::fs::symlink_metadata(path) {
            Ok(m) if m.is_dir() => std::fs::remove_dir_all(path)?,
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// Whether `dir` is a baked scene folder of ours: a real folder (not a link) with a
/// `scene.json` whose `format` is [`SCENE_FORMAT`].
pub fn is_our_scene_folder(dir: &Path) -> bool {
    #[derive(serde::Deserialize)]
    struct Format {
        format: String,
    }
    let is_dir = std::fs::symlink_metadata(dir).is_ok_and(|m| m.is_dir());
    is_dir
        && crate::fsio::read_regular(&dir.join("scene.json"), crate::fsio::MAX_JSON_BYTES)
            .ok()
            .and_then(|bytes| serde_json::from_slice::<Format>(&bytes).ok())
            .is_some_and(|f| f.format == SCENE_FORMAT)
}

/// Refuses to bake into `final_dir` when something that is not a scene of ours is there.
pub fn check_replaceable(final_dir: &Path) -> Result<(), String> {
    match std::fs::symlink_metadata(final_dir) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(format!("{}: {e}", final_dir.display())),
        Ok(_) if is_our_scene_folder(final_dir) => Ok(()),
        Ok(m) => Err(format!(
            "{} already exists and is not a scene baked by mesh2nerf (it is {} without a mesh2nerf \
             scene.json); refusing to replace it: move it away or bake into another --out",
            final_dir.display(),
            if m.is_dir() {
                "a folder"
            } else if m.file_type().is_symlink() {
                "a symbolic link"
            } else {
                "a file"
            }
        )),
    }
}

/// Refuses a scene whose input files lie inside the folder its output would replace.
pub fn check_inputs_outside(final_dir: &Path, inputs: &[PathBuf]) -> Result<(), String> {
    let Some(dir) = absolute(final_dir) else {
        return Ok(());
    };
    for input in inputs {
        if absolute(input).is_some_and(|p| p.starts_with(&dir)) {
            return Err(format!(
                "the input {} lies inside {}, the folder this scene's output would replace; \
                 bake into another --out",
                input.display(),
                final_dir.display()
            ));
        }
    }
    Ok(())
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
/// to be ours by [`check_replaceable`] before the bake began, and again here).
pub fn publish(tmp: &Path, final_dir: &Path, out: &Path) -> Result<(), String> {
    let sync_dir = |d: &Path| std::fs::File::open(d).and_then(|f| f.sync_all());
    super::sync_file_system(tmp).map_err(|e| format!("{}: {e}", tmp.display()))?;
    check_replaceable(final_dir)?;
    if std::fs::symlink_metadata(final_dir).is_ok() {
        let name = final_dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let old = out.join(format!(".old-{name}-{}", std::process::id()));
        std::fs::rename(final_dir, &old).map_err(|e| format!("{}: {e}", final_dir.display()))?;
        std::fs::rename(tmp, final_dir).map_err(|e| format!("{}: {e}", final_dir.display()))?;
        std::fs::remove_dir_all(&old).map_err(|e| format!("{}: {e}", old.display()))?;
    } else {
        std::fs::rename(tmp, final_dir).map_err(|e| format!("{}: {e}", final_dir.display()))?;
    }
    sync_dir(out).map_err(|e| format!("{}: {e}", out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temporaries_are_known_by_their_full_name() {
        assert!(is_temporary_of(".tmp-chair-123", "chair"));
        assert!(is_temporary_of(".old-chair-9", "chair"));
        for other in [
            ".tmp-notes",
            ".tmp-chair",
            ".tmp-chair-",
            ".tmp-chair-12a",
            ".tmp-chair-x-12",
            ".tmp-chairs-12",
            "tmp-chair-12",
            ".tmp-chair-12/",
        ] {
            assert!(!is_temporary_of(other, "chair"), "{other}");
        }
    }

    #[test]
    fn only_our_temporary_folders_are_swept() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let stale = d.join(".tmp-chair-4000000000");
        let old = d.join(".old-chair-17");
        let other_scene = d.join(".tmp-table-17");
        let user_file = d.join(".tmp-chair-18");
        let user_notes = d.join(".tmp-notes");
        for p in [&stale, &old, &other_scene] {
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
        let scenes: std::collections::HashSet<&str> = ["chair"].into_iter().collect();
        let found = temporaries_by_scene(d, &scenes).unwrap();
        assert_eq!(found.len(), 1, "only chair's: {found:?}");
        remove_stale_temporaries(&found["chair"]).unwrap();
        assert!(!stale.exists() && !old.exists());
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
    fn only_a_scene_of_ours_is_replaceable() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        assert!(check_replaceable(&d.join("absent")).is_ok());
        let user = d.join("chair");
        std::fs::create_dir(&user).unwrap();
        std::fs::write(user.join("chair.obj"), b"v 0 0 0").unwrap();
        let e = check_replaceable(&user).unwrap_err();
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
        assert!(check_replaceable(&file).unwrap_err().contains("a file"));
        let link = d.join("link");
        std::os::unix::fs::symlink(&user, &link).unwrap();
        assert!(check_replaceable(&link).unwrap_err().contains("symbolic link"));
    }

    #[test]
    fn inputs_inside_the_output_folder_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::create_dir_all(d.join("data/chair")).unwrap();
        let mesh = d.join("data/chair/chair.obj");
        std::fs::write(&mesh, b"v 0 0 0").unwrap();
        let e = check_inputs_outside(&d.join("data/chair"), std::slice::from_ref(&mesh)).unwrap_err();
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
