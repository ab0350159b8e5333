//! The whole triplane field of [`super::triplane_field`] as one CPU kernel: lookup and
//! decoder, forward and a hand-written backward, one point at a time, no intermediate tensor
//! in memory but the features' gradient. `bench-generator` measured the decoder in burn ops
//! at about 0.2 M samples/s for forward and backward on this CPU, which made rendering, not the
//! U-Net, the generator's cost; this kernel is what that measurement asked for.
//!
//! The decoder's parameters are one flat vector in [`DecoderLayout`]'s order. Outputs are
//! [N, 4]: σ, then the three colour channels.
//!
//! Backward, in two passes: over blocks of points (each block recomputes its forward, writes
//! the features' gradient and sums its own parameter gradient; the blocks' sums are added in
//! block order, so the result does not depend on the threads), then the triplane's scatter
//! ([`Triplane::backward`]).

use rayon::prelude::*;

use super::triplane::{Triplane, PLANE_AXES};
use super::SH_COEFFS;

/// The decoder's hidden width.
pub const HIDDEN: usize = 64;
/// The most features a point may have (3 planes × 16 channels).
pub const MAX_FEATURES: usize = 48;

/// Offsets of the decoder's parameters in its flat vector: W_base [F, 64] (row-major, input
/// by input), b_base [64], w_density [64], b_density [1], W_dir [16, 64], b_dir [64],
/// W_color [64, 3], b_color [3].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DecoderLayout {
    pub features: usize,
}

impl DecoderLayout {
    pub fn w_base(&self) -> usize {
        0
    }
    pub fn b_base(&self) -> usize {
        self.features * HIDDEN
    }
    pub fn w_density(&self) -> usize {
        self.b_base() + HIDDEN
    }
    pub fn b_density(&self) -> usize {
        self.w_density() + HIDDEN
    }
    pub fn w_dir(&self) -> usize {
        self.b_density() + 1
    }
    pub fn b_dir(&self) -> usize {
        self.w_dir() + SH_COEFFS * HIDDEN
    }
    pub fn w_color(&self) -> usize {
        self.b_dir() + HIDDEN
    }
    pub fn b_color(&self) -> usize {
        self.w_color() + HIDDEN * 3
    }
    /// The number of parameters (2,564 at 18 features).
    pub fn len(&self) -> usize {
        self.b_color() + 3
    }
    pub fn is_empty(&self) -> bool {
        false
    }
}

/// SSDNeRF's colour stretch: rgb · (1 + 2s) − s with s = 0.001.
pub const SIGMOID_SATURATION: f32 = 0.001;

/// e^x for the sigmoids, in straight-line arithmetic that vectorises (libm's `expf` is a call
/// per value, and the 64-wide sigmoids were most of the kernel's time): Cephes' `expf`, range
/// reduction by n = round(x·log₂e) with ln 2 in two parts, a degree-5 polynomial, then 2ⁿ
/// through the exponent bits; within 2 ulp of `f32::exp` on [−87, 88], to which x is clamped.
#[inline(always)]
fn exp_vec(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest by adding and removing 1.5·2²³ (no call, unlike `round`).
    const MAGIC: f32 = 12_582_912.0;
    let n = (x * std::f32::consts::LOG2_E + MAGIC) - MAGIC;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut y = 1.987_569_1e-4f32;
    y = y * r + 1.398_199_9e-3;
    y = y * r + 8.333_452e-3;
    y = y * r + 4.166_579_6e-2;
    y = y * r + 1.666_666_5e-1;
    y = y * r + 5.000_000_1e-1;
    y = y * r * r + r + 1.0;
    y * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp_vec(-x))
}

/// One point's forward values that the backward pass reuses.
struct Point {
    features: [f32; MAX_FEATURES],
    h: [f32; HIDDEN],
    /// sigmoid(h).
    sh: [f32; HIDDEN],
    g: [f32; HIDDEN],
    /// sigmoid(g).
    sg: [f32; HIDDEN],
    s: f32,
    o: [f32; 3],
}

