//! The configuration of one scene fit, as a manifest writes it and a checkpoint records it.
//! Every field has a default; unknown fields are rejected.

use serde::{Deserialize, Serialize};

use crate::field::ngp::EncodingImpl;
use crate::train::losses::LossWeights;

/// What the model learns from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Supervision {
    /// Mesh2NeRF: alpha and colour of every sample from the mesh (L_alpha + L_color + L_integral).
    Mesh,
    /// Instant-NGP style: the colour of each pixel of the training images (optionally its depth).
    Image,
}

impl Supervision {
    pub fn name(self) -> &'static str {
        match self {
            Supervision::Mesh => "mesh",
            Supervision::Image => "image",
        }
    }
}

/// How big a model to fit.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelSize {
    /// REFERENCE §6: finest level 2048, 2^19 entries per level.
    Default,
    /// Sized to the scene: finest resolution from the views' pixel footprint, table from the
    /// surface area the occupancy grid measures (see `train::fit::auto_size`).
    Auto,
    /// Given explicitly.
    Explicit { finest_resolution: f64, log2_table: u32 },
}

/// The interval δ in α̂ = 1 − exp(−σ δ) of a mesh-supervised sample. The paper writes the
/// sample spacing but its shell samples lie ~1e-5 apart, where α̂ ≈ σ δ and the gradient of the
/// shell's α = 1 vanishes against the stratified samples' α = 0 beside it (measured: L_alpha does
/// not fall). `Inference` supervises the opacity the model shows at inference instead, with the
/// step of `eval_samples` uniform samples over the ray's chord of the cube.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlphaInterval {
    /// δ_i = t_{i+1} − t_i (the paper's formula).
    Spacing,
    /// δ = chord / eval_samples for every sample of the ray.
    Inference,
}

/// Where a mesh-supervised miss ray's second group of samples goes (REFERENCE §3: "uniform
/// along the ray"). Along the whole ray they land ~0.02 apart and almost never in the thin band
/// beside the surface that a grazing ray crosses, while the neighbouring hit rays' shell samples
/// pack α = 1 into it: the learned silhouette comes out about a pixel too wide (measured: that
/// one-pixel ring held 2/3 of the mesh model's error on car_000). `NearSurface` draws them
/// stratified over the part of the ray inside the mesh's occupancy grid (the cells around the
/// training views' hits), where α = 0 has to be learned sharply. Measured on car_000 (1200
/// steps, same model): it does not pay: the held-out PSNR fell from 23.5 to 20.5 dB (the α = 0
/// samples beside the surface thin the hit rays' shell too), so the paper's `AlongRay` stays
/// the default.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MissSamples {
    AlongRay,
    NearSurface,
}

/// Mesh supervision: which cameras a surface point is seen from, for its colour (the bake's
/// shading of the surface there, seen from that camera) and the direction the field is asked.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SurfaceViews {
    /// One of the training views' cameras.
    Training,
    /// Anywhere on the sphere around the origin at the training cameras' mean distance: the
    /// shading is known from every direction, not only the training views'.
    Sphere,
}

/// Mesh supervision: where a ray's stratified samples (and a miss's second group, and the
/// front band) are drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SampleSpace {
    /// Over the ray's chord of the bounding cube (the paper).
    Cube,
    /// Over the part of the chord that the mesh's occupancy grid marks occupied, the only part
    /// that evaluation and `render` look at (they skip empty cells, so the field's value there
    /// never shows). Rays that cross no occupied cell are left out of the batches for the same
    /// reason. Over the whole chord, most of a ray's 64 stratified samples fell in cells that
    /// are never rendered. The default (measured on car_000 at an equal 330 s,
    /// with the default 32 + 16 + 16 samples: 29.7 dB against image supervision's 23.1, which
    /// it passes after a tenth of the time; BENCHMARKS.md, "Samples where the render looks").
    /// Under it a miss's second group lies in the occupied space too, whatever `miss_samples`
    /// says.
    Occupied,
}

