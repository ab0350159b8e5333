//! The shard format: safetensors files (readable with `safetensors.numpy` or PyTorch without this
//! project) holding the rays of a range of views of one scene. Tensors, dtypes and metadata are
//! documented in `docs/shard-format.md`; [`FORMAT_VERSION`] changes whenever they do.
//!
//! The writer lays tensors out contiguously in the order given, 8-byte aligned header, and records
//! the BLAKE3 hash of the data section in the metadata so a reader can detect corruption. Shards
//! of format 1 recorded a sha256 instead; the reader still verifies those. (sha256 in software
//! was a third of a bake's time on this project's machine, which has no SHA extensions; BLAKE3
//! runs at several GB/s on one core.)

use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::camera::{Intrinsics, PixelRays};
use crate::geom::{Pose, Ray};

pub const FORMAT_VERSION: &str = "mesh2nerf-shard/3";
/// Format 2: per-ray `origins`, `dirs` and `pixel` tensors, no per-view tensors. Still written
/// on request (`shard_format: 2`) for tools that read those tensors.
pub const FORMAT_V2: &str = "mesh2nerf-shard/2";
/// The format string of shard format `n`, as a scene's `shard_format` names it (2 or 3, the
/// values `resolve_config` accepts; records older than the field read as 2).
pub fn format_name(n: u32) -> &'static str {
    match n {
        2 => FORMAT_V2,
        3 => FORMAT_VERSION,
        other => unreachable!("shard_format {other}: resolve_config accepts 2 or 3"),
    }
}

/// The metadata key of the data section's checksum in the current format.
pub const CHECKSUM_KEY: &str = "data_blake3";
/// Format 1: format 2's layout, with the data section's sha256 under `data_sha256`.
const FORMAT_V1: &str = "mesh2nerf-shard/1";
/// Largest header a reader accepts (safetensors' own limit is 100 MB).
const MAX_HEADER: u64 = 100 << 20;

#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    #[error("{path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: corrupt shard: {message}")]
    Corrupt { path: PathBuf, message: String },
    #[error("{path}: no tensor named {name}")]
    Missing { path: PathBuf, name: String },
}

/// Element types the project writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    F64,
    F32,
    F16,
    U32,
    U8,
}

impl Dtype {
    pub fn name(self) -> &'static str {
        match self {
            Dtype::F64 => "F64",
            Dtype::F32 => "F32",
            Dtype::F16 => "F16",
            Dtype::U32 => "U32",
            Dtype::U8 => "U8",
        }
    }

    pub fn size(self) -> usize {
        match self {
            Dtype::F64 => 8,
            Dtype::F32 | Dtype::U32 => 4,
            Dtype::F16 => 2,
            Dtype::U8 => 1,
        }
    }

    fn parse(s: &str) -> Option<Dtype> {
        Some(match s {
            "F64" => Dtype::F64,
            "F32" => Dtype::F32,
            "F16" => Dtype::F16,
            "U32" => Dtype::U32,
            "U8" => Dtype::U8,
            _ => return None,
        })
    }
}

