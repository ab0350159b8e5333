//! An exponential moving average of a model's parameters (burn has none), as SSDNeRF keeps of
//! its U-Net and decoder: after every iteration, ema ← θ + β·(ema − θ), with β from mmgen's
//! `ExponentialMovingAverageHook` in its ramp-up form: half-life h = min(4000, 0.05·B·(i + 1))
//! images at iteration i with B scenes a batch, β = 0.5^(B/h).
//!
//! The average lives in its own copy of the module; parameters are matched by their ids and
//! pass through the host, so the training model sits on an autodiff device and the average on
//! the plain one (start it from `model.valid()`). An average on the autodiff device would chain
//! every update into a graph that no backward pass ever frees.

use std::collections::HashMap;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::{Tensor, TensorData};

/// SSDNeRF's β after iteration `iteration` (from 0) with `batch` scenes an iteration.
pub fn ema_beta(iteration: u64, batch: usize) -> f64 {
    let half_life = (0.05 * batch as f64 * (iteration + 1) as f64).min(4000.0).max(1e-8);
    0.5f64.powf(batch as f64 / half_life)
}

/// The current parameters by id, as host data.
struct Collect(HashMap<ParamId, TensorData>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.insert(param.id, param.val().into_data());
    }
}

/// Whether any parameter is on an autodiff device.
struct OnAutodiff(bool);

impl ModuleVisitor for OnAutodiff {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0 |= param.val().device().is_autodiff();
    }
}

/// ema ← θ + β·(ema − θ) for each parameter found in the collection.
struct Blend {
    current: HashMap<ParamId, TensorData>,
    beta: f32,
    missing: usize,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        match self.current.remove(&param.id) {
            Some(data) => {
                let beta = self.beta;
                param.map(|ema| {
                    let theta = Tensor::<D>::from_data(data, &ema.device());
                    theta.clone() + (ema - theta) * beta
                })
            }
            None => {
                self.missing += 1;
                param
            }
        }
    }
}

/// The moving average of a model of type `M`.
#[derive(Clone, Debug)]
pub struct Ema<M: Module> {
    pub model: M,
}

impl<M: Module> Ema<M> {
    /// Starts at `model`'s parameters (the average's copy keeps their ids).
    /// # Panics
    /// When `model`'s parameters are on an autodiff device (pass `model.valid()`).
    pub fn new(model: M) -> Ema<M> {
        let mut check = OnAutodiff(false);
        model.visit(&mut check);
        assert!(!check.0, "a moving average lives on a plain device: pass model.valid()");
        Ema { model }
    }

    /// Moves the average towards `current` by 1 − β.
    /// # Panics
    /// When a parameter of the average has no counterpart in `current` (another model).
    pub fn update<N: Module>(&mut self, current: &N, beta: f64) {
        let mut collect = Collect(HashMap::new());
        current.visit(&mut collect);
        let mut blend = Blend {
            current: collect.0,
            beta: beta as f32,
            missing: 0,
        };
        self.model = self.model.clone().map(&mut blend);
        assert_eq!(blend.missing, 0, "the average and the model have different parameters");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::Device;

    fn weights(l: &Linear) -> Vec<f32> {
        l.weight.val().into_data().convert::<f32>().try_into_vec().unwrap()
    }

    #[test]
    fn beta_follows_the_ramp_up_then_a_4000_image_half_life() {
        // Iteration 0 with 16 scenes: h = 0.8 images, β = 0.5^20.
        assert!((ema_beta(0, 16) - 0.5f64.powi(20)).abs() < 1e-18);
        // From iteration 4999 on (0.05·16·5000 = 4000): β = 0.5^(16/4000).
        assert!((ema_beta(4999, 16) - 0.5f64.powf(0.004)).abs() < 1e-15);
        assert_eq!(ema_beta(10_000, 16), ema_beta(4999, 16));
        assert!(ema_beta(100, 16) < ema_beta(1000, 16));
    }

    #[test]
    fn update_blends_every_parameter_by_beta() {
        let device = Device::flex();
        let mut model = LinearConfig::new(3, 2).init(&device);
        let mut ema = Ema::new(model.clone());
        let start = weights(&model);
        // A training step moves the model; the average moves a quarter of the way.
        model.weight = model.weight.map(|w| w + 1.0);
        ema.update(&model, 0.75);
        let now = weights(&model);
        for ((e, s), m) in weights(&ema.model).iter().zip(&start).zip(&now) {
            assert!((e - (m + 0.75 * (s - m))).abs() < 1e-6);
        }
        // β = 0 copies the model.
        ema.update(&model, 0.0);
        assert_eq!(weights(&ema.model), now);
    }

    #[test]
    fn the_average_of_a_model_in_training_stays_off_the_graph() {
        let device = Device::flex().autodiff();
        let model = LinearConfig::new(3, 2).init(&device);
        let mut ema = Ema::new(model.valid());
        for _ in 0..3 {
            ema.update(&model, 0.5);
        }
        let w = ema.model.weight.val();
        assert!(!w.device().is_autodiff());
    }

    #[test]
    #[should_panic(expected = "plain device")]
    fn an_average_on_the_autodiff_device_is_refused() {
        Ema::new(LinearConfig::new(3, 2).init(&Device::flex().autodiff()));
    }

    #[test]
    #[should_panic(expected = "different parameters")]
    fn another_models_parameters_are_refused() {
        let device = Device::flex();
        let mut ema = Ema::new(LinearConfig::new(3, 2).init(&device));
        ema.update(&LinearConfig::new(3, 2).init(&device), 0.5);
    }
}
