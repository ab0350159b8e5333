//! Reading input files defensively: regular files only (a FIFO would block forever and a link to
//! `/dev/zero` would be read until memory runs out), each kind with a size bound, and file
//! references of a mesh resolved through symbolic links and kept inside a root folder.
//!
//! Every loader and reader of the project opens its inputs through this module, so the limits
//! below are the whole list (the README's "Hostile input" section repeats them).

use std::fs::File;
use std::io::Read;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

/// Mesh files (OBJ, glTF, GLB) and glTF buffers.
pub const MAX_MESH_BYTES: u64 = 4 << 30;
/// Encoded textures (PNG, JPEG, BMP, TGA); decoding has its own limit, [`MAX_TEXTURE_BYTES`].
pub const MAX_IMAGE_FILE_BYTES: u64 = 1 << 30;
/// Decoded texture memory (width × height × channels × bytes per channel), the `image` crate's
/// own default limit, applied to every format.
pub const MAX_TEXTURE_BYTES: u64 = 512 << 20;
/// MTL files, manifests, camera lists, scene records, locks, figures, training options.
pub const MAX_JSON_BYTES: u64 = 256 << 20;
/// `.npy` arrays (`raycast --rays`).
pub const MAX_NPY_BYTES: u64 = 16 << 30;

/// What kind of file system object `meta` describes, for messages.
fn kind(meta: &std::fs::Metadata) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    let t = meta.file_type();
    if t.is_dir() {
        "a folder"
    } else if t.is_fifo() {
        "a FIFO (named pipe)"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    }
}

fn invalid(message: String) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::InvalidInput, message)
}

/// Opens a regular file for reading, refusing anything else (following symbolic links). Opened
/// non-blocking, so a FIFO swapped in after the check cannot block the open either.
pub fn open_regular(path: &Path) -> std::io::Result<File> {
    let pre = std::fs::metadata(path)?;
    if !pre.is_file() {
        return Err(invalid(format!("{} (only regular files are read)", kind(&pre))));
    }
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)?;
    let meta = file.metadata()?;
    if !meta.is_file() {
        return Err(invalid(format!("{} (only regular files are read)", kind(&meta))));
    }
    Ok(file)
}

/// The whole of a regular file of at most `max_bytes` bytes.
pub fn read_regular(path: &Path, max_bytes: u64) -> std::io::Result<Vec<u8>> {
    let file = open_regular(path)?;
    let len = file.metadata()?.len();
    if len > max_bytes {
        return Err(invalid(format!(
            "the file is {} large, more than the {} this kind of input may be",
            human_bytes(len),
            human_bytes(max_bytes)
        )));
    }
    let mut bytes = Vec::new();
    bytes
        .try_reserve_exact(len as usize)
        .map_err(|_| invalid(format!("cannot allocate {} to read it", human_bytes(len))))?;
    // Bounded even if the file grows while it is read.
    file.take(max_bytes + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > max_bytes {
        return Err(invalid(format!(
            "the file grew past {} while it was read",
            human_bytes(max_bytes)
        )));
    }
    Ok(bytes)
}

/// [`read_regular`] as UTF-8 text.
pub fn read_text(path: &Path, max_bytes: u64) -> std::io::Result<String> {
    String::from_utf8(read_regular(path, max_bytes)?).map_err(|e| invalid(format!("not UTF-8 text: {e}")))
}

/// Lower-case hex of `bytes`.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// sha256 of a regular file, streamed (the hash that pins inputs in `datasets.lock` and
/// `scene.json`).
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    use sha2::Digest;
    let mut f = open_regular(path)?;
    let mut h = sha2::Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex(&h.finalize()))
}

/// `1.5 GiB`-style sizes for messages.
pub fn human_bytes(n: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = n as f64;
    let mut unit = 0;
    while v >= 1024.0 && unit + 1 < UNITS.len() {
        v /= 1024.0;
        unit += 1;
    }
    if unit == 0 {
        format!("{n} B")
    } else {
        format!("{v:.1} {}", UNITS[unit])
    }
}

/// The shared test meshes (Kenney, Khronos, Poly Haven and others) that tests and benchmarks
/// read: `$MESH2NERF_SHARED_MESHES`, else `../shared/meshes` beside the checkout.
pub fn shared_meshes() -> PathBuf {
    std::env::var_os("MESH2NERF_SHARED_MESHES")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/meshes"))
}

/// Where the files a mesh names (MTL libraries, textures, glTF buffers and images) may be.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub enum References {
    /// Inside the mesh file's own folder, after resolving symbolic links (the default).
    #[default]
    MeshFolder,
    /// Inside this folder (a dataset whose models name `../images/...`, as ShapeNet's do).
    Within(PathBuf),
    /// Anywhere: trusted data only.
    Trusted,
}

