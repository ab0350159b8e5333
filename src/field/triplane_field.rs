//! SSDNeRF's triplane decoder (`decoders/triplane_decoder.py` with the cars configuration;
//! docs/generator.md): the 3·C features of a point go through Linear(3C, 64); density is
//! exp(Linear(64, 1)(SiLU(h))) with the gradient's exp clamped to [1e-6, 1e6] (SSDNeRF's
//! `TruncExp`); colour is sigmoid(Linear(64, 3)(SiLU(h + Linear(16, 64)(SH₄(d))))) stretched by
//! 0.001 past each end. Xavier-uniform weights and zero biases, the direction layer all zero;
//! 2,564 parameters at C = 6.
//!
//! One decoder serves every scene; a scene is its planes. [`TriplaneField`] is one scene as a
//! [`Field`] (rendering, evaluation); [`TriplaneDecoder::decode`] takes a batch of scenes,
//! through the fused kernel of [`super::decoder_kernel`] or its plain burn twin.

use burn::module::{Module, Param};
use burn::tensor::activation::{sigmoid, silu};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

pub use super::decoder_kernel::SIGMOID_SATURATION;
use super::decoder_kernel::{DecoderLayout, FieldKernel, HIDDEN};
use super::triplane::Triplane;
use super::triplane_ops::{field, lookup, lookup_plain};
use super::{Field, FieldOut, SH_COEFFS};
use crate::rng::Stream;

/// Which implementation of the field runs (they compute the same function).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LookupImpl {
    /// Fused kernels with hand-written backward passes: on the CPU the lookup and decoder in one
    /// kernel; on a GPU the lookup (CubeCL), then the decoder in burn ops.
    #[default]
    Fused,
    /// Stock burn tensor ops (gathers, matmuls), autodiff-derived backward: the reference twin.
    Plain,
}

/// The decoder: its parameters in one vector, laid out as [`DecoderLayout`] says (the fused
/// kernel reads them in place; the plain twin takes views of the same vector).
#[derive(Module, Debug)]
pub struct TriplaneDecoder {
    pub params: Param<Tensor<1>>,
    #[module(skip)]
    pub tri: Triplane,
}

/// exp(x) whose gradient is exp(x) clamped to [1e-6, 1e6], as SSDNeRF's `trunc_exp` (unlike
/// torch-ngp's, it does not bound the forward value).
pub fn exp_clamped_grad(x: Tensor<2>) -> Tensor<2> {
    let e = x.clone().exp().detach();
    let slope = e.clone().clamp(1e-6, 1e6);
    // (x − x̄) is 0 in value and has gradient 1: the sum's gradient is the clamped slope.
    e + (x.clone() - x.detach()) * slope
}

/// The decoder's layers as views of its parameter vector (the plain twin's matrices).
struct Layers {
    w_base: Tensor<2>,
    b_base: Tensor<2>,
    w_density: Tensor<2>,
    b_density: Tensor<2>,
    w_dir: Tensor<2>,
    b_dir: Tensor<2>,
    w_color: Tensor<2>,
    b_color: Tensor<2>,
}

impl TriplaneDecoder {
    /// SSDNeRF's decoder for planes of shape `tri`, 64 wide: Xavier-uniform weights (bound
    /// √(6/(fan_in + fan_out))) drawn from `seed`, zero biases, the direction layer all zero.
    pub fn new(tri: Triplane, seed: u64, device: &Device) -> TriplaneDecoder {
        let l = DecoderLayout {
            features: tri.n_features(),
        };
        let mut v = vec![0.0f32; l.len()];
        let mut xavier = |offset: usize, fan_in: usize, fan_out: usize, which: u64| {
            let s = Stream::new(seed, 0x7472_6970_6c61_6e65, which, 0);
            let bound = (6.0 / (fan_in + fan_out) as f32).sqrt();
            for i in 0..fan_in * fan_out {
                v[offset + i] = (2.0 * s.uniform(i as u64) - 1.0) * bound;
            }
        };
        xavier(l.w_base(), l.features, HIDDEN, 0);
        xavier(l.w_density(), HIDDEN, 1, 1);
        xavier(l.w_color(), HIDDEN, 3, 2);
        let n = v.len();
        TriplaneDecoder {
            params: Param::from_tensor(Tensor::from_data(TensorData::new(v, [n]), device)),
            tri,
        }
    }

    fn kernel(&self) -> FieldKernel {
        FieldKernel { tri: self.tri }
    }

