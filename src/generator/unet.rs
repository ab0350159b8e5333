//! The denoiser: SSDNeRF's ADM-style U-Net (`DenoisingUnetMod` over mmgen's blocks,
//! docs/generator.md), layer for layer as `benches/generator_sizing.py` walks it.
//!
//! - Time: sinusoidal embedding of t (cos then sin, max period 10⁴) of `base` channels, then
//!   Linear(base, 4·base), SiLU, Linear(4·base, 4·base).
//! - Residual block: GroupNorm, SiLU, conv3×3; GroupNorm scaled and shifted by
//!   Linear(SiLU(embedding)) (`out·(1 + scale) + shift`); SiLU, [dropout], conv3×3 (zero at the
//!   start); a 1×1 shortcut where the width changes.
//! - Attention (where the side is in `attention_sides`): GroupNorm, a 1×1 qkv projection split
//!   into `heads` heads (head-major, then q, k, v), softmax(qᵀk/√d), a 1×1 output projection
//!   (zero at the start), added to the input.
//! - Down: conv3×3 with stride 2. Up: nearest ×2, conv3×3. Out: GroupNorm, SiLU, conv3×3 (zero
//!   at the start).
//!
//! Other weights start as PyTorch's defaults do (uniform in ±1/√fan_in, weights and biases),
//! drawn from a counter-based stream so a seed fixes the model.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Dropout, DropoutConfig, GroupNorm, GroupNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::{silu, softmax};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::conv::ConvImpl;
use crate::rng::Stream;

/// The U-Net's shape.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnetConfig {
    /// The code's side (the triplane's resolution).
    pub side: usize,
    /// Code channels (3 planes × C).
    pub in_channels: usize,
    pub base: usize,
    /// Width factors per level; the side halves between levels.
    pub widths: Vec<usize>,
    /// Residual blocks per level going down (one more going up).
    pub res_blocks: usize,
    /// Sides at which the blocks attend.
    pub attention_sides: Vec<usize>,
    pub heads: usize,
    /// GroupNorm's groups.
    pub groups: usize,
    pub dropout: f64,
    /// Training timesteps (t is rescaled by 1000/T before the embedding, as mmgen does).
    pub timesteps: usize,
}

impl UnetConfig {
    /// SSDNeRF's cars U-Net (`ssdnerf_cars_recons1v.py`): 122,434,194 parameters.
    pub fn paper() -> UnetConfig {
        UnetConfig {
            side: 128,
            in_channels: 18,
            base: 128,
            widths: vec![1, 2, 2, 4, 4],
            res_blocks: 2,
            attention_sides: vec![32, 16, 8],
            heads: 4,
            groups: 32,
            dropout: 0.1,
            timesteps: 1000,
        }
    }

    /// Issue 24's plan for two cores: triplanes (3, 6, 32, 32), base 32, widths [1, 2, 2, 4],
    /// attention at 8² and 4², GroupNorm(8), no dropout: 4,873,266 parameters.
    pub fn plan() -> UnetConfig {
        UnetConfig {
            side: 32,
            in_channels: 18,
            base: 32,
            widths: vec![1, 2, 2, 4],
            res_blocks: 2,
            attention_sides: vec![8, 4],
            heads: 4,
            groups: 8,
            dropout: 0.0,
            timesteps: 1000,
        }
    }

    /// `manifests/generator/cars.json`'s U-Net: the plan at base 16, 1,226,786 parameters. On
    /// the validation cars, at the same 1,050 s of training, it made 2.5 times the plan's U-Net
    /// steps and gave guided reconstruction 0.66 dB more from one view (base 8: no faster an
    /// iteration, 0.60 dB below it; docs/bench/log/2026-12-25.md#unet-base).
    pub fn cars() -> UnetConfig {
        UnetConfig {
            base: 16,
            ..UnetConfig::plan()
        }
    }

    fn embedding(&self) -> usize {
        4 * self.base
    }

