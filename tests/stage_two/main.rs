//! Stage two end to end, in one test binary: rays streamed out of a baked scene, and
//! `train-scene`, `eval` and `render` on a small scene (both supervisions, the divergence guard,
//! resuming, bad inputs).

#[path = "../common/mod.rs"]
mod common;

mod ray_stream;
mod train_scene;
