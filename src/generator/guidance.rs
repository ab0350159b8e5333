//! The guided DDIM step of reconstruction (SSDNeRF's `pred_x_0` with a guidance function,
//! docs/generator.md): the U-Net's x̂₀ for x_t, clamped to the code range, is rendered against
//! the conditioning views' pixels; the rendering loss is differentiated through x̂₀ and the
//! U-Net back to x_t, and x̂₀ steps against that gradient ([`super::diffusion::guide_x0`]).
//!
//! The rays are given as their samples (points, directions' SH, intervals) with the pixels they
//! should composite to over the background, so that any ray source (an SRN folder's views, a
//! shard) can feed it.

use burn::tensor::{Device, Tensor, TensorData};

use super::diffusion::{guide_x0, x0_from_v, CodeNorm, Schedule};
use super::unet::Unet;
use crate::field::triplane_field::{LookupImpl, TriplaneDecoder};
use crate::render::tensor::weights;

/// The conditioning rays of a guided step, as samples.
#[derive(Clone, Debug)]
pub struct GuideRays {
    /// [B·S, 3] plane coordinates (world over the bound).
    pub points: Vec<[f32; 3]>,
    /// [B·S, 16] the directions' SH.
    pub sh: Vec<f32>,
    /// [B, S] intervals.
    pub delta: Vec<f32>,
    /// [B, 3] the pixels.
    pub rgb: Vec<f32>,
    pub rays: usize,
    pub samples: usize,
    pub background: [f32; 3],
}

/// Mean squared error of the rays rendered through `planes` [1, 3·C·R²] against their pixels.
pub fn render_loss(decoder: &TriplaneDecoder, planes: Tensor<2>, rays: &GuideRays, device: &Device) -> Tensor<1> {
    let (b, s) = (rays.rays, rays.samples);
    let t2 = |v: Vec<f32>, shape: [usize; 2]| Tensor::<2>::from_data(TensorData::new(v, shape), device);
    let flat: Vec<f32> = rays.points.iter().flatten().copied().collect();
    let out = decoder.decode(
        t2(flat, [b * s, 3]),
        t2(rays.sh.clone(), [b * s, 16]),
        planes,
        LookupImpl::Fused,
    );
    let (_, w, t_after) = weights(out.sigma.reshape([b, s]), t2(rays.delta.clone(), [b, s]));
    let rgb: Tensor<3> = out.rgb.reshape([b, s, 3]);
    let composite = (w.unsqueeze_dim::<3>(2) * rgb).sum_dim(1).reshape([b, 3]);
    let pred = composite + t_after * t2(rays.background.to_vec(), [1, 3]);
    (pred - t2(rays.rgb.clone(), [b, 3])).powi_scalar(2).mean()
}

/// The rendering loss of the clamped x̂₀ of `xt` [1, C, R, R] at `t` (both in the prior's
/// space, `norm`; the planes clamped to ±`clip`), as a function of x_t, and its gradient with
/// respect to x_t (through the U-Net): (loss, x̂₀, ∂loss/∂x_t).
#[allow(clippy::too_many_arguments)]
pub fn guidance_gradient(
    unet: &Unet,
    decoder: &TriplaneDecoder,
    schedule: &Schedule,
    norm: &CodeNorm,
    xt: Tensor<4>,
    t: usize,
    rays: &GuideRays,
    clip: f32,
) -> (f32, Tensor<4>, Tensor<4>) {
    let device = xt.device();
    let xt = xt.detach().require_grad();
    let [n, c, h, w] = xt.dims();
    assert_eq!(n, 1, "guidance steps one code at a time");
    let x0 = norm.clamp(
        x0_from_v(schedule, xt.clone(), unet.forward(xt.clone(), &[t]), &[t]),
        clip,
    );
    let planes = norm.to_planes(x0.clone()).reshape([1, c * h * w]);
    let loss = render_loss(decoder, planes, rays, &device);
    let value = loss.clone().into_scalar::<f32>();
    let grad = xt.grad(&loss.backward()).expect("x_t is differentiated");
    (value, x0.detach(), Tensor::from_inner(grad))
}