    fn layers(&self) -> Layers {
        let l = self.kernel().layout();
        let p = self.params.val();
        let view =
            |offset: usize, rows: usize, cols: usize| p.clone().narrow(0, offset, rows * cols).reshape([rows, cols]);
        Layers {
            w_base: view(l.w_base(), l.features, HIDDEN),
            b_base: view(l.b_base(), 1, HIDDEN),
            w_density: view(l.w_density(), HIDDEN, 1),
            b_density: view(l.b_density(), 1, 1),
            w_dir: view(l.w_dir(), SH_COEFFS, HIDDEN),
            b_dir: view(l.b_dir(), 1, HIDDEN),
            w_color: view(l.w_color(), HIDDEN, 3),
            b_color: view(l.b_color(), 1, 3),
        }
    }

    /// Density [N, 1] and colour [N, 3] from features [N, 3·C] and the view directions' SH
    /// [N, 16], in burn ops (the twin).
    pub fn decode_features(&self, features: Tensor<2>, sh: Tensor<2>) -> FieldOut {
        let w = self.layers();
        let h = features.matmul(w.w_base) + w.b_base;
        let sigma = exp_clamped_grad(silu(h.clone()).matmul(w.w_density) + w.b_density);
        let g = h + sh.matmul(w.w_dir) + w.b_dir;
        let rgb = sigmoid(silu(g).matmul(w.w_color) + w.b_color);
        FieldOut {
            sigma,
            rgb: rgb * (1.0 + 2.0 * SIGMOID_SATURATION) - SIGMOID_SATURATION,
        }
    }

    /// A batch of scenes: `points` [S·M, 3] (plane coordinates, [−1, 1] inside; M per scene,
    /// in order), `sh` [S·M, 16], `planes` [S, 3·C·R²].
    pub fn decode(&self, points: Tensor<2>, sh: Tensor<2>, planes: Tensor<2>, how: LookupImpl) -> FieldOut {
        match how {
            LookupImpl::Fused if !super::fuses_triplane_field(&planes.device()) => {
                self.decode_features(lookup(points, planes, self.tri), sh)
            }
            LookupImpl::Fused => {
                let out = field(points, sh, planes, self.params.val(), self.kernel());
                FieldOut {
                    sigma: out.clone().narrow(1, 0, 1),
                    rgb: out.narrow(1, 1, 3),
                }
            }
            LookupImpl::Plain => self.decode_features(lookup_plain(points, planes, self.tri), sh),
        }
    }
}

/// One scene's triplane with the shared decoder, as a [`Field`]. World points are divided by
/// `bound` (SSDNeRF's is 1: the SRN-normalised car spans the planes).
pub struct TriplaneField<'a> {
    pub decoder: &'a TriplaneDecoder,
    /// [1, 3·C·R²].
    pub planes: Tensor<2>,
    pub bound: f32,
    pub lookup: LookupImpl,
}