/// A tensor to write: little-endian bytes of `shape` elements of `dtype`.
pub struct Tensor {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl Tensor {
    pub fn f32(name: &str, shape: &[usize], values: &[f32]) -> Tensor {
        Tensor {
            name: name.into(),
            dtype: Dtype::F32,
            shape: shape.to_vec(),
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    pub fn f64(name: &str, shape: &[usize], values: &[f64]) -> Tensor {
        Tensor {
            name: name.into(),
            dtype: Dtype::F64,
            shape: shape.to_vec(),
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    pub fn f16(name: &str, shape: &[usize], values: &[f32]) -> Tensor {
        let data = values
            .iter()
            .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
            .collect();
        Tensor {
            name: name.into(),
            dtype: Dtype::F16,
            shape: shape.to_vec(),
            data,
        }
    }

    pub fn u32(name: &str, shape: &[usize], values: &[u32]) -> Tensor {
        Tensor {
            name: name.into(),
            dtype: Dtype::U32,
            shape: shape.to_vec(),
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    pub fn u8(name: &str, shape: &[usize], values: Vec<u8>) -> Tensor {
        Tensor {
            name: name.into(),
            dtype: Dtype::U8,
            shape: shape.to_vec(),
            data: values,
        }
    }
}

/// The safetensors header (length prefix included) for `tensors` and `metadata`, and the data
/// section's BLAKE3 hash, which the header records. A pure function of the arguments (metadata is a
/// sorted map; tensors keep the given order).
pub fn encode_header(tensors: &[Tensor], metadata: BTreeMap<String, String>) -> (Vec<u8>, String) {
    let mut hasher = blake3::Hasher::new();
    for t in tensors {
        assert_eq!(
            t.data.len(),
            t.shape.iter().product::<usize>() * t.dtype.size(),
            "tensor {} has the wrong size",
            t.name
        );
        hasher.update(&t.data);
    }
    let checksum = hasher.finalize().to_hex().to_string();
    let sizes: Vec<usize> = tensors.iter().map(|t| t.data.len()).collect();
    (header_bytes(tensors, &sizes, metadata, &checksum), checksum)
}

/// The length-prefixed JSON header for tensors of the given byte sizes.
fn header_bytes(
    tensors: &[Tensor],
    sizes: &[usize],
    mut metadata: BTreeMap<String, String>,
    checksum: &str,
) -> Vec<u8> {
    metadata.insert(CHECKSUM_KEY.into(), checksum.to_string());
    // The format is the current one unless the caller names another (format 2 on request).
    metadata.entry("format".into()).or_insert_with(|| FORMAT_VERSION.into());
    let mut header = serde_json::Map::new();
    header.insert(
        "__metadata__".into(),
        serde_json::to_value(&metadata).expect("string map serialises"),
    );
    let mut offset = 0usize;
    for (t, size) in tensors.iter().zip(sizes) {
        let end = offset + size;
        header.insert(
            t.name.clone(),
            serde_json::json!({"dtype": t.dtype.name(), "shape": t.shape, "data_offsets": [offset, end]}),
        );
        offset = end;
    }
    let mut json = serde_json::to_vec(&header).expect("json serialises");
    // Pad with spaces so the data section starts 8-byte aligned, as the reference writer does.
    while (8 + json.len()) % 8 != 0 {
        json.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + json.len());
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    out
}

/// A tensor whose bytes are produced on demand, chunk by chunk, so a shard can be written
/// without ever holding its data in one buffer.
pub struct TensorSource<'a> {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub chunks: Box<dyn Fn(&mut dyn FnMut(&[u8])) + Sync + 'a>,
}

impl TensorSource<'_> {
    fn n_bytes(&self) -> usize {
        self.shape.iter().product::<usize>() * self.dtype.size()
    }
}

/// Writes a shard from streamed tensors; returns its size and data checksum. The bytes are
/// identical to [`encode`] of the same tensors. Not synced: callers publish folders atomically.
///
/// The header goes first with a placeholder checksum of the right length, then the data, and the
/// header is rewritten in place at the end (the checksum is fixed-length hex, so the header's
/// length cannot change). On one thread the data is hashed as it is written, in one pass; with
/// more threads in the pool, one thread hashes while another writes, each producing the chunks
/// itself, since the hash and the copy into the page cache take about as long each (0.53 and
/// 0.47 ms for one 128² view's 1.18 MB on the 2-core development machine).
pub fn write_streamed(
    path: &Path,
    tensors: &[TensorSource],
    metadata: BTreeMap<String, String>,
) -> std::io::Result<Written> {
    let layout: Vec<Tensor> = tensors
        .iter()
        .map(|t| Tensor {
            name: t.name.clone(),
            dtype: t.dtype,
            shape: t.shape.clone(),
            data: Vec::new(),
        })
        .collect();
    let sizes: Vec<usize> = tensors.iter().map(TensorSource::n_bytes).collect();
    let placeholder = "0".repeat(2 * blake3::OUT_LEN);
    let header = header_bytes(&layout, &sizes, metadata.clone(), &placeholder);
    let write = |mut hasher: Option<&mut blake3::Hasher>| -> std::io::Result<std::fs::File> {
        let mut f = std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(path)?);
        f.write_all(&header)?;
        let mut result = Ok(());
        for t in tensors {
            let mut n = 0usize;
            (t.chunks)(&mut |b| {
                if let Some(h) = hasher.as_mut() {
                    h.update(b);
                }
                n += b.len();
                if result.is_ok() {
                    result = f.write_all(b);
                }
            });
            assert_eq!(
                n,
                t.n_bytes(),
                "tensor {} produced {n} bytes for shape {:?}",
                t.name,
                t.shape
            );
        }
        result?;
        f.into_inner().map_err(|e| e.into_error())
    };
    let mut hasher = blake3::Hasher::new();
    let mut file = if rayon::current_num_threads() > 1 {
        let (file, ()) = rayon::join(
            || write(None),
            || {
                for t in tensors {
                    (t.chunks)(&mut |b| {
                        hasher.update(b);
                    });
                }
            },
        );
        file?
    } else {
        write(Some(&mut hasher))?
    };
    let checksum = hasher.finalize().to_hex().to_string();
    let final_header = header_bytes(&layout, &sizes, metadata, &checksum);
    assert_eq!(final_header.len(), header.len(), "the checksum is fixed-length");
    file.seek(SeekFrom::Start(0))?;
    file.write_all(&final_header)?;
    Ok(Written {
        bytes: header.len() as u64 + sizes.iter().sum::<usize>() as u64,
        data_blake3: checksum,
        header_blake3: blake3::hash(&final_header).to_hex().to_string(),
    })
}

/// What [`write_streamed`] wrote: the file's size and the checksums a scene record keeps.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Written {
    pub bytes: u64,
    /// BLAKE3 of the data section (also in the header's metadata).
    pub data_blake3: String,
    /// BLAKE3 of the header (its length prefix included), which the data checksum cannot cover:
    /// a scene record keeps it, so an edited shape or offset is caught before it is read.
    pub header_blake3: String,
}

/// The checks [`verify_file`] makes against what a scene record says of a shard.
#[derive(Clone, Copy, Debug)]
pub struct Expected<'a> {
    pub data_blake3: &'a str,
    /// Recorded since scene records had it; `None` for older ones (the header's structure is
    /// still checked).
    pub header_blake3: Option<&'a str>,
    /// Rays (rows of every tensor).
    pub rays: u64,
    /// Hits kept per ray (columns of `hit_t`).
    pub max_hits: usize,
}

/// The whole file in memory: the reference the streamed writer is tested against.
pub fn encode(tensors: &[Tensor], metadata: BTreeMap<String, String>) -> (Vec<u8>, String) {
    let (mut out, sha) = encode_header(tensors, metadata);
    for t in tensors {
        out.extend_from_slice(&t.data);
    }
    (out, sha)
}

/// One tensor's entry in a shard header.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorInfo {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub begin: u64,
    pub end: u64,
}

/// A shard opened for reading: the header is parsed and checked; tensors are read on demand,
/// whole or by row ranges, so a trainer streams a scene larger than memory.
pub struct ShardReader {
    path: PathBuf,
    file: std::fs::File,
    data_start: u64,
    /// BLAKE3 of the header as read (length prefix included).
    pub header_blake3: String,
    pub metadata: BTreeMap<String, String>,
    pub tensors: BTreeMap<String, TensorInfo>,
    /// Format 3's per-view cameras, from which every ray's pixel, origin and direction are
    /// recomputed (`None` in formats 1 and 2, which store them per ray, and in files without
    /// rays, such as the surface samples).
    pub cameras: Option<ViewCameras>,
}

/// The prefix of a format-3 shard's per-view tensors (one row per view, not per ray).
pub const VIEW_PREFIX: &str = "view_";
/// Format 3's per-view camera tensor: F64 [V, 4, 4], the rows of each view's world-from-camera
/// matrix (OpenCV axes), exactly as the bake made its rays from.
pub const VIEW_CAM2WORLD: &str = "view_cam2world";

/// A format-3 shard's cameras: the views' poses and the intrinsics. Its rays are every pixel of
/// each view in turn, row-major (`y * width + x`), and ray `i`'s origin and direction are what
/// [`PixelRays::ray`] gives for its pixel: the function the bake made them with, so the same
/// bits as format 2 stored.
#[derive(Clone, Debug)]
pub struct ViewCameras {
    pub intrinsics: Intrinsics,
    /// The scene's index of the shard's first view.
    pub first_view: usize,
    pub poses: Vec<Pose>,
    rays: Vec<PixelRays>,
}

impl ViewCameras {
    pub fn new(intrinsics: Intrinsics, first_view: usize, poses: Vec<Pose>) -> ViewCameras {
        let rays = poses.iter().map(|p| PixelRays::new(&intrinsics, p)).collect();
        ViewCameras {
            intrinsics,
            first_view,
            poses,
            rays,
        }
    }

