//! The Instant-NGP radiance field (REFERENCE §6): hash-grid encoding → density MLP (64 wide,
//! one hidden layer, 16 outputs: a truncated-exp density and 15 features) → colour MLP (64 wide,
//! two hidden layers) on those 15 features and the degree-4 spherical harmonics of the view
//! direction, sigmoid output. Like tiny-cuda-nn's fully fused MLPs, the layers have no bias;
//! the table starts uniform in ±1e-4 as tiny-cuda-nn initialises it.

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::nn::LinearConfig;
use burn::tensor::{Device, Tensor, TensorData};

use crate::rng::Stream;
use serde::{Deserialize, Serialize};

use super::encoding::{encode, encode_plain};
use super::hashgrid::{HashGrid, HashGridConfig};
use super::{Field, FieldOut};

/// Which implementation of the encoding runs (they compute the same function).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncodingImpl {
    /// The fused kernel with its hand-written backward pass: the CPU's, or CubeCL's on a GPU.
    #[default]
    Fused,
    /// Stock burn tensor ops (gathers), autodiff-derived backward: the reference twin.
    Plain,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NgpConfig {
    pub grid: HashGridConfig,
    /// Width of both MLPs.
    pub hidden: usize,
    pub density_hidden_layers: usize,
    pub color_hidden_layers: usize,
    /// Density-MLP outputs passed on to the colour MLP (besides the density).
    pub geo_features: usize,
    /// World positions in [−bound, bound]³ map to the grid's unit cube.
    pub bound: f32,
    #[serde(default)]
    pub encoding: EncodingImpl,
    /// Caps the density logit (σ ≤ e^cap, no gradient above it); `None`: only `trunc_exp`'s
    /// bound at 15. See `TrainConfig::max_log_density`.
    #[serde(default)]
    pub max_log_density: Option<f32>,
}

impl NgpConfig {
    /// REFERENCE §6 with the finest level at `finest_resolution` and 2^log2_table entries.
    pub fn ngp(finest_resolution: f64, log2_table: u32, bound: f32) -> NgpConfig {
        NgpConfig {
            grid: HashGridConfig::with_finest(16, 2, log2_table, 16, finest_resolution),
            hidden: 64,
            density_hidden_layers: 1,
            color_hidden_layers: 2,
            geo_features: 15,
            bound,
            encoding: EncodingImpl::Fused,
            max_log_density: None,
        }
    }

    /// Parameters: table entries and MLP weights.
    pub fn n_params(&self) -> usize {
        let grid = HashGrid::new(self.grid);
        let mlp = |inp: usize, hidden_layers: usize, out: usize| {
            let mut n = 0;
            let mut d = inp;
            for _ in 0..hidden_layers {
                n += d * self.hidden;
                d = self.hidden;
            }
            n + d * out
        };
        grid.n_params()
            + mlp(grid.n_output_dims(), self.density_hidden_layers, 1 + self.geo_features)
            + mlp(self.geo_features + SH_COEFFS, self.color_hidden_layers, 3)
    }

    /// Bytes of the model's parameters in f32.
    pub fn n_bytes(&self) -> usize {
        4 * self.n_params()
    }
}

/// Coefficients of degree-4 real spherical harmonics (degrees 0–3, as tiny-cuda-nn counts).
pub const SH_COEFFS: usize = 16;

/// tiny-cuda-nn's `SphericalHarmonics` encoding of degree 4 of a unit direction.
pub fn sh4(d: [f32; 3]) -> [f32; SH_COEFFS] {
    let [x, y, z] = d;
    let (x2, y2, z2) = (x * x, y * y, z * z);
    [
        0.282_094_8,
        -0.488_602_5 * y,
        0.488_602_5 * z,
        -0.488_602_5 * x,
        1.092_548_4 * x * y,
        -1.092_548_4 * y * z,
        0.946_174_7 * z2 - 0.315_391_57,
        -1.092_548_4 * x * z,
        0.546_274_2 * (x2 - y2),
        0.590_043_6 * y * (-3.0 * x2 + y2),
        2.890_611_4 * x * y * z,
        0.457_045_8 * y * (1.0 - 5.0 * z2),
        0.373_176_33 * z * (5.0 * z2 - 3.0),
        0.457_045_8 * x * (1.0 - 5.0 * z2),
        1.445_305_7 * z * (x2 - y2),
        0.590_043_6 * x * (-x2 + 3.0 * y2),
    ]
}

#[derive(Module, Debug)]
pub struct Ngp {
    /// [n_entries, F] hash-grid table.
    pub table: Param<Tensor<2>>,
    pub density: Vec<Linear>,
    pub color: Vec<Linear>,
    #[module(skip)]
    pub config: NgpConfig,
}

