//! The per-view files the Blender depth renderer writes (`color_###.png`, `depth_###.exr`,
//! `cam_RT_###.txt`, `cam_K.txt`) and the SRN layout (`rgb/`, `pose/`, `intrinsics.txt`).
//! PNGs are 16-bit RGB, linear values clamped to [0, 1] (no gamma); depth is ray distance
//! with +inf for background, one f32 channel `Y`, RLE compressed (ZIP16 took 13% of a bunny
//! bake's instructions for files 2.2× smaller, 20 KB against 45 KB beside a 1.2 MB shard per view).

use std::io::{Cursor, Write};
use std::path::{Path, PathBuf};

use image::codecs::png::{CompressionType, FilterType, PngEncoder};

use super::ViewImage;
use crate::camera::Intrinsics;
use crate::geom::Pose;

/// What can go wrong encoding or reading a per-view file.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    #[error("a {width}x{height} image needs {} values, got {values}", 3 * *width as usize * *height as usize)]
    Size { width: u32, height: u32, values: usize },
    #[error("cannot encode the PNG")]
    Png(#[source] image::ImageError),
    #[error("cannot encode the EXR")]
    Exr(#[source] exr::error::Error),
    #[error("{path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}")]
    Palette {
        path: PathBuf,
        #[source]
        source: crate::mesh::TextureError,
    },
    #[error("{path}: cannot read the image")]
    Image {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("{path}: cannot read the EXR")]
    ReadExr {
        path: PathBuf,
        #[source]
        source: exr::error::Error,
    },
    #[error("{path}: the EXR has no channels")]
    NoChannels { path: PathBuf },
}

/// A linear colour in [0, 1] as a 16-bit PNG value: `(c · 65535).round()`, clamped. Rounded
/// half away from zero as `f32::round` would, without libm's `roundf` (2.6% of a bake): x + 0.5
/// is exact in f64 for an f32 x in [0, 65535], so truncating it is that rounding; NaN gives 0.
#[inline]
fn unorm16(c: f32) -> u16 {
    ((c.clamp(0.0, 1.0) * 65535.0) as f64 + 0.5) as u16
}

/// 16-bit RGB PNG bytes of linear colours in [0, 1] (row-major, RGB interleaved).
pub fn png16(width: u32, height: u32, rgb: &[f32]) -> Result<Vec<u8>, FileError> {
    let px: Vec<u16> = rgb.iter().map(|&c| unorm16(c)).collect();
    let img = image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::from_raw(width, height, px).ok_or(FileError::Size {
        width,
        height,
        values: rgb.len(),
    })?;
    // Fast deflate: a third of the default level's encode time for about 10% more bytes.
    let mut out = Cursor::new(Vec::with_capacity(rgb.len() * 2 + 4096));
    let encoder = PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive);
    img.write_with_encoder(encoder).map_err(FileError::Png)?;
    Ok(out.into_inner())
}

/// The bytes of a one-channel f32 EXR (channel `Y`, RLE compressed).
pub fn depth_exr(width: u32, height: u32, depth: &[f32]) -> Result<Vec<u8>, FileError> {
    use exr::prelude::*;
    let channel = AnyChannel::new("Y", FlatSamples::F32(depth.to_vec()));
    let layer = Layer::new(
        (width as usize, height as usize),
        LayerAttributes::default(),
        Encoding {
            compression: Compression::RLE,
            ..Encoding::FAST_LOSSLESS
        },
        AnyChannels::sort(SmallVec::from_vec(vec![channel])),
    );
    let mut out = Cursor::new(Vec::new());
    Image::from_layer(layer)
        .write()
        .non_parallel()
        .to_buffered(&mut out)
        .map_err(FileError::Exr)?;
    Ok(out.into_inner())
}

