//! The U-Net's convolutions on the CPU as one backend extension with a hand-written backward
//! pass, beside burn's own `Conv2d` (the twin it is tested against, and what every other device
//! runs).
//!
//! Why: burn-flex's convolution converts to NHWC and builds its im2col tile by tile, and burn's
//! generic backward takes the weight gradient as a second convolution whose kernel is the
//! output gradient (32×32 at the plan's top level, one narrow product per input channel). Here
//! one im2col of the whole batch, [C_in·k², S·H_o·W_o], serves three matrix products (gemm, the
//! crate burn-flex itself uses):
//!
//! - forward: y = W · col, W the weight [C_out, C_in·k²] as it is stored;
//! - ∂W = ∂y · colᵀ, ∂b = Σ ∂y, ∂col = Wᵀ · ∂y, scattered back to ∂x (col2im).
//!
//! The batch is one product's columns, so the 4² and 8² levels still give the kernel a wide
//! matrix. gemm splits its work over output tiles, never along the sum, so the result does not
//! depend on the number of threads (the reconstruction test checks this end to end).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::Autodiff;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Flex};
use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
use burn::tensor::{Device, Tensor, TensorData};
use rayon::prelude::*;

use crate::field::encoding::flex_f32;

/// One convolution's shapes: `batch` inputs [C_in, h, w], a square kernel `k` with `stride`
/// and zero padding `pad` on every side, no dilation, no groups.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvShape {
    pub batch: usize,
    pub c_in: usize,
    pub c_out: usize,
    pub h: usize,
    pub w: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
}

impl ConvShape {
    pub fn h_out(&self) -> usize {
        (self.h + 2 * self.pad - self.k) / self.stride + 1
    }

    pub fn w_out(&self) -> usize {
        (self.w + 2 * self.pad - self.k) / self.stride + 1
    }

    /// Output positions per input.
    fn spatial_out(&self) -> usize {
        self.h_out() * self.w_out()
    }

    /// im2col rows: C_in·k².
    fn rows(&self) -> usize {
        self.c_in * self.k * self.k
    }

    /// im2col columns: every output position of the batch.
    fn cols(&self) -> usize {
        self.batch * self.spatial_out()
    }

    /// The input coordinate that output coordinate `o` reads at kernel offset `kk`, if it lies
    /// inside a side of length `n` (else the padding's zero).
    #[inline]
    fn source(&self, o: usize, kk: usize, n: usize) -> Option<usize> {
        (o * self.stride + kk).checked_sub(self.pad).filter(|&i| i < n)
    }

    /// The range of output coordinates (of `n_out`) whose source at offset `kk` lies inside a
    /// side of length `n`.
    fn valid(&self, kk: usize, n: usize, n_out: usize) -> std::ops::Range<usize> {
        let lo = (0..n_out).find(|&o| self.source(o, kk, n).is_some()).unwrap_or(n_out);
        let hi = (lo..n_out)
            .rev()
            .find(|&o| self.source(o, kk, n).is_some())
            .map_or(lo, |o| o + 1);
        lo..hi
    }
}

fn parallelism() -> gemm::Parallelism {
    match rayon::current_num_threads() {
        0 | 1 => gemm::Parallelism::None,
        n => gemm::Parallelism::Rayon(n),
    }
}

/// dst [m, n] (row stride `dst_rs`) = (dst if `accumulate`) + lhs · rhs, each operand given by
/// its row and column strides.
#[allow(clippy::too_many_arguments)]
fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    lhs: &[f32],
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: &[f32],
    (rhs_rs, rhs_cs): (usize, usize),
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(dst.len() >= m * n);
    assert!(k == 0 || lhs.len() > (m - 1) * lhs_rs + (k - 1) * lhs_cs);
    assert!(k == 0 || rhs.len() > (k - 1) * rhs_rs + (n - 1) * rhs_cs);
    // SAFETY: the asserts above keep every index gemm forms inside the three slices; dst does
    // not alias the operands (a &mut and two & of the same call).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism(),
        );
    }
}

