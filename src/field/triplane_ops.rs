//! The triplane lookup as burn operations, in two versions that must agree (as the hash grid
//! has, [`super::encoding`]):
//! - [`lookup`]: the fused kernel, a backend extension with its own backward pass on
//!   `Autodiff`: the CPU kernel of [`super::triplane`] on burn-flex, CubeCL's on a GPU
//!   ([`super::cube`]);
//! - [`lookup_plain`]: the same function in stock burn ops (gathers of the four texels,
//!   bilinear weights), whose gradient autodiff derives. burn's `grid_sample_2d` would do the
//!   forward, but its backward is a slow composed fallback; this twin is what the kernel is
//!   tested against.
//!
//! - [`field`]: the lookup and the decoder fused in one CPU kernel ([`super::decoder_kernel`]),
//!   an extension of its own (`TriplaneFieldBackend`), on burn-flex only.
//!
//! Planes are [S, 3·C·R²] (a batch of S scenes' [3, C, R, R] triplanes, flattened) and points
//! [S·M, 3], M per scene in order; the output is [S·M, 3·C].

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{unary, Backward, Ops, OpsKind};
use burn::backend::autodiff::Autodiff;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Flex};
use burn::tensor::{Int, Tensor, TensorData};

use super::decoder_kernel::FieldKernel;
use super::encoding::{as_points, flex_f32};
use super::triplane::{Triplane, PLANE_AXES};

/// Backends that run the fused triplane lookup: the CPU's, and CubeCL's on a GPU
/// ([`super::cube`]).
#[backend_extension(Flex, Cube: cfg(any(feature = "gpu-train", feature = "gpu-cuda")), Autodiff)]
pub trait TriplaneBackend: Backend {
    /// Features of `points` [S·M, 3] from `planes` [S, 3·C·R²] (S = `scenes`): [S·M, 3·C].
    fn triplane_forward(
        points: FloatTensor<Self>,
        planes: FloatTensor<Self>,
        tri: Triplane,
        scenes: usize,
    ) -> FloatTensor<Self>;
    /// ∂L/∂planes [scenes, 3·C·R²] from ∂L/∂features [S·M, 3·C].
    fn triplane_backward(
        points: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        tri: Triplane,
        scenes: usize,
    ) -> FloatTensor<Self>;
}

/// Backends that run the whole triplane field fused (lookup and decoder,
/// [`super::decoder_kernel`]): the CPU only. On a GPU the decoder's matrix products are
/// burn's own, after the fused lookup.
#[backend_extension(Flex, Autodiff)]
pub trait TriplaneFieldBackend: Backend {
    /// (σ, r, g, b) [S·M, 4] of `points` [S·M, 3] seen through `sh` [S·M, 16], from `planes`
    /// [S, 3·C·R²] and the decoder's flat `params`.
    fn triplane_field_forward(
        points: FloatTensor<Self>,
        sh: FloatTensor<Self>,
        planes: FloatTensor<Self>,
        params: FloatTensor<Self>,
        kernel: FieldKernel,
        scenes: usize,
    ) -> FloatTensor<Self>;
    /// (∂L/∂planes, ∂L/∂params) from ∂L/∂out [S·M, 4].
    fn triplane_field_backward(
        points: FloatTensor<Self>,
        sh: FloatTensor<Self>,
        planes: FloatTensor<Self>,
        params: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        kernel: FieldKernel,
        scenes: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
}

impl TriplaneBackend for Flex {
    fn triplane_forward(
        points: FloatTensor<Self>,
        planes: FloatTensor<Self>,
        tri: Triplane,
        _scenes: usize,
    ) -> FloatTensor<Self> {
        let p = flex_f32(&points);
        let pl = flex_f32(&planes);
        let pts = as_points(&p);
        let mut out = vec![0.0f32; pts.len() * tri.n_features()];
        tri.forward(pts, &pl, &mut out);
        burn::backend::flex::FlexTensor::from_data(TensorData::new(out, [pts.len(), tri.n_features()]))
    }