    /// Refuses shapes the U-Net cannot be built with (a manifest's typo must be an error, not a
    /// panic): no levels, a side that does not halve between them, widths that GroupNorm's
    /// groups or attention's heads do not divide.
    pub fn validate(&self) -> Result<(), String> {
        if self.widths.is_empty() || self.widths.contains(&0) || self.base == 0 || self.in_channels == 0 {
            return Err("the U-Net needs a base width, input channels and positive width factors".into());
        }
        let halvings = self.widths.len() - 1;
        if self.side == 0 || halvings >= usize::BITS as usize || self.side % (1 << halvings) != 0 {
            return Err(format!("side {} does not halve {halvings} times", self.side));
        }
        if self.groups == 0 || self.heads == 0 {
            return Err("groups and heads must be positive".into());
        }
        if self.base % self.groups != 0 {
            return Err(format!(
                "GroupNorm's {} groups do not divide the base width {}",
                self.groups, self.base
            ));
        }
        let mut side = self.side;
        for f in &self.widths {
            let c = self.base * f;
            if c % self.groups != 0 {
                return Err(format!("GroupNorm's {} groups do not divide {c} channels", self.groups));
            }
            if self.attention_sides.contains(&side) && c % self.heads != 0 {
                return Err(format!(
                    "{} heads do not divide {c} channels at side {side}",
                    self.heads
                ));
            }
            side /= 2;
        }
        if !(0.0..1.0).contains(&self.dropout) || self.timesteps == 0 {
            return Err("dropout must be in [0, 1) and timesteps positive".into());
        }
        Ok(())
    }
}

/// Draws every layer's initial weights from one seed, a layer number apart.
struct Init<'a> {
    seed: u64,
    layer: u64,
    device: &'a Device,
}

impl Init<'_> {
    fn uniform(&mut self, n: usize, bound: f32) -> Vec<f32> {
        let s = Stream::new(self.seed, 0x756e_6574, self.layer, 0);
        self.layer += 1;
        (0..n).map(|i| (2.0 * s.uniform(i as u64) - 1.0) * bound).collect()
    }

    /// A k×k convolution, zero-padded to keep the side (or halve it with `stride` 2).
    fn conv(&mut self, c_in: usize, c_out: usize, k: usize, stride: usize, zero: bool) -> Conv2d {
        let pad = k / 2;
        let mut conv = Conv2dConfig::new([c_in, c_out], [k, k])
            .with_stride([stride, stride])
            .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
            .init(self.device);
        let bound = 1.0 / ((c_in * k * k) as f32).sqrt();
        let (w, b) = if zero {
            (vec![0.0; c_out * c_in * k * k], vec![0.0; c_out])
        } else {
            (self.uniform(c_out * c_in * k * k, bound), self.uniform(c_out, bound))
        };
        conv.weight = Param::from_tensor(Tensor::from_data(TensorData::new(w, [c_out, c_in, k, k]), self.device));
        conv.bias = Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(b, [c_out]),
            self.device,
        )));
        conv
    }

    fn linear(&mut self, d_in: usize, d_out: usize) -> Linear {
        let mut l = LinearConfig::new(d_in, d_out).init(self.device);
        let bound = 1.0 / (d_in as f32).sqrt();
        let (w, b) = (self.uniform(d_in * d_out, bound), self.uniform(d_out, bound));
        l.weight = Param::from_tensor(Tensor::from_data(TensorData::new(w, [d_in, d_out]), self.device));
        l.bias = Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(b, [d_out]),
            self.device,
        )));
        l
    }

    fn norm(&self, groups: usize, channels: usize) -> GroupNorm {
        GroupNormConfig::new(groups, channels).init(self.device)
    }
}

#[derive(Module, Debug)]
pub struct ResBlock {
    pub norm_1: GroupNorm,
    pub conv_1: Conv2d,
    /// Linear(embedding, 2·out): scale then shift.
    pub embedding: Linear,
    pub norm_2: GroupNorm,
    pub dropout: Option<Dropout>,
    pub conv_2: Conv2d,
    pub shortcut: Option<Conv2d>,
}