/// The batch's im2col: row (c, ky, kx), column (b, oy, ox) holds x[b, c, oy·s + ky − p,
/// ox·s + kx − p] (0 in the padding). `x` is [S, C_in, h, w].
pub fn im2col(s: &ConvShape, x: &[f32]) -> Vec<f32> {
    let (ho, wo, so, cols) = (s.h_out(), s.w_out(), s.spatial_out(), s.cols());
    assert_eq!(x.len(), s.batch * s.c_in * s.h * s.w, "input is not [S, C_in, h, w]");
    let mut col = vec![0.0f32; s.rows() * cols];
    col.par_chunks_mut(s.k * s.k * cols).enumerate().for_each(|(c, rows)| {
        for ky in 0..s.k {
            let oys = s.valid(ky, s.h, ho);
            for kx in 0..s.k {
                let oxs = s.valid(kx, s.w, wo);
                let row = &mut rows[(ky * s.k + kx) * cols..][..cols];
                for b in 0..s.batch {
                    let plane = &x[(b * s.c_in + c) * s.h * s.w..][..s.h * s.w];
                    let out = &mut row[b * so..][..so];
                    for oy in oys.clone() {
                        let src = &plane[(oy * s.stride + ky - s.pad) * s.w..][..s.w];
                        let dst = &mut out[oy * wo..][..wo];
                        let ix0 = oxs.start * s.stride + kx - s.pad;
                        if s.stride == 1 {
                            dst[oxs.clone()].copy_from_slice(&src[ix0..ix0 + oxs.len()]);
                        } else {
                            for (j, ox) in oxs.clone().enumerate() {
                                dst[ox] = src[ix0 + j * s.stride];
                            }
                        }
                    }
                }
            }
        }
    });
    col
}

/// The adjoint of [`im2col`]: every column entry added back to the input position it was read
/// from, [S, C_in, h, w].
pub fn col2im(s: &ConvShape, col: &[f32]) -> Vec<f32> {
    let (ho, wo, so, cols) = (s.h_out(), s.w_out(), s.spatial_out(), s.cols());
    assert_eq!(col.len(), s.rows() * cols);
    let hw = s.h * s.w;
    // One task per input plane (b, c), summing what its channel's rows read from it.
    let mut dx = vec![0.0f32; s.batch * s.c_in * hw];
    dx.par_chunks_mut(hw).enumerate().for_each(|(i, plane)| {
        let (b, c) = (i / s.c_in, i % s.c_in);
        let rows = &col[c * s.k * s.k * cols..][..s.k * s.k * cols];
        for ky in 0..s.k {
            let oys = s.valid(ky, s.h, ho);
            for kx in 0..s.k {
                let oxs = s.valid(kx, s.w, wo);
                let src = &rows[(ky * s.k + kx) * cols + b * so..][..so];
                for oy in oys.clone() {
                    let dst = &mut plane[(oy * s.stride + ky - s.pad) * s.w..][..s.w];
                    let ix0 = oxs.start * s.stride + kx - s.pad;
                    for (j, ox) in oxs.clone().enumerate() {
                        dst[ix0 + j * s.stride] += src[oy * wo + ox];
                    }
                }
            }
        }
    });
    dx
}

/// y [S, C_out, h_o, w_o] of `x` [S, C_in, h, w], `weight` [C_out, C_in, k, k], `bias` [C_out].
pub fn forward(s: &ConvShape, x: &[f32], weight: &[f32], bias: &[f32]) -> Vec<f32> {
    assert_eq!(weight.len(), s.c_out * s.rows(), "weight is not [C_out, C_in, k, k]");
    assert_eq!(bias.len(), s.c_out, "bias is not [C_out]");
    let (rows, cols, so) = (s.rows(), s.cols(), s.spatial_out());
    let col = im2col(s, x);
    let mut y = vec![0.0f32; s.c_out * cols];
    matmul(s.c_out, cols, rows, &mut y, false, weight, (rows, 1), &col, (cols, 1));
    // [C_out, S·so] → [S, C_out, so], adding the bias.
    let mut out = vec![0.0f32; s.batch * s.c_out * so];
    out.par_chunks_mut(so).enumerate().for_each(|(i, dst)| {
        let (b, o) = (i / s.c_out, i % s.c_out);
        let src = &y[o * cols + b * so..][..so];
        for (d, v) in dst.iter_mut().zip(src) {
            *d = v + bias[o];
        }
    });
    out
}

