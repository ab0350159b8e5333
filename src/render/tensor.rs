//! Compositing as tensor operations, for training: the weights of [B, S] densities over [B, S]
//! intervals, differentiable (REFERENCE §1, the same sums [`super::composite`] makes per ray).

use burn::tensor::Tensor;

/// α = 1 − exp(−σδ) of densities times their intervals, any shape.
pub fn alpha(sigma_delta: Tensor<2>) -> Tensor<2> {
    -(sigma_delta.neg().exp()) + 1.0
}

/// Compositing weights of [B, S] densities over [B, S] intervals: (α, w = T·α, T after the last).
/// T_i = exp(−Σ_{j<i} σ_j δ_j) exactly, with no log of 1 − α.
/// # Shapes
/// `sigma`, `delta`: [B, S]; returns α [B, S], w [B, S], T [B, 1].
pub fn weights(sigma: Tensor<2>, delta: Tensor<2>) -> (Tensor<2>, Tensor<2>, Tensor<2>) {
    let sd = sigma * delta;
    let cum = sd.clone().cumsum(1);
    let [b, s] = cum.dims();
    let alpha = alpha(sd.clone());
    let t_before = (-(cum.clone() - sd)).exp();
    let t_after = (-cum.narrow(1, s - 1, 1)).exp().reshape([b, 1]);
    (alpha.clone(), t_before * alpha, t_after)
}