/// The occupancy grid the image-supervised model learns from its density (Instant-NGP's).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OccupancyConfig {
    pub resolution: usize,
    pub update_every: u64,
    /// Steps before the first update (everything counts as occupied until then).
    pub warmup_steps: u64,
    pub decay: f32,
    /// A cell is occupied while the α its density gives over one training step exceeds this.
    pub threshold: f32,
}

impl Default for OccupancyConfig {
    fn default() -> Self {
        OccupancyConfig {
            resolution: 64,
            update_every: 16,
            warmup_steps: 128,
            decay: 0.95,
            threshold: 0.01,
        }
    }
}

/// Training samples per ray (mesh: stratified + shell + front; image: `image_samples`).
pub const MAX_SAMPLES_PER_RAY: usize = 4096;
/// Samples per ray when rendering or evaluating.
pub const MAX_EVAL_SAMPLES: usize = 1 << 16;
/// Rays per training step.
pub const MAX_BATCH_RAYS: usize = 1 << 20;
/// Cells per side of the occupancy grid (512³ = 134M cells).
pub const MAX_OCCUPANCY_RESOLUTION: usize = 512;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub supervision: Supervision,
    /// Optimiser steps (the schedule's length).
    pub steps: u64,
    /// Stop early after this much training time (seconds, evaluation excluded); the learning-rate
    /// schedule then runs over whichever of `steps` and `max_seconds` ends first.
    pub max_seconds: Option<f64>,
    pub batch_rays: usize,
    /// Mesh supervision: fresh stratified samples per ray every step. The default 32 with
    /// `n_shell` 16 and `n_front` 16 (they were 64 / 64 / 32): in the occupied space
    /// alone 32 samples still lie about 0.01 apart, and the cheaper step passed image
    /// supervision's final PSNR in 32 s against 111 s (BENCHMARKS.md, "Samples where the
    /// render looks").
    pub n_strat: u32,
    /// Mesh supervision: fresh samples in the shell (hit rays) or along the ray (misses).
    pub n_shell: u32,
    /// Shell thickness 2h; `None` takes the one the scene was baked with.
    pub thickness: Option<f32>,
    /// Mesh supervision: which δ turns density into a sample's alpha.
    pub alpha_interval: AlphaInterval,
    /// Mesh supervision: where a miss ray's second sample group goes.
    pub miss_samples: MissSamples,
    pub sample_space: SampleSpace,
    /// Mesh supervision: extra α = 0 samples per ray in the band of `front_width` just in front
    /// of a hit ray's shell ([t_hit − h − front_width, t_hit − h)); a miss draws them stratified
    /// along the ray. The paper has none (its 512 stratified samples lie ~0.005 apart); with 64
    /// stratified samples ~0.04 apart little tells the density in front of the shell to stay
    /// empty, and it spreads into an opaque halo (BENCHMARKS.md, "The density halo").
    /// This, `integral_quadrature` and `integral_opacity` are on by default (measured: +0.9 dB
    /// over the paper's form on car_000, three seeds); 0 / false / false is the paper's form.
    pub n_front: u32,
    pub front_width: f32,
    /// Caps the density logit at inference and in training (σ ≤ e^cap, no gradient above it).
    /// `None`: only `trunc_exp`'s bound at 15.
    pub max_log_density: Option<f32>,
    /// Mesh supervision: composite L_integral's ray with the samples' spacing as intervals (the
    /// quadrature of the continuous ray) instead of α's intervals. With `alpha_interval:
    /// inference` every sample stands for one inference step, so a ray's few training samples
    /// under-count the optical depth that inference's 800 accumulate in a diffuse halo.
    pub integral_quadrature: bool,
    /// Mesh supervision: add the ray's opacity (1 on a hit, 0 on a miss) as a fourth channel
    /// of L_integral. The paper composites without background, so a miss ray's colour 0 is
    /// also met by an opaque black ray.
    pub integral_opacity: bool,
    /// Mesh supervision: points per step drawn from the scene's surface samples
    /// ([`crate::dataset::surface`]) and offset along their face normal by s, uniform in
    /// (−`surface_band`, `surface_band`) half the time and in the shell (|s| < h) the other half:
    /// α = 1 inside the shell, 0 outside, and inside it the shaded colour seen from a camera of
    /// `surface_views`. They supervise the field between the training rays, where the per-ray losses say
    /// nothing (with sparse rays the field was a cloud of points along them); 0 turns them off.
    /// Their losses are summed over the points and divided by `batch_rays`, as a ray's samples are.
    pub surface_points: usize,
    /// Mesh supervision: the training hits up to which a step draws all `surface_points`; past
    /// them the count halves for every doubling of the training views' hit rays (rounded to the
    /// nearest doubling), since dense rays supervise the surface themselves and the points then
    /// cost step time for little (0 = always `surface_points`). 36,000 is about the hits of a
    /// Kenney car's 43 training views at 64² (8,192 points); the default car's 45 views at 128²
    /// hit with about 129,000 rays (2,048 points).
    pub surface_hits: u64,
    /// Mesh supervision: the half-width of the band around the surface in which surface points are
    /// offset (cube units).
    pub surface_band: f32,
    /// Mesh supervision: the occupancy grid also marks the cells of the surface samples, not only
    /// those of the training rays' hits (with sparse rays some surface cells hold no hit, and
    /// evaluation, which samples only marked cells, renders holes there).
    pub surface_grid: bool,
    /// Mesh supervision: the cameras a surface point's colour is shaded for.
    pub surface_views: SurfaceViews,
    /// Image supervision: samples per ray, placed in occupied space.
    pub image_samples: usize,
    /// Image supervision: weight of the depth loss (0 = colour only; REFERENCE §7, Table 5).
    pub depth_weight: f32,
    pub weights: LossWeights,
    /// One-cycle schedule (REFERENCE §3: max 1e-3, pct_start 0.001).
    pub max_lr: f64,
    pub pct_start: f64,
    pub adam_beta1: f32,
    pub adam_beta2: f32,
    pub adam_epsilon: f32,
    pub model: ModelSize,
    pub encoding: EncodingImpl,
    pub seed: u64,
    /// Every `test_every`-th view (starting at `test_every / 2`) is held out for evaluation.
    pub test_every: usize,
    /// Train on this many of the remaining views (evenly spread); `None`: all of them.
    pub train_views: Option<usize>,
    pub checkpoint_every: u64,
    /// Evaluate the held-out views every this many steps (0: only at the end).
    pub eval_every: u64,
    /// Samples per ray when evaluating (the paper: 800 inside the cube).
    pub eval_samples: usize,
    /// Evaluate on at most this many held-out views (`None`: all).
    pub eval_views: Option<usize>,
    pub occupancy: OccupancyConfig,
    /// The run diverged when a step's loss exceeds this multiple of its first steps' mean.
    pub divergence_factor: f32,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            supervision: Supervision::Mesh,
            steps: 2000,
            max_seconds: None,
            batch_rays: 512,
            n_strat: 32,
            n_shell: 16,
            thickness: None,
            alpha_interval: AlphaInterval::Inference,
            miss_samples: MissSamples::AlongRay,
            sample_space: SampleSpace::Occupied,
            n_front: 16,
            front_width: 0.05,
            max_log_density: None,
            integral_quadrature: true,
            integral_opacity: true,
            surface_points: 8192,
            surface_band: 0.02,
            surface_grid: true,
            surface_hits: 36_000,
            surface_views: SurfaceViews::Sphere,
            image_samples: 128,
            depth_weight: 0.0,
            weights: LossWeights::single_scene(),
            max_lr: 1e-2,
            pct_start: 0.001,
            adam_beta1: 0.9,
            adam_beta2: 0.99,
            adam_epsilon: 1e-15,
            model: ModelSize::Auto,
            encoding: EncodingImpl::Fused,
            seed: 0,
            test_every: 10,
            train_views: None,
            checkpoint_every: 500,
            eval_every: 0,
            eval_samples: 800,
            eval_views: None,
            occupancy: OccupancyConfig::default(),
            divergence_factor: 1e3,
        }
    }
}

