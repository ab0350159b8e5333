//! Multiresolution hash encoding (Müller et al. 2022, tiny-cuda-nn `encodings/grid.h`), 3-D,
//! trilinear, with tiny-cuda-nn's option names and level layout:
//! - level l has scale s_l = base_resolution · per_level_scale^l − 1 and resolution
//!   ⌈s_l⌉ + 1 per axis; a level whose dense grid (resolution³, rounded up to a multiple of 8)
//!   fits in 2^log2_hashmap_size entries is stored densely, otherwise hashed into that many;
//! - a point x ∈ [0, 1]³ lands at x · s_l + 0.5, its 8 surrounding vertices are interpolated
//!   trilinearly; hashed levels index vertex v by (v_x · 1) ⊕ (v_y · 2654435761) ⊕
//!   (v_z · 805459861) mod table size, dense levels by x + y·r + z·r².
//!
//! The forward pass writes [N, n_levels · F] features; the backward pass scatters the output
//! gradient into the table, one level per task (levels own disjoint slices of the table, so
//! no atomics are needed and the sum order is fixed: gradients are deterministic).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// tiny-cuda-nn's `HashGrid` options.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HashGridConfig {
    pub n_levels: u32,
    pub n_features_per_level: u32,
    pub log2_hashmap_size: u32,
    pub base_resolution: u32,
    pub per_level_scale: f64,
}

impl HashGridConfig {
    /// Instant-NGP's NeRF setting with the finest level at `finest_resolution` over the cube:
    /// 16 levels × 2 features, 2^19 entries, base 16 (REFERENCE §6; 2048 gives scale ≈ 1.38).
    pub fn ngp(finest_resolution: f64) -> HashGridConfig {
        HashGridConfig::with_finest(16, 2, 19, 16, finest_resolution)
    }

    pub fn with_finest(
        n_levels: u32,
        n_features_per_level: u32,
        log2_hashmap_size: u32,
        base_resolution: u32,
        finest: f64,
    ) -> HashGridConfig {
        let per_level_scale = if n_levels > 1 {
            ((finest / base_resolution as f64).ln() / (n_levels - 1) as f64).exp()
        } else {
            1.0
        };
        HashGridConfig {
            n_levels,
            n_features_per_level,
            log2_hashmap_size,
            base_resolution,
            per_level_scale,
        }
    }
}

/// Where one level lives in the table.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Level {
    pub scale: f32,
    pub resolution: u32,
    /// Entries (each `n_features_per_level` floats).
    pub size: u32,
    /// First entry of the level in the table.
    pub offset: u32,
    pub hashed: bool,
}

/// The encoding's layout; the parameters live outside it (a burn tensor, or a plain slice).
#[derive(Clone, Debug)]
pub struct HashGrid {
    pub config: HashGridConfig,
    pub levels: Vec<Level>,
    /// Total entries over all levels.
    pub n_entries: u32,
}

const PRIMES: [u32; 3] = [1, 2_654_435_761, 805_459_861];

impl HashGrid {
    pub fn new(config: HashGridConfig) -> HashGrid {
        assert!(
            config.n_levels > 0 && config.n_features_per_level > 0,
            "a hash grid needs levels and features"
        );
        assert!(
            config.log2_hashmap_size <= 30,
            "log2_hashmap_size above 30 does not fit u32 offsets"
        );
        let max = 1u64 << config.log2_hashmap_size;
        let mut offset = 0u64;
        let mut levels = Vec::new();
        for l in 0..config.n_levels {
            // tiny-cuda-nn: scale = exp2(l · log2(per_level_scale)) · base_resolution − 1.
            let scale =
                ((l as f64 * config.per_level_scale.log2()).exp2() * config.base_resolution as f64 - 1.0) as f32;
            let resolution = (scale.ceil() as u32) + 1;
            let dense = (resolution as u64).pow(3).div_ceil(8) * 8;
            let size = dense.min(max);
            levels.push(Level {
                scale,
                resolution,
                size: size as u32,
                offset: offset as u32,
                hashed: dense > max,
            });
            offset += size;
        }
        assert!(offset < u32::MAX as u64, "table too large");
        HashGrid {
            config,
            levels,
            n_entries: offset as u32,
        }
    }

    pub fn n_params(&self) -> usize {
        self.n_entries as usize * self.config.n_features_per_level as usize
    }

    pub fn n_output_dims(&self) -> usize {
        (self.config.n_levels * self.config.n_features_per_level) as usize
    }

    /// Table entry of integer vertex `v` on `level`.
    #[inline(always)]
    pub fn index(level: &Level, v: [u32; 3]) -> u32 {
        let local = if level.hashed {
            // Hashed levels hold exactly 2^log2_hashmap_size entries: the modulo is a mask.
            (v[0].wrapping_mul(PRIMES[0]) ^ v[1].wrapping_mul(PRIMES[1]) ^ v[2].wrapping_mul(PRIMES[2]))
                & (level.size - 1)
        } else {
            let r = level.resolution;
            // Vertices on the far face (v = resolution) clamp, as the dense grid has no more.
            let c = v.map(|x| x.min(r - 1));
            // Clamped vertices index inside the r³ ≤ size dense entries.
            c[0] + c[1] * r + c[2] * r * r
        };
        level.offset + local
    }

