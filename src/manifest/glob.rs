//! `scene_globs` patterns: `*` within path segments, expanded depth-first in sorted order.

use std::path::{Path, PathBuf};

/// The most files one `scene_globs` pattern may match.
pub const MAX_GLOB_MATCHES: usize = 10_000_000;

/// Expands `*` within path segments (one star a segment; bytes, so names that are not UTF-8
/// match too): matches sorted by path, with the bytes each star matched. The walk is depth-first
/// in sorted order, so it stops as soon as it has `limit` matches (a trial run over a huge
/// category reads only what it needs), and a folder reached again through a link to itself or
/// to a folder above it is not entered again (a folder of links `lNN -> .` expanded without end).
/// `None` when the pattern matches more than [`MAX_GLOB_MATCHES`] files.
pub(super) fn expand_glob(pattern: &Path, limit: usize) -> Option<Vec<(PathBuf, Vec<std::ffi::OsString>)>> {
    use std::os::unix::ffi::OsStrExt;
    use std::os::unix::fs::MetadataExt;
    struct Walk<'a> {
        segments: Vec<&'a std::ffi::OsStr>,
        limit: usize,
        out: Vec<(PathBuf, Vec<std::ffi::OsString>)>,
    }
    impl Walk<'_> {
        fn visit(
            &mut self,
            base: PathBuf,
            i: usize,
            caps: &mut Vec<std::ffi::OsString>,
            ancestors: &mut Vec<(u64, u64)>,
        ) -> Option<()> {
            if self.out.len() >= self.limit {
                return Some(());
            }
            let Some(seg) = self.segments.get(i) else {
                if base.is_file() {
                    if self.out.len() >= MAX_GLOB_MATCHES {
                        return None;
                    }
                    self.out.push((base, caps.clone()));
                }
                return Some(());
            };
            let bytes = seg.as_bytes();
            let Some(star) = bytes.iter().position(|&b| b == b'*') else {
                return self.visit(base.join(seg), i + 1, caps, ancestors);
            };
            let (pre, post) = (&bytes[..star], &bytes[star + 1..]);
            let dir = if base.as_os_str().is_empty() {
                PathBuf::from(".")
            } else {
                base.clone()
            };
            let Ok(meta) = std::fs::metadata(&dir) else {
                return Some(());
            };
            let id = (meta.dev(), meta.ino());
            if ancestors.contains(&id) {
                return Some(()); // a link back to a folder this path already passed through
            }
            let Ok(rd) = std::fs::read_dir(&dir) else {
                return Some(());
            };
            let mut names: Vec<std::ffi::OsString> = rd.filter_map(|e| e.ok()).map(|e| e.file_name()).collect();
            names.sort();
            ancestors.push(id);
            for n in names {
                let nb = n.as_bytes();
                if nb.len() >= pre.len() + post.len() && nb.starts_with(pre) && nb.ends_with(post) {
                    caps.push(std::ffi::OsStr::from_bytes(&nb[pre.len()..nb.len() - post.len()]).to_os_string());
                    let r = self.visit(base.join(&n), i + 1, caps, ancestors);
                    caps.pop();
                    r?;
                    if self.out.len() >= self.limit {
                        break;
                    }
                }
            }
            ancestors.pop();
            Some(())
        }
    }
    let mut walk = Walk {
        segments: pattern.components().map(|c| c.as_os_str()).collect(),
        limit,
        out: Vec::new(),
    };
    walk.visit(PathBuf::new(), 0, &mut Vec::new(), &mut Vec::new())?;
    Some(walk.out)
}