    /// Ray `i` of the shard: its pixel (scene view index, x, y) and its ray.
    #[inline]
    pub fn ray(&self, i: usize) -> ([u32; 3], Ray) {
        let n = self.intrinsics.n_pixels();
        let (view, p) = (i / n, i % n);
        let w = self.intrinsics.width as usize;
        let (x, y) = ((p % w) as u32, (p / w) as u32);
        ([(self.first_view + view) as u32, x, y], self.rays[view].ray(x, y))
    }

    /// Reads the cameras of the format-3 shard `r` (metadata `intrinsics` and `views`, tensor
    /// [`VIEW_CAM2WORLD`]) and checks them against its rows.
    fn read(r: &mut ShardReader) -> Result<ViewCameras, ShardError> {
        let path = r.path.clone();
        let corrupt = |message: String| ShardError::Corrupt {
            path: path.clone(),
            message,
        };
        let meta = |key: &str| {
            r.metadata
                .get(key)
                .ok_or_else(|| corrupt(format!("format 3 needs metadata {key}")))
        };
        let intrinsics: Intrinsics =
            serde_json::from_str(meta("intrinsics")?).map_err(|e| corrupt(format!("metadata intrinsics: {e}")))?;
        intrinsics
            .validate()
            .map_err(|e| corrupt(format!("metadata intrinsics: {e}")))?;
        #[derive(serde::Deserialize)]
        struct Views {
            first: usize,
            count: usize,
        }
        let views: Views = serde_json::from_str(meta("views")?).map_err(|e| corrupt(format!("metadata views: {e}")))?;
        // View indices are stored as u32 in a ray's pixel: the last one must fit.
        if views
            .first
            .checked_add(views.count)
            .is_none_or(|end| end > u32::MAX as usize + 1)
        {
            return Err(corrupt(format!(
                "metadata views: first {} and count {} pass the largest view index",
                views.first, views.count
            )));
        }
        let info = r.info(VIEW_CAM2WORLD)?;
        if info.dtype != Dtype::F64 || info.shape != [views.count, 4, 4] {
            return Err(corrupt(format!(
                "tensor {VIEW_CAM2WORLD} is {} {:?}; the format has F64 [{}, 4, 4] for its {} views",
                info.dtype.name(),
                info.shape,
                views.count,
                views.count
            )));
        }
        let rays = (views.count as u64).checked_mul(intrinsics.n_pixels() as u64);
        if rays != Some(r.n_rows() as u64) {
            return Err(corrupt(format!(
                "{} rays, but {} views of {}x{} pixels",
                r.n_rows(),
                views.count,
                intrinsics.width,
                intrinsics.height
            )));
        }
        let values: Vec<f64> = r
            .read_raw(VIEW_CAM2WORLD)?
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect();
        let poses = values
            .chunks_exact(16)
            .enumerate()
            .map(|(v, m)| {
                let rows = [0, 1, 2, 3].map(|i| [m[4 * i], m[4 * i + 1], m[4 * i + 2], m[4 * i + 3]]);
                Pose::from_rows(rows).map_err(|e| corrupt(format!("view {v}'s camera: {e}")))
            })
            .collect::<Result<Vec<Pose>, ShardError>>()?;
        Ok(ViewCameras::new(intrinsics, views.first, poses))
    }
}

impl ShardReader {
    pub fn open(path: &Path) -> Result<ShardReader, ShardError> {
        let io = |source| ShardError::Io {
            path: path.to_path_buf(),
            source,
        };
        let corrupt = |message: String| ShardError::Corrupt {
            path: path.to_path_buf(),
            message,
        };
        let mut file = crate::fsio::open_regular(path).map_err(io)?;
        let file_len = file.metadata().map_err(io)?.len();
        let mut len = [0u8; 8];
        file.read_exact(&mut len)
            .map_err(|_| corrupt("shorter than the 8-byte header length".into()))?;
        let n = u64::from_le_bytes(len);
        if n > MAX_HEADER || 8 + n > file_len {
            return Err(corrupt(format!(
                "header length {n} does not fit the file ({file_len} bytes)"
            )));
        }
        let mut header_bytes = vec![0u8; n as usize];
        file.read_exact(&mut header_bytes).map_err(io)?;
        let mut hasher = blake3::Hasher::new();
        hasher.update(&len);
        hasher.update(&header_bytes);
        let header_blake3 = hasher.finalize().to_hex().to_string();
        let header: serde_json::Map<String, serde_json::Value> =
            serde_json::from_slice(&header_bytes).map_err(|e| corrupt(format!("header is not JSON: {e}")))?;
        let mut metadata = BTreeMap::new();
        let mut tensors = BTreeMap::new();
        for (name, v) in header {
            if name == "__metadata__" {
                metadata = serde_json::from_value(v).map_err(|e| corrupt(format!("metadata: {e}")))?;
                continue;
            }
            let dtype = v["dtype"]
                .as_str()
                .and_then(Dtype::parse)
                .ok_or_else(|| corrupt(format!("tensor {name}: bad dtype")))?;
            let shape: Vec<usize> = serde_json::from_value(v["shape"].clone())
                .map_err(|e| corrupt(format!("tensor {name}: shape: {e}")))?;
            let offs: [u64; 2] = serde_json::from_value(v["data_offsets"].clone())
                .map_err(|e| corrupt(format!("tensor {name}: data_offsets: {e}")))?;
            // Checked: a shape of [2^32, 2^32, 3] wrapped to 0 bytes and passed as empty.
            let expected = shape
                .iter()
                .try_fold(dtype.size() as u64, |acc, &d| acc.checked_mul(d as u64))
                .ok_or_else(|| corrupt(format!("tensor {name}: shape {shape:?} overflows")))?;
            let fits = (8 + n).checked_add(offs[1]).is_some_and(|end| end <= file_len);
            if offs[1] < offs[0] || offs[1] - offs[0] != expected || !fits {
                return Err(corrupt(format!(
                    "tensor {name}: offsets {offs:?} disagree with its shape or the file size"
                )));
            }
            tensors.insert(
                name,
                TensorInfo {
                    dtype,
                    shape,
                    begin: offs[0],
                    end: offs[1],
                },
            );
        }
        // Rows run along the first axis, and every tensor of a shard but the per-view ones has
        // one row per ray.
        let mut rows: Option<(&str, usize)> = None;
        for (name, t) in &tensors {
            let Some(&r) = t.shape.first() else {
                return Err(corrupt(format!("tensor {name} has no dimensions")));
            };
            if name.starts_with(VIEW_PREFIX) {
                continue;
            }
            match rows {
                Some((first, n)) if n != r => {
                    return Err(corrupt(format!(
                        "tensor {name} has {r} rows but {first} has {n}: every tensor has one row per ray"
                    )))
                }
                _ => rows = Some((name, r)),
            }
        }
        let format = metadata.get("format").map(String::as_str);
        match format {
            Some(FORMAT_VERSION | FORMAT_V2 | FORMAT_V1) => {}
            other => {
                return Err(corrupt(format!(
                    "format is {other:?}, this reader understands {FORMAT_VERSION}, {FORMAT_V2} and {FORMAT_V1}"
                )))
            }
        }
        if format != Some(FORMAT_VERSION) {
            if let Some(name) = tensors.keys().find(|n| n.starts_with(VIEW_PREFIX)) {
                return Err(corrupt(format!("tensor {name}: per-view tensors are format 3's")));
            }
        }
        let has_cameras = tensors.contains_key(VIEW_CAM2WORLD);
        let mut reader = ShardReader {
            path: path.to_path_buf(),
            file,
            data_start: 8 + n,
            header_blake3,
            metadata,
            tensors,
            cameras: None,
        };
        if has_cameras {
            reader.cameras = Some(ViewCameras::read(&mut reader)?);
        }
        Ok(reader)
    }