impl ResBlock {
    fn new(init: &mut Init, c: &UnetConfig, c_in: usize, c_out: usize) -> ResBlock {
        ResBlock {
            norm_1: init.norm(c.groups, c_in),
            conv_1: init.conv(c_in, c_out, 3, 1, false),
            embedding: init.linear(c.embedding(), 2 * c_out),
            norm_2: init.norm(c.groups, c_out),
            dropout: (c.dropout > 0.0).then(|| DropoutConfig::new(c.dropout).init()),
            conv_2: init.conv(c_out, c_out, 3, 1, true),
            shortcut: (c_in != c_out).then(|| init.conv(c_in, c_out, 1, 1, false)),
        }
    }

    /// `x` [S, C_in, H, W]; `emb` the SiLU of the time embedding [S, 4·base].
    fn forward(&self, x: Tensor<4>, emb: Tensor<2>, how: ConvImpl) -> Tensor<4> {
        let skip = match &self.shortcut {
            Some(s) => how.conv(s, x.clone()),
            None => x.clone(),
        };
        let h = how.conv(&self.conv_1, silu(self.norm_1.forward(x)));
        let [s, c, _, _] = h.dims();
        let e = self.embedding.forward(emb).reshape([s, 2 * c, 1, 1]);
        let (scale, shift) = (e.clone().narrow(1, 0, c), e.narrow(1, c, c));
        let mut h = silu(self.norm_2.forward(h) * (scale + 1.0) + shift);
        if let Some(d) = &self.dropout {
            h = d.forward(h);
        }
        how.conv(&self.conv_2, h) + skip
    }
}

#[derive(Module, Debug)]
pub struct Attention {
    pub norm: GroupNorm,
    pub qkv: Conv2d,
    pub proj: Conv2d,
    #[module(skip)]
    pub heads: usize,
}

impl Attention {
    fn new(init: &mut Init, c: &UnetConfig, channels: usize) -> Attention {
        assert_eq!(
            channels % c.heads,
            0,
            "{channels} channels do not split into {} heads",
            c.heads
        );
        Attention {
            norm: init.norm(c.groups, channels),
            qkv: init.conv(channels, 3 * channels, 1, 1, false),
            proj: init.conv(channels, channels, 1, 1, true),
            heads: c.heads,
        }
    }

    fn forward(&self, x: Tensor<4>, how: ConvImpl) -> Tensor<4> {
        let [s, c, h, w] = x.dims();
        let (t, d) = (h * w, c / self.heads);
        let qkv = how
            .conv(&self.qkv, self.norm.forward(x.clone()))
            .reshape([s * self.heads, 3 * d, t]);
        // mmgen scales q and k by d^(−1/4) each.
        let scale = 1.0 / (d as f32).sqrt().sqrt();
        let q = qkv.clone().narrow(1, 0, d) * scale;
        let k = qkv.clone().narrow(1, d, d) * scale;
        let v = qkv.narrow(1, 2 * d, d);
        // weight[b, t, s] = Σ_c q[b, c, t] k[b, c, s], softmax over s; out[b, c, t] = Σ_s weight[b, t, s] v[b, c, s].
        let weight = softmax(q.swap_dims(1, 2).matmul(k), 2);
        let out = v.matmul(weight.swap_dims(1, 2)).reshape([s, c, h, w]);
        how.conv(&self.proj, out) + x
    }
}

/// A residual block and, where the side is right, attention.
#[derive(Module, Debug)]
pub struct Block {
    pub res: ResBlock,
    pub attention: Option<Attention>,
}

impl Block {
    fn forward(&self, x: Tensor<4>, emb: Tensor<2>, how: ConvImpl) -> Tensor<4> {
        let h = self.res.forward(x, emb, how);
        match &self.attention {
            Some(a) => a.forward(h, how),
            None => h,
        }
    }
}

#[derive(Module, Debug)]
pub struct Level {
    pub blocks: Vec<Block>,
    /// The down (or up) step after the blocks; none on the coarsest level.
    pub step: Option<Conv2d>,
}

#[derive(Module, Debug)]
pub struct Unet {
    pub time_1: Linear,
    pub time_2: Linear,
    pub conv_in: Conv2d,
    pub down: Vec<Level>,
    pub mid_1: ResBlock,
    pub mid_attention: Attention,
    pub mid_2: ResBlock,
    pub up: Vec<Level>,
    pub norm_out: GroupNorm,
    pub conv_out: Conv2d,
    #[module(skip)]
    pub config: UnetConfig,
}

