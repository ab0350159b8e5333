//! Tracing one tile of rows of one view: each pixel's ray and its first K hits (the camera
//! kernel or a BVH query), the first hit shaded, the samples drawn and their alphas packed.

use crate::camera::{Intrinsics, PixelRays};
use crate::geom::{Aabb, Pose, Ray, Vec3};
use crate::gpu;
use crate::manifest::{FloatDtype, SceneConfig};
use crate::raycast::{pinhole, Hit, RayCaster};
use crate::rng::Stream;
use crate::shade::{shade, SurfaceShader};
use crate::supervision::{alpha, draw_samples, first_hit_alpha_run, pack_bits, pack_run, AlphaMode};

/// Rows per tile: small enough to balance two cores on a 128² view, large enough to amortise.
pub(super) const TILE_ROWS: u32 = 16;

/// Per-scene state shared by every tile.
pub(super) struct SceneCtx<'a> {
    pub config: &'a SceneConfig,
    pub k: Intrinsics,
    pub poses: &'a [Pose],
    pub hits: HitFinder,
    pub shader: SurfaceShader<'a>,
    pub cube: Aabb,
    pub scene_key: u64,
}

thread_local! {
    /// Each worker's camera-kernel scratch (one tile's hits and ray shears), kept across tiles,
    /// shards and scenes.
    pub(super) static BAND_SCRATCH: std::cell::RefCell<pinhole::BandHits> = Default::default();
}

/// A scene's hit kernel with what it searches: the camera kernel's sorted triangles, a BVH, or
/// the same BVH on the GPU.
pub(super) enum HitFinder {
    Camera(pinhole::Scene),
    Bvh(RayCaster),
    Gpu(gpu::GpuScene),
}