/// (∂x, ∂weight, ∂bias) from ∂y [S, C_out, h_o, w_o]; ∂x only when `want_x` (else empty).
pub fn backward(
    s: &ConvShape,
    x: &[f32],
    weight: &[f32],
    grad_out: &[f32],
    want_x: bool,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (rows, cols, so) = (s.rows(), s.cols(), s.spatial_out());
    assert_eq!(
        grad_out.len(),
        s.batch * s.c_out * so,
        "output gradient is not [S, C_out, h_o, w_o]"
    );
    // ∂y as [C_out, S·so], the layout of the forward product.
    let mut dy = vec![0.0f32; s.c_out * cols];
    dy.par_chunks_mut(cols).enumerate().for_each(|(o, dst)| {
        for b in 0..s.batch {
            dst[b * so..][..so].copy_from_slice(&grad_out[(b * s.c_out + o) * so..][..so]);
        }
    });
    let db: Vec<f32> = dy.par_chunks(cols).map(|r| r.iter().sum()).collect();
    let col = im2col(s, x);
    let mut dw = vec![0.0f32; s.c_out * rows];
    // ∂W [C_out, rows] = ∂y [C_out, cols] · colᵀ [cols, rows].
    matmul(s.c_out, rows, cols, &mut dw, false, &dy, (cols, 1), &col, (1, cols));
    let dx = if want_x {
        // ∂col [rows, cols] = Wᵀ [rows, C_out] · ∂y [C_out, cols].
        let mut dcol = col;
        matmul(rows, cols, s.c_out, &mut dcol, false, weight, (1, rows), &dy, (cols, 1));
        col2im(s, &dcol)
    } else {
        Vec::new()
    };
    (dx, dw, db)
}

/// Backends that run the U-Net's convolutions through [`forward`] and [`backward`]: the CPU.
#[backend_extension(Flex, Autodiff)]
pub trait ConvBackend: Backend {
    /// y [S, C_out, h_o, w_o] of `x` [S, C_in, h, w], `weight` [C_out, C_in, k, k], `bias` [C_out].
    fn unet_conv_forward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        shape: ConvShape,
    ) -> FloatTensor<Self>;
    /// (∂x, ∂weight, ∂bias) from ∂y; ∂x only when `want_x` (else an empty tensor).
    fn unet_conv_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        shape: ConvShape,
        want_x: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

fn flex_tensor<const D: usize>(v: Vec<f32>, shape: [usize; D]) -> burn::backend::flex::FlexTensor {
    burn::backend::flex::FlexTensor::from_data(TensorData::new(v, shape))
}

impl ConvBackend for Flex {
    fn unet_conv_forward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        s: ConvShape,
    ) -> FloatTensor<Self> {
        let y = forward(&s, &flex_f32(&x), &flex_f32(&weight), &flex_f32(&bias));
        flex_tensor(y, [s.batch, s.c_out, s.h_out(), s.w_out()])
    }

    fn unet_conv_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        s: ConvShape,
        want_x: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (dx, dw, db) = backward(&s, &flex_f32(&x), &flex_f32(&weight), &flex_f32(&grad_out), want_x);
        let dx_shape = if want_x { [s.batch, s.c_in, s.h, s.w] } else { [0; 4] };
        (
            flex_tensor(dx, dx_shape),
            flex_tensor(dw, [s.c_out, s.c_in, s.k, s.k]),
            flex_tensor(db, [s.c_out]),
        )
    }
}

impl<B: Backend + ConvBackend, C: CheckpointStrategy> ConvBackend for Autodiff<B, C> {
    fn unet_conv_forward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        shape: ConvShape,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct Conv;

        impl<B: Backend + ConvBackend> Backward<B, 3> for Conv {
            // The input and weight as they were, and the shapes.
            type State = (B::FloatTensorPrimitive, B::FloatTensorPrimitive, ConvShape);

            fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
                let (x, weight, shape) = ops.state;
                let grad = grads.consume::<B>(&ops.node);
                let [x_node, w_node, b_node] = ops.parents;
                // An input that is not tracked (the codes in the U-Net's own training) needs no
                // ∂x: no Wᵀ·∂y product, no col2im.
                let (gx, gw, gb) = B::unet_conv_backward(x, weight, grad, shape, x_node.is_some());
                if let Some(node) = x_node {
                    grads.register::<B>(node.id, gx);
                }
                if let Some(node) = w_node {
                    grads.register::<B>(node.id, gw);
                }
                if let Some(node) = b_node {
                    grads.register::<B>(node.id, gb);
                }
            }
        }

        let (x, x_guard) = x.into_parts();
        let (weight, w_guard) = weight.into_parts();
        let (bias, b_guard) = bias.into_parts();
        let out = B::unet_conv_forward(x.clone(), weight.clone(), bias, shape);
        match Conv
            .prepare::<C>([x_guard, w_guard, b_guard])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish((x, weight, shape), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn unet_conv_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        shape: ConvShape,
        want_x: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        // Not differentiable itself: computed on the inner backend, returned as constants.
        let (gx, gw, gb) = B::unet_conv_backward(
            x.into_primitive(),
            weight.into_primitive(),
            grad_out.into_primitive(),
            shape,
            want_x,
        );
        (
            <Self as burn::backend::AutodiffBackend>::from_inner(gx),
            <Self as burn::backend::AutodiffBackend>::from_inner(gw),
            <Self as burn::backend::AutodiffBackend>::from_inner(gb),
        )
    }
}