impl Field for TriplaneField<'_> {
    fn forward(&self, points: Tensor<2>, sh: Tensor<2>) -> FieldOut {
        self.decoder
            .decode(points / self.bound, sh, self.planes.clone(), self.lookup)
    }

    /// The density through the same decoder, seen along +z (the density does not depend on
    /// the direction).
    fn sigma(&self, points: Tensor<2>) -> Tensor<2> {
        let n = points.dims()[0];
        let device = points.device();
        let sh = super::sh_tensor(&vec![[0.0, 0.0, 1.0]; n], &device);
        self.forward(points, sh).sigma
    }

    fn device(&self) -> Device {
        self.planes.device()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::{points_tensor, sh_tensor, to_vec};

    const CARS: Triplane = Triplane {
        channels: 6,
        resolution: 32,
    };

    fn random(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
        let s = Stream::new(seed, 0, 0, 0);
        (0..n).map(|i| lo + (hi - lo) * s.uniform(i as u64)).collect()
    }

    #[test]
    fn the_decoder_has_ssdnerfs_2564_parameters_and_starts_as_it_does() {
        let device = Device::flex();
        let d = TriplaneDecoder::new(CARS, 0, &device);
        assert_eq!(d.num_params(), 2_564);
        // The direction layer starts at zero, the biases at zero, the weights within Xavier's bound.
        let l = DecoderLayout { features: 18 };
        let p: Vec<f32> = d.params.val().into_data().convert::<f32>().try_into_vec().unwrap();
        assert!(p[l.w_dir()..l.w_color()].iter().all(|w| *w == 0.0), "W_dir and b_dir");
        assert!(p[l.b_base()..l.w_density()].iter().all(|w| *w == 0.0));
        assert_eq!((p[l.b_density()], &p[l.b_color()..]), (0.0, &[0.0f32, 0.0, 0.0][..]));
        let w = &p[l.w_base()..l.b_base()];
        let bound = (6.0f32 / (18 + 64) as f32).sqrt();
        assert!(w.iter().all(|v| v.abs() <= bound) && w.iter().any(|v| v.abs() > 0.5 * bound));
        // A zero code gives density exp(0) = 1 and colour sigmoid(0) stretched = 0.5 everywhere.
        let f = TriplaneField {
            decoder: &d,
            planes: Tensor::zeros([1, CARS.scene_len()], &device),
            bound: 1.0,
            lookup: LookupImpl::Fused,
        };
        let pts = [[0.1, -0.5, 0.9], [2.0, 0.0, -3.0]];
        let out = f.forward(
            points_tensor(&pts, &device),
            sh_tensor(&[[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], &device),
        );
        assert!(to_vec(out.sigma).iter().all(|s| (*s - 1.0).abs() < 1e-6));
        assert!(to_vec(out.rgb).iter().all(|c| (*c - 0.5).abs() < 1e-6));
    }

    #[test]
    fn fused_and_plain_fields_agree_through_the_decoder_in_values_and_gradients() {
        let device = Device::flex().autodiff();
        let run = |how: LookupImpl| {
            // Every parameter away from its start (the direction layer starts at zero), so that
            // every path through the decoder is compared.
            let mut d = TriplaneDecoder::new(CARS, 7, &device);
            let n_params = d.params.val().dims()[0];
            let mut p = random(n_params, 3, -0.5, 0.5);
            // The density's logit near 13.8, where exp reaches the gradient's clamp at 1e6: some
            // points on each side of it.
            p[crate::field::decoder_kernel::DecoderLayout { features: 18 }.b_density()] = 13.5;
            d.params =
                Param::from_tensor(Tensor::<1>::from_data(TensorData::new(p, [n_params]), &device).require_grad());
            let planes = Tensor::<2>::from_data(
                TensorData::new(random(2 * CARS.scene_len(), 1, -2.0, 2.0), [2, CARS.scene_len()]),
                &device,
            )
            .require_grad();
            // Two scenes of 2,600 points: three of the backward's 2,048-point blocks, the scene
            // boundary inside one of them.
            let n = 5_200;
            let pts: Vec<[f32; 3]> = random(3 * n, 2, -1.05, 1.05)
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect();
            let dirs: Vec<[f32; 3]> = pts
                .iter()
                .map(|p| {
                    let l = (p[0] * p[0] + p[1] * p[1] + 1.0).sqrt();
                    [p[1] / l, -p[0] / l, 1.0 / l]
                })
                .collect();
            let out = d.decode(
                points_tensor(&pts, &device),
                sh_tensor(&dirs, &device),
                planes.clone(),
                how,
            );
            let loss = out.sigma.clone().log().sum() + (out.rgb.clone() * out.rgb.clone()).sum();
            let grads = loss.backward();
            let g_planes = to_vec(planes.grad(&grads).unwrap());
            let g_params: Vec<f32> = d
                .params
                .val()
                .grad(&grads)
                .unwrap()
                .into_data()
                .convert::<f32>()
                .try_into_vec()
                .unwrap();
            (to_vec(out.sigma.inner()), to_vec(out.rgb.inner()), g_planes, g_params)
        };
        let (a, b) = (run(LookupImpl::Fused), run(LookupImpl::Plain));
        let again = run(LookupImpl::Fused);
        assert_eq!(
            (&a.2, &a.3),
            (&again.2, &again.3),
            "the fused gradients repeat bit for bit"
        );
        let close = |x: &[f32], y: &[f32], tol: f32, what: &str| {
            let d = x
                .iter()
                .zip(y)
                .map(|(p, q)| (p - q).abs() / (1.0 + q.abs()))
                .fold(0.0, f32::max);
            assert!(d <= tol, "{what} differ by {d}");
        };
        close(&a.0, &b.0, 1e-5, "densities");
        close(&a.1, &b.1, 1e-5, "colours");
        close(&a.2, &b.2, 1e-5, "plane gradients");
        // The decoder's gradients are sums over all 5,200 points, added in another order by each
        // side (the kernel block by block, burn's matmul its own way): f32 rounding of such sums
        // is some 1e-5 of their size, so they are held to 1e-4.
        close(&a.3, &b.3, 1e-4, "decoder gradients");
        assert_eq!(a.3.len(), 2_564);
        assert!(a.2.iter().any(|g| *g != 0.0));
    }

    #[test]
    fn exp_clamped_grad_is_exp_with_a_bounded_slope() {
        let device = Device::flex().autodiff();
        let x = Tensor::<2>::from_data(TensorData::new(vec![-20.0f32, 0.0, 2.0, 20.0], [4, 1]), &device).require_grad();
        let y = exp_clamped_grad(x.clone());
        let v = to_vec(y.clone().inner());
        for (got, x) in v.iter().zip([-20.0f32, 0.0, 2.0, 20.0]) {
            assert!((got / x.exp() - 1.0).abs() < 1e-6);
        }
        let g = to_vec(x.grad(&y.sum().backward()).unwrap());
        assert_eq!(g[0], 1e-6);
        assert!((g[2] - 2.0f32.exp()).abs() < 1e-5);
        assert_eq!(g[3], 1e6);
    }
}
