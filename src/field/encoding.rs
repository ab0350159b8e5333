//! The hash-grid encoding as burn operations, in two versions that must agree:
//! - [`encode`]: the fused kernel, registered as a backend extension with its own backward pass
//!   on `Autodiff` (forward writes the features, backward scatters the output gradient into the
//!   table): the CPU kernel of [`super::hashgrid`] on burn-flex, one level per task, and
//!   CubeCL's on a GPU ([`super::cube`]);
//! - [`encode_plain`]: the same function written with stock burn tensor ops (gathers by index,
//!   trilinear weights), whose gradient burn's autodiff derives. It is the twin the kernel is
//!   tested against and the baseline the training benchmark compares with.
//!
//! Positions are not differentiated (they come from the rays); the table is.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{unary, Backward, Ops, OpsKind};
use burn::backend::autodiff::Autodiff;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Flex};
use burn::tensor::{DType, Int, Tensor, TensorData};

use super::hashgrid::{HashGrid, HashGridConfig};

/// Backends that run the fused hash-grid kernel: the CPU's, and CubeCL's on a GPU
/// ([`super::cube`]).
#[backend_extension(Flex, Cube: cfg(any(feature = "gpu-train", feature = "gpu-cuda")), Autodiff)]
pub trait HashGridBackend: Backend {
    /// Features of `points` [N, 3] (in [0, 1]) from `table` [n_entries, F]: [N, n_levels·F].
    fn hashgrid_forward(
        points: FloatTensor<Self>,
        table: FloatTensor<Self>,
        config: HashGridConfig,
    ) -> FloatTensor<Self>;
    /// ∂L/∂table [n_entries, F] from ∂L/∂features [N, n_levels·F].
    fn hashgrid_backward(
        points: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        config: HashGridConfig,
    ) -> FloatTensor<Self>;
}

/// A flex tensor's f32 values, borrowed where they are contiguous (the fused kernels' input).
pub(crate) fn flex_f32(t: &burn::backend::flex::FlexTensor) -> std::borrow::Cow<'_, [f32]> {
    assert_eq!(t.dtype(), DType::F32, "the fused kernels work in f32");
    match t.as_slice::<f32>() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(t.to_contiguous().as_slice::<f32>().expect("contiguous").to_vec()),
    }
}

/// Flat [N·3] values as N points.
pub(super) fn as_points(flat: &[f32]) -> &[[f32; 3]] {
    assert_eq!(flat.len() % 3, 0, "points must be [N, 3]");
    bytemuck::cast_slice(flat)
}

impl HashGridBackend for Flex {
    fn hashgrid_forward(
        points: FloatTensor<Self>,
        table: FloatTensor<Self>,
        config: HashGridConfig,
    ) -> FloatTensor<Self> {
        let grid = HashGrid::new(config);
        let p = flex_f32(&points);
        let t = flex_f32(&table);
        let pts = as_points(&p);
        let mut out = vec![0.0f32; pts.len() * grid.n_output_dims()];
        grid.forward(pts, &t, &mut out);
        burn::backend::flex::FlexTensor::from_data(TensorData::new(out, [pts.len(), grid.n_output_dims()]))
    }

    fn hashgrid_backward(
        points: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        config: HashGridConfig,
    ) -> FloatTensor<Self> {
        let grid = HashGrid::new(config);
        let p = flex_f32(&points);
        let g = flex_f32(&grad_out);
        let mut grad = vec![0.0f32; grid.n_params()];
        grid.backward(as_points(&p), &g, &mut grad);
        burn::backend::flex::FlexTensor::from_data(TensorData::new(
            grad,
            [grid.n_entries as usize, config.n_features_per_level as usize],
        ))
    }
}

#[cfg(any(feature = "gpu-train", feature = "gpu-cuda"))]
impl HashGridBackend for burn_cubecl::CubeBackend {
    fn hashgrid_forward(
        points: FloatTensor<Self>,
        table: FloatTensor<Self>,
        config: HashGridConfig,
    ) -> FloatTensor<Self> {
        super::cube::hashgrid_forward(points, table, config)
    }

