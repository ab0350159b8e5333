//! Evaluation: image metrics (PSNR, SSIM as scikit-image computes them), a field's renders of a
//! baked scene's views against their images and depth maps ([`view`]), charts of measured data,
//! and reports over training runs ([`report`]).

pub mod chart;
pub mod metrics;
#[cfg(feature = "learn")]
pub mod report;
pub mod view;
