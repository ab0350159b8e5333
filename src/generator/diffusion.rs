//! The generator's diffusion prior as SSDNeRF's code runs it for cars (docs/generator.md,
//! `lib/models/diffusions/gaussian_diffusion.py`, `losses/ddpm_loss.py`): a linear β schedule,
//! v-prediction, the SNR loss weight over a running normaliser, DDIM with η = 0, and the
//! guidance step that reconstruction takes on x̂₀.
//!
//! The schedule is f64, as numpy computes it; tensors receive its numbers per sample as
//! [S, 1, 1, 1] factors. A code batch is [S, C, H, W] (a triplane seen as 18 channels).

use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

/// Where the prior's diffusion runs. SSDNeRF diffuses the planes themselves (`centre`
/// false, `scale` 1). `centre` subtracts the training codes' exact running mean first, and
/// `scale` divides what is left (LDM's fixed latent scale): the prior then works on unit-sized
/// residuals, and a U-Net that has learned nothing yet returns the mean code rather than
/// noise.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorSpace {
    pub centre: bool,
    pub scale: f32,
}

impl Default for PriorSpace {
    fn default() -> PriorSpace {
        PriorSpace {
            centre: false,
            scale: 1.0,
        }
    }
}

impl PriorSpace {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return Err(format!("prior_space.scale must be positive, not {}", self.scale));
        }
        Ok(())
    }
}

/// A [`PriorSpace`] with the mean it centres on: maps planes [S, C, R, R] to the prior's
/// space and back.
#[derive(Clone, Debug)]
pub struct CodeNorm {
    /// The mean planes, flat, or none when the space is not centred.
    mean: Option<Vec<f32>>,
    shape: [usize; 3],
    scale: f32,
}

impl CodeNorm {
    /// `mean`: the training codes' mean planes, flat, of a code's `shape` [C, R, R] (used when
    /// `space.centre`). The map works on any device.
    pub fn new(space: PriorSpace, mean: &[f32], shape: [usize; 3]) -> CodeNorm {
        CodeNorm {
            mean: space.centre.then(|| mean.to_vec()),
            shape,
            scale: space.scale,
        }
    }

    fn mean_on(&self, device: &Device) -> Option<Tensor<4>> {
        let [c, h, w] = self.shape;
        self.mean
            .as_ref()
            .map(|m| Tensor::<4>::from_data(TensorData::new(m.clone(), [1, c, h, w]), device))
    }

    /// (planes − mean) / scale.
    pub fn to_prior(&self, planes: Tensor<4>) -> Tensor<4> {
        let centred = match self.mean_on(&planes.device()) {
            Some(m) => planes - m,
            None => planes,
        };
        if self.scale == 1.0 {
            centred
        } else {
            centred / self.scale
        }
    }

    /// mean + scale · x.
    pub fn to_planes(&self, x: Tensor<4>) -> Tensor<4> {
        let scaled = if self.scale == 1.0 { x } else { x * self.scale };
        match self.mean_on(&scaled.device()) {
            Some(m) => scaled + m,
            None => scaled,
        }
    }

    /// The planes of x, clamped to ±`clip` (the code range).
    pub fn planes_of(&self, x: Tensor<4>, clip: f32) -> Tensor<4> {
        self.to_planes(x).clamp(-clip, clip)
    }

    /// x whose planes are clamped to ±`clip` (the code range): SSDNeRF's clamp of x̂₀.
    pub fn clamp(&self, x: Tensor<4>, clip: f32) -> Tensor<4> {
        if self.mean.is_none() && self.scale == 1.0 {
            return x.clamp(-clip, clip);
        }
        self.to_prior(self.to_planes(x).clamp(-clip, clip))
    }
}

/// β_t and ᾱ_t = Π_{s ≤ t} (1 − β_s) for t = 0..T−1.
#[derive(Clone, Debug)]
pub struct Schedule {
    pub betas: Vec<f64>,
    pub alphas_bar: Vec<f64>,
}

