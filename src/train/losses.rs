//! The Mesh2NeRF losses on one ray (REFERENCE §2), all squared L2:
//! L_alpha = Σ_i (α̂_i − α_i)², L_color = Σ_i w_i ‖ĉ_i − c_i‖² with w_i = 1 inside the shell,
//! L_integral = ‖Σ_i T̂_i α̂_i ĉ_i − Σ_i T_i α_i c_i‖², combined as
//! L = w_alpha · L_alpha + w_color · L_color + w_integral · L_integral (w_alpha = 1 in the paper: w_integral 10 for single
//! scenes, w_color = w_integral = 1 for generation). The paper does not say how a batch is
//! reduced; here the per-ray sums are averaged over the rays of the batch.
//!
//! [`ray_loss`] and [`batch_mean`] are the plain reference on one ray; [`mesh_loss`] and the
//! step's loss compute the same sums as tensor operations and are tested against them.

use burn::tensor::{Device, Tensor, TensorData};

use crate::field::{points_tensor, tensor2, Field, SH_COEFFS};
use crate::render::composite;
use crate::render::tensor::{alpha, weights};
use crate::train::config::{Supervision, TrainConfig};
use crate::train::samples::StepInputs;
use crate::train::surface::SurfaceInputs;

#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossWeights {
    /// Weight of L_alpha (1 in the paper; 0 for the "integral loss only" ablation).
    #[serde(default = "one")]
    pub w_alpha: f32,
    pub w_color: f32,
    pub w_integral: f32,
}

fn one() -> f32 {
    1.0
}