/// The field's shapes: the planes and the decoder's layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FieldKernel {
    pub tri: Triplane,
}

impl FieldKernel {
    pub fn layout(&self) -> DecoderLayout {
        DecoderLayout {
            features: self.tri.n_features(),
        }
    }

    /// Features of point `x` of scene `scene`, in the lookup's order (c·3 + p).
    #[inline(always)]
    fn features(&self, x: &[f32; 3], scene: usize, planes: &[f32], out: &mut [f32; MAX_FEATURES]) {
        let (ch, rr) = (self.tri.channels, self.tri.resolution * self.tri.resolution);
        for (p, &(ia, ib)) in PLANE_AXES.iter().enumerate() {
            let plane = &planes[(scene * 3 + p) * ch * rr..(scene * 3 + p + 1) * ch * rr];
            let taps = self.tri.taps(x[ia], x[ib]);
            for c in 0..ch {
                let texels = &plane[c * rr..(c + 1) * rr];
                out[c * 3 + p] = taps.iter().map(|&(t, w)| w * texels[t]).sum();
            }
        }
    }

    #[inline(always)]
    fn point(&self, x: &[f32; 3], sh: &[f32], scene: usize, planes: &[f32], params: &[f32]) -> Point {
        let l = self.layout();
        let nf = l.features;
        let mut p = Point {
            features: [0.0; MAX_FEATURES],
            h: [0.0; HIDDEN],
            sh: [0.0; HIDDEN],
            g: [0.0; HIDDEN],
            sg: [0.0; HIDDEN],
            s: 0.0,
            o: [0.0; 3],
        };
        self.features(x, scene, planes, &mut p.features);
        p.h.copy_from_slice(&params[l.b_base()..l.b_base() + HIDDEN]);
        for i in 0..nf {
            let f = p.features[i];
            let w = &params[l.w_base() + i * HIDDEN..l.w_base() + (i + 1) * HIDDEN];
            for j in 0..HIDDEN {
                p.h[j] += f * w[j];
            }
        }
        // The sigmoids first, in a loop of their own that vectorises; the dot products after.
        for j in 0..HIDDEN {
            p.sh[j] = sigmoid(p.h[j]);
        }
        let wd = &params[l.w_density()..l.w_density() + HIDDEN];
        let mut s = params[l.b_density()];
        for j in 0..HIDDEN {
            s += p.h[j] * p.sh[j] * wd[j];
        }
        p.s = s;
        p.g.copy_from_slice(&params[l.b_dir()..l.b_dir() + HIDDEN]);
        for (i, &e) in sh.iter().enumerate() {
            let w = &params[l.w_dir() + i * HIDDEN..l.w_dir() + (i + 1) * HIDDEN];
            for j in 0..HIDDEN {
                p.g[j] += e * w[j];
            }
        }
        for j in 0..HIDDEN {
            p.g[j] += p.h[j];
        }
        for j in 0..HIDDEN {
            p.sg[j] = sigmoid(p.g[j]);
        }
        p.o.copy_from_slice(&params[l.b_color()..l.b_color() + 3]);
        let wc = &params[l.w_color()..l.w_color() + 3 * HIDDEN];
        for j in 0..HIDDEN {
            let c = p.g[j] * p.sg[j];
            for k in 0..3 {
                p.o[k] += c * wc[j * 3 + k];
            }
        }
        p
    }

    fn scenes_of(&self, n_points: usize, planes_len: usize) -> usize {
        assert_eq!(planes_len % self.tri.scene_len(), 0, "planes must be [S, 3, C, R, R]");
        let scenes = planes_len / self.tri.scene_len();
        assert!(
            scenes > 0 && n_points % scenes == 0,
            "{n_points} points do not split evenly over {scenes} scenes"
        );
        n_points / scenes
    }

    fn check(&self, points: &[[f32; 3]], sh: &[f32], params: &[f32]) {
        assert!(self.tri.n_features() <= MAX_FEATURES, "at most {MAX_FEATURES} features");
        assert_eq!(sh.len(), points.len() * SH_COEFFS, "sh must be [N, 16]");
        assert_eq!(
            params.len(),
            self.layout().len(),
            "decoder parameters have the wrong size"
        );
    }

