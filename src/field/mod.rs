//! Radiance fields. For now the multiresolution hash-grid encoding (Instant-NGP's), as a fused
//! CPU kernel with its own backward pass; the burn modules (MLPs, the NGP model) will wrap it.

pub mod hashgrid;