impl LossWeights {
    pub fn single_scene() -> LossWeights {
        LossWeights {
            w_alpha: 1.0,
            w_color: 1.0,
            w_integral: 10.0,
        }
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RayLoss {
    pub alpha: f32,
    pub color: f32,
    pub integral: f32,
    pub total: f32,
}

/// The losses of one ray: predicted (α̂, ĉ) against ground truth (α, c) at the same sorted
/// samples `t`. The ray colours are composited without background (a miss has colour 0).
/// # Shapes
/// all slices [S]; colours RGB.
pub fn ray_loss(
    t: &[f32],
    pred_alpha: &[f32],
    pred_color: &[[f32; 3]],
    gt_alpha: &[f32],
    gt_color: &[[f32; 3]],
    w: LossWeights,
) -> RayLoss {
    let n = t.len();
    assert!(
        pred_alpha.len() == n && pred_color.len() == n && gt_alpha.len() == n && gt_color.len() == n,
        "one value per sample"
    );
    let sq = |a: &[f32; 3], b: &[f32; 3]| (0..3).map(|k| (a[k] - b[k]) * (a[k] - b[k])).sum::<f32>();
    let alpha: f32 = pred_alpha.iter().zip(gt_alpha).map(|(p, g)| (p - g) * (p - g)).sum();
    // w_color,i = 1 where the ground truth is opaque (inside the shell), else 0.
    let color: f32 = (0..n)
        .filter(|&i| gt_alpha[i] > 0.0)
        .map(|i| sq(&pred_color[i], &gt_color[i]))
        .sum();
    let p = composite(t, pred_alpha, pred_color, [0.0; 3]);
    let g = composite(t, gt_alpha, gt_color, [0.0; 3]);
    let integral = sq(&p.color, &g.color);
    RayLoss {
        alpha,
        color,
        integral,
        total: w.w_alpha * alpha + w.w_color * color + w.w_integral * integral,
    }
}

/// Mean of the per-ray losses over a batch.
pub fn batch_mean(losses: &[RayLoss]) -> RayLoss {
    let n = losses.len().max(1) as f32;
    let mut m = RayLoss::default();
    for l in losses {
        m.alpha += l.alpha / n;
        m.color += l.color / n;
        m.integral += l.integral / n;
        m.total += l.total / n;
    }
    m
}

// ---------------------------------------------------------------------------------------------
// The same losses as tensor operations over a batch, which training differentiates.

/// Mesh2NeRF's loss (REFERENCE §2) on [B, S] predicted alphas and [B, S, 3] colours, with their
/// composited [B, 3] ray colours, against the ground truth; the per-ray sums are averaged over
/// the batch as `losses::batch_mean` does. Returns (total, [total, L_alpha, L_color, L_integral]).
pub fn mesh_loss(
    alpha: Tensor<2>,
    rgb: Tensor<3>,
    ray_rgb: Tensor<2>,
    gt_alpha: Tensor<2>,
    gt_rgb: Tensor<2>,
    gt_ray: Tensor<2>,
    w: LossWeights,
) -> (Tensor<1>, Tensor<1>) {
    let inv_b = 1.0 / alpha.dims()[0] as f32;
    let l_alpha = (alpha - gt_alpha.clone()).powi_scalar(2).sum() * inv_b;
    let diff: Tensor<3> = rgb - gt_rgb.unsqueeze_dim::<3>(1);
    let l_color = (diff.powi_scalar(2) * gt_alpha.unsqueeze_dim::<3>(2)).sum() * inv_b;
    let l_int = (ray_rgb - gt_ray).powi_scalar(2).sum() * inv_b;
    let total = l_alpha.clone() * w.w_alpha + l_color.clone() * w.w_color + l_int.clone() * w.w_integral;
    let terms = Tensor::cat(vec![total.clone(), l_alpha, l_color, l_int], 0);
    (total, terms)
}

/// The surface points' losses ([`crate::train::surface`]) with the rays' weights and
/// reduction: Σ_p w_alpha (α̂_p − α_p)² + w_color m_p ‖ĉ_p − c_p‖², divided by the step's ray
/// count `b`, with α̂ = 1 − exp(−σ δ) at the interval `delta`.
pub(crate) fn surface_loss(
    model: &impl Field,
    inp: SurfaceInputs,
    delta: f32,
    w: LossWeights,
    b: usize,
    device: &Device,
) -> Tensor<1> {
    let p = inp.points.len();
    let out = model.forward(
        points_tensor(&inp.points, device),
        tensor2(inp.sh, [p, SH_COEFFS], device),
    );
    let alpha = alpha(out.sigma * delta);
    let inv_b = 1.0 / b as f32;
    let l_alpha = (alpha - tensor2(inp.gt_alpha, [p, 1], device)).powi_scalar(2).sum() * inv_b;
    let diff = out.rgb - tensor2(inp.gt_rgb, [p, 3], device);
    let l_color = (diff.powi_scalar(2) * tensor2(inp.color_mask, [p, 1], device)).sum() * inv_b;
    l_alpha * w.w_alpha + l_color * w.w_color
}

/// The loss of one step and its terms (a [5] tensor of the scalars, read once: total, the three
/// terms of the rays, the surface points' part of the total).
pub(crate) fn step_loss(
    model: &impl Field,
    inp: StepInputs,
    surface: Option<(SurfaceInputs, f32)>,
    config: &TrainConfig,
    background: [f32; 3],
    device: &Device,
) -> (Tensor<1>, Tensor<1>) {
    let (b, s) = (inp.b, inp.s);
    let points = points_tensor(&inp.points, device);
    let sh = tensor2(inp.sh, [b * s, SH_COEFFS], device);
    let out = model.forward(points, sh);
    let sigma = out.sigma.reshape([b, s]);
    let rgb: Tensor<3> = out.rgb.reshape([b, s, 3]);
    let delta = tensor2(inp.delta, [b, s], device);
    let (alpha, w, t_after) = weights(sigma.clone(), delta);
    // A ray's colour from its compositing weights [B, S] (computed only where a loss uses it).
    let composite = |w: Tensor<2>| -> Tensor<2> { (w.unsqueeze_dim::<3>(2) * rgb.clone()).sum_dim(1).reshape([b, 3]) };
    let gt_rgb = tensor2(inp.gt_rgb, [b, 3], device);
    let inv_b = 1.0 / b as f32;
    match config.supervision {
        Supervision::Mesh => {
            let gt_alpha = tensor2(inp.gt_alpha, [b, s], device);
            let mut gt_ray = tensor2(inp.gt_ray, [b, 3], device);
            // The ray's composite for L_integral: with the samples' own spacing as quadrature
            // intervals (what the continuous ray integral is), or with α's intervals.
            let (mut ray_rgb, t_after) = if config.integral_quadrature {
                let (_, wq, tq) = weights(sigma, tensor2(inp.delta_quad, [b, s], device));
                (composite(wq), tq)
            } else {
                (composite(w), t_after)
            };
            if config.integral_opacity {
                // The ray's opacity as a fourth channel of L_integral: a miss that renders an
                // opaque black halo costs as much as one that renders a wrong colour.
                ray_rgb = Tensor::cat(vec![ray_rgb, -t_after + 1.0], 1);
                gt_ray = Tensor::cat(vec![gt_ray, tensor2(inp.gt_opacity, [b, 1], device)], 1);
            }
            let (total, terms) = mesh_loss(alpha, rgb, ray_rgb, gt_alpha, gt_rgb, gt_ray, config.weights);
            match surface {
                Some((points, delta)) if !points.points.is_empty() => {
                    let l_surface = surface_loss(model, points, delta, config.weights, b, device);
                    let total = total + l_surface.clone();
                    let terms = Tensor::cat(vec![total.clone(), terms.narrow(0, 1, 3), l_surface], 0);
                    (total, terms)
                }
                _ => (total, Tensor::cat(vec![terms, Tensor::<1>::zeros([1], device)], 0)),
            }
        }
        Supervision::Image => {
            let bg = Tensor::<2>::from_data(TensorData::new(background.to_vec(), [1, 3]), device);
            let pred = composite(w.clone()) + t_after * bg;
            let l_color = (pred - gt_rgb).powi_scalar(2).sum() * (inv_b / 3.0);
            let mut total = l_color.clone();
            let mut l_depth = Tensor::<1>::zeros([1], device);
            if config.depth_weight > 0.0 {
                let t = tensor2(inp.t, [b, s], device);
                let depth = (w * t).sum_dim(1);
                let target = tensor2(inp.depth, [b, 1], device);
                let mask = tensor2(inp.depth_mask, [b, 1], device);
                l_depth = ((depth - target).powi_scalar(2) * mask).sum() * inv_b;
                total = total + l_depth.clone() * config.depth_weight;
            }
            let zero = Tensor::<1>::zeros([1], device);
            let terms = Tensor::cat(vec![total.clone(), zero.clone(), l_color, l_depth, zero], 0);
            (total, terms)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Stream;

    #[test]
    fn losses_on_a_hand_computed_ray() {
        // Three samples; the ground truth is opaque at the middle one with colour (1, 0, 0).
        let t = [1.0, 2.0, 3.0];
        let gt_a = [0.0, 1.0, 0.0];
        let gt_c = [[1.0, 0.0, 0.0]; 3];
        // Prediction: α̂ = (0.5, 0.5, 1), ĉ = (0, 1, 0) everywhere.
        let p_a = [0.5, 0.5, 1.0];
        let p_c = [[0.0, 1.0, 0.0]; 3];
        let l = ray_loss(&t, &p_a, &p_c, &gt_a, &gt_c, LossWeights::single_scene());
        // L_alpha = 0.25 + 0.25 + 1 = 1.5.
        assert!((l.alpha - 1.5).abs() < 1e-6);
        // L_color: only the middle sample counts: ‖(0,1,0) − (1,0,0)‖² = 2.
        assert!((l.color - 2.0).abs() < 1e-6);
        // Predicted ray colour: weights 0.5, 0.25, 0.25 (T = 1, 0.5, 0.25) on (0,1,0) → (0, 1, 0);
        // ground truth (1, 0, 0); L_integral = 1 + 1 = 2.
        assert!((l.integral - 2.0).abs() < 1e-6);
        assert!((l.total - (1.5 + 2.0 + 10.0 * 2.0)).abs() < 1e-5);
        // A perfect prediction costs nothing; a miss ray with a transparent prediction too.
        let perfect = ray_loss(&t, &gt_a, &gt_c, &gt_a, &gt_c, LossWeights::single_scene());
        assert_eq!(perfect.total, 0.0);
        let m = batch_mean(&[l, perfect]);
        assert!((m.total - l.total / 2.0).abs() < 1e-5);
    }

    #[test]
    fn the_tensor_losses_equal_the_per_ray_reference() {
        // Random densities, intervals and colours on 7 rays × 9 samples; binary ground truth with
        // an opaque run on some rays. The tensor path (compositing weights from cumsum, batch
        // mean) must equal losses::ray_loss, which is checked by hand on its own.
        let (b, s) = (7, 9);
        let r = Stream::new(3, 1, 4, 1);
        let u = |i: u64| r.uniform(i);
        let sigma: Vec<f32> = (0..b * s).map(|i| 30.0 * u(i as u64)).collect();
        let delta: Vec<f32> = (0..b * s).map(|i| 0.05 * u(1000 + i as u64)).collect();
        let rgb: Vec<f32> = (0..b * s * 3).map(|i| u(2000 + i as u64)).collect();
        let gt_alpha: Vec<f32> = (0..b * s)
            .map(|i| ((i % s) >= 3 && (i % s) < 3 + (i / s) % 3) as u8 as f32)
            .collect();
        let gt_c: Vec<f32> = (0..b * 3).map(|i| u(3000 + i as u64)).collect();
        let gt_ray: Vec<f32> = (0..b * 3)
            .map(|i| {
                if gt_alpha[(i / 3) * s..(i / 3 + 1) * s].iter().any(|a| *a > 0.0) {
                    gt_c[i]
                } else {
                    0.0
                }
            })
            .collect();
        let w = LossWeights {
            w_alpha: 0.7,
            w_color: 1.3,
            w_integral: 10.0,
        };
        let device = Device::flex();
        let (alpha, wt, _) = weights(
            tensor2(sigma.clone(), [b, s], &device),
            tensor2(delta.clone(), [b, s], &device),
        );
        let rgb_t: Tensor<3> = Tensor::from_data(TensorData::new(rgb.clone(), [b, s, 3]), &device);
        let ray_rgb: Tensor<2> = (wt.unsqueeze_dim::<3>(2) * rgb_t.clone()).sum_dim(1).reshape([b, 3]);
        let (_, terms) = mesh_loss(
            alpha,
            rgb_t,
            ray_rgb,
            tensor2(gt_alpha.clone(), [b, s], &device),
            tensor2(gt_c.clone(), [b, 3], &device),
            tensor2(gt_ray, [b, 3], &device),
            w,
        );
        let got = terms.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        let per_ray: Vec<_> = (0..b)
            .map(|i| {
                let a: Vec<f32> = (0..s)
                    .map(|j| 1.0 - (-sigma[i * s + j] * delta[i * s + j]).exp())
                    .collect();
                let c: Vec<[f32; 3]> = (0..s).map(|j| [0, 1, 2].map(|k| rgb[(i * s + j) * 3 + k])).collect();
                let t: Vec<f32> = (0..s).map(|j| j as f32).collect();
                let g = [gt_c[3 * i], gt_c[3 * i + 1], gt_c[3 * i + 2]];
                ray_loss(&t, &a, &c, &gt_alpha[i * s..(i + 1) * s], &vec![g; s], w)
            })
            .collect();
        let want = batch_mean(&per_ray);
        for (g, w) in got.iter().zip([want.total, want.alpha, want.color, want.integral]) {
            assert!(
                (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                "tensor {got:?} vs reference {want:?}"
            );
        }
        assert!(
            want.alpha > 0.1 && want.color > 0.1 && want.integral > 0.01,
            "every term is exercised: {want:?}"
        );
    }
}