    /// The format version the shard's metadata records (`mesh2nerf-shard/N`).
    pub fn format(&self) -> &str {
        self.metadata.get("format").map_or("", String::as_str)
    }

    pub fn info(&self, name: &str) -> Result<&TensorInfo, ShardError> {
        self.tensors.get(name).ok_or_else(|| ShardError::Missing {
            path: self.path.clone(),
            name: name.into(),
        })
    }

    /// The rays of the shard: the rows every per-ray tensor has (0 for a shard without tensors).
    pub fn n_rows(&self) -> usize {
        self.tensors
            .iter()
            .find(|(name, _)| !name.starts_with(VIEW_PREFIX))
            .map_or(0, |(_, t)| t.shape[0])
    }

    /// Checks that the ray tensors a trainer reads are there with the dtypes and columns the
    /// format gives them: `hit_t` F32 [R, `max_hits`], `hit_rgb` F16 or F32 [R, 3], and in
    /// format 3 the per-view cameras (checked against the rows when the shard was opened), in
    /// formats 1 and 2 `origins`, `dirs` F32 [R, 3] and `pixel` U32 [R, 3].
    pub fn check_ray_layout(&self, max_hits: usize) -> Result<(), ShardError> {
        let per_ray: &[(&str, &[Dtype], usize)] = &[
            ("origins", &[Dtype::F32], 3),
            ("dirs", &[Dtype::F32], 3),
            ("pixel", &[Dtype::U32], 3),
        ];
        let mut want: Vec<(&str, &[Dtype], usize)> = vec![
            ("hit_t", &[Dtype::F32], max_hits),
            ("hit_rgb", &[Dtype::F16, Dtype::F32], 3),
        ];
        if self.format() == FORMAT_VERSION {
            if self.cameras.is_none() {
                return Err(ShardError::Missing {
                    path: self.path.clone(),
                    name: VIEW_CAM2WORLD.into(),
                });
            }
        } else {
            want.extend_from_slice(per_ray);
        }
        for (name, dtypes, cols) in want {
            let info = self.info(name)?;
            if !dtypes.contains(&info.dtype) || info.shape.len() != 2 || info.shape[1] != cols {
                return Err(ShardError::Corrupt {
                    path: self.path.clone(),
                    message: format!(
                        "tensor {name} is {} {:?}; the format has {} [rays, {cols}]",
                        info.dtype.name(),
                        info.shape,
                        dtypes.iter().map(|d| d.name()).collect::<Vec<_>>().join(" or ")
                    ),
                });
            }
        }
        Ok(())
    }