/// Nearest-neighbour ×2 upsampling of [S, C, H, W].
fn upsample(x: Tensor<4>) -> Tensor<4> {
    let [s, c, h, w] = x.dims();
    x.reshape([s, c, h, 1, w, 1])
        .expand([s, c, h, 2, w, 2])
        .reshape([s, c, 2 * h, 2 * w])
}

/// mmgen's sinusoidal embedding of timesteps `t` into `dim` channels: cos(t·f) then sin(t·f),
/// f_i = exp(−ln(10⁴)·i/half).
pub fn timestep_embedding(t: &[f32], dim: usize, device: &Device) -> Tensor<2> {
    let half = dim / 2;
    let mut v = Vec::with_capacity(t.len() * dim);
    for &t in t {
        let args: Vec<f32> = (0..half)
            .map(|i| t * (-(10_000f32.ln()) * i as f32 / half as f32).exp())
            .collect();
        v.extend(args.iter().map(|a| a.cos()));
        v.extend(args.iter().map(|a| a.sin()));
        if dim % 2 == 1 {
            v.push(0.0);
        }
    }
    Tensor::from_data(TensorData::new(v, [t.len(), dim]), device)
}

impl Unet {
    /// The same U-Net with its dropout layers removed, for sampling and reconstruction (SSDNeRF
    /// runs them in eval mode; on the training device a dropout layer would draw masks).
    pub fn without_dropout(mut self) -> Unet {
        let off = |r: &mut ResBlock| r.dropout = None;
        off(&mut self.mid_1);
        off(&mut self.mid_2);
        for level in self.down.iter_mut().chain(self.up.iter_mut()) {
            for b in &mut level.blocks {
                off(&mut b.res);
            }
        }
        self.config.dropout = 0.0;
        self
    }

    /// The U-Net of `config` with its initial weights drawn from `seed`.
    pub fn new(config: UnetConfig, seed: u64, device: &Device) -> Unet {
        let c = &config;
        assert!(
            c.side % (1 << (c.widths.len() - 1)) == 0,
            "side {} does not halve {} times",
            c.side,
            c.widths.len() - 1
        );
        let mut init = Init { seed, layer: 0, device };
        let emb = c.embedding();
        let time_1 = init.linear(c.base, emb);
        let time_2 = init.linear(emb, emb);
        let conv_in = init.conv(c.in_channels, c.base, 3, 1, false);
        let attends = |side: usize| c.attention_sides.contains(&side);
        let mut skips = vec![c.base];
        let (mut ch, mut side) = (c.base, c.side);
        let mut down = Vec::new();
        for (level, f) in c.widths.iter().enumerate() {
            let mut blocks = Vec::new();
            for _ in 0..c.res_blocks {
                let res = ResBlock::new(&mut init, c, ch, c.base * f);
                ch = c.base * f;
                let attention = attends(side).then(|| Attention::new(&mut init, c, ch));
                blocks.push(Block { res, attention });
                skips.push(ch);
            }
            let step = (level + 1 < c.widths.len()).then(|| {
                skips.push(ch);
                side /= 2;
                init.conv(ch, ch, 3, 2, false)
            });
            down.push(Level { blocks, step });
        }
        let mid_1 = ResBlock::new(&mut init, c, ch, ch);
        let mid_attention = Attention::new(&mut init, c, ch);
        let mid_2 = ResBlock::new(&mut init, c, ch, ch);
        let mut up = Vec::new();
        for (level, f) in c.widths.iter().rev().enumerate() {
            let mut blocks = Vec::new();
            for _ in 0..=c.res_blocks {
                let skip = skips.pop().expect("one skip per block");
                let res = ResBlock::new(&mut init, c, ch + skip, c.base * f);
                ch = c.base * f;
                let attention = attends(side).then(|| Attention::new(&mut init, c, ch));
                blocks.push(Block { res, attention });
            }
            let step = (level + 1 < c.widths.len()).then(|| {
                side *= 2;
                init.conv(ch, ch, 3, 1, false)
            });
            up.push(Level { blocks, step });
        }
        assert!(skips.is_empty());
        Unet {
            time_1,
            time_2,
            conv_in,
            down,
            mid_1,
            mid_attention,
            mid_2,
            up,
            norm_out: init.norm(c.groups, ch),
            conv_out: init.conv(ch, c.in_channels, 3, 1, true),
            config,
        }
    }