impl Schedule {
    /// β linear from `beta_0` to `beta_last` over `n` steps, both scaled by 1000/n as SSDNeRF's
    /// `linear_beta_schedule` does, with numpy's `linspace` arithmetic (start + i·step, the last
    /// value exactly the end) and `cumprod`'s running product, so the f64 bits are numpy's.
    pub fn linear(n: usize, beta_0: f64, beta_last: f64) -> Schedule {
        assert!(n >= 2, "a schedule needs two steps or more");
        let scale = 1000.0 / n as f64;
        let (b0, b1) = (beta_0 * scale, beta_last * scale);
        let step = (b1 - b0) / (n - 1) as f64;
        let mut betas: Vec<f64> = (0..n).map(|i| i as f64 * step + b0).collect();
        betas[n - 1] = b1;
        let mut alphas_bar = Vec::with_capacity(n);
        let mut prod = 1.0f64;
        for b in &betas {
            prod *= 1.0 - b;
            alphas_bar.push(prod);
        }
        Schedule { betas, alphas_bar }
    }

    /// SSDNeRF's: 1000 steps, β from 1e-4 to 2e-2.
    pub fn ssdnerf() -> Schedule {
        Schedule::linear(1000, 1e-4, 2e-2)
    }

    /// T, the number of training timesteps.
    pub fn steps(&self) -> usize {
        self.betas.len()
    }

    /// ᾱ at `t`, or 1 before the first step (`None`: where DDIM's last step lands).
    pub fn alpha_bar(&self, t: Option<usize>) -> f64 {
        t.map_or(1.0, |t| self.alphas_bar[t])
    }

    /// √ᾱ_t, the signal's factor in x_t.
    pub fn signal(&self, t: usize) -> f64 {
        self.alphas_bar[t].sqrt()
    }

    /// σ_t = √(1 − ᾱ_t), the noise's factor in x_t.
    pub fn sigma(&self, t: usize) -> f64 {
        (1.0 - self.alphas_bar[t]).sqrt()
    }

    /// SSDNeRF's loss weight in v mode (`SNRWeightedTimeStepSampler`): SNR^ω · (1 − ᾱ) with
    /// SNR = ᾱ/(1 − ᾱ); at ω = 0.5 it is √(ᾱ(1 − ᾱ)).
    pub fn v_loss_weight(&self, t: usize, omega: f64) -> f64 {
        let ab = self.alphas_bar[t];
        (ab / (1.0 - ab)).powf(omega) * (1.0 - ab)
    }
}

/// DDIM's timesteps as SSDNeRF takes them: `torch.arange(T − 1, −1, −T/n).long()`, whose
/// values are computed in f64, stored as f32 (torch's default dtype) and truncated. 50 of 1000
/// steps give 999, 979, …, 19; 75 give 999, 985, 972, …, 25, 12.
pub fn ddim_timesteps(train_steps: usize, n: usize) -> Vec<usize> {
    assert!(
        n >= 1 && n <= train_steps,
        "DDIM takes 1 to {train_steps} steps, not {n}"
    );
    let step = -(train_steps as f64 / n as f64);
    let start = (train_steps - 1) as f64;
    // arange's length: ceil((end − start)/step).
    let len = ((-1.0 - start) / step).ceil() as usize;
    (0..len).map(|i| ((start + step * i as f64) as f32) as usize).collect()
}

/// Per-sample factors as a [S, 1, 1, 1] tensor.
fn factors(values: impl Iterator<Item = f64>, device: &Device) -> Tensor<4> {
    let v: Vec<f32> = values.map(|x| x as f32).collect();
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n, 1, 1, 1]), device)
}

/// x_t = √ᾱ_t · x₀ + σ_t · ε, with `t` per sample.
pub fn q_sample(s: &Schedule, x0: Tensor<4>, eps: Tensor<4>, t: &[usize]) -> Tensor<4> {
    let device = x0.device();
    x0 * factors(t.iter().map(|&t| s.signal(t)), &device) + eps * factors(t.iter().map(|&t| s.sigma(t)), &device)
}

/// The v-prediction target v = √ᾱ_t · ε − σ_t · x₀.
pub fn v_target(s: &Schedule, x0: Tensor<4>, eps: Tensor<4>, t: &[usize]) -> Tensor<4> {
    let device = x0.device();
    eps * factors(t.iter().map(|&t| s.signal(t)), &device) - x0 * factors(t.iter().map(|&t| s.sigma(t)), &device)
}

