//! Stage two's training: the configuration ([`config`]), the rays streamed out of a scene's
//! shards ([`stream`]), each step's samples and ground truth ([`samples`]), the Mesh2NeRF losses
//! with their plain reference ([`losses`]), the one-cycle schedule ([`schedule`]), the model sized
//! to the scene ([`sizing`]), the surface points that supervise the field between the rays
//! ([`surface`]), the learned occupancy grid ([`occupancy`]), checkpoints
//! ([`checkpoint`]) and the scene trainer that ties them together ([`fit`]).

pub mod checkpoint;
pub mod config;
pub mod fit;
pub mod losses;
pub mod occupancy;
pub mod samples;
pub mod schedule;
pub mod sizing;
pub mod stream;
pub mod surface;
