//! mesh2nerf: direct mesh supervision for neural radiance fields (Mesh2NeRF, Chen et al. 2024).
//!
//! Modules follow the data flow (DESIGN.md). Stage one: `mesh → raycast → shade → supervision
//! → bake`, writing what [`dataset`] defines (the stage contract: `scene.json`, the shards, the
//! per-view files, the store they go to) from a [`manifest`]'s plan. Stage two, behind the
//! default `learn` feature: `field → render → train → eval`, reading the same contract.
//! `fsio` reads every input defensively; `error` prints error chains.

pub mod bake;
pub mod camera;
pub mod datagen;
pub mod dataset;
pub mod error;
pub mod eval;
#[cfg(feature = "learn")]
pub mod field;
pub mod fsio;
#[cfg(feature = "learn")]
pub mod generator;
pub mod geom;
pub mod gpu;
pub mod manifest;
pub mod mesh;
pub mod npy;
pub mod raycast;
pub mod render;
pub mod rng;
pub mod shade;
pub mod supervision;
#[cfg(feature = "learn")]
pub mod train;