/// x̂₀ from a predicted v: √ᾱ_t · x_t − σ_t · v̂ (exact for the true v, since ᾱ + σ² = 1).
pub fn x0_from_v(s: &Schedule, xt: Tensor<4>, v: Tensor<4>, t: &[usize]) -> Tensor<4> {
    let device = xt.device();
    xt * factors(t.iter().map(|&t| s.signal(t)), &device) - v * factors(t.iter().map(|&t| s.sigma(t)), &device)
}

/// One DDIM step with η = 0 from x_t to x at `t_prev` (`None` after the last step):
/// ε̂ = (x_t − √ᾱ_t x̂₀)/σ_t, x_prev = √ᾱ_prev · x̂₀ + √(1 − ᾱ_prev) · ε̂.
pub fn ddim_step(s: &Schedule, xt: Tensor<4>, x0: Tensor<4>, t: usize, t_prev: Option<usize>) -> Tensor<4> {
    let ab_prev = s.alpha_bar(t_prev);
    let eps = (xt - x0.clone() * s.signal(t) as f32) / s.sigma(t) as f32;
    x0 * ab_prev.sqrt() as f32 + eps * (1.0 - ab_prev).sqrt() as f32
}

/// The guidance step of SSDNeRF's `pred_x_0`: x̂₀ − g · σ_t^(2 − 2p) · √ᾱ_t^(2p − 1) · gain,
/// where g is the rendering loss's gradient with respect to x_t (or x̂₀) and p the SNR weight
/// power (0.5 for cars, which leaves g · σ_t · gain), clamped to `clip` as SSDNeRF does.
pub fn guide_x0(s: &Schedule, x0: Tensor<4>, grad: Tensor<4>, t: usize, gain: f64, power: f64, clip: f32) -> Tensor<4> {
    let k = s.sigma(t).powf(2.0 - 2.0 * power) * s.signal(t).powf(2.0 * power - 1.0) * gain;
    (x0 - grad * k as f32).clamp(-clip, clip)
}

/// SSDNeRF's diffusion loss (`DDPMMSELossMod` with `scale_norm`): per sample 0.5 · mean((v̂ − v)²)
/// times the v weight of its t and `weight_scale`, averaged over the batch and divided by a
/// running mean of mean(x₀²), which training updates before dividing.
#[derive(Clone, Debug, PartialEq)]
pub struct DiffusionLoss {
    /// ω of the SNR weight (0.5).
    pub omega: f64,
    /// c_diff, 4 in training and 1 in reconstruction's fine-tuning.
    pub weight_scale: f64,
    pub momentum: f64,
    /// The running normaliser; starts at 1.
    pub norm: f64,
}

impl Default for DiffusionLoss {
    fn default() -> DiffusionLoss {
        DiffusionLoss {
            omega: 0.5,
            weight_scale: 4.0,
            momentum: 0.001,
            norm: 1.0,
        }
    }
}

impl DiffusionLoss {
    /// Moves the normaliser towards mean(x₀²) of this batch (training only).
    pub fn update_norm(&mut self, x0_mean_square: f64) {
        self.norm = (1.0 - self.momentum) * self.norm + self.momentum * x0_mean_square;
    }

    /// The loss of predictions `v_pred` against targets `v` [S, C, H, W] at timesteps `t`.
    pub fn loss(&self, s: &Schedule, v_pred: Tensor<4>, v: Tensor<4>, t: &[usize]) -> Tensor<1> {
        let [n, c, h, w] = v.dims();
        assert_eq!(n, t.len(), "one timestep per sample");
        let device = v.device();
        let per_sample = (v_pred - v).powi_scalar(2).reshape([n, c * h * w]).mean_dim(1) * 0.5;
        let weights = factors(
            t.iter()
                .map(|&t| s.v_loss_weight(t, self.omega) * self.weight_scale / self.norm),
            &device,
        )
        .reshape([n, 1]);
        (per_sample * weights).mean()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Stream;

    fn device() -> Device {
        Device::flex()
    }

    fn normal4(shape: [usize; 4], seed: u64) -> Tensor<4> {
        let s = Stream::new(seed, 0, 0, 0);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|i| s.normal(i as u64)).collect();
        Tensor::from_data(TensorData::new(v, shape), &device())
    }