/// One guided x̂₀ (SSDNeRF's `pred_x_0` with guidance): x̂₀ − g·σ_t^(2 − 2p)·√ᾱ_t^(2p − 1)·gain,
/// clamped, in the prior's space. `gain` is SSDNeRF's 3.2·2¹⁴ for cars scaled by its loss factor.
#[allow(clippy::too_many_arguments)]
pub fn guided_x0(
    unet: &Unet,
    decoder: &TriplaneDecoder,
    schedule: &Schedule,
    norm: &CodeNorm,
    xt: Tensor<4>,
    t: usize,
    rays: &GuideRays,
    gain: f64,
    power: f64,
    clip: f32,
) -> Tensor<4> {
    let (_, x0, grad) = guidance_gradient(unet, decoder, schedule, norm, xt, t, rays, clip);
    norm.clamp(guide_x0(schedule, x0, grad, t, gain, power, f32::INFINITY), clip)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::triplane::Triplane;
    use crate::generator::unet::UnetConfig;
    use crate::rng::Stream;
    use burn::module::Param;

    fn random(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
        let s = Stream::new(seed, 5, 5, 5);
        (0..n).map(|i| lo + (hi - lo) * s.uniform(i as u64)).collect()
    }

    #[test]
    fn the_guidance_gradient_matches_finite_differences_through_the_unet() {
        let device = Device::flex().autodiff();
        let tri = Triplane {
            channels: 2,
            resolution: 8,
        };
        let config = UnetConfig {
            side: 8,
            in_channels: 6,
            base: 8,
            widths: vec![1, 2],
            res_blocks: 1,
            attention_sides: vec![4],
            heads: 2,
            groups: 4,
            dropout: 0.0,
            timesteps: 1000,
        };
        let mut unet = Unet::new(config, 3, &device);
        // The output layer starts at zero (v̂ = 0 for every input); away from zero, the gradient
        // goes through the whole U-Net.
        let dims = unet.conv_out.weight.val().dims();
        let n: usize = dims.iter().product();
        unet.conv_out.weight = Param::from_tensor(Tensor::from_data(
            TensorData::new(random(n, 1, -0.3, 0.3), dims),
            &device,
        ));
        let decoder = TriplaneDecoder::new(tri, 4, &device);
        let (b, s) = (24, 6);
        let sh: Vec<f32> = (0..b * s)
            .flat_map(|i| crate::field::sh4([0.6, -0.48, 0.64 * if i % 2 == 0 { 1.0 } else { -1.0 }]))
            .collect();
        let rays = GuideRays {
            points: random(3 * b * s, 2, -0.9, 0.9)
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect(),
            sh,
            delta: random(b * s, 3, 0.05, 0.3),
            rgb: random(3 * b, 4, 0.0, 1.0),
            rays: b,
            samples: s,
            background: [1.0, 1.0, 1.0],
        };
        let schedule = Schedule::ssdnerf();
        let shape = [1, 6, 8, 8];
        let st = Stream::new(9, 0, 0, 0);
        let xt_v: Vec<f32> = (0..384).map(|i| 0.8 * st.normal(i)).collect();
        let xt = Tensor::<4>::from_data(TensorData::new(xt_v.clone(), shape), &device);
        let t = 400;
        // In a centred, scaled prior space, so that the map back to planes is differentiated too.
        let space = CodeNorm::new(
            crate::generator::diffusion::PriorSpace {
                centre: true,
                scale: 0.5,
            },
            &random(384, 6, -0.2, 0.2),
            [6, 8, 8],
        );
        let (_, _, grad) = guidance_gradient(&unet, &decoder, &schedule, &space, xt, t, &rays, 2.0);
        let g: Vec<f32> = grad.into_data().convert::<f32>().try_into_vec().unwrap();
        let loss_at = |x: &[f32]| {
            let xt = Tensor::<4>::from_data(TensorData::new(x.to_vec(), shape), &device);
            guidance_gradient(&unet, &decoder, &schedule, &space, xt, t, &rays, 2.0).0 as f64
        };
        // Directional derivatives, central differences. A random direction in 384 dimensions
        // sees about 1/20 of the gradient, too little for f32 differences of the loss; each
        // direction is the gradient's plus an equal random part, so that it is half off the
        // gradient and the derivative stands well above the loss's rounding.
        let g_norm = g.iter().map(|v| v * v).sum::<f32>().sqrt();
        for k in 0..4u64 {
            let su = Stream::new(11, k, 0, 0);
            let r: Vec<f32> = (0..384).map(|i| su.normal(i)).collect();
            let r_norm = r.iter().map(|v| v * v).sum::<f32>().sqrt();
            let u: Vec<f32> = g.iter().zip(&r).map(|(a, b)| a / g_norm + b / r_norm).collect();
            let norm = u.iter().map(|v| v * v).sum::<f32>().sqrt();
            let u: Vec<f32> = u.iter().map(|v| v / norm).collect();
            let eps = 1e-2f32;
            let plus: Vec<f32> = xt_v.iter().zip(&u).map(|(x, d)| x + eps * d).collect();
            let minus: Vec<f32> = xt_v.iter().zip(&u).map(|(x, d)| x - eps * d).collect();
            let fd = (loss_at(&plus) - loss_at(&minus)) / (2.0 * eps as f64);
            let analytic: f64 = g.iter().zip(&u).map(|(a, b)| *a as f64 * *b as f64).sum();
            assert!(
                (fd - analytic).abs() <= 0.02 * analytic.abs().max(1e-4),
                "direction {k}: finite differences {fd:.6e}, autodiff {analytic:.6e}"
            );
        }
        assert!(g.iter().any(|v| *v != 0.0));
    }
}