/// What a view's tiles read that was made for the whole view before them.
#[derive(Clone, Copy)]
pub(super) enum ViewPrep<'a> {
    /// Nothing: the BVH kernel queries ray by ray.
    None,
    /// The view binned for the camera kernel.
    Bins(&'a pinhole::View),
    /// The hits the GPU found for the shard's rays; pixel p of this view is ray `first + p`.
    Gpu { hits: &'a gpu::Hits, first: usize },
}

/// What one tile of rows of one view produced, struct-of-arrays in ray order. `origins`,
/// `dirs` and `pixel` are filled for format-2 shards only (format 3 recomputes them).
#[derive(Default)]
pub(super) struct TileOut {
    pub origins: Vec<f32>,
    pub dirs: Vec<f32>,
    pub pixel: Vec<u32>,
    pub hit_t: Vec<f32>,
    pub rgb: Vec<f32>,
    pub normal: Vec<f32>,
    pub alpha: Vec<u8>,
    pub sample_t: Vec<f32>,
    pub n_hit: u64,
    /// CPU seconds this tile took, and of them finding its hits with the camera kernel.
    pub tile_s: f64,
    pub hits_s: f64,
    /// The first pixel (x, y) whose colour or normal is not finite in the shard's dtype, with them.
    pub non_finite: Option<(u32, u32, Vec3, Vec3)>,
}

impl TileOut {
    /// Empties the tile and makes room for `n` rays of `k` hits and `samples` samples (stored
    /// sample distances only when `sample_t`), so that filling it never reallocates: growing
    /// from empty copied every buffer several times over (3.4M of a bunny view's 43M instructions
    /// in the first shard, whose buffers are fresh) and touched twice the memory.
    fn clear_for(&mut self, n: usize, k: usize, samples: usize, sample_t: bool, geometry: bool) {
        let g = if geometry { 3 } else { 0 };
        for (v, per_ray) in [
            (&mut self.origins, g),
            (&mut self.dirs, g),
            (&mut self.hit_t, k),
            (&mut self.rgb, 3),
            (&mut self.normal, 3),
            (&mut self.sample_t, if sample_t { samples } else { 0 }),
        ] {
            v.clear();
            v.reserve_exact(n * per_ray);
        }
        self.pixel.clear();
        self.pixel.reserve_exact(g * n);
        self.alpha.clear();
        self.alpha.reserve_exact(n * samples.div_ceil(8));
        self.n_hit = 0;
        self.non_finite = None;
        self.tile_s = 0.0;
        self.hits_s = 0.0;
    }
}

impl SceneCtx<'_> {
    /// Traces rows [y0, y1) of `view`: hits, shading, samples and alphas of every pixel.
    /// `out` is cleared first and keeps its capacity, so buffers recycled from the previous shard
    /// are filled without fresh page faults. `prep` is the view binned for the camera kernel
    /// (whose rows are one of its bands, traced into `band`: a worker's scratch, reused from
    /// tile to tile, since one per tile was 32 MB touched per shard) or the GPU's hits.
    pub(super) fn trace_tile(
        &self,
        view: usize,
        y0: u32,
        y1: u32,
        prep: ViewPrep<'_>,
        band: &mut pinhole::BandHits,
        out: &mut TileOut,
    ) {
        let t_tile = std::time::Instant::now();
        let c = self.config;
        let kmax = c.max_hits as usize;
        let n_samples = c.schedule.n_samples();
        let geometry = c.shard_format == 2;
        out.clear_for(
            ((y1 - y0) * self.k.width) as usize,
            kmax,
            n_samples,
            c.store_sample_t,
            geometry,
        );
        let pose = &self.poses[view];
        let eye = pose.eye().as_vec3();
        let rays = PixelRays::new(&self.k, pose);
        let h = c.schedule.half_thickness();
        let background = Vec3::from(c.background);
        // Colours are stored as f16 by default, where anything above 65504 is infinite.
        let largest = match c.color_dtype {
            FloatDtype::F16 => half::f16::MAX.to_f32(),
            FloatDtype::F32 => f32::MAX,
        };
        let mut bvh_hits: Vec<Hit> = Vec::with_capacity(2 * kmax);
        let mut t_hits: Vec<f32> = Vec::with_capacity(kmax);
        let mut samples: Vec<f32> = Vec::with_capacity(n_samples);
        if let HitFinder::Camera(scene) = &self.hits {
            let ViewPrep::Bins(bins) = prep else {
                panic!("the camera kernel bins every view first")
            };
            debug_assert_eq!(y0 % TILE_ROWS, 0, "tiles are the binning's bands");
            // K = 1 asks for the closest hit, which the camera kernel finds as a list of one.
            band.trace(bins, (y0 / TILE_ROWS) as usize, scene, &rays, kmax);
            out.hits_s = t_tile.elapsed().as_secs_f64();
        }
        for y in y0..y1 {
            for x in 0..self.k.width {
                // 1. The pixel's ray and every hit along it, closest first (the camera kernel
                // made the band's rays already).
                let (ray, hits): (Ray, &[Hit]) = match &self.hits {
                    HitFinder::Camera(_) => {
                        let (row, x) = ((y - y0) as usize, x as usize);
                        // The shader's reads for the pixels ahead, in two stages (a triangle's
                        // indices, then its corners): one pixel's work is too long for the
                        // processor to reach the next pixel's loads by itself.
                        let width = self.k.width as usize;
                        if self.shader.prefetches() {
                            if let Some(h) = (x + 8 < width).then(|| band.pixel(row, x + 8).first()).flatten() {
                                self.shader.prefetch_triangle(h.tri);
                            }
                            if let Some(h) = (x + 4 < width).then(|| band.pixel(row, x + 4).first()).flatten() {
                                self.shader.prefetch_corners(h.tri);
                            }
                        }
                        (
                            Ray {
                                origin: eye,
                                dir: band.dir(row, x),
                            },
                            band.pixel(row, x),
                        )
                    }
                    HitFinder::Bvh(caster) => {
                        let ray = rays.ray(x, y);
                        caster.hits(ray.origin, ray.dir, f32::INFINITY, kmax, &mut bvh_hits);
                        (ray, &bvh_hits)
                    }
                    HitFinder::Gpu(_) => {
                        let ViewPrep::Gpu { hits, first } = prep else {
                            panic!("the GPU finds each shard's hits first")
                        };
                        (rays.ray(x, y), hits.ray(first + (y * self.k.width + x) as usize))
                    }
                };
                t_hits.clear();
                t_hits.extend(hits.iter().map(|h| h.t));
                t_hits.resize(kmax, f32::INFINITY);
                // 2. Shade the first hit; a miss sees the background.
                let (rgb, normal) = match hits.first() {
                    Some(hit) => {
                        out.n_hit += 1;
                        let s = self.shader.surface(hit);
                        (shade(&c.shading, &s, eye), s.normal)
                    }
                    None => (background, Vec3::ZERO),
                };
                if !(rgb.abs().max_element() <= largest && normal.is_finite()) && out.non_finite.is_none() {
                    out.non_finite = Some((x, y, rgb, normal));
                }
                // 3. Samples between the ray's entry and exit of the cube, plus the shell.
                let (t_near, t_far) = self.cube.intersect(&ray).unwrap_or((0.0, 0.0));
                let pixel_index = (y * self.k.width + x) as u64;
                let stream = Stream::new(c.sample_seed, self.scene_key, view as u64, pixel_index);
                let full = c.store_sample_t || (c.schedule.alpha == AlphaMode::AllHits && hits.len() > 1);
                match hits.first() {
                    _ if full => {
                        let t_hit = hits.first().map(|h| h.t);
                        draw_samples(&c.schedule, &stream, t_near, t_far, t_hit, &mut samples);
                        let alphas = samples.iter().map(|&t| alpha(t, &t_hits, h, c.schedule.alpha));
                        pack_bits(alphas, &mut out.alpha, n_samples);
                        if c.store_sample_t {
                            out.sample_t.extend_from_slice(&samples);
                        }
                    }
                    // One surface: the opaque samples are one run, found without drawing them all.
                    Some(hit) => {
                        let (first, count) = first_hit_alpha_run(&c.schedule, &stream, t_near, t_far, hit.t);
                        pack_run(first, count, &mut out.alpha, n_samples);
                    }
                    // A miss is transparent everywhere, whatever its samples.
                    None => pack_run(0, 0, &mut out.alpha, n_samples),
                }
                if geometry {
                    out.origins.extend_from_slice(&ray.origin.to_array());
                    out.dirs.extend_from_slice(&ray.dir.to_array());
                    out.pixel.extend_from_slice(&[view as u32, x, y]);
                }
                out.hit_t.extend_from_slice(&t_hits);
                out.rgb.extend_from_slice(&rgb.to_array());
                out.normal.extend_from_slice(&normal.to_array());
            }
        }
        out.tile_s = t_tile.elapsed().as_secs_f64();
    }
}