    fn values(t: Tensor<4>) -> Vec<f32> {
        t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap()
    }

    #[test]
    fn linear_schedule_matches_the_closed_forms() {
        let s = Schedule::ssdnerf();
        assert_eq!(s.steps(), 1000);
        assert_eq!((s.betas[0], s.betas[999]), (1e-4, 2e-2));
        // ᾱ_t = Π (1 − β_i), β_i = 1e-4 + i·(2e-2 − 1e-4)/999; numpy gives 0.07858724288177821 and
        // 4.0358297653756754e-05 (docs/generator.md). Recomputed here as a product in f64.
        let closed = |t: usize| {
            (0..=t)
                .map(|i| 1.0 - (1e-4 + i as f64 * (2e-2 - 1e-4) / 999.0))
                .product::<f64>()
        };
        for t in [0, 1, 499, 999] {
            assert!((s.alphas_bar[t] / closed(t) - 1.0).abs() < 1e-12, "t {t}");
        }
        assert!((s.alphas_bar[499] - 0.078_587_242_881_778_21).abs() < 1e-15);
        assert!((s.alphas_bar[999] - 4.035_829_765_375_675_4e-5).abs() < 1e-18);
        // The weight at ω = 0.5 is √(ᾱ(1 − ᾱ)), and the factors of x_t are a unit vector.
        for t in [0, 250, 499, 999] {
            let ab = s.alphas_bar[t];
            assert!((s.v_loss_weight(t, 0.5) - (ab * (1.0 - ab)).sqrt()).abs() < 1e-15);
            assert!((s.signal(t).powi(2) + s.sigma(t).powi(2) - 1.0).abs() < 1e-15);
        }
        // Other lengths rescale β by 1000/n (SSDNeRF's extension of Ho et al.'s schedule).
        let short = Schedule::linear(100, 1e-4, 2e-2);
        assert!((short.betas[0] - 1e-3).abs() < 1e-18 && (short.betas[99] - 0.2).abs() < 1e-15);
    }

    #[test]
    fn ddim_timesteps_are_ssdnerf_lists() {
        let t50 = ddim_timesteps(1000, 50);
        assert_eq!(t50, (0..50).map(|i| 999 - 20 * i).collect::<Vec<_>>());
        assert_eq!(*t50.last().unwrap(), 19);
        let t75 = ddim_timesteps(1000, 75);
        assert_eq!(t75.len(), 75);
        assert_eq!(&t75[..8], &[999, 985, 972, 959, 945, 932, 919, 905]);
        assert_eq!(&t75[71..], &[52, 39, 25, 12]);
        assert!(t75.windows(2).all(|w| w[0] > w[1]));
        assert_eq!(ddim_timesteps(1000, 1000), (0..1000).rev().collect::<Vec<_>>());
    }