/// A bias-free layer with burn's default initialisation (uniform in ±1/√fan_in) drawn from our
/// counter-based stream, so a seed fixes the model whatever the threads do.
fn layer(d_in: usize, d_out: usize, stream: &Stream, device: &Device) -> Linear {
    let mut l = LinearConfig::new(d_in, d_out).with_bias(false).init(device);
    let bound = 1.0 / (d_in as f32).sqrt();
    let w: Vec<f32> = (0..d_in * d_out)
        .map(|i| (2.0 * stream.uniform(i as u64) - 1.0) * bound)
        .collect();
    l.weight = Param::from_tensor(Tensor::from_data(TensorData::new(w, [d_in, d_out]), device));
    l
}

fn mlp(inp: usize, hidden: usize, layers: usize, out: usize, seed: u64, which: u64, device: &Device) -> Vec<Linear> {
    let mut v = Vec::new();
    let mut d = inp;
    for i in 0..=layers {
        let o = if i == layers { out } else { hidden };
        v.push(layer(d, o, &Stream::new(seed, which, i as u64, 0), device));
        d = hidden;
    }
    v
}

fn run_mlp(layers: &[Linear], mut h: Tensor<2>) -> Tensor<2> {
    let last = layers.len() - 1;
    for (i, l) in layers.iter().enumerate() {
        h = l.forward(h);
        if i < last {
            h = burn::tensor::activation::relu(h);
        }
    }
    h
}

impl Ngp {
    /// A model with parameters drawn from `seed`.
    pub fn new(config: NgpConfig, seed: u64, device: &Device) -> Ngp {
        let grid = HashGrid::new(config.grid);
        let s = Stream::new(seed, 0x7461_626c_65, 0, 0);
        let values: Vec<f32> = (0..grid.n_params())
            .map(|i| (2.0 * s.uniform(i as u64) - 1.0) * 1e-4)
            .collect();
        let table = Tensor::<2>::from_data(
            TensorData::new(
                values,
                [grid.n_entries as usize, config.grid.n_features_per_level as usize],
            ),
            device,
        );
        Ngp {
            table: Param::from_tensor(table),
            density: mlp(
                grid.n_output_dims(),
                config.hidden,
                config.density_hidden_layers,
                1 + config.geo_features,
                seed,
                1,
                device,
            ),
            color: mlp(
                config.geo_features + SH_COEFFS,
                config.hidden,
                config.color_hidden_layers,
                3,
                seed,
                2,
                device,
            ),
            config,
        }
    }

    /// The hash-grid features of world `points` [N, 3].
    pub fn encode(&self, points: Tensor<2>) -> Tensor<2> {
        let b = self.config.bound;
        let unit = (points + b) / (2.0 * b);
        let table = self.table.val();
        match self.config.encoding {
            EncodingImpl::Fused => encode(unit, table, self.config.grid),
            EncodingImpl::Plain => encode_plain(unit, table, self.config.grid),
        }
    }

    /// Density logit and features at `points` [N, 3]: (σ [N, 1], features [N, geo]).
    pub fn density(&self, points: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let h = run_mlp(&self.density, self.encode(points));
        let geo = self.config.geo_features;
        let logit = h.clone().narrow(1, 0, 1);
        let sigma = match self.config.max_log_density {
            Some(cap) => logit.clamp_max(cap).exp(),
            None => trunc_exp(logit),
        };
        (sigma, h.narrow(1, 1, geo))
    }

    /// Density and colour at `points` [N, 3] seen along directions encoded as `sh` [N, 16].
    pub fn forward(&self, points: Tensor<2>, sh: Tensor<2>) -> FieldOut {
        let (sigma, geo) = self.density(points);
        let rgb = burn::tensor::activation::sigmoid(run_mlp(&self.color, Tensor::cat(vec![geo, sh], 1)));
        FieldOut { sigma, rgb }
    }
}

/// exp with its argument truncated at 15 (forward and backward: the gradient is exp(min(x, 15))
/// everywhere, so a large logit is never stuck), as torch-ngp's `trunc_exp` bounds the backward.
pub fn trunc_exp(x: Tensor<2>) -> Tensor<2> {
    let over = (x.clone() - 15.0).clamp_min(0.0).detach();
    (x - over).exp()
}

impl Field for Ngp {
    fn forward(&self, points: Tensor<2>, sh: Tensor<2>) -> FieldOut {
        Ngp::forward(self, points, sh)
    }

    fn sigma(&self, points: Tensor<2>) -> Tensor<2> {
        self.density(points).0
    }

    fn device(&self) -> Device {
        self.table.val().device()
    }
}