    fn hashgrid_backward(
        points: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        config: HashGridConfig,
    ) -> FloatTensor<Self> {
        super::cube::hashgrid_backward(points, grad_out, config)
    }
}

impl<B: Backend + HashGridBackend, C: CheckpointStrategy> HashGridBackend for Autodiff<B, C> {
    fn hashgrid_forward(
        points: FloatTensor<Self>,
        table: FloatTensor<Self>,
        config: HashGridConfig,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct Encode;

        impl<B: Backend + HashGridBackend> Backward<B, 1> for Encode {
            // The points (a constant of the graph) and the layout.
            type State = (B::FloatTensorPrimitive, HashGridConfig);

            fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
                let (points, config) = ops.state;
                unary::<B, _>(ops.parents, ops.node, grads, |grad| {
                    B::hashgrid_backward(points, grad, config)
                });
            }
        }

        let points = points.into_primitive();
        let (table, table_guard) = table.into_parts();
        let out = B::hashgrid_forward(points.clone(), table, config);
        match Encode.prepare::<C>([table_guard]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((points, config), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn hashgrid_backward(
        points: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        config: HashGridConfig,
    ) -> FloatTensor<Self> {
        // Not differentiable itself: computed on the inner backend, returned as a constant.
        let g = B::hashgrid_backward(points.into_primitive(), grad_out.into_primitive(), config);
        <Self as burn::backend::AutodiffBackend>::from_inner(g)
    }
}

/// The fused encoding: `points` [N, 3] in [0, 1], `table` [n_entries, F] → [N, n_levels·F].
pub fn encode(points: Tensor<2>, table: Tensor<2>, config: HashGridConfig) -> Tensor<2> {
    let out = <burn::backend::Dispatch as HashGridBackend>::hashgrid_forward(
        points.into_dispatch(),
        table.into_dispatch(),
        config,
    );
    Tensor::from_dispatch(out)
}

/// The same encoding in stock burn ops (the twin). Integer vertex coordinates are exact in
/// i64, and only the low `log2_hashmap_size` bits of the hash are kept, so the products need
/// not wrap as the kernel's u32 arithmetic does: the masked result is the same.
pub fn encode_plain(points: Tensor<2>, table: Tensor<2>, config: HashGridConfig) -> Tensor<2> {
    let grid = HashGrid::new(config);
    let [n, _] = points.dims();
    let f = config.n_features_per_level as usize;
    let x = points.clamp(0.0, 1.0);
    let mut levels = Vec::with_capacity(grid.levels.len());
    for level in &grid.levels {
        let p = x.clone() * level.scale + 0.5;
        let base = p.clone().floor();
        let frac = p - base.clone();
        let base = base.int();
        let mut acc: Option<Tensor<2>> = None;
        for c in 0..8 {
            let mut w: Option<Tensor<2>> = None;
            let mut v: Vec<Tensor<2, Int>> = Vec::with_capacity(3);
            for d in 0..3 {
                let fd = frac.clone().narrow(1, d, 1);
                let bd = base.clone().narrow(1, d, 1);
                let (wd, vd) = if c & (1 << d) != 0 {
                    (fd, bd + 1)
                } else {
                    (fd.neg() + 1.0, bd)
                };
                w = Some(match w {
                    Some(w) => w * wd,
                    None => wd,
                });
                v.push(vd);
            }
            let index = if level.hashed {
                // Instant-NGP's primes 1, 2,654,435,761 and 805,459,861 in u32 arithmetic. The
                // second is above i32's range, which a GPU backend's 32-bit ints cannot take as
                // a scalar; it is written as its 32-bit two's complement instead. Only the low
                // bits survive the mask, and they are the same whether the product is taken in
                // 64 bits (the CPU) or wraps in 32 (a GPU).
                let h = (v[0].clone() * 1i64)
                    .bitwise_xor(v[1].clone() * (2_654_435_761u32 as i32 as i64))
                    .bitwise_xor(v[2].clone() * 805_459_861i64);
                h.bitwise_and_scalar((level.size - 1) as i64)
            } else {
                let r = level.resolution as i64;
                let c: Vec<Tensor<2, Int>> = v.into_iter().map(|t| t.clamp_max(r - 1)).collect();
                c[0].clone() + c[1].clone() * r + c[2].clone() * (r * r)
            } + level.offset as i64;
            let rows = table.clone().select(0, index.reshape([n]));
            let term = rows * w.expect("three axes");
            acc = Some(match acc {
                Some(a) => a + term,
                None => term,
            });
        }
        levels.push(acc.expect("eight corners"));
    }
    let out = Tensor::cat(levels, 1);
    debug_assert_eq!(out.dims(), [n, grid.levels.len() * f]);
    out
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

    /// Output and table gradient of `encode_fn` for L = Σ out · g.
    fn run(
        encode_fn: fn(Tensor<2>, Tensor<2>, HashGridConfig) -> Tensor<2>,
        config: HashGridConfig,
        points: &[f32],
        table: &[f32],
        g: &[f32],
    ) -> (Vec<f32>, Vec<f32>) {
        let device = Device::flex().autodiff();
        let grid = HashGrid::new(config);
        let n = points.len() / 3;
        let f = config.n_features_per_level as usize;
        let p = Tensor::<2>::from_data(TensorData::new(points.to_vec(), [n, 3]), &device);
        let t = Tensor::<2>::from_data(TensorData::new(table.to_vec(), [grid.n_entries as usize, f]), &device)
            .require_grad();
        let gt = Tensor::<2>::from_data(TensorData::new(g.to_vec(), [n, grid.n_output_dims()]), &device);
        let out = encode_fn(p, t.clone(), config);
        let loss = (out.clone() * gt).sum();
        let grads = loss.backward();
        let grad = t.grad(&grads).expect("the table is differentiated");
        let v = |x: Tensor<2>| x.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        (v(out.inner()), v(grad))
    }

    #[test]
    fn fused_kernel_matches_its_plain_twin_in_outputs_and_gradients() {
        // Dense and hashed levels, 2 and 4 features, points on and off the cube's faces.
        for (config, seed) in [
            (HashGridConfig::with_finest(8, 2, 12, 4, 128.0), 1),
            (HashGridConfig::with_finest(5, 4, 10, 8, 64.0), 2),
            (HashGridConfig::ngp(512.0), 3),
        ] {
            let grid = HashGrid::new(config);
            assert!(grid.levels.iter().any(|l| l.hashed) && grid.levels.iter().any(|l| !l.hashed));
            let n = 500;
            let mut points = random(3 * n, seed, -0.05, 1.05);
            points[..6].copy_from_slice(&[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
            let table = random(grid.n_params(), seed + 10, -1.0, 1.0);
            let g = random(n * grid.n_output_dims(), seed + 20, -1.0, 1.0);
            let (out_f, grad_f) = run(encode, config, &points, &table, &g);
            let (out_p, grad_p) = run(encode_plain, config, &points, &table, &g);
            assert!(
                max_abs_diff(&out_f, &out_p) <= 1e-5,
                "outputs differ: {}",
                max_abs_diff(&out_f, &out_p)
            );
            assert!(
                max_abs_diff(&grad_f, &grad_p) <= 1e-5,
                "gradients differ: {}",
                max_abs_diff(&grad_f, &grad_p)
            );
            // The gradient reaches many entries (the comparison is not over zeros).
            assert!(grad_f.iter().filter(|v| **v != 0.0).count() > 2 * n);
            // And the forward equals the kernel called directly on slices.
            let mut direct = vec![0.0; n * grid.n_output_dims()];
            grid.forward(bytemuck::cast_slice(&points), &table, &mut direct);
            assert_eq!(out_f, direct);
        }
    }
}
