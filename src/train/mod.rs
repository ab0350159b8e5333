//! Training: schedules, the Mesh2NeRF losses and streaming rays out of shards. The model side
//! (burn) comes with the radiance fields; these parts need no tensors and are the reference the
//! tensor versions are tested against.

pub mod config;
pub mod fit;
pub mod losses;
pub mod schedule;
pub mod stream;