    /// Forward: `out[n]` = (σ, r, g, b) at point n of scene n / M.
    /// # Shapes
    /// `points` [S·M, 3]; `sh` [S·M, 16]; `planes` [S, 3·C·R²]; `params` [layout.len()];
    /// `out` [S·M, 4].
    pub fn forward(&self, points: &[[f32; 3]], sh: &[f32], planes: &[f32], params: &[f32], out: &mut [f32]) {
        self.check(points, sh, params);
        let per_scene = self.scenes_of(points.len(), planes.len());
        assert_eq!(out.len(), points.len() * 4, "output has the wrong size");
        const BLOCK: usize = 512;
        out.par_chunks_mut(4 * BLOCK)
            .zip(points.par_chunks(BLOCK))
            .zip(sh.par_chunks(SH_COEFFS * BLOCK))
            .enumerate()
            .for_each(|(block, ((out, pts), sh))| {
                let b = Block {
                    first: block * BLOCK,
                    per_scene,
                    points: pts,
                    sh,
                    planes,
                    params,
                };
                forward_block(self, &b, out);
            });
    }

    /// Backward: (∂L/∂planes [S, 3·C·R²], ∂L/∂params) from ∂L/∂out [S·M, 4]. The density's
    /// gradient uses exp(s) clamped to [1e-6, 1e6], as SSDNeRF's `trunc_exp`.
    pub fn backward(
        &self,
        points: &[[f32; 3]],
        sh: &[f32],
        planes: &[f32],
        params: &[f32],
        grad_out: &[f32],
    ) -> (Vec<f32>, Vec<f32>) {
        self.check(points, sh, params);
        let per_scene = self.scenes_of(points.len(), planes.len());
        assert_eq!(grad_out.len(), points.len() * 4, "output gradient has the wrong size");
        let l = self.layout();
        let nf = l.features;
        const BLOCK: usize = 2048;
        let mut grad_features = vec![0.0f32; points.len() * nf];
        let partials: Vec<Vec<f32>> = grad_features
            .par_chunks_mut(nf * BLOCK)
            .zip(points.par_chunks(BLOCK))
            .zip(sh.par_chunks(SH_COEFFS * BLOCK))
            .zip(grad_out.par_chunks(4 * BLOCK))
            .enumerate()
            .map(|(block, (((gf, pts), sh), go))| {
                let b = Block {
                    first: block * BLOCK,
                    per_scene,
                    points: pts,
                    sh,
                    planes,
                    params,
                };
                backward_block(self, &b, go, gf)
            })
            .collect();
        // The blocks' sums in block order.
        let mut grad_params = vec![0.0f32; l.len()];
        for part in &partials {
            for (g, p) in grad_params.iter_mut().zip(part) {
                *g += p;
            }
        }
        let mut grad_planes = vec![0.0f32; planes.len()];
        self.tri.backward(points, &grad_features, &mut grad_planes);
        (grad_planes, grad_params)
    }
}

/// A block of points and what the kernel reads for them.
struct Block<'a> {
    /// The index of the block's first point.
    first: usize,
    per_scene: usize,
    points: &'a [[f32; 3]],
    sh: &'a [f32],
    planes: &'a [f32],
    params: &'a [f32],
}

/// The forward pass over one block: a function of its own so that it is also compiled for
/// AVX2 and picked at run time (the same operations in the same order: the same bits).
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn forward_block(k: &FieldKernel, b: &Block, out: &mut [f32]) {
    for (i, ((o, x), e)) in out
        .chunks_exact_mut(4)
        .zip(b.points)
        .zip(b.sh.chunks_exact(SH_COEFFS))
        .enumerate()
    {
        let p = k.point(x, e, (b.first + i) / b.per_scene, b.planes, b.params);
        o[0] = p.s.exp();
        for c in 0..3 {
            o[1 + c] = sigmoid(p.o[c]) * (1.0 + 2.0 * SIGMOID_SATURATION) - SIGMOID_SATURATION;
        }
    }
}

