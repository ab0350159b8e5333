//! The triplane lookup of SSDNeRF's decoder (`decoders/triplane_decoder.py`) as a CPU kernel
//! with its own backward pass: each point's xy, xz and yz coordinates sample three C-channel
//! planes bilinearly, as `F.grid_sample(mode='bilinear', padding_mode='border',
//! align_corners=False)` does, and the 3·C features come out channel-major, plane-minor
//! (feature c·3 + p), SSDNeRF's order after its `permute(0, 3, 2, 1)`.
//!
//! A batch holds S scenes' planes, [S, 3, C, R, R] flattened, and S·M points, the first M on
//! scene 0 and so on. The backward pass scatters the output gradient into the planes, one
//! (scene, plane) slice per task: the slices are disjoint, so no atomics are needed and the sum
//! order is fixed (gradients are deterministic). Points are not differentiated.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The planes' shape: `channels` per plane, `resolution`² texels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Triplane {
    pub channels: usize,
    pub resolution: usize,
}

/// The coordinate pairs of the three planes: (width axis, height axis) = xy, xz, yz.
pub const PLANE_AXES: [(usize, usize); 3] = [(0, 1), (0, 2), (1, 2)];

impl Triplane {
    /// Features per point, 3·C.
    pub fn n_features(&self) -> usize {
        3 * self.channels
    }

    /// Values per scene, 3·C·R².
    pub fn scene_len(&self) -> usize {
        3 * self.channels * self.resolution * self.resolution
    }

    /// grid_sample's unnormalisation with align_corners false and border padding: the texel
    /// coordinate ((a + 1)·R − 1)/2 clamped to [0, R − 1].
    #[inline(always)]
    pub fn texel(&self, a: f32) -> f32 {
        let r = self.resolution as f32;
        (((a + 1.0) * r - 1.0) / 2.0).clamp(0.0, r - 1.0)
    }

    /// The 4 (texel index row·R + column, weight) pairs of plane coordinates (a, b): a picks
    /// the column, b the row. Past the last texel the second tap repeats the first with
    /// weight 0.
    #[inline(always)]
    pub(crate) fn taps(&self, a: f32, b: f32) -> [(usize, f32); 4] {
        let r = self.resolution;
        let (u, v) = (self.texel(a), self.texel(b));
        let (u0, v0) = (u.floor(), v.floor());
        let (wu, wv) = (u - u0, v - v0);
        // NaN coordinates cast to 0: they read texel 0 rather than out of bounds.
        let (c0, r0) = (u0 as usize, v0 as usize);
        let (c1, r1) = ((c0 + 1).min(r - 1), (r0 + 1).min(r - 1));
        [
            (r0 * r + c0, (1.0 - wv) * (1.0 - wu)),
            (r0 * r + c1, (1.0 - wv) * wu),
            (r1 * r + c0, wv * (1.0 - wu)),
            (r1 * r + c1, wv * wu),
        ]
    }

    fn scenes_of(&self, n_points: usize, planes_len: usize) -> (usize, usize) {
        assert_eq!(planes_len % self.scene_len(), 0, "planes must be [S, 3, C, R, R]");
        let scenes = planes_len / self.scene_len();
        assert!(
            scenes > 0 && n_points % scenes == 0,
            "{n_points} points do not split evenly over {scenes} scenes"
        );
        (scenes, n_points / scenes)
    }

    /// Forward: `out[n, c·3 + p]` = Σ_taps w · planes[scene(n), p, c, tap].
    /// # Shapes
    /// `points` [S·M, 3] in [−1, 1] (outside, the border texels); `planes` [S, 3, C, R, R];
    /// `out` [S·M, 3·C].
    pub fn forward(&self, points: &[[f32; 3]], planes: &[f32], out: &mut [f32]) {
        let (_, per_scene) = self.scenes_of(points.len(), planes.len());
        let (ch, rr, nf) = (self.channels, self.resolution * self.resolution, self.n_features());
        assert_eq!(out.len(), points.len() * nf, "output has the wrong size");
        const BLOCK: usize = 1024;
        out.par_chunks_mut(nf * BLOCK)
            .zip(points.par_chunks(BLOCK))
            .enumerate()
            .for_each(|(block, (out, pts))| {
                for (i, (o, x)) in out.chunks_exact_mut(nf).zip(pts).enumerate() {
                    let scene = (block * BLOCK + i) / per_scene;
                    for (p, &(ia, ib)) in PLANE_AXES.iter().enumerate() {
                        let plane = &planes[(scene * 3 + p) * ch * rr..(scene * 3 + p + 1) * ch * rr];
                        let taps = self.taps(x[ia], x[ib]);
                        for c in 0..ch {
                            let texels = &plane[c * rr..(c + 1) * rr];
                            o[c * 3 + p] = taps.iter().map(|&(t, w)| w * texels[t]).sum();
                        }
                    }
                }
            });
    }

