//! `scene.json`, the record that stage one writes beside a scene's files and stage two reads:
//! what was baked from what (configuration, inputs and their hashes), the shards with their
//! checksums, every file with its size. It is read here and only here ([`SceneRecord::read`]),
//! and [`Scene`] opens a baked scene folder for its consumers: the record, the camera list, the
//! view split, the colour images and depth maps of its views.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::shard;
use super::surface::{SurfaceRecord, SurfaceSamples};
use super::DatasetError;
use crate::camera::{CameraList, Intrinsics};
use crate::geom::Pose;
use crate::manifest::SceneConfig;
use crate::mesh::NormalisationTransform;

/// The record's format; a folder whose `scene.json` has it is a baked scene of ours.
pub const SCENE_FORMAT: &str = "mesh2nerf-scene/1";

/// What `scene.json` holds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SceneRecord {
    pub format: String,
    pub scene: String,
    /// The mesh by its input key: relative to the lock's folder (the manifest's parent folder
    /// without a lock) or `$DATA_ROOT/...` (records baked before 2026-12-22 name an absolute
    /// path; they rebake once).
    pub mesh: String,
    pub config: SceneConfig,
    pub config_sha256: String,
    /// [`super::index::generation_of`] the configuration hash and the inputs: an object store
    /// keeps the scene's files under this prefix (empty in records written before it was kept).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub generation: String,
    /// In an object store, the prefix under the scene that holds its files:
    /// `<generation>.<host>-<job>-<pid>-<time>`, one per upload, so that no upload ever writes
    /// where a committed record points (empty in a folder).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub objects: String,
    /// Every input file and its sha256, by the same keys.
    pub inputs: BTreeMap<String, String>,
    pub normalisation: NormalisationTransform,
    pub mesh_stats: MeshStats,
    pub counts: Counts,
    pub bytes: Bytes,
    pub shards: Vec<ShardRecord>,
    /// Each view's world-from-camera matrix (rows, OpenCV axes), as the format-3 shards'
    /// `view_cam2world` holds it, so that a reader can place every view without opening a shard
    /// (the intrinsics are `config.intrinsics`). Empty in records written before format 3.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cam2world: Vec<[[f64; 4]; 4]>,
    /// The surface samples' file (absent in scenes baked before they were, or with
    /// `samples.surface` 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub surface: Option<SurfaceRecord>,
    /// Every file of the scene folder but scene.json, with its size in bytes (the incremental
    /// shortcut checks them; absent in records written before it was kept).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub files: BTreeMap<String, u64>,
    pub timings: Timings,
    pub tool: String,
    /// The baker's output version (`bake::BAKE_VERSION`) that wrote the scene; 0 in records
    /// written before it was kept. The index's change report tells a rebake for new code from
    /// one for a new configuration by it.
    #[serde(default)]
    pub bake_version: u32,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct MeshStats {
    pub triangles: usize,
    pub vertices: usize,
    pub materials: usize,
    pub textures: usize,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Counts {
    pub views: usize,
    pub rays: u64,
    pub hit_rays: u64,
    pub samples_per_ray: usize,
    pub max_hits: u32,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Bytes {
    pub shards: u64,
    pub per_ray: f64,
    pub scene_total: u64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ShardRecord {
    pub file: String,
    pub first_view: usize,
    pub n_views: usize,
    pub rays: u64,
    pub bytes: u64,
    /// BLAKE3 hash of the shard's data section, as its header records it (`ShardReader::verify`).
    /// A scene baked in shard format 1 records the sha256 under `data_sha256`; it is read into
    /// this field, and compared with its shards' own format-1 headers.
    #[serde(alias = "data_sha256")]
    pub data_blake3: String,
    /// BLAKE3 of the shard's header (length prefix included), which its data checksum cannot
    /// cover; absent in records written before it was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub header_blake3: Option<String>,
}

impl ShardRecord {
    /// What [`shard::verify_file`] checks the shard against, for a scene of `max_hits` hits.
    pub fn expected(&self, max_hits: u32) -> shard::Expected<'_> {
        shard::Expected {
            data_blake3: &self.data_blake3,
            header_blake3: self.header_blake3.as_deref(),
            rays: self.rays,
            max_hits: max_hits as usize,
        }
    }
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Timings {
    pub load_s: f64,
    pub bvh_s: f64,
    pub trace_s: f64,
    pub write_s: f64,
    /// Drawing and writing the surface samples (absent in older records).
    #[serde(default)]
    pub surface_s: f64,
    pub total_s: f64,
    pub rays_per_s: f64,
    /// Where `trace_s` and `write_s` went (absent in older records): see [`TimeParts`].
    #[serde(default)]
    pub parts: TimeParts,
}

/// The parts of a bake's tracing and writing. The tracing parts are CPU seconds summed over
/// the worker threads (they overlap in wall time); the writing parts are wall seconds.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct TimeParts {
    /// Finding every pixel's first K hits with the camera kernel (0 with the BVH kernel,
    /// whose hits are found pixel by pixel among the shading).
    pub hits_cpu_s: f64,
    /// Shading the first hits, drawing the samples and their alphas (and, with the BVH kernel,
    /// finding the hits).
    pub shade_samples_cpu_s: f64,
    /// The per-view files: encoding the PNGs and EXRs and writing them with the camera files.
    pub view_files_s: f64,
    /// The shards: their bytes made from the tiles, hashed (BLAKE3) and written.
    pub shards_s: f64,
}

impl SceneRecord {
    /// What identifies the object a scene shows, whatever its cameras: the sha256 of its input
    /// files (sorted, so paths do not matter), its normalisation and its bound, hashed. Two
    /// scenes baked from one mesh with different rigs have the same key, so a model trained on
    /// one can be evaluated on the other's views.
    pub fn object_key(&self) -> String {
        use sha2::Digest;
        let mut inputs: Vec<&String> = self.inputs.values().collect();
        inputs.sort();
        let key = serde_json::json!({
            "inputs": inputs,
            "normalisation": self.normalisation,
            "bound": self.config.bound,
            "normalise": self.config.normalisation,
        });
        crate::fsio::hex(&sha2::Sha256::digest(key.to_string().as_bytes()))
    }

    /// The record of the scene folder `dir`.
    pub fn read(dir: &Path) -> Result<SceneRecord, DatasetError> {
        let path = dir.join("scene.json");
        let bytes =
            crate::fsio::read_regular(&path, crate::fsio::MAX_JSON_BYTES).map_err(|source| DatasetError::Io {
                path: path.clone(),
                source,
            })?;
        serde_json::from_slice(&bytes).map_err(|source| DatasetError::Record { path, source })
    }

    /// Only the `format` of the record in `dir`, read leniently (any version of our record has
    /// it): `None` when there is no record or it is not JSON with a string `format`.
    pub fn format_of(dir: &Path) -> Option<String> {
        #[derive(Deserialize)]
        struct Format {
            format: String,
        }
        let bytes = crate::fsio::read_regular(&dir.join("scene.json"), crate::fsio::MAX_JSON_BYTES).ok()?;
        serde_json::from_slice::<Format>(&bytes).ok().map(|f| f.format)
    }

    /// The path of `file`, a file a scene record names, inside the scene folder `dir`: a relative
    /// path without `..` that, symbolic links resolved, stays inside `dir`. A record that names
    /// `/etc/passwd` or `../x` as a shard is refused, not followed.
    pub fn file_in(dir: &Path, file: &str) -> Result<PathBuf, DatasetError> {
        let rel = Path::new(file);
        let plain = !file.is_empty()
            && rel
                .components()
                .all(|c| matches!(c, std::path::Component::Normal(_) | std::path::Component::CurDir));
        let record = dir.join("scene.json");
        if !plain {
            return Err(DatasetError::Invalid {
                path: record,
                message: format!("the scene record names {file:?}, which is not a path inside the scene folder"),
            });
        }
        let path = dir.join(rel);
        if let (Ok(target), Ok(root)) = (path.canonicalize(), dir.canonicalize()) {
            if !target.starts_with(&root) {
                return Err(DatasetError::Invalid {
                    path: record,
                    message: format!("{file} leads to {}, outside the scene folder", target.display()),
                });
            }
        }
        Ok(path)
    }
}

/// (train, test) views of `n_views`: every `test_every`-th view from `test_every / 2` is held out;
/// of the rest, `train_views` evenly spread ones (all when `None`). The one definition of the
/// split that training, evaluation and reports share.
pub fn split_views(n_views: usize, test_every: usize, train_views: Option<usize>) -> (Vec<usize>, Vec<usize>) {
    let test: Vec<usize> = (0..n_views)
        .filter(|v| v % test_every == test_every / 2 % test_every)
        .collect();
    let rest: Vec<usize> = (0..n_views).filter(|v| !test.contains(v)).collect();
    let train = match train_views {
        Some(k) if k < rest.len() => (0..k).map(|i| rest[i * rest.len() / k.max(1)]).collect(),
        _ => rest,
    };
    (train, test)
}

/// A view's colour image as stage one wrote it: linear RGB in [0, 1], row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewImage {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<f32>,
}

/// A baked scene folder opened for reading: its record and its camera list, checked against
/// each other.
pub struct Scene {
    pub dir: PathBuf,
    pub record: SceneRecord,
    pub cameras: CameraList,
    /// The views' poses (checked when the folder was opened).
    pub poses: Vec<Pose>,
    pub background: [f32; 3],
    pub bound: f32,
}

impl Scene {
    pub fn open(dir: &Path) -> Result<Scene, DatasetError> {
        let record = SceneRecord::read(dir)?;
        let cam_path = dir.join("cameras.json");
        let cameras = CameraList::load(&cam_path)?;
        let poses = cameras.poses().map_err(|source| DatasetError::Camera {
            path: cam_path.clone(),
            source,
        })?;
        if cameras.cam2world_opencv.len() != record.counts.views {
            return Err(DatasetError::Invalid {
                path: cam_path,
                message: format!(
                    "{} cameras but scene.json records {} views",
                    cameras.cam2world_opencv.len(),
                    record.counts.views
                ),
            });
        }
        let background = record.config.background;
        let bound = record.config.bound;
        Ok(Scene {
            dir: dir.to_path_buf(),
            record,
            cameras,
            poses,
            background,
            bound,
        })
    }

    pub fn n_views(&self) -> usize {
        self.record.counts.views
    }

    pub fn intrinsics(&self) -> Intrinsics {
        self.cameras.intrinsics()
    }

    /// The path of the scene's shard `s` (refused when the record names one outside the folder).
    pub fn shard_path(&self, s: &ShardRecord) -> Result<PathBuf, DatasetError> {
        SceneRecord::file_in(&self.dir, &s.file)
    }

    /// Checks every shard against what the record says of it (header hash, data checksum, rows,
    /// the ray tensors' layout), once before a consumer trusts its rows: they are read chunk by
    /// chunk, and a flipped bit inside a chunk would otherwise go unnoticed.
    /// The surface samples are checked too, by reading them: they are returned, so that a
    /// consumer does not read them twice.
    pub fn verify_shards(&self) -> Result<Option<SurfaceSamples>, DatasetError> {
        for s in &self.record.shards {
            shard::verify_file(&self.shard_path(s)?, &s.expected(self.record.counts.max_hits))?;
        }
        self.surface_samples()
    }

    /// The scene's surface samples, checked against the record; `None` where it has none.
    pub fn surface_samples(&self) -> Result<Option<SurfaceSamples>, DatasetError> {
        match &self.record.surface {
            Some(r) => Ok(Some(SurfaceSamples::read(
                &SceneRecord::file_in(&self.dir, &r.file)?,
                r,
            )?)),
            None => Ok(None),
        }
    }

    /// (train, test) views ([`split_views`]).
    pub fn split(&self, test_every: usize, train_views: Option<usize>) -> (Vec<usize>, Vec<usize>) {
        split_views(self.n_views(), test_every, train_views)
    }

    /// One flag per view, true for those in `views`.
    pub fn view_mask(&self, views: &[usize]) -> Vec<bool> {
        let mut m = vec![false; self.n_views()];
        for &v in views {
            m[v] = true;
        }
        m
    }

    /// The baked colour image of `view` (16-bit PNG, linear values in [0, 1]).
    pub fn image(&self, view: usize) -> Result<ViewImage, DatasetError> {
        Ok(super::files::read_color_png(
            &self.dir.join(format!("color_{view:03}.png")),
        )?)
    }

    /// The baked depth map of `view` (ray distance, +inf for background), where the scene has
    /// the depth-renderer layout.
    pub fn depth_path(&self, view: usize) -> PathBuf {
        self.dir.join(format!("depth_{view:03}.exr"))
    }
}
