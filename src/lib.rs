//! mesh2nerf: direct mesh supervision for neural radiance fields (Mesh2NeRF, Chen et al. 2024).
//!
//! Stage one bakes meshes into per-view supervision shards. Modules follow the data flow
//! (DESIGN.md): `mesh → raycast → shade → supervision → shard → bake`.

pub mod bake;
pub mod camera;
pub mod datagen;
pub mod eval;
pub mod field;
pub mod fsio;
pub mod geom;
pub mod manifest;
pub mod mesh;
pub mod npy;
pub mod raycast;
pub mod render;
pub mod rng;
pub mod shade;
pub mod shard;
pub mod supervision;
pub mod train;