    /// The 8 (entry, weight) pairs of point `x` ∈ [0, 1]³ on `level`.
    #[inline(always)]
    fn corners(level: &Level, x: [f32; 3]) -> [(u32, f32); 8] {
        let mut base = [0u32; 3];
        let mut frac = [0f32; 3];
        for d in 0..3 {
            let p = x[d].clamp(0.0, 1.0) * level.scale + 0.5;
            let f = p.floor();
            base[d] = f as u32;
            frac[d] = p - f;
        }
        let mut out = [(0u32, 0f32); 8];
        for (c, o) in out.iter_mut().enumerate() {
            let mut w = 1.0;
            let mut v = base;
            for d in 0..3 {
                if c & (1 << d) != 0 {
                    v[d] += 1;
                    w *= frac[d];
                } else {
                    w *= 1.0 - frac[d];
                }
            }
            *o = (Self::index(level, v), w);
        }
        out
    }

    /// Forward: `out[n, l·F + f]` = Σ_corners w · table[entry·F + f].
    /// # Shapes
    /// `points` [N, 3] in [0, 1]; `table` [n_entries, F]; `out` [N, n_levels·F].
    pub fn forward(&self, points: &[[f32; 3]], table: &[f32], out: &mut [f32]) {
        let f = self.config.n_features_per_level as usize;
        let dims = self.n_output_dims();
        assert_eq!(table.len(), self.n_params(), "table has the wrong size");
        assert_eq!(out.len(), points.len() * dims, "output has the wrong size");
        // Blocks of points, levels outer within a block, so one level's table is hot at a time.
        const BLOCK: usize = 2048;
        out.par_chunks_mut(dims * BLOCK)
            .zip(points.par_chunks(BLOCK))
            .for_each(|(out, pts)| {
                for (l, level) in self.levels.iter().enumerate() {
                    for (o, x) in out.chunks_exact_mut(dims).zip(pts) {
                        let acc = &mut o[l * f..(l + 1) * f];
                        acc.iter_mut().for_each(|a| *a = 0.0);
                        for (entry, w) in Self::corners(level, *x) {
                            let row = &table[entry as usize * f..entry as usize * f + f];
                            for k in 0..f {
                                acc[k] += w * row[k];
                            }
                        }
                    }
                }
            });
    }