    fn triplane_backward(
        points: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        tri: Triplane,
        scenes: usize,
    ) -> FloatTensor<Self> {
        let p = flex_f32(&points);
        let g = flex_f32(&grad_out);
        let mut grad = vec![0.0f32; scenes * tri.scene_len()];
        tri.backward(as_points(&p), &g, &mut grad);
        burn::backend::flex::FlexTensor::from_data(TensorData::new(grad, [scenes, tri.scene_len()]))
    }
}

#[cfg(any(feature = "gpu-train", feature = "gpu-cuda"))]
impl TriplaneBackend for burn_cubecl::CubeBackend {
    fn triplane_forward(
        points: FloatTensor<Self>,
        planes: FloatTensor<Self>,
        tri: Triplane,
        scenes: usize,
    ) -> FloatTensor<Self> {
        super::cube::triplane_forward(points, planes, tri, scenes)
    }

    fn triplane_backward(
        points: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        tri: Triplane,
        scenes: usize,
    ) -> FloatTensor<Self> {
        super::cube::triplane_backward(points, grad_out, tri, scenes)
    }
}

impl TriplaneFieldBackend for Flex {
    fn triplane_field_forward(
        points: FloatTensor<Self>,
        sh: FloatTensor<Self>,
        planes: FloatTensor<Self>,
        params: FloatTensor<Self>,
        kernel: FieldKernel,
        _scenes: usize,
    ) -> FloatTensor<Self> {
        let (p, e, pl, w) = (flex_f32(&points), flex_f32(&sh), flex_f32(&planes), flex_f32(&params));
        let pts = as_points(&p);
        let mut out = vec![0.0f32; pts.len() * 4];
        kernel.forward(pts, &e, &pl, &w, &mut out);
        burn::backend::flex::FlexTensor::from_data(TensorData::new(out, [pts.len(), 4]))
    }

    fn triplane_field_backward(
        points: FloatTensor<Self>,
        sh: FloatTensor<Self>,
        planes: FloatTensor<Self>,
        params: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        kernel: FieldKernel,
        scenes: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (p, e, pl, w) = (flex_f32(&points), flex_f32(&sh), flex_f32(&planes), flex_f32(&params));
        let g = flex_f32(&grad_out);
        let (gp, gw) = kernel.backward(as_points(&p), &e, &pl, &w, &g);
        let n_params = gw.len();
        (
            burn::backend::flex::FlexTensor::from_data(TensorData::new(gp, [scenes, kernel.tri.scene_len()])),
            burn::backend::flex::FlexTensor::from_data(TensorData::new(gw, [n_params])),
        )
    }
}

impl<B: Backend + TriplaneBackend, C: CheckpointStrategy> TriplaneBackend for Autodiff<B, C> {
    fn triplane_forward(
        points: FloatTensor<Self>,
        planes: FloatTensor<Self>,
        tri: Triplane,
        scenes: usize,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct Lookup;

        impl<B: Backend + TriplaneBackend> Backward<B, 1> for Lookup {
            // The points (a constant of the graph), the shape and the number of scenes.
            type State = (B::FloatTensorPrimitive, Triplane, usize);

            fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
                let (points, tri, scenes) = ops.state;
                unary::<B, _>(ops.parents, ops.node, grads, |grad| {
                    B::triplane_backward(points, grad, tri, scenes)
                });
            }
        }