/// Reads a one-channel f32 EXR (as [`depth_exr`] writes it): (width, height, values).
pub fn read_depth_exr(path: &Path) -> Result<(u32, u32, Vec<f32>), FileError> {
    use exr::prelude::*;
    let file = crate::fsio::open_regular(path).map_err(|source| FileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .non_parallel()
        .from_buffered(std::io::BufReader::new(file))
        .map_err(|source| FileError::ReadExr {
            path: path.to_path_buf(),
            source,
        })?;
    let layer = image.layer_data;
    let size = layer.size;
    let channel = layer.channel_data.list.first().ok_or_else(|| FileError::NoChannels {
        path: path.to_path_buf(),
    })?;
    let values: Vec<f32> = channel.sample_data.values_as_f32().collect();
    Ok((size.0 as u32, size.1 as u32, values))
}

/// A view's colour PNG (16-bit, as [`png16`] writes it) as linear floats in [0, 1].
pub fn read_color_png(path: &Path) -> Result<ViewImage, FileError> {
    let bytes = crate::fsio::read_regular(path, crate::fsio::MAX_IMAGE_FILE_BYTES).map_err(|source| FileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    // A palette the png crate would panic on is refused first (crate::mesh::check_png_palette).
    crate::mesh::check_png_palette(&bytes).map_err(|source| FileError::Palette {
        path: path.to_path_buf(),
        source,
    })?;
    let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
        .map_err(|source| FileError::Image {
            path: path.to_path_buf(),
            source,
        })?
        .to_rgb32f();
    let (width, height) = img.dimensions();
    Ok(ViewImage {
        width,
        height,
        rgb: img.into_raw(),
    })
}

/// Writes `bytes` to `path` durably: a temporary name beside it (with the pid, so two writers
/// never share one), fsync, rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()
    };
    if let Err(e) = write() {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })
}

/// Moves the complete folder `tmp` to `dest`, replacing what is there (the caller has checked
/// that it may) by renaming it to `aside` first and removing it last. If `tmp` cannot be moved
/// in, the old folder is moved back. On error, the path that failed and why.
pub fn swap_folder(tmp: &Path, dest: &Path, aside: &Path) -> Result<(), (PathBuf, std::io::Error)> {
    let at = |p: &Path| {
        let p = p.to_path_buf();
        move |e| (p, e)
    };
    if std::fs::symlink_metadata(dest).is_err() {
        return std::fs::rename(tmp, dest).map_err(at(dest));
    }
    std::fs::rename(dest, aside).map_err(at(dest))?;
    if let Err(e) = std::fs::rename(tmp, dest) {
        if let Err(back) = std::fs::rename(aside, dest) {
            let why = format!("could not move the new folder in ({e}) nor the old one back ({back}): it is left here");
            return Err((aside.to_path_buf(), std::io::Error::other(why)));
        }
        return Err((dest.to_path_buf(), e));
    }
    std::fs::remove_dir_all(aside).map_err(at(aside))
}

/// Every channel of a (multi-part) EXR by its full name, e.g. `ViewLayer.Depth.Z` in Blender's
/// multilayer files; returns (width, height, channels).
pub fn read_exr_channels(
    path: &Path,
) -> Result<(usize, usize, std::collections::BTreeMap<String, Vec<f32>>), FileError> {
    use exr::prelude::*;
    let image = read_all_flat_layers_from_file(path).map_err(|source| FileError::ReadExr {
        path: path.to_path_buf(),
        source,
    })?;
    let mut out = std::collections::BTreeMap::new();
    let (mut w, mut h) = (0, 0);
    for layer in &image.layer_data {
        (w, h) = (layer.size.0, layer.size.1);
        let prefix = layer.attributes.layer_name.as_ref().map(|n| n.to_string());
        for ch in &layer.channel_data.list {
            let name = ch.name.to_string();
            let full = match &prefix {
                Some(p) if !name.starts_with(p.as_str()) => format!("{p}.{name}"),
                _ => name,
            };
            out.insert(full, ch.sample_data.values_as_f32().collect());
        }
    }
    Ok((w, h, out))
}

fn rows_text<const C: usize>(rows: &[[f64; C]]) -> String {
    rows.iter()
        .map(|r| r.iter().map(|v| format!("{v:.9}")).collect::<Vec<_>>().join(" ") + "\n")
        .collect()
}

/// `cam_RT_###.txt`: the 3x4 world→camera matrix [R | t] in OpenCV axes.
pub fn cam_rt_text(pose: &Pose) -> String {
    let m = pose.camera_from_world().transpose().to_cols_array_2d();
    rows_text(&[m[0], m[1], m[2]])
}

/// `cam_K.txt`: the 3x3 intrinsics.
pub fn cam_k_text(k: &Intrinsics) -> String {
    rows_text(&k.k_rows())
}

