//! Radiance fields: the multiresolution hash-grid encoding (Instant-NGP's) as a fused CPU
//! kernel with its own backward pass (`hashgrid`), the same encoding as burn operations, fused
//! and plain (`encoding`), and the NGP model built on it (`ngp`).

pub mod encoding;
pub mod hashgrid;
pub mod ngp;