    /// The prediction (v) for codes `x` [S, C, side, side] at timesteps `t` (one per code).
    pub fn forward(&self, x: Tensor<4>, t: &[usize]) -> Tensor<4> {
        self.forward_traced(x, t, ConvImpl::Fused, &mut |_, _| {})
    }

    /// [`Unet::forward`] with the convolutions `how` says, calling `trace(name, dims)` after
    /// every block (the shape test).
    pub fn forward_traced(
        &self,
        x: Tensor<4>,
        t: &[usize],
        how: ConvImpl,
        trace: &mut dyn FnMut(&str, [usize; 4]),
    ) -> Tensor<4> {
        let c = &self.config;
        assert_eq!(x.dims()[0], t.len(), "one timestep per code");
        let device = x.device();
        let scale = 1000.0 / c.timesteps as f32;
        let ts: Vec<f32> = t.iter().map(|&t| t as f32 * scale).collect();
        let emb = self
            .time_2
            .forward(silu(self.time_1.forward(timestep_embedding(&ts, c.base, &device))));
        // Every block's scale-and-shift layer starts with a SiLU of the embedding.
        let emb = silu(emb);
        let mut h = how.conv(&self.conv_in, x);
        trace("in", h.dims());
        let mut skips = vec![h.clone()];
        for (l, level) in self.down.iter().enumerate() {
            for (b, block) in level.blocks.iter().enumerate() {
                h = block.forward(h, emb.clone(), how);
                trace(&format!("down {l} block {b}"), h.dims());
                skips.push(h.clone());
            }
            if let Some(step) = &level.step {
                h = how.conv(step, h);
                trace(&format!("down {l} step"), h.dims());
                skips.push(h.clone());
            }
        }
        h = self.mid_2.forward(
            self.mid_attention.forward(self.mid_1.forward(h, emb.clone(), how), how),
            emb.clone(),
            how,
        );
        trace("mid", h.dims());
        for (l, level) in self.up.iter().enumerate() {
            for (b, block) in level.blocks.iter().enumerate() {
                let skip = skips.pop().expect("one skip per block");
                h = block.forward(Tensor::cat(vec![h, skip], 1), emb.clone(), how);
                trace(&format!("up {l} block {b}"), h.dims());
            }
            if let Some(step) = &level.step {
                h = how.conv(step, upsample(h));
                trace(&format!("up {l} step"), h.dims());
            }
        }
        let out = how.conv(&self.conv_out, silu(self.norm_out.forward(h)));
        trace("out", out.dims());
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_unets_have_the_parameter_counts_of_generator_sizing_py() {
        // benches/generator_sizing.py walks SSDNeRF's layers by arithmetic: 122,434,194 for the
        // paper's cars U-Net, 4,873,266 for the 2-core plan, 1,226,786 for cars.json's.
        let device = Device::flex();
        assert_eq!(Unet::new(UnetConfig::plan(), 0, &device).num_params(), 4_873_266);
        assert_eq!(Unet::new(UnetConfig::cars(), 0, &device).num_params(), 1_226_786);
        assert_eq!(Unet::new(UnetConfig::paper(), 0, &device).num_params(), 122_434_194);
    }

    #[test]
    fn shapes_at_every_level_of_the_plan() {
        let device = Device::flex();
        let unet = Unet::new(UnetConfig::plan(), 1, &device);
        let x = Tensor::<4>::ones([2, 18, 32, 32], &device);
        let mut seen = Vec::new();
        let out = unet.forward_traced(x, &[10, 900], ConvImpl::Fused, &mut |name, dims| {
            seen.push((name.to_string(), dims))
        });
        assert_eq!(out.dims(), [2, 18, 32, 32]);
        let want: Vec<(&str, [usize; 4])> = vec![
            ("in", [2, 32, 32, 32]),
            ("down 0 block 0", [2, 32, 32, 32]),
            ("down 0 block 1", [2, 32, 32, 32]),
            ("down 0 step", [2, 32, 16, 16]),
            ("down 1 block 0", [2, 64, 16, 16]),
            ("down 1 block 1", [2, 64, 16, 16]),
            ("down 1 step", [2, 64, 8, 8]),
            ("down 2 block 0", [2, 64, 8, 8]),
            ("down 2 block 1", [2, 64, 8, 8]),
            ("down 2 step", [2, 64, 4, 4]),
            ("down 3 block 0", [2, 128, 4, 4]),
            ("down 3 block 1", [2, 128, 4, 4]),
            ("mid", [2, 128, 4, 4]),
            ("up 0 block 0", [2, 128, 4, 4]),
            ("up 0 block 1", [2, 128, 4, 4]),
            ("up 0 block 2", [2, 128, 4, 4]),
            ("up 0 step", [2, 128, 8, 8]),
            ("up 1 block 0", [2, 64, 8, 8]),
            ("up 1 block 1", [2, 64, 8, 8]),
            ("up 1 block 2", [2, 64, 8, 8]),
            ("up 1 step", [2, 64, 16, 16]),
            ("up 2 block 0", [2, 64, 16, 16]),
            ("up 2 block 1", [2, 64, 16, 16]),
            ("up 2 block 2", [2, 64, 16, 16]),
            ("up 2 step", [2, 64, 32, 32]),
            ("up 3 block 0", [2, 32, 32, 32]),
            ("up 3 block 1", [2, 32, 32, 32]),
            ("up 3 block 2", [2, 32, 32, 32]),
            ("out", [2, 18, 32, 32]),
        ];
        let seen: Vec<(&str, [usize; 4])> = seen.iter().map(|(n, d)| (n.as_str(), *d)).collect();
        assert_eq!(seen, want);
        // Attention where the side is 8 or 4, on both paths and in the middle.
        let attends: Vec<bool> = unet.down.iter().map(|l| l.blocks[0].attention.is_some()).collect();
        assert_eq!(attends, [false, false, true, true]);
        let attends: Vec<bool> = unet.up.iter().map(|l| l.blocks[0].attention.is_some()).collect();
        assert_eq!(attends, [true, true, false, false]);
    }

    #[test]
    fn the_output_starts_at_zero_and_gradients_reach_the_input_layer() {
        // As Improved-DDPM (and mmgen), the output conv starts at zero: the first prediction is
        // v̂ = 0 for any input, and the output layer is the one that learns first (upstream of
        // a zero layer every gradient is zero); once it is not zero, gradients reach the input
        // layer.
        let device = Device::flex().autodiff();
        let unet = Unet::new(UnetConfig::plan(), 2, &device);
        let x = Tensor::<4>::ones([1, 18, 32, 32], &device).require_grad();
        let out = unet.forward(x.clone(), &[500]);
        let v: Vec<f32> = out.clone().inner().into_data().convert::<f32>().try_into_vec().unwrap();
        assert!(v.iter().all(|v| *v == 0.0));
        let target = Tensor::<4>::ones([1, 18, 32, 32], &device);
        let grads = (out - target).powi_scalar(2).mean().backward();
        let g: Vec<f32> = unet
            .conv_out
            .weight
            .val()
            .grad(&grads)
            .unwrap()
            .into_data()
            .convert::<f32>()
            .try_into_vec()
            .unwrap();
        assert!(g.iter().any(|g| *g != 0.0), "the output layer learns first");
        let mut unet = unet;
        let dims = unet.conv_out.weight.val().dims();
        let w: Vec<f32> = (0..dims.iter().product::<usize>())
            .map(|i| ((i % 7) as f32 - 3.0) * 0.01)
            .collect();
        unet.conv_out.weight = Param::from_tensor(Tensor::from_data(TensorData::new(w, dims), &device));
        let out = unet.forward(x, &[500]);
        let target = Tensor::<4>::ones([1, 18, 32, 32], &device);
        let grads = (out - target).powi_scalar(2).mean().backward();
        let g: Vec<f32> = unet
            .conv_in
            .weight
            .val()
            .grad(&grads)
            .unwrap()
            .into_data()
            .convert::<f32>()
            .try_into_vec()
            .unwrap();
        assert!(g.iter().any(|g| *g != 0.0), "the input layer's gradient");
    }

    #[test]
    fn the_unet_with_the_conv_kernel_matches_the_unet_with_burns_conv2d() {
        // The whole U-Net (the plan's and cars.json's), with the output conv and the down path's second convs (zero at
        // the start) given weights so no layer is zero, through the kernel and through burn's
        // Conv2d: the same prediction and the same gradient for the input (what
        // guidance differentiates) to 1e-5 of their scale.
        for config in [UnetConfig::plan(), UnetConfig::cars()] {
            twin_check(config);
        }
    }

    fn twin_check(config: UnetConfig) {
        let base = config.base;
        let device = Device::flex().autodiff();
        let mut unet = Unet::new(config, 3, &device);
        let dims = unet.conv_out.weight.val().dims();
        let w: Vec<f32> = (0..dims.iter().product::<usize>())
            .map(|i| ((i % 11) as f32 - 5.0) * 0.01)
            .collect();
        unet.conv_out.weight = Param::from_tensor(Tensor::from_data(TensorData::new(w, dims), &device));
        for r in unet
            .down
            .iter_mut()
            .flat_map(|l| l.blocks.iter_mut())
            .map(|b| &mut b.res)
        {
            let dims = r.conv_2.weight.val().dims();
            let w: Vec<f32> = (0..dims.iter().product::<usize>())
                .map(|i| ((i % 13) as f32 - 6.0) * 0.002)
                .collect();
            r.conv_2.weight = Param::from_tensor(Tensor::from_data(TensorData::new(w, dims), &device));
        }
        let n = 2 * 18 * 32 * 32;
        let x: Vec<f32> = (0..n).map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0).collect();
        let run = |how: ConvImpl| {
            let x = Tensor::<4>::from_data(TensorData::new(x.clone(), [2, 18, 32, 32]), &device).require_grad();
            let out = unet.forward_traced(x.clone(), &[10, 900], how, &mut |_, _| {});
            let grads = (out.clone() * out.clone()).sum().backward();
            let to = |t: Tensor<4>| t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
            (to(out.inner()), to(x.grad(&grads).unwrap()))
        };
        let (out, grad) = run(ConvImpl::Fused);
        let (out_twin, grad_twin) = run(ConvImpl::Plain);
        let rel = crate::generator::conv::tests::rel_err;
        assert!(
            rel(&out, &out_twin) < 1e-5,
            "base {base}: predictions differ by {}",
            rel(&out, &out_twin)
        );
        assert!(
            rel(&grad, &grad_twin) < 1e-5,
            "base {base}: input gradients differ by {}",
            rel(&grad, &grad_twin)
        );
    }