    /// Raw bytes of rows `[row, row + n_rows)` of a tensor (rows along the first axis).
    pub fn read_rows_raw(&mut self, name: &str, row: usize, n_rows: usize) -> Result<Vec<u8>, ShardError> {
        let info = self.info(name)?.clone();
        let rows = info.shape.first().copied().unwrap_or(1);
        if row.checked_add(n_rows).is_none_or(|end| end > rows) {
            return Err(ShardError::Corrupt {
                path: self.path.clone(),
                message: format!("{name}: rows {row}..{} of {rows}", row + n_rows),
            });
        }
        let row_bytes = (info.end - info.begin) / rows.max(1) as u64;
        let start = self.data_start + info.begin + row as u64 * row_bytes;
        let mut buf = vec![0u8; (n_rows as u64 * row_bytes) as usize];
        let io = |source| ShardError::Io {
            path: self.path.clone(),
            source,
        };
        self.file.seek(SeekFrom::Start(start)).map_err(io)?;
        self.file.read_exact(&mut buf).map_err(io)?;
        Ok(buf)
    }

    pub fn read_raw(&mut self, name: &str) -> Result<Vec<u8>, ShardError> {
        let rows = self.info(name)?.shape.first().copied().unwrap_or(1);
        self.read_rows_raw(name, 0, rows)
    }