impl References {
    /// Resolves `name`, a reference found in `mesh` (relative to `base`, the folder of the file
    /// that names it), and checks that the file it reaches, symbolic links followed, lies inside
    /// the allowed root. Returns the path to read (as written, not canonicalised, so messages
    /// and lock keys keep the user's spelling).
    pub fn resolve(&self, mesh: &Path, base: &Path, name: &Path) -> Result<PathBuf, ReferenceError> {
        let full = base.join(name);
        let root = match self {
            References::Trusted => return Ok(full),
            References::MeshFolder => mesh.parent().unwrap_or(Path::new("")).to_path_buf(),
            References::Within(root) => root.clone(),
        };
        let root_text = if root.as_os_str().is_empty() {
            PathBuf::from(".")
        } else {
            root
        };
        let root_c = root_text.canonicalize().map_err(|source| ReferenceError::Root {
            root: root_text.clone(),
            source,
        })?;
        let outside = |target: PathBuf| ReferenceError::Outside {
            name: name.to_path_buf(),
            target,
            root: root_text.clone(),
            mesh_folder: *self == References::MeshFolder,
        };
        // A file that does not exist cannot escape; the read that follows names it.
        let Ok(target) = full.canonicalize() else {
            let lexical = crate::manifest::normalize_lexically(&std::path::absolute(&full).unwrap_or(full.clone()));
            let root_abs = crate::manifest::normalize_lexically(&std::path::absolute(&root_text).unwrap_or_default());
            if !lexical.starts_with(&root_abs) && !lexical.starts_with(&root_c) {
                return Err(outside(full));
            }
            return Ok(full);
        };
        if !target.starts_with(&root_c) {
            return Err(outside(target));
        }
        Ok(full)
    }
}

/// A file a mesh names that lies where it may not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReferenceError {
    #[error("cannot resolve the folder {root}")]
    Root {
        root: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{name} reaches {target}, outside {} {root}; refusing to read it (for trusted data, \
         `\"references\": \"trusted\"` in the manifest or --trust-references allows it)",
        if *.mesh_folder { "the mesh's folder" } else { "the allowed folder" }
    )]
    Outside {
        name: PathBuf,
        target: PathBuf,
        root: PathBuf,
        mesh_folder: bool,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_regular_files_are_read_and_sizes_are_bounded() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let f = d.join("f");
        std::fs::write(&f, b"hello").unwrap();
        assert_eq!(read_regular(&f, 5).unwrap(), b"hello");
        let e = read_regular(&f, 4).unwrap_err().to_string();
        assert!(e.contains("5 B") && e.contains("4 B"), "{e}");
        // A FIFO would block a plain open and read forever; it is refused at once.
        let fifo = d.join("fifo.mtl");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
        let e = read_regular(&fifo, 100).unwrap_err().to_string();
        assert!(e.contains("FIFO"), "{e}");
        // A link to a device is judged by what it reaches.
        let zero = d.join("zero.png");
        std::os::unix::fs::symlink("/dev/zero", &zero).unwrap();
        let e = read_regular(&zero, 100).unwrap_err().to_string();
        assert!(e.contains("character device"), "{e}");
        assert!(read_regular(d, 100).unwrap_err().to_string().contains("folder"));
        assert!(open_regular(&fifo).is_err());
    }

    #[test]
    fn references_stay_inside_their_root_through_links() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::create_dir_all(d.join("m/tex")).unwrap();
        std::fs::create_dir_all(d.join("images")).unwrap();
        std::fs::write(d.join("m/tex/a.png"), b"a").unwrap();
        std::fs::write(d.join("images/b.png"), b"b").unwrap();
        std::os::unix::fs::symlink("/etc/passwd", d.join("m/passwd.bin")).unwrap();
        let mesh = d.join("m/model.obj");
        let base = d.join("m");
        let refs = References::MeshFolder;
        assert_eq!(
            refs.resolve(&mesh, &base, Path::new("tex/a.png")).unwrap(),
            d.join("m/tex/a.png")
        );
        for bad in ["passwd.bin", "../images/b.png", "/etc/passwd", "tex/../../images/b.png"] {
            let e = refs.resolve(&mesh, &base, Path::new(bad)).unwrap_err().to_string();
            assert!(e.contains("outside") && e.contains("--trust-references"), "{bad}: {e}");
        }
        // A missing file inside the folder resolves (its read fails later, named); one outside does not.
        assert!(refs.resolve(&mesh, &base, Path::new("tex/none.png")).is_ok());
        assert!(refs.resolve(&mesh, &base, Path::new("../none.png")).is_err());
        // A dataset root lets `../images` in, still not /etc.
        let within = References::Within(d.to_path_buf());
        assert!(within.resolve(&mesh, &base, Path::new("../images/b.png")).is_ok());
        assert!(within.resolve(&mesh, &base, Path::new("passwd.bin")).is_err());
        assert!(References::Trusted
            .resolve(&mesh, &base, Path::new("passwd.bin"))
            .is_ok());
    }
}