        let points = points.into_primitive();
        let (planes, planes_guard) = planes.into_parts();
        let out = B::triplane_forward(points.clone(), planes, tri, scenes);
        match Lookup.prepare::<C>([planes_guard]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((points, tri, scenes), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn triplane_backward(
        points: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        tri: Triplane,
        scenes: usize,
    ) -> FloatTensor<Self> {
        // Not differentiable itself: computed on the inner backend, returned as a constant.
        let g = B::triplane_backward(points.into_primitive(), grad_out.into_primitive(), tri, scenes);
        <Self as burn::backend::AutodiffBackend>::from_inner(g)
    }
}

impl<B: Backend + TriplaneFieldBackend, C: CheckpointStrategy> TriplaneFieldBackend for Autodiff<B, C> {
    fn triplane_field_forward(
        points: FloatTensor<Self>,
        sh: FloatTensor<Self>,
        planes: FloatTensor<Self>,
        params: FloatTensor<Self>,
        kernel: FieldKernel,
        scenes: usize,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct Decode;

        impl<B: Backend + TriplaneFieldBackend> Backward<B, 2> for Decode {
            // The points and SH (constants), the planes and parameters as they were.
            type State = (
                B::FloatTensorPrimitive,
                B::FloatTensorPrimitive,
                B::FloatTensorPrimitive,
                B::FloatTensorPrimitive,
                FieldKernel,
                usize,
            );

            fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
                let (points, sh, planes, params, kernel, scenes) = ops.state;
                let grad = grads.consume::<B>(&ops.node);
                let (g_planes, g_params) = B::triplane_field_backward(points, sh, planes, params, grad, kernel, scenes);
                let [planes_node, params_node] = ops.parents;
                if let Some(node) = planes_node {
                    grads.register::<B>(node.id, g_planes);
                }
                if let Some(node) = params_node {
                    grads.register::<B>(node.id, g_params);
                }
            }
        }

        let points = points.into_primitive();
        let sh = sh.into_primitive();
        let (planes, planes_guard) = planes.into_parts();
        let (params, params_guard) = params.into_parts();
        let out = B::triplane_field_forward(
            points.clone(),
            sh.clone(),
            planes.clone(),
            params.clone(),
            kernel,
            scenes,
        );
        match Decode
            .prepare::<C>([planes_guard, params_guard])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish((points, sh, planes, params, kernel, scenes), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn triplane_field_backward(
        points: FloatTensor<Self>,
        sh: FloatTensor<Self>,
        planes: FloatTensor<Self>,
        params: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        kernel: FieldKernel,
        scenes: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (gp, gw) = B::triplane_field_backward(
            points.into_primitive(),
            sh.into_primitive(),
            planes.into_primitive(),
            params.into_primitive(),
            grad_out.into_primitive(),
            kernel,
            scenes,
        );
        (
            <Self as burn::backend::AutodiffBackend>::from_inner(gp),
            <Self as burn::backend::AutodiffBackend>::from_inner(gw),
        )
    }
}

/// The fused field: (σ, r, g, b) [S·M, 4] of `points` [S·M, 3] with view SH `sh` [S·M, 16],
/// from `planes` [S, 3·C·R²] and the decoder's flat `params`.
pub fn field(points: Tensor<2>, sh: Tensor<2>, planes: Tensor<2>, params: Tensor<1>, kernel: FieldKernel) -> Tensor<2> {
    let [scenes, len] = planes.dims();
    assert_eq!(len, kernel.tri.scene_len(), "planes must be [S, 3·C·R²]");
    let out = <burn::backend::Dispatch as TriplaneFieldBackend>::triplane_field_forward(
        points.into_dispatch(),
        sh.into_dispatch(),
        planes.into_dispatch(),
        params.into_dispatch(),
        kernel,
        scenes,
    );
    Tensor::from_dispatch(out)
}

/// The fused lookup: `points` [S·M, 3], `planes` [S, 3·C·R²] → features [S·M, 3·C].
pub fn lookup(points: Tensor<2>, planes: Tensor<2>, tri: Triplane) -> Tensor<2> {
    let [scenes, len] = planes.dims();
    assert_eq!(len, tri.scene_len(), "planes must be [S, 3·C·R²]");
    let out = <burn::backend::Dispatch as TriplaneBackend>::triplane_forward(
        points.into_dispatch(),
        planes.into_dispatch(),
        tri,
        scenes,
    );
    Tensor::from_dispatch(out)
}

/// The same lookup in stock burn ops (the twin).
pub fn lookup_plain(points: Tensor<2>, planes: Tensor<2>, tri: Triplane) -> Tensor<2> {
    let [n, _] = points.dims();
    let [scenes, len] = planes.dims();
    assert_eq!(len, tri.scene_len(), "planes must be [S, 3·C·R²]");
    assert_eq!(n % scenes, 0, "points must split evenly over the scenes");
    let (ch, r) = (tri.channels, tri.resolution);
    let rr = r * r;
    let device = points.device();
    // Texel rows [S·3·R², C], so one gather reads all channels of a texel.
    let texels = planes
        .reshape([scenes * 3, ch, rr])
        .swap_dims(1, 2)
        .reshape([scenes * 3 * rr, ch]);
    let scene = Tensor::<1, Int>::arange(0..n as i64, &device)
        .div_scalar((n / scenes) as i64)
        .reshape([n, 1]);
    let mut features = Vec::with_capacity(3);
    for (p, &(ia, ib)) in PLANE_AXES.iter().enumerate() {
        let unnorm = |a: Tensor<2>| (((a + 1.0) * r as f32 - 1.0) / 2.0).clamp(0.0, (r - 1) as f32);
        let u = unnorm(points.clone().narrow(1, ia, 1));
        let v = unnorm(points.clone().narrow(1, ib, 1));
        let (u0, v0) = (u.clone().floor(), v.clone().floor());
        let (wu, wv) = (u - u0.clone(), v - v0.clone());
        let (c0, r0) = (u0.int(), v0.int());
        let (c1, r1) = (
            (c0.clone() + 1).clamp_max(r as i64 - 1),
            (r0.clone() + 1).clamp_max(r as i64 - 1),
        );
        let base = (scene.clone() * 3 + p as i64) * rr as i64;
        let taps = [
            (
                r0.clone(),
                c0.clone(),
                (wv.clone().neg() + 1.0) * (wu.clone().neg() + 1.0),
            ),
            (r0, c1.clone(), (wv.clone().neg() + 1.0) * wu.clone()),
            (r1.clone(), c0, wv.clone() * (wu.clone().neg() + 1.0)),
            (r1, c1, wv * wu),
        ];
        let mut acc: Option<Tensor<2>> = None;
        for (row, col, w) in taps {
            let index = (base.clone() + row * r as i64 + col).reshape([n]);
            let term = texels.clone().select(0, index) * w;
            acc = Some(match acc {
                Some(a) => a + term,
                None => term,
            });
        }
        features.push(acc.expect("four taps").unsqueeze_dim::<3>(2));
    }
    // [N, C, 3] → [N, 3·C]: channel-major, plane-minor, SSDNeRF's order.
    Tensor::cat(features, 2).reshape([n, 3 * ch])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Stream;
    use burn::tensor::Device;

    fn random(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
        let s = Stream::new(seed, 0, 0, 0);
        (0..n).map(|i| lo + (hi - lo) * s.uniform(i as u64)).collect()
    }

    fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    }

    /// Output and planes gradient of `lookup_fn` for L = Σ out · g.
    fn run(
        lookup_fn: fn(Tensor<2>, Tensor<2>, Triplane) -> Tensor<2>,
        tri: Triplane,
        scenes: usize,
        points: &[f32],
        planes: &[f32],
        g: &[f32],
    ) -> (Vec<f32>, Vec<f32>) {
        let device = Device::flex().autodiff();
        let n = points.len() / 3;
        let p = Tensor::<2>::from_data(TensorData::new(points.to_vec(), [n, 3]), &device);
        let pl =
            Tensor::<2>::from_data(TensorData::new(planes.to_vec(), [scenes, tri.scene_len()]), &device).require_grad();
        let gt = Tensor::<2>::from_data(TensorData::new(g.to_vec(), [n, tri.n_features()]), &device);
        let out = lookup_fn(p, pl.clone(), tri);
        let grads = (out.clone() * gt).sum().backward();
        let grad = pl.grad(&grads).expect("the planes are differentiated");
        let v = |x: Tensor<2>| x.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        (v(out.inner()), v(grad))
    }

    #[test]
    fn fused_kernel_matches_its_plain_twin_in_outputs_and_gradients() {
        // One scene and several, the 6 channels, points inside and past the cube.
        for (tri, scenes, seed) in [
            (
                Triplane {
                    channels: 6,
                    resolution: 32,
                },
                1,
                1,
            ),
            (
                Triplane {
                    channels: 6,
                    resolution: 8,
                },
                4,
                2,
            ),
            (
                Triplane {
                    channels: 3,
                    resolution: 17,
                },
                2,
                3,
            ),
        ] {
            let n = 400 * scenes;
            let mut points = random(3 * n, seed, -1.1, 1.1);
            points[..6].copy_from_slice(&[-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]);
            let planes = random(scenes * tri.scene_len(), seed + 10, -2.0, 2.0);
            let g = random(n * tri.n_features(), seed + 20, -1.0, 1.0);
            let (out_f, grad_f) = run(lookup, tri, scenes, &points, &planes, &g);
            let (out_p, grad_p) = run(lookup_plain, tri, scenes, &points, &planes, &g);
            let (d_out, d_grad) = (max_abs_diff(&out_f, &out_p), max_abs_diff(&grad_f, &grad_p));
            assert!(d_out <= 1e-5, "outputs differ by {d_out}");
            assert!(d_grad <= 1e-5, "gradients differ by {d_grad}");
            assert!(
                grad_f.iter().filter(|v| **v != 0.0).count() > n,
                "the gradient reaches many texels"
            );
            let mut direct = vec![0.0; n * tri.n_features()];
            tri.forward(bytemuck::cast_slice(&points), &planes, &mut direct);
            assert_eq!(out_f, direct, "the extension returns the kernel's values");
        }
    }
}