    /// Backward: adds ∂L/∂planes given ∂L/∂out into `grad_planes` (the lookup is linear in the
    /// planes: the transpose of the forward). Parallel over (scene, plane) slices.
    /// # Shapes
    /// `points` [S·M, 3]; `grad_out` [S·M, 3·C]; `grad_planes` [S, 3, C, R, R].
    pub fn backward(&self, points: &[[f32; 3]], grad_out: &[f32], grad_planes: &mut [f32]) {
        let (_, per_scene) = self.scenes_of(points.len(), grad_planes.len());
        let (ch, rr, nf) = (self.channels, self.resolution * self.resolution, self.n_features());
        assert_eq!(grad_out.len(), points.len() * nf, "output gradient has the wrong size");
        grad_planes.par_chunks_mut(ch * rr).enumerate().for_each(|(slice, g)| {
            let (scene, p) = (slice / 3, slice % 3);
            let (ia, ib) = PLANE_AXES[p];
            for n in scene * per_scene..(scene + 1) * per_scene {
                let x = points[n];
                let go = &grad_out[n * nf..(n + 1) * nf];
                for (t, w) in self.taps(x[ia], x[ib]) {
                    for c in 0..ch {
                        g[c * rr + t] += w * go[c * 3 + p];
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

    fn random(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
        let s = Stream::new(seed, 0, 0, 0);
        (0..n).map(|i| lo + (hi - lo) * s.uniform(i as u64)).collect()
    }

    /// grid_sample by its definition, in f64: bilinear over the four texels around the
    /// unnormalised coordinate, border padding by clamping the coordinate.
    fn grid_sample(plane: &[f32], r: usize, a: f32, b: f32) -> f64 {
        let unnorm = |a: f32| ((((a as f64) + 1.0) * r as f64 - 1.0) / 2.0).clamp(0.0, (r - 1) as f64);
        let (u, v) = (unnorm(a), unnorm(b));
        let mut acc = 0.0;
        for (row, wr) in [(v.floor(), 1.0 - (v - v.floor())), (v.floor() + 1.0, v - v.floor())] {
            for (col, wc) in [(u.floor(), 1.0 - (u - u.floor())), (u.floor() + 1.0, u - u.floor())] {
                if (row as usize) < r && (col as usize) < r {
                    acc += wr * wc * plane[row as usize * r + col as usize] as f64;
                }
            }
        }
        acc
    }

    #[test]
    fn forward_is_grid_sample_with_border_padding_in_ssdnerf_feature_order() {
        let tri = Triplane {
            channels: 3,
            resolution: 5,
        };
        let scenes = 2;
        let planes = random(scenes * tri.scene_len(), 1, -1.0, 1.0);
        let mut pts: Vec<[f32; 3]> = random(3 * 40, 2, -1.3, 1.3)
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        // Corners of the cube and texel centres: the border and exact taps.
        pts[0] = [-1.0, -1.0, -1.0];
        pts[1] = [1.0, 1.0, 1.0];
        pts[2] = [-0.6, 0.2, 0.6];
        let mut out = vec![0.0; pts.len() * tri.n_features()];
        tri.forward(&pts, &planes, &mut out);
        let rr = 25;
        for (n, x) in pts.iter().enumerate() {
            let scene = n / 20;
            for (p, &(ia, ib)) in PLANE_AXES.iter().enumerate() {
                for c in 0..3 {
                    let plane = &planes[((scene * 3 + p) * 3 + c) * rr..][..rr];
                    let want = grid_sample(plane, 5, x[ia], x[ib]);
                    let got = out[n * 9 + c * 3 + p] as f64;
                    assert!(
                        (got - want).abs() < 1e-6,
                        "point {n} plane {p} channel {c}: {got} vs {want}"
                    );
                }
            }
        }
        // x = −0.6 is texel column 0.5·(0.4·5 − 1) = 0.5; y = 0.2 is row 2.5: the xy feature of
        // channel 0 of scene 0 averages texels (2,0), (2,1), (3,0), (3,1).
        let t = |row: usize, col: usize| planes[row * 5 + col];
        let want = (t(2, 0) + t(2, 1) + t(3, 0) + t(3, 1)) / 4.0;
        assert!((out[2 * 9] - want).abs() < 1e-6);
    }

    #[test]
    fn backward_is_the_exact_gradient_and_deterministic() {
        let tri = Triplane {
            channels: 2,
            resolution: 6,
        };
        let scenes = 3;
        let planes = random(scenes * tri.scene_len(), 3, -1.0, 1.0);
        let pts: Vec<[f32; 3]> = random(3 * 90, 4, -1.1, 1.1)
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        let go = random(pts.len() * tri.n_features(), 5, -0.5, 0.5);
        let mut grad = vec![0.0; planes.len()];
        tri.backward(&pts, &go, &mut grad);
        let loss = |pl: &[f32]| {
            let mut out = vec![0.0; pts.len() * tri.n_features()];
            tri.forward(&pts, pl, &mut out);
            out.iter().zip(&go).map(|(a, b)| *a as f64 * *b as f64).sum::<f64>()
        };
        let eps = 1e-2f32;
        let mut touched = 0;
        for i in (0..planes.len()).step_by(7) {
            let (mut hi, mut lo) = (planes.clone(), planes.clone());
            hi[i] += eps;
            lo[i] -= eps;
            let fd = (loss(&hi) - loss(&lo)) / (2.0 * eps as f64);
            assert!(
                (fd - grad[i] as f64).abs() < 2e-4 * (1.0 + fd.abs()),
                "texel {i}: fd {fd} vs {}",
                grad[i]
            );
            touched += (grad[i] != 0.0) as usize;
        }
        assert!(touched > 20, "the probes must reach touched texels");
        let mut again = vec![0.0; planes.len()];
        tri.backward(&pts, &go, &mut again);
        assert_eq!(grad, again);
    }
}
