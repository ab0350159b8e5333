//! Stage two's second consumer of the shards: the SSDNeRF-style car generator (issue 24,
//! docs/generator.md). Triplane codes, one per training scene, decoded by one shared decoder
//! ([`crate::field::triplane_field`]), with a diffusion prior over the codes: the schedule,
//! v-prediction loss, DDIM and guidance step ([`diffusion`]), the denoising U-Net ([`unet`]) and
//! the moving average of its weights ([`ema`]).
//! Built in the order docs/generator.md gives.

pub mod diffusion;
pub mod ema;
pub mod unet;