/// The kernel's shape for `conv` applied to `x`, if the kernel computes it: a square kernel with
/// equal strides, zero padding of k/2 on every side, no dilation or groups, and a bias (every
/// convolution of the U-Net).
fn fused_shape(conv: &Conv2d, dims: [usize; 4]) -> Option<ConvShape> {
    let [k, kw] = conv.kernel_size;
    let [sy, sx] = conv.stride;
    let pad = k / 2;
    let padded = conv.padding == PaddingConfig2d::Explicit(pad, pad, pad, pad);
    let [c_out, c_in, _, _] = conv.weight.dims();
    let plain = k == kw && sy == sx && conv.dilation == [1, 1] && conv.groups == 1 && conv.bias.is_some();
    (plain && padded && dims[1] == c_in && dims[2] + 2 * pad >= k && dims[3] + 2 * pad >= k).then_some(ConvShape {
        batch: dims[0],
        c_in,
        c_out,
        h: dims[2],
        w: dims[3],
        k,
        stride: sy,
        pad,
    })
}

/// Which convolution the U-Net runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvImpl {
    /// [`conv2d`]: the kernel on the CPU, burn's `Conv2d` elsewhere (the default).
    Fused,
    /// burn's `Conv2d` everywhere (the twin, and the benchmark's baseline).
    Plain,
}

impl ConvImpl {
    pub fn conv(self, conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
        match self {
            ConvImpl::Fused => conv2d(conv, x),
            ConvImpl::Plain => conv.forward(x),
        }
    }
}