    /// A tensor as f32 values (F32 and F16 tensors).
    pub fn read_f32(&mut self, name: &str) -> Result<Vec<f32>, ShardError> {
        let dtype = self.info(name)?.dtype;
        let raw = self.read_raw(name)?;
        Ok(match dtype {
            Dtype::F32 => raw
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            Dtype::F16 => raw
                .chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            _ => {
                return Err(ShardError::Corrupt {
                    path: self.path.clone(),
                    message: format!("{name} is not a float tensor"),
                })
            }
        })
    }

    pub fn read_u32(&mut self, name: &str) -> Result<Vec<u32>, ShardError> {
        let raw = self.read_raw(name)?;
        Ok(raw
            .chunks_exact(4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect())
    }

    /// The data section's checksum as the metadata records it (BLAKE3; sha256 in format 1).
    pub fn recorded_checksum(&self) -> &str {
        let key = if self.is_v1() { "data_sha256" } else { CHECKSUM_KEY };
        self.metadata.get(key).map_or("", String::as_str)
    }

    fn is_v1(&self) -> bool {
        self.metadata.get("format").is_some_and(|f| f == FORMAT_V1)
    }

    /// Compares the header's hash and the recorded data checksum with a scene record's
    /// (`header_blake3` `None` for records older than it): a changed header, or a file that
    /// records another checksum than the record, is refused before any data is read.
    pub fn check_hashes(&self, header_blake3: Option<&str>, data_blake3: &str) -> Result<(), ShardError> {
        let corrupt = |message: String| ShardError::Corrupt {
            path: self.path.clone(),
            message,
        };
        if let Some(h) = header_blake3 {
            if self.header_blake3 != h {
                return Err(corrupt(format!(
                    "its header hashes to {}, but its scene record has {h} (the header was changed)",
                    self.header_blake3
                )));
            }
        }
        let recorded = self.recorded_checksum();
        if recorded != data_blake3 {
            return Err(corrupt(format!(
                "its header records data checksum {recorded}, its scene record {data_blake3}"
            )));
        }
        Ok(())
    }

    /// Recomputes the data section's checksum and compares it with the metadata's.
    pub fn verify(&mut self) -> Result<(), ShardError> {
        let expected = self.recorded_checksum().to_string();
        let io = |source| ShardError::Io {
            path: self.path.clone(),
            source,
        };
        self.file.seek(SeekFrom::Start(self.data_start)).map_err(io)?;
        let (mut sha, mut b3) = (Sha256::new(), blake3::Hasher::new());
        let v1 = self.is_v1();
        let mut buf = vec![0u8; 1 << 20];
        loop {
            let n = self.file.read(&mut buf).map_err(io)?;
            if n == 0 {
                break;
            }
            if v1 {
                sha.update(&buf[..n]);
            } else {
                b3.update(&buf[..n]);
            }
        }
        let got = if v1 {
            crate::fsio::hex(&sha.finalize())
        } else {
            b3.finalize().to_hex().to_string()
        };
        if got != expected {
            return Err(ShardError::Corrupt {
                path: self.path.clone(),
                message: format!("data checksum {got} does not match the recorded {expected}"),
            });
        }
        Ok(())
    }
}

/// Rays of a shard, struct of arrays: what a trainer reads.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RayBatch {
    pub origins: Vec<[f32; 3]>,
    pub dirs: Vec<[f32; 3]>,
    /// [R × K] hit distances, +inf padded.
    pub hit_t: Vec<f32>,
    pub hit_rgb: Vec<[f32; 3]>,
    /// (view, x, y) of each ray.
    pub pixel: Vec<[u32; 3]>,
}

impl RayBatch {
    pub fn len(&self) -> usize {
        self.origins.len()
    }