/// The fields in which JSON value `asked` differs from `ours`, as "field: ours, asked theirs"
/// with nested fields dotted (`occupancy.resolution`); empty when they are equal.
pub fn json_differences(ours: &serde_json::Value, asked: &serde_json::Value) -> Vec<String> {
    fn walk(path: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
        match (a, b) {
            (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
                let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
                let null = serde_json::Value::Null;
                for k in keys {
                    let sub = if path.is_empty() {
                        k.clone()
                    } else {
                        format!("{path}.{k}")
                    };
                    walk(&sub, x.get(k).unwrap_or(&null), y.get(k).unwrap_or(&null), out);
                }
            }
            _ if a != b => out.push(format!("{path}: {a}, asked {b}")),
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk("", ours, asked, &mut out);
    out
}

impl TrainConfig {
    /// The options in which `asked` differs from `self`, as "field: ours, asked theirs" with
    /// nested fields dotted (`occupancy.resolution`); empty when the two are the same run's.
    pub fn differences(&self, asked: &TrainConfig) -> Vec<String> {
        let value = |c: &TrainConfig| serde_json::to_value(c).expect("a training configuration serialises");
        json_differences(&value(self), &value(asked))
    }

    /// The surface points a step draws when the training views hit the mesh with `train_hits`
    /// rays (`surface_points` and `surface_hits`).
    pub fn surface_points_for(&self, train_hits: u64) -> usize {
        if self.surface_points == 0 || self.surface_hits == 0 || train_hits <= self.surface_hits {
            return self.surface_points;
        }
        let halvings = (train_hits as f64 / self.surface_hits as f64).log2().round() as u32;
        self.surface_points.checked_shr(halvings).unwrap_or(0).max(1)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = [
            ("steps", self.steps as f64),
            ("batch_rays", self.batch_rays as f64),
            ("image_samples", self.image_samples as f64),
            ("eval_samples", self.eval_samples as f64),
            ("test_every", self.test_every as f64),
            ("checkpoint_every", self.checkpoint_every as f64),
            ("max_lr", self.max_lr),
            ("occupancy.resolution", self.occupancy.resolution as f64),
            ("occupancy.update_every", self.occupancy.update_every as f64),
        ];
        for (name, v) in positive {
            if !(v > 0.0) {
                return Err(ConfigError::NotPositive(name));
            }
        }
        // A NaN limit never ends a run and an infinite rate is no rate: both are refused, as is
        // a time limit of zero (no step at all), which `steps` cannot be either.
        if let Some(t) = self.max_seconds {
            if !(t.is_finite() && t > 0.0) {
                return Err(ConfigError::MaxSeconds(t));
            }
        }
        if !self.max_lr.is_finite() {
            return Err(ConfigError::Range {
                name: "max_lr",
                value: self.max_lr,
                rule: "must be finite",
            });
        }
        // Counted in u64: n_strat 4294967295 wrapped the u32 sum.
        let per_ray = self.n_strat as u64 + self.n_shell as u64 + self.n_front as u64;
        if self.supervision == Supervision::Mesh && self.n_strat as u64 + self.n_shell as u64 == 0 {
            return Err(ConfigError::NotPositive("n_strat + n_shell"));
        }
        // What a size implies is bounded before anything is allocated: each of these multiplies
        // a step's or an evaluation's tensors (1e12 image samples aborted on allocation).
        let at_most = [
            ("n_strat + n_shell + n_front", per_ray, MAX_SAMPLES_PER_RAY as u64),
            ("image_samples", self.image_samples as u64, MAX_SAMPLES_PER_RAY as u64),
            ("eval_samples", self.eval_samples as u64, MAX_EVAL_SAMPLES as u64),
            ("batch_rays", self.batch_rays as u64, MAX_BATCH_RAYS as u64),
            ("surface_points", self.surface_points as u64, MAX_BATCH_RAYS as u64),
            (
                "occupancy.resolution",
                self.occupancy.resolution as u64,
                MAX_OCCUPANCY_RESOLUTION as u64,
            ),
        ];
        for (name, value, most) in at_most {
            if value > most {
                return Err(ConfigError::TooLarge { name, value, most });
            }
        }
        if !(self.surface_band > 0.0 && self.surface_band < 1.0) {
            return Err(ConfigError::Range {
                name: "surface_band",
                value: self.surface_band as f64,
                rule: "must lie in (0, 1)",
            });
        }
        if !(self.front_width > 0.0 && self.front_width < 2.0) {
            return Err(ConfigError::Range {
                name: "front_width",
                value: self.front_width as f64,
                rule: "must lie in (0, 2)",
            });
        }
        if let Some(c) = self.max_log_density {
            if !(c.is_finite() && c > 0.0) {
                return Err(ConfigError::Range {
                    name: "max_log_density",
                    value: c as f64,
                    rule: "must be positive",
                });
            }
        }
        if let Some(t) = self.thickness {
            if !(t > 0.0 && t < 1.0) {
                return Err(ConfigError::Range {
                    name: "thickness",
                    value: t as f64,
                    rule: "must lie in (0, 1)",
                });
            }
        }
        if !(0.0..1.0).contains(&self.pct_start) {
            return Err(ConfigError::Range {
                name: "pct_start",
                value: self.pct_start,
                rule: "must lie in [0, 1)",
            });
        }
        if let ModelSize::Explicit {
            finest_resolution,
            log2_table,
        } = self.model
        {
            if !(finest_resolution >= 16.0) || !(10..=24).contains(&log2_table) {
                return Err(ConfigError::ExplicitModel);
            }
        }
        // Two settings for the same samples: occupied-space sampling already places a miss's
        // second group in the occupied cells, so `near_surface` would be silently ignored.
        if self.sample_space == SampleSpace::Occupied && self.miss_samples == MissSamples::NearSurface {
            return Err(ConfigError::Contradiction(
                "miss_samples \"near_surface\" has no effect with sample_space \"occupied\" (which places every \
                 miss sample in occupied space); use sample_space \"cube\" with it",
            ));
        }
        Ok(())
    }
}

/// A training option outside what it may be.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{0} must be positive")]
    NotPositive(&'static str),
    #[error("max_seconds {0} must be a positive number of seconds")]
    MaxSeconds(f64),
    #[error("{name} {value} {rule}")]
    Range {
        name: &'static str,
        value: f64,
        rule: &'static str,
    },
    #[error("{name} is {value}, more than the {most} allowed")]
    TooLarge { name: &'static str, value: u64, most: u64 },
    #[error("model.explicit needs finest_resolution >= 16 and log2_table in 10..=24")]
    ExplicitModel,
    #[error("{0}")]
    Contradiction(&'static str),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn surface_points_halve_for_every_doubling_of_the_training_hits() {
        let c = TrainConfig::default();
        assert_eq!((c.surface_points, c.surface_hits), (8192, 36_000));
        // Sparse rays (the 12- to 48-view Kenney cars at 64²) get them all.
        for hits in [0, 8_000, 35_275, 36_000] {
            assert_eq!(c.surface_points_for(hits), 8192, "{hits}");
        }
        // Rounded to the nearest doubling: 1.41× is the boundary.
        assert_eq!(c.surface_points_for(50_000), 8192);
        assert_eq!(c.surface_points_for(52_000), 4096);
        // The default car (45 views at 128², 128,682 training hits): 3.57×, two halvings.
        assert_eq!(c.surface_points_for(128_682), 2048);
        // Never below one point, and off when asked.
        assert_eq!(c.surface_points_for(u64::MAX), 1);
        let off = TrainConfig {
            surface_hits: 0,
            ..c.clone()
        };
        assert_eq!(off.surface_points_for(10_000_000), 8192);
        let none = TrainConfig { surface_points: 0, ..c };
        assert_eq!(none.surface_points_for(10_000_000), 0);
    }
}
