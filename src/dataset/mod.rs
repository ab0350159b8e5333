//! The contract between the stages: what stage one writes for a scene and stage two reads.
//!
//! - [`record`]: `scene.json` (read in one place), a baked scene folder opened for reading, the
//!   view split;
//! - [`shard`]: the shard format (safetensors), its streamed writer, checked reader and typed
//!   ray rows;
//! - [`files`]: the per-view files a Blender depth renderer writes (colour PNG, depth EXR,
//!   camera files) and the SRN layout;
//! - [`surface`]: the surface samples (`surface.safetensors`), points on the mesh with their
//!   normals and albedo, for supervision away from the rays;
//! - [`index`]: one `index.json` over a folder that several workers baked into, with the
//!   report of what changed since the last one;
//! - [`store`]: where a scene's files go (a `Store` stages a scene, takes its files and commits
//!   them whole), with the local folder's atomic publish, per-scene locks and temporaries.

pub mod files;
pub mod index;
pub mod record;
#[cfg(feature = "s3")]
pub mod s3;
pub mod shard;
pub mod srn;
pub mod store;
pub mod surface;

use std::path::PathBuf;

pub use record::{
    Bytes, Counts, MeshStats, Scene, SceneRecord, ShardRecord, TimeParts, Timings, ViewImage, SCENE_FORMAT,
};

/// What can go wrong reading or writing a scene's files; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a scene record")]
    Record {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("{path}")]
    Camera {
        path: PathBuf,
        #[source]
        source: crate::camera::CameraError,
    },
    #[error(transparent)]
    CameraList(#[from] crate::camera::CameraError),
    #[error(transparent)]
    Shard(#[from] shard::ShardError),
    #[error(transparent)]
    File(#[from] files::FileError),
    #[error(transparent)]
    Store(#[from] store::StoreError),
}