/// SRN `pose/NNNNNN.txt`: the 4x4 cam2world matrix, row-major on one line, in SRN's world (Z
/// up, half the project's scale: [`super::srn::srn_rows_of`]), as SRN's ShapeNet renders have
/// it.
pub fn srn_pose_text(pose: &Pose) -> String {
    let r = super::srn::srn_rows_of(pose);
    r.iter()
        .flatten()
        .map(|v| format!("{v:.9}"))
        .collect::<Vec<_>>()
        .join(" ")
        + "\n"
}

/// SRN `intrinsics.txt`: `f cx cy 0.`, `0. 0. 0.`, `1.`, `H W` (square pixels assumed, fx used).
pub fn srn_intrinsics_text(k: &Intrinsics) -> String {
    format!(
        "{:.6} {:.6} {:.6} 0.\n0. 0. 0.\n1.\n{} {}\n",
        k.fx, k.cx, k.cy, k.height, k.width
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_exr_bytes_read_back_exactly_and_a_write_is_atomic() {
        let dir = tempfile::tempdir().unwrap();
        let depth = [1.5f32, f32::INFINITY, 0.25, 7.0, f32::INFINITY, 2.0];
        let p = dir.path().join("d.exr");
        write_atomic(&p, &depth_exr(3, 2, &depth).unwrap()).unwrap();
        let (w, h, back) = read_depth_exr(&p).unwrap();
        assert_eq!((w, h), (3, 2));
        assert_eq!(
            back.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            depth.map(f32::to_bits).to_vec()
        );
        // Nothing but the file is left beside it.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        let e = png16(2, 2, &[0.0; 5]).unwrap_err().to_string();
        assert!(e.contains("2x2 image needs 12 values, got 5"), "{e}");
    }

    #[test]
    fn unorm16_rounds_as_f32_round_does() {
        // Every 61st f32 in [−0.5, 1.5], every tie (k + 0.5) / 65535 with the f32s on either
        // side of it, and the special values.
        let draws = (0..=1.5f32.to_bits()).step_by(61).map(f32::from_bits);
        let below_zero = (0..=0.5f32.to_bits()).step_by(61).map(|b| -f32::from_bits(b));
        let ties = (0..65535).flat_map(|k| {
            let t = (k as f32 + 0.5) / 65535.0;
            [t, f32::from_bits(t.to_bits() - 1), f32::from_bits(t.to_bits() + 1)]
        });
        let special = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 0.0, -0.0, 1.0];
        let mut n = 0;
        for c in draws.chain(below_zero).chain(ties).chain(special) {
            let want = (c.clamp(0.0, 1.0) * 65535.0).round() as u16;
            assert_eq!(unorm16(c), want, "{c:e} ({:#x})", c.to_bits());
            n += 1;
        }
        assert!(n > 1_000_000, "{n} values");
    }

    #[test]
    fn a_folder_swap_replaces_whole_and_puts_the_old_back_when_it_cannot() {
        let dir = tempfile::tempdir().unwrap();
        let (tmp, dest, aside) = (
            dir.path().join("tmp"),
            dir.path().join("dest"),
            dir.path().join("aside"),
        );
        let fill = |d: &Path, name: &str| {
            std::fs::create_dir_all(d).unwrap();
            std::fs::write(d.join(name), name).unwrap();
        };
        let names = |d: &Path| {
            let mut v: Vec<String> = std::fs::read_dir(d)
                .unwrap()
                .map(|e| e.unwrap().file_name().into_string().unwrap())
                .collect();
            v.sort();
            v
        };
        // Into an empty place, then over it.
        fill(&tmp, "first");
        swap_folder(&tmp, &dest, &aside).unwrap();
        fill(&tmp, "second");
        swap_folder(&tmp, &dest, &aside).unwrap();
        assert_eq!(names(&dest), ["second"]);
        assert_eq!(names(dir.path()), ["dest"], "nothing beside it");
        // A temporary that cannot be moved in (here: none): the old folder is back, named.
        let (path, _) = swap_folder(&tmp, &dest, &aside).unwrap_err();
        assert_eq!(path, dest);
        assert_eq!(names(&dest), ["second"]);
        assert_eq!(names(dir.path()), ["dest"]);
    }
}
