//! Stage one end to end, in one test binary: the baker run as a user runs it on temporary
//! folders, cross-checked against its oracles (Embree on the shared meshes, the committed Blender
//! fixtures, an independent Phong, scikit-image's metrics) and against hostile input.

#[path = "../common/mod.rs"]
mod common;

mod bake_cli;
mod blender_fixtures;
mod cluster;
mod fuzz_regressions;
mod gpu;
mod hostile;
mod metrics;
mod phong;
mod render_gt;
mod s3;
mod shared_meshes;
