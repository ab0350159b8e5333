//! The one definition of the Mesh2NeRF supervision field (REFERENCE §1, §3): the sample schedule
//! along a ray and the ground-truth alpha of each sample. The baker and every trainer call these
//! functions, so baked `sample_alpha` and freshly drawn samples always agree.
//!
//! A sample at distance t is opaque (α = 1) when |t − t_hit| < h, with h half the shell
//! `thickness` (the whole shell is `thickness` wide: with the paper's 0.005 and its 800 uniform
//! inference samples over the cube, every ray gets a sample inside it).

use serde::{Deserialize, Serialize};

use crate::rng::Stream;

/// Which surfaces along a ray are opaque shells.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlphaMode {
    /// Only the first hit (the practical reading of the paper: later surfaces are occluded).
    #[default]
    FirstHit,
    /// Every recorded hit along the ray.
    AllHits,
}

/// The per-ray sample schedule.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Schedule {
    /// Stratified samples between the ray's entry to and exit from the bounding cube.
    pub n_strat: u32,
    /// Samples uniform in the shell around the first hit (hit rays) or along the ray (misses).
    pub n_shell: u32,
    /// Full shell width 2h.
    pub thickness: f32,
    pub alpha: AlphaMode,
}

impl Schedule {
    pub fn n_samples(&self) -> usize {
        (self.n_strat + self.n_shell) as usize
    }

    pub fn half_thickness(&self) -> f32 {
        0.5 * self.thickness
    }
}

/// Draws the samples of one ray into `out` (cleared first), ascending.
/// Random draw n of the ray's stream: stratified sample i uses n = i, shell sample j uses
/// n = n_strat + j. A ray that misses the cube (`t_near >= t_far`) gets all samples at t_near.
pub fn draw_samples(s: &Schedule, stream: &Stream, t_near: f32, t_far: f32, t_hit: Option<f32>, out: &mut Vec<f32>) {
    out.clear();
    let span = (t_far - t_near).max(0.0);
    let n = s.n_strat as f32;
    for i in 0..s.n_strat {
        out.push(t_near + (i as f32 + stream.uniform(i as u64)) / n * span);
    }
    let h = s.half_thickness();
    for j in 0..s.n_shell {
        let u = stream.uniform((s.n_strat + j) as u64);
        out.push(match t_hit {
            Some(t) => t + (2.0 * u - 1.0) * h,
            None => t_near + u * span,
        });
    }
    out.sort_unstable_by(f32::total_cmp);
}

/// Ground-truth alpha of a sample at distance t, given the ray's ascending hit distances
/// (`inf`-padded). Empty or all-`inf` hits: a miss, α = 0.
#[inline]
pub fn alpha(t: f32, hits: &[f32], h: f32, mode: AlphaMode) -> bool {
    match mode {
        AlphaMode::FirstHit => hits.first().is_some_and(|&th| (t - th).abs() < h),
        AlphaMode::AllHits => hits.iter().any(|&th| (t - th).abs() < h),
    }
}

/// Packs booleans little-endian within each byte (bit i of byte i/8), as
/// `numpy.unpackbits(.., bitorder="little")` reads them.
pub fn pack_bits(bits: impl Iterator<Item = bool>, out: &mut Vec<u8>, n: usize) {
    let start = out.len();
    out.resize(start + n.div_ceil(8), 0);
    for (i, b) in bits.enumerate() {
        if b {
            out[start + i / 8] |= 1 << (i % 8);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schedule() -> Schedule {
        Schedule {
            n_strat: 32,
            n_shell: 32,
            thickness: 0.01,
            alpha: AlphaMode::FirstHit,
        }
    }

    #[test]
    fn strata_shell_and_order() {
        let s = schedule();
        let st = Stream::new(1, 2, 3, 4);
        let mut t = Vec::new();
        draw_samples(&s, &st, 1.0, 3.0, Some(2.0), &mut t);
        assert_eq!(t.len(), 64);
        assert!(t.windows(2).all(|w| w[0] <= w[1]));
        let in_shell = t.iter().filter(|&&x| (x - 2.0).abs() < 0.005).count();
        // All 32 shell samples plus whatever strata fall in the shell (at most one or two).
        assert!((32..=34).contains(&in_shell), "{in_shell}");
        // Each stratum holds exactly one stratified sample.
        let mut strat = Vec::new();
        draw_samples(&Schedule { n_shell: 0, ..s }, &st, 1.0, 3.0, Some(2.0), &mut strat);
        for (i, x) in strat.iter().enumerate() {
            let lo = 1.0 + 2.0 * i as f32 / 32.0;
            assert!(*x >= lo && *x < lo + 2.0 / 32.0 + 1e-6);
        }
    }

    #[test]
    fn misses_sample_along_the_ray_and_are_transparent() {
        let s = schedule();
        let mut t = Vec::new();
        draw_samples(&s, &Stream::new(5, 0, 0, 0), 0.5, 2.5, None, &mut t);
        assert!(t.iter().all(|&x| (0.5..=2.5).contains(&x)));
        assert!(t
            .iter()
            .all(|&x| !alpha(x, &[f32::INFINITY], 0.005, AlphaMode::FirstHit)));
    }

    #[test]
    fn alpha_is_the_open_shell() {
        let h = 0.0025;
        assert!(alpha(1.0, &[1.0], h, AlphaMode::FirstHit));
        assert!(alpha(1.0024, &[1.0], h, AlphaMode::FirstHit));
        assert!(!alpha(1.0026, &[1.0], h, AlphaMode::FirstHit));
        assert!(!alpha(2.0, &[1.0, 2.0], h, AlphaMode::FirstHit));
        assert!(alpha(2.0, &[1.0, 2.0], h, AlphaMode::AllHits));
    }

    #[test]
    fn bits_pack_little_endian() {
        let mut out = Vec::new();
        pack_bits(
            [true, false, false, true, false, false, false, false, true].into_iter(),
            &mut out,
            9,
        );
        assert_eq!(out, vec![0b0000_1001, 0b0000_0001]);
    }
}