    #[test]
    fn v_parameterisation_inverts_and_its_loss_has_the_closed_form() {
        let s = Schedule::ssdnerf();
        let shape = [3, 2, 4, 4];
        let (x0, eps) = (normal4(shape, 1), normal4(shape, 2));
        let t = [0, 499, 999];
        let xt = q_sample(&s, x0.clone(), eps.clone(), &t);
        let v = v_target(&s, x0.clone(), eps.clone(), &t);
        // The true v gives x₀ back.
        let back = values(x0_from_v(&s, xt.clone(), v.clone(), &t));
        let want = values(x0.clone());
        assert!(back.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5));
        // Toy: v̂ = v + δ with δ constant per sample; the loss is mean_s 0.5 δ_s² w(t_s) c / norm.
        let delta = [0.5f64, -1.0, 2.0];
        let offset = factors(delta.iter().copied(), &device());
        let loss = DiffusionLoss {
            norm: 0.8,
            ..DiffusionLoss::default()
        };
        let got = loss.loss(&s, v.clone() + offset, v, &t).into_scalar::<f32>() as f64;
        let closed = (0..3)
            .map(|i| 0.5 * delta[i] * delta[i] * s.v_loss_weight(t[i], 0.5) * 4.0 / 0.8)
            .sum::<f64>()
            / 3.0;
        assert!((got / closed - 1.0).abs() < 1e-5, "{got} vs {closed}");
        // The normaliser moves by the momentum towards mean(x₀²).
        let mut l = DiffusionLoss::default();
        l.update_norm(3.0);
        assert!((l.norm - (0.999 + 0.003)).abs() < 1e-15);
    }

    #[test]
    fn ddim_with_the_true_x0_lands_on_it_and_repeats_bit_for_bit() {
        // An oracle denoiser that knows x₀: DDIM's deterministic path keeps ε̂ = ε and ends at
        // x₀ exactly (the last step has ᾱ_prev = 1).
        let s = Schedule::ssdnerf();
        let shape = [2, 3, 4, 4];
        let x0 = normal4(shape, 5);
        let run = || {
            let mut x = normal4(shape, 6);
            let steps = ddim_timesteps(1000, 50);
            for (i, &t) in steps.iter().enumerate() {
                x = ddim_step(&s, x, x0.clone(), t, steps.get(i + 1).copied());
            }
            values(x)
        };
        let (a, b) = (run(), run());
        assert_eq!(a, b, "DDIM is deterministic from one seed");
        let want = values(x0.clone());
        assert!(a.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-4));
        // One step from x_t to t_prev with the true x₀ is q_sample at t_prev with the same ε.
        let eps = normal4(shape, 7);
        let xt = q_sample(&s, x0.clone(), eps.clone(), &[500, 500]);
        let step = values(ddim_step(&s, xt, x0.clone(), 500, Some(480)));
        let direct = values(q_sample(&s, x0, eps, &[480, 480]));
        assert!(step.iter().zip(&direct).all(|(a, b)| (a - b).abs() < 1e-5));
    }

    #[test]
    fn guidance_at_power_one_half_steps_by_sigma_times_gain() {
        let s = Schedule::ssdnerf();
        let x0 = Tensor::<4>::zeros([1, 1, 1, 2], &device());
        let grad = Tensor::<4>::from_data(TensorData::new(vec![1e-6f32, 1.0], [1, 1, 1, 2]), &device());
        let out = values(guide_x0(&s, x0, grad, 499, 3.2 * 16384.0, 0.5, 2.0));
        let want = -1e-6 * s.sigma(499) * 3.2 * 16384.0;
        assert!((out[0] as f64 - want).abs() < 1e-6, "{} vs {want}", out[0]);
        assert_eq!(out[1], -2.0, "clamped to the code range");
    }

    #[test]
    fn the_prior_space_maps_planes_there_and_back_and_clamps_in_planes() {
        let device = Device::flex();
        let shape = [2, 1, 2];
        let mean = [0.5f32, -0.25, 1.5, 0.0];
        let space = PriorSpace {
            centre: true,
            scale: 0.25,
        };
        let norm = CodeNorm::new(space, &mean, shape);
        let t = |v: Vec<f32>| Tensor::<4>::from_data(TensorData::new(v, [1, 2, 1, 2]), &device);
        let v = |x: Tensor<4>| x.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        let planes = [0.75f32, -0.25, 1.0, 1.0];
        // (p − mean) / scale, and back.
        assert_eq!(v(norm.to_prior(t(planes.to_vec()))), [1.0, 0.0, -2.0, 4.0]);
        assert_eq!(v(norm.to_planes(norm.to_prior(t(planes.to_vec())))), planes);
        // x = 4 is planes 1.5 + 1 = 2.5 for the third value: clamped to 2, x = 2; the others stay.
        let x = t(vec![4.0, -4.0, 4.0, -12.0]);
        assert_eq!(v(norm.planes_of(x.clone(), 2.0)), [1.5, -1.25, 2.0, -2.0]);
        assert_eq!(v(norm.clamp(x, 2.0)), [4.0, -4.0, 2.0, -8.0]);
        // SSDNeRF's space is the identity.
        let plain = CodeNorm::new(PriorSpace::default(), &[], shape);
        assert_eq!(v(plain.to_prior(t(planes.to_vec()))), planes);
        assert_eq!(v(plain.clamp(t(vec![3.0, -3.0, 1.0, 0.0]), 2.0)), [2.0, -2.0, 1.0, 0.0]);
        assert!(PriorSpace {
            centre: false,
            scale: 0.0
        }
        .validate()
        .is_err());
    }
}
