//! Stage two end to end, in one test binary: rays streamed out of a baked scene, and
//! `train-scene`, `eval` and `render` on a small scene (both supervisions, the divergence guard,
//! resuming, bad inputs), and mesh supervision from sparse rays on a new rig.

#[path = "../common/mod.rs"]
mod common;

mod autodecode;
#[cfg(feature = "gpu-train")]
mod gpu_train;
mod ray_stream;
mod sparse_rays;
mod train_cars;
mod train_scene;