    /// Backward: adds ∂L/∂table given ∂L/∂out into `grad_table` (the encoding is linear in
    /// the table, so this is the transpose of the forward). Parallel over levels.
    /// # Shapes
    /// `points` [N, 3]; `grad_out` [N, n_levels·F]; `grad_table` [n_entries, F].
    pub fn backward(&self, points: &[[f32; 3]], grad_out: &[f32], grad_table: &mut [f32]) {
        let f = self.config.n_features_per_level as usize;
        let dims = self.n_output_dims();
        assert_eq!(grad_table.len(), self.n_params(), "gradient table has the wrong size");
        assert_eq!(
            grad_out.len(),
            points.len() * dims,
            "output gradient has the wrong size"
        );
        // Split the gradient table into the levels' disjoint slices.
        let mut slices: Vec<(usize, &Level, &mut [f32])> = Vec::with_capacity(self.levels.len());
        let mut rest = grad_table;
        for (l, level) in self.levels.iter().enumerate() {
            let (head, tail) = rest.split_at_mut(level.size as usize * f);
            slices.push((l, level, head));
            rest = tail;
        }
        slices.into_par_iter().for_each(|(l, level, g)| {
            for (n, x) in points.iter().enumerate() {
                let go = &grad_out[n * dims + l * f..n * dims + l * f + f];
                for (entry, w) in Self::corners(level, *x) {
                    let local = (entry - level.offset) as usize * f;
                    for k in 0..f {
                        g[local + k] += w * go[k];
                    }
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Stream;

    #[test]
    fn level_sizes_and_offsets_follow_tiny_cuda_nn() {
        let g = HashGrid::new(HashGridConfig::ngp(2048.0));
        assert!(
            (g.config.per_level_scale - 1.3819).abs() < 1e-4,
            "{}",
            g.config.per_level_scale
        );
        // Level 0: scale 15, resolution 16, dense 16³ = 4096 entries.
        assert_eq!(
            (
                g.levels[0].scale,
                g.levels[0].resolution,
                g.levels[0].size,
                g.levels[0].hashed
            ),
            (15.0, 16, 4096, false)
        );
        // Level 1: scale 16·1.3819 − 1 = 21.11 → resolution 23, 23³ = 12167 → 12168 (multiple of 8).
        assert_eq!(
            (g.levels[1].resolution, g.levels[1].size, g.levels[1].offset),
            (23, 12168, 4096)
        );
        // From the first level with more than 2^19 dense entries on, every level holds 2^19.
        let first_hashed = g.levels.iter().position(|l| l.hashed).unwrap();
        assert!((g.levels[first_hashed].resolution as u64).pow(3) > 1 << 19);
        assert!((g.levels[first_hashed - 1].resolution as u64).pow(3) <= 1 << 19);
        assert!(g.levels[first_hashed..].iter().all(|l| l.size == 1 << 19));
        // Offsets are the running sum of sizes; the finest level reaches ≈ 2048.
        let mut off = 0;
        for l in &g.levels {
            assert_eq!(l.offset, off);
            off += l.size;
        }
        assert_eq!(g.n_entries, off);
        assert_eq!(g.levels[15].resolution, 2048);
        assert_eq!(g.n_output_dims(), 32);
    }

    fn table(g: &HashGrid, seed: u64) -> Vec<f32> {
        let s = Stream::new(seed, 0, 0, 0);
        (0..g.n_params()).map(|i| s.uniform(i as u64) * 2.0 - 1.0).collect()
    }

    fn points(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let s = Stream::new(seed, 1, 0, 0);
        (0..n)
            .map(|i| {
                [
                    s.uniform(3 * i as u64),
                    s.uniform(3 * i as u64 + 1),
                    s.uniform(3 * i as u64 + 2),
                ]
            })
            .collect()
    }

    #[test]
    fn forward_equals_trilinear_interpolation_by_hand() {
        // A small grid with dense and hashed levels: each output is recomputed from the
        // definition with explicit vertex loops.
        let g = HashGrid::new(HashGridConfig::with_finest(6, 2, 12, 4, 64.0));
        assert!(g.levels.iter().any(|l| l.hashed) && g.levels.iter().any(|l| !l.hashed));
        let t = table(&g, 3);
        let pts = points(300, 4);
        let mut out = vec![0.0; pts.len() * g.n_output_dims()];
        g.forward(&pts, &t, &mut out);
        for (n, x) in pts.iter().enumerate() {
            for (l, level) in g.levels.iter().enumerate() {
                let p: Vec<f64> = x.iter().map(|&c| c as f64 * level.scale as f64 + 0.5).collect();
                for k in 0..2 {
                    let mut want = 0.0f64;
                    for dz in 0..2u32 {
                        for dy in 0..2u32 {
                            for dx in 0..2u32 {
                                let v = [
                                    p[0].floor() as u32 + dx,
                                    p[1].floor() as u32 + dy,
                                    p[2].floor() as u32 + dz,
                                ];
                                let w: f64 = (0..3)
                                    .map(|d| {
                                        let fr = p[d] - p[d].floor();
                                        if [dx, dy, dz][d] == 1 {
                                            fr
                                        } else {
                                            1.0 - fr
                                        }
                                    })
                                    .product();
                                want += w * t[HashGrid::index(level, v) as usize * 2 + k] as f64;
                            }
                        }
                    }
                    let got = out[n * g.n_output_dims() + l * 2 + k] as f64;
                    assert!((got - want).abs() < 1e-5, "point {n} level {l}: {got} vs {want}");
                }
            }
        }
    }

    #[test]
    fn backward_is_the_exact_gradient() {
        // The encoding is linear in the table: finite differences of L = Σ g_out · out must
        // equal the scattered gradient for every probed entry (f64 differences of f32 sums).
        let g = HashGrid::new(HashGridConfig::with_finest(4, 2, 10, 4, 40.0));
        let t = table(&g, 5);
        let pts = points(200, 6);
        let dims = g.n_output_dims();
        let s = Stream::new(7, 0, 0, 0);
        let go: Vec<f32> = (0..pts.len() * dims).map(|i| s.uniform(i as u64) - 0.5).collect();
        let mut grad = vec![0.0; g.n_params()];
        g.backward(&pts, &go, &mut grad);
        let loss = |t: &[f32]| {
            let mut out = vec![0.0; pts.len() * dims];
            g.forward(&pts, t, &mut out);
            out.iter().zip(&go).map(|(a, b)| *a as f64 * *b as f64).sum::<f64>()
        };
        let eps = 1e-2f32;
        let mut checked = 0;
        for i in (0..g.n_params()).step_by(37) {
            let mut tp = t.clone();
            tp[i] += eps;
            let mut tm = t.clone();
            tm[i] -= eps;
            let fd = (loss(&tp) - loss(&tm)) / (2.0 * eps as f64);
            assert!(
                (fd - grad[i] as f64).abs() < 2e-4 * (1.0 + fd.abs()),
                "entry {i}: fd {fd} vs {}",
                grad[i]
            );
            checked += (grad[i] != 0.0) as usize;
        }
        assert!(checked > 20, "the probes must reach touched entries");
        // Deterministic: the same gradient on a second run.
        let mut again = vec![0.0; g.n_params()];
        g.backward(&pts, &go, &mut again);
        assert_eq!(grad, again);
    }
}