/// `conv` applied to `x`: through the kernel on the CPU, through burn's `Conv2d` elsewhere (or
/// for a shape the kernel does not take).
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    match fused_shape(conv, x.dims()) {
        Some(shape) if x.device() == Device::flex() => {
            let bias = conv.bias.as_ref().expect("fused_shape checked the bias").val();
            let out = <burn::backend::Dispatch as ConvBackend>::unet_conv_forward(
                x.into_dispatch(),
                conv.weight.val().into_dispatch(),
                bias.into_dispatch(),
                shape,
            );
            Tensor::from_dispatch(out)
        }
        _ => conv.forward(x),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::Tensor;

    use crate::rng::Stream;

    fn values(n: usize, seed: u64) -> Vec<f32> {
        let s = Stream::new(seed, 0xc0, 0xf1, 0);
        (0..n).map(|i| 2.0 * s.uniform(i as u64) - 1.0).collect()
    }

    fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().convert::<f32>().try_into_vec().unwrap()
    }

    /// The largest |a − b| relative to the largest |b| (the U-Net's twin test uses it too).
    pub(crate) fn rel_err(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert!(scale > 0.0, "a comparison of zeros tests nothing");
        a.iter().zip(b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs())) / scale
    }

    /// A conv of the U-Net's kind with seeded weights on `device`.
    fn conv(c_in: usize, c_out: usize, k: usize, stride: usize, device: &Device) -> Conv2d {
        let pad = k / 2;
        let mut c = Conv2dConfig::new([c_in, c_out], [k, k])
            .with_stride([stride, stride])
            .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
            .init(device);
        let n = c_out * c_in * k * k;
        c.weight = burn::module::Param::from_tensor(Tensor::from_data(
            TensorData::new(values(n, 1), [c_out, c_in, k, k]),
            device,
        ));
        c.bias = Some(burn::module::Param::from_tensor(Tensor::from_data(
            TensorData::new(values(c_out, 2), [c_out]),
            device,
        )));
        c
    }

    /// The kernel and burn's Conv2d (the twin) agree to 1e-5 in values and in all three
    /// gradients, at every shape the U-Net uses: 3×3 with stride 1 and 2 (even and odd sides),
    /// 1×1, a batch of one and of several.
    #[test]
    fn the_kernel_matches_burns_conv2d_in_values_and_gradients() {
        let device = Device::flex().autodiff();
        for &(batch, c_in, c_out, side, k, stride) in &[
            (3, 5, 7, 9, 3, 1),
            (2, 4, 6, 8, 3, 2),
            (2, 4, 6, 7, 3, 2),
            (1, 18, 32, 32, 3, 1),
            (4, 64, 64, 4, 3, 1),
            (3, 6, 12, 5, 1, 1),
            (1, 8, 24, 4, 1, 1),
        ] {
            let c = conv(c_in, c_out, k, stride, &device);
            let n = batch * c_in * side * side;
            let x_data = TensorData::new(values(n, 3), [batch, c_in, side, side]);
            let x = Tensor::<4>::from_data(x_data.clone(), &device).require_grad();
            let x_twin = Tensor::<4>::from_data(x_data, &device).require_grad();
            let y = conv2d(&c, x.clone());
            let y_twin = c.forward(x_twin.clone());
            assert_eq!(y.dims(), y_twin.dims());
            let what = format!("batch {batch}, {c_in}→{c_out}, side {side}, k {k}, stride {stride}");
            let e = rel_err(&to_vec(y.clone()), &to_vec(y_twin.clone()));
            assert!(e < 1e-5, "{what}: values differ by {e}");
            // A loss that weighs every output differently.
            let m = y.dims().iter().product();
            let wts = Tensor::<4>::from_data(TensorData::new(values(m, 4), y.dims()), &device);
            let g = (y * wts.clone()).sum().backward();
            let g_twin = (y_twin * wts).sum().backward();
            let pairs = [
                ("x", to_vec(x.grad(&g).unwrap()), to_vec(x_twin.grad(&g_twin).unwrap())),
                (
                    "weight",
                    to_vec(c.weight.val().grad(&g).unwrap()),
                    to_vec(c.weight.val().grad(&g_twin).unwrap()),
                ),
                (
                    "bias",
                    to_vec(c.bias.as_ref().unwrap().val().grad(&g).unwrap()),
                    to_vec(c.bias.as_ref().unwrap().val().grad(&g_twin).unwrap()),
                ),
            ];
            for (name, ours, twin) in pairs {
                let e = rel_err(&ours, &twin);
                assert!(e < 1e-5, "{what}: ∂{name} differs by {e}");
            }
        }
    }

    #[test]
    fn an_untracked_input_still_gives_the_weight_and_bias_gradients() {
        // The U-Net's own steps differentiate its weights only (the codes are constants): the
        // backward then skips ∂x, and ∂W and ∂b are the twin's.
        let device = Device::flex().autodiff();
        let c = conv(5, 7, 3, 1, &device);
        let x_data = TensorData::new(values(2 * 5 * 6 * 6, 7), [2, 5, 6, 6]);
        let x = Tensor::<4>::from_data(x_data, &device);
        let wts = Tensor::<4>::from_data(TensorData::new(values(2 * 7 * 36, 8), [2, 7, 6, 6]), &device);
        let g = (conv2d(&c, x.clone()) * wts.clone()).sum().backward();
        let g_twin = (c.forward(x) * wts).sum().backward();
        let weight = |g| to_vec(c.weight.val().grad(g).unwrap());
        let bias = |g| to_vec(c.bias.as_ref().unwrap().val().grad(g).unwrap());
        assert!(rel_err(&weight(&g), &weight(&g_twin)) < 1e-5);
        assert!(rel_err(&bias(&g), &bias(&g_twin)) < 1e-5);
    }

    #[test]
    fn col2im_is_the_adjoint_of_im2col() {
        // <im2col(x), c> = <x, col2im(c)> for random x and c, with stride 2 and padding.
        let s = ConvShape {
            batch: 2,
            c_in: 3,
            c_out: 1,
            h: 7,
            w: 6,
            k: 3,
            stride: 2,
            pad: 1,
        };
        let x = values(2 * 3 * 7 * 6, 5);
        let col = im2col(&s, &x);
        let c = values(col.len(), 6);
        let lhs: f64 = col.iter().zip(&c).map(|(a, b)| (a * b) as f64).sum();
        let back = col2im(&s, &c);
        let rhs: f64 = x.iter().zip(&back).map(|(a, b)| (a * b) as f64).sum();
        assert!((lhs - rhs).abs() < 1e-4 * lhs.abs().max(1.0), "{lhs} vs {rhs}");
    }

    #[test]
    fn other_devices_and_other_shapes_take_burns_conv2d() {
        let device = Device::flex();
        let mut c = conv(4, 4, 3, 1, &device);
        assert!(fused_shape(&c, [1, 4, 8, 8]).is_some());
        c.padding = PaddingConfig2d::Valid;
        assert!(fused_shape(&c, [1, 4, 8, 8]).is_none(), "only the U-Net's k/2 padding");
        let c = conv(4, 4, 3, 1, &device);
        assert!(
            fused_shape(&c, [1, 5, 8, 8]).is_none(),
            "channels must match the weight"
        );
    }
}
