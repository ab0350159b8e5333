//! The Mesh2NeRF losses on one ray (REFERENCE §2), all squared L2:
//! L_alpha = Σ_i (α̂_i − α_i)², L_color = Σ_i w_i ‖ĉ_i − c_i‖² with w_i = 1 inside the shell,
//! L_integral = ‖Σ_i T̂_i α̂_i ĉ_i − Σ_i T_i α_i c_i‖², combined as
//! L = w_alpha · L_alpha + w_color · L_color + w_integral · L_integral (w_alpha = 1 in the paper: w_integral 10 for single
//! scenes, w_color = w_integral = 1 for generation). The paper does not say how a batch is
//! reduced; here the per-ray sums are averaged over the rays of the batch.

use crate::render::composite;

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

#[cfg(test)]
mod tests {
    use super::*;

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
}