/// The backward pass over one block: writes the features' gradient into `gf` and returns the
/// block's sum of the parameters' gradient.
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn backward_block(k: &FieldKernel, b: &Block, go: &[f32], gf: &mut [f32]) -> Vec<f32> {
    let (l, params) = (k.layout(), b.params);
    let nf = l.features;
    let mut gp = vec![0.0f32; l.len()];
    let wd = &params[l.w_density()..l.w_density() + HIDDEN];
    let wc = &params[l.w_color()..l.w_color() + 3 * HIDDEN];
    for (i, (((gf, x), e), go)) in gf
        .chunks_exact_mut(nf)
        .zip(b.points)
        .zip(b.sh.chunks_exact(SH_COEFFS))
        .zip(go.chunks_exact(4))
        .enumerate()
    {
        let p = k.point(x, e, (b.first + i) / b.per_scene, b.planes, params);
        let ds = go[0] * p.s.exp().clamp(1e-6, 1e6);
        let mut d_o = [0.0f32; 3];
        for c in 0..3 {
            let sg = sigmoid(p.o[c]);
            d_o[c] = go[1 + c] * (1.0 + 2.0 * SIGMOID_SATURATION) * sg * (1.0 - sg);
        }
        let mut dh = [0.0f32; HIDDEN];
        let mut dg = [0.0f32; HIDDEN];
        for j in 0..HIDDEN {
            // Colour branch: c = silu(g), o = W_colorᵀ c.
            let (g, sg) = (p.g[j], p.sg[j]);
            let c = g * sg;
            let dc = d_o[0] * wc[j * 3] + d_o[1] * wc[j * 3 + 1] + d_o[2] * wc[j * 3 + 2];
            dg[j] = dc * sg * (1.0 + g * (1.0 - sg));
            for q in 0..3 {
                gp[l.w_color() + j * 3 + q] += c * d_o[q];
            }
            // Density branch: a = silu(h), s = w_densityᵀ a.
            let (h, sgh) = (p.h[j], p.sh[j]);
            gp[l.w_density() + j] += h * sgh * ds;
            dh[j] = ds * wd[j] * sgh * (1.0 + h * (1.0 - sgh)) + dg[j];
        }
        gp[l.b_density()] += ds;
        for q in 0..3 {
            gp[l.b_color() + q] += d_o[q];
        }
        for j in 0..HIDDEN {
            gp[l.b_dir() + j] += dg[j];
            gp[l.b_base() + j] += dh[j];
        }
        for (r, &v) in e.iter().enumerate() {
            let row = &mut gp[l.w_dir() + r * HIDDEN..l.w_dir() + (r + 1) * HIDDEN];
            for j in 0..HIDDEN {
                row[j] += v * dg[j];
            }
        }
        for r in 0..nf {
            let f = p.features[r];
            let w = &params[l.w_base() + r * HIDDEN..l.w_base() + (r + 1) * HIDDEN];
            let row = &mut gp[l.w_base() + r * HIDDEN..l.w_base() + (r + 1) * HIDDEN];
            let mut acc = 0.0;
            for j in 0..HIDDEN {
                row[j] += f * dh[j];
                acc += w[j] * dh[j];
            }
            gf[r] = acc;
        }
    }
    gp
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_vec_is_within_two_ulp_of_libm() {
        let mut worst = 0u32;
        for i in 0..=200_000 {
            let x = -87.0 + 175.0 * i as f32 / 200_000.0;
            let (a, b) = (exp_vec(x), x.exp());
            worst = worst.max((a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32);
        }
        assert!(worst <= 2, "{worst} ulp");
        // Clamped past the ends, never infinite or NaN.
        assert!(exp_vec(1e4).is_finite() && exp_vec(-1e4) >= 0.0);
        assert_eq!(sigmoid(0.0), 0.5);
    }
}