    #[test]
    fn shapes_that_cannot_be_built_are_refused() {
        assert_eq!(UnetConfig::plan().validate(), Ok(()));
        assert_eq!(UnetConfig::paper().validate(), Ok(()));
        let bad = |f: &dyn Fn(&mut UnetConfig)| {
            let mut c = UnetConfig::plan();
            f(&mut c);
            c.validate().unwrap_err()
        };
        assert!(bad(&|c| c.widths.clear()).contains("positive width"));
        assert!(bad(&|c| c.side = 20).contains("does not halve 3 times"));
        assert!(bad(&|c| c.groups = 5).contains("groups"));
        assert!(bad(&|c| c.heads = 3).contains("heads do not divide"));
        assert!(bad(&|c| c.dropout = 1.0).contains("dropout"));
    }

    #[test]
    fn the_time_embedding_is_mmgens() {
        let device = Device::flex();
        let e: Vec<f32> = timestep_embedding(&[0.0, 999.0], 8, &device)
            .into_data()
            .convert::<f32>()
            .try_into_vec()
            .unwrap();
        // t = 0: cos = 1, sin = 0.
        assert_eq!(&e[..8], &[1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
        // t = 999, f_1 = 10^(−1/4): cos(999·0.17783) and sin of the same.
        let a = 999.0f32 * (-(10_000f32.ln()) / 4.0).exp();
        assert!((e[9] - a.cos()).abs() < 1e-4 && (e[13] - a.sin()).abs() < 1e-4);
    }
}