    pub fn is_empty(&self) -> bool {
        self.origins.is_empty()
    }
}

impl ShardReader {
    /// Rows `[start, start + n)` of the ray tensors, decoded (little-endian; F16 colours widened)
    /// and appended to `out`; `k` is the hits kept per ray (checked by [`check_ray_layout`]).
    ///
    /// [`check_ray_layout`]: ShardReader::check_ray_layout
    pub fn read_rays(&mut self, start: usize, n: usize, k: usize, out: &mut RayBatch) -> Result<(), ShardError> {
        let f32s = |b: Vec<u8>| {
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect::<Vec<f32>>()
        };
        let hit_t = f32s(self.read_rows_raw("hit_t", start, n)?);
        let rgb_raw = self.read_rows_raw("hit_rgb", start, n)?;
        let rgb: Vec<f32> = match self.info("hit_rgb")?.dtype {
            Dtype::F16 => rgb_raw
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            _ => f32s(rgb_raw),
        };
        out.hit_rgb.extend(rgb.chunks_exact(3).map(|c| [c[0], c[1], c[2]]));
        out.hit_t.extend_from_slice(&hit_t[..n * k]);
        self.read_geometry(start, n, out)
    }

    /// The pixel, origin and direction of rows `[start, start + n)`, appended to `out`:
    /// recomputed from the cameras in format 3, read from the per-ray tensors before it.
    pub fn read_geometry(&mut self, start: usize, n: usize, out: &mut RayBatch) -> Result<(), ShardError> {
        if let Some(cams) = &self.cameras {
            if start.checked_add(n).is_none_or(|end| end > self.n_rows()) {
                return Err(ShardError::Corrupt {
                    path: self.path.clone(),
                    message: format!("rays {start}..{} of {}", start.saturating_add(n), self.n_rows()),
                });
            }
            for i in start..start + n {
                let (pixel, ray) = cams.ray(i);
                out.pixel.push(pixel);
                out.origins.push(ray.origin.to_array());
                out.dirs.push(ray.dir.to_array());
            }
            return Ok(());
        }
        let triples = |b: Vec<u8>| -> Vec<[u32; 3]> {
            let word = |c: &[u8]| u32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            b.chunks_exact(12)
                .map(|c| [word(&c[..4]), word(&c[4..8]), word(&c[8..])])
                .collect()
        };
        let floats = |t: Vec<[u32; 3]>| t.into_iter().map(|c| c.map(f32::from_bits));
        let origins = triples(self.read_rows_raw("origins", start, n)?);
        let dirs = triples(self.read_rows_raw("dirs", start, n)?);
        out.pixel.extend(triples(self.read_rows_raw("pixel", start, n)?));
        out.origins.extend(floats(origins));
        out.dirs.extend(floats(dirs));
        Ok(())
    }
}

/// Checks the shard at `path` against `expected`, the data checksum its scene record holds:
/// its header must record the same checksum, and its data must hash to it. What `inspect` and
/// training do before they trust a shard's rows (rows are read in chunks, which no checksum
/// covers on its own).
pub fn verify_file(path: &Path, expected: &Expected) -> Result<(), ShardError> {
    let mut reader = ShardReader::open(path)?;
    reader.check_hashes(expected.header_blake3, expected.data_blake3)?;
    if reader.n_rows() as u64 != expected.rays {
        return Err(ShardError::Corrupt {
            path: path.to_path_buf(),
            message: format!("it holds {} rays, its scene record {}", reader.n_rows(), expected.rays),
        });
    }
    reader.check_ray_layout(expected.max_hits)?;
    reader.verify()
}

#[cfg(test)]
#[path = "shard_tests.rs"]
mod tests;
