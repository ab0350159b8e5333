//! Evaluation: image metrics (PSNR, SSIM as scikit-image computes them) and charts of measured data.

pub mod chart;
pub mod metrics;
