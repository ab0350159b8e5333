//! Ray casting against a triangle mesh: an 8-wide BVH traversed with a
//! watertight ray/triangle test (Woop, Benthin, Wald, "Watertight Ray/Triangle Intersection",
//! JCGT 2013), closest hit with triangle id and barycentrics, and the first K hits along a ray.
//!
//! A binary tree is built first (by default our own SAH build that counts leaf packs, [`sah`];
//! the fast presets run obvhs's PLOC and reinsertion; spatial pre-splits by obvhs); queries
//! traverse our own 8-wide layout of it ([`wide`], collapsed for the least SAH cost), four
//! triangles at a time. With AVX2 the batch query [`RayCaster::closest_rays`] traces runs of
//! eight coherent rays (a camera's neighbouring pixels) as one packet (`packet`), with the
//! same hits to the bit.
//! Exact ties in the closest hit go to the smallest triangle id, so answers do not depend on the
//! tree. obvhs's own triangle test is not
//! watertight and its `Triangle::compute_barycentric` is scaled wrongly in 0.4.0 (CRATES.md), so
//! only [`intersect_watertight`] decides hits.

#[cfg(target_arch = "x86_64")]
pub mod batch;
mod packet;
pub mod pinhole;
mod sah;
mod wide;

use std::time::Duration;

use glam::Vec4Swizzles;
use obvhs::aabb::Aabb as BvhAabb;
use obvhs::bvh2::reinsertion::ReinsertionOptimizer;
use obvhs::bvh2::Bvh2;
use obvhs::ploc::PlocBuilder;
use obvhs::splits::split_aabbs_preset;
use obvhs::triangle::Triangle;
use obvhs::BvhBuildParams;
use serde::{Deserialize, Serialize};

use crate::geom::{Vec3, Vec3A, Vec4};

pub use wide::WIDTH;

/// One intersection: distance along the ray's direction (in units of `|dir|`), the triangle's
/// index in the mesh, and Embree's barycentrics: hit = (1 − u − v)·v0 + u·v1 + v·v2.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub t: f32,
    pub tri: u32,
    pub u: f32,
    pub v: f32,
}

/// BVH build presets, with obvhs's names: how the binary BVH is built before the collapse into
/// 8-wide nodes, from the quickest build to the slowest (build time against traversal speed).
/// The three fast presets run obvhs's PLOC with its presets' parameters; the default and the
/// slower ones run [`sah`]'s top-down build, whose splits count leaf packs (fuller packs: 97% of
/// the lanes on the subdivided bunny against PLOC's 69%, a smaller tree; 1.05–1.21× the rays per
/// second on meshes of 12k–278k triangles and 1.00–1.07× on the 2k–4k of the cars in two
/// interleaved A/Bs, BENCHMARKS.md). Every preset gives the same hits; only speed differs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BvhPreset {
    /// PLOC, smallest search distance, no reinsertion.
    FastestBuild,
    /// PLOC, smallest search distance, reinsertion of 1% of the nodes.
    VeryFastBuild,
    /// PLOC, low search distance, reinsertion of 2%.
    FastBuild,
    /// The pack-counting SAH build, binned (a full sweep on nodes of at most 64 primitives).
    #[default]
    MediumBuild,
    /// The same over spatial pre-splits of the largest triangles' boxes (obvhs's
    /// `split_aabbs_preset`).
    SlowBuild,
    /// The same as `SlowBuild` with a full sweep at every node rather than bins (1.3–1.9× the
    /// build time of `MediumBuild` on 278k triangles, and no faster to trace in BENCHMARKS.md).
    VerySlowBuild,
}

impl BvhPreset {
    pub const ALL: [BvhPreset; 6] = [
        BvhPreset::FastestBuild,
        BvhPreset::VeryFastBuild,
        BvhPreset::FastBuild,
        BvhPreset::MediumBuild,
        BvhPreset::SlowBuild,
        BvhPreset::VerySlowBuild,
    ];

    fn params(self) -> BvhBuildParams {
        match self {
            BvhPreset::FastestBuild => BvhBuildParams::fastest_build(),
            BvhPreset::VeryFastBuild => BvhBuildParams::very_fast_build(),
            BvhPreset::FastBuild => BvhBuildParams::fast_build(),
            BvhPreset::MediumBuild => BvhBuildParams::medium_build(),
            BvhPreset::SlowBuild => BvhBuildParams::slow_build(),
            BvhPreset::VerySlowBuild => BvhBuildParams::very_slow_build(),
        }
    }

    /// For the presets built by [`sah`]: the largest node it splits by a full sweep.
    fn sah_sweep_max(self) -> Option<usize> {
        match self {
            BvhPreset::FastestBuild | BvhPreset::VeryFastBuild | BvhPreset::FastBuild => None,
            BvhPreset::MediumBuild | BvhPreset::SlowBuild => Some(sah::SWEEP_MAX),
            BvhPreset::VerySlowBuild => Some(usize::MAX),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            BvhPreset::FastestBuild => "fastest_build",
            BvhPreset::VeryFastBuild => "very_fast_build",
            BvhPreset::FastBuild => "fast_build",
            BvhPreset::MediumBuild => "medium_build",
            BvhPreset::SlowBuild => "slow_build",
            BvhPreset::VerySlowBuild => "very_slow_build",
        }
    }
}

/// A BVH over a triangle soup, ready for queries from many threads.
pub struct RayCaster {
    bvh: wide::Wide,
    /// Number of BVH primitives (a triangle appears more than once with spatial splits).
    n_prims: usize,
    /// Whether the traversal runs its AVX2 build (checked once, at build time).
    avx2: bool,
    pub build_time: Duration,
}

/// Per-ray constants of the watertight test: the dominant axis and the shear that maps the ray
/// onto +z (Woop et al., section 3).
#[derive(Clone, Copy)]
pub(crate) struct Shear {
    origin: Vec3A,
    /// The origin's coordinates along kx, ky, kz.
    o_k: [f32; 3],
    kx: usize,
    ky: usize,
    kz: usize,
    sx: f32,
    sy: f32,
    sz: f32,
}

/// A component of −0.0 is not < 0 yet has a negative inverse, which can set a box test's near
/// and far planes against each other (it did in obvhs's traversal). Adding +0.0 turns −0.0
/// into +0.0 and changes nothing else.
#[inline(always)]
fn definite_direction(d: Vec3A) -> Vec3A {
    d + Vec3A::ZERO
}

/// Rays are traced from a point [`LEAD`] (in units of t) behind their origin and the lead is
/// subtracted from every hit again; the shifted origin is the ray the watertight test sees
/// exactly. It was introduced because obvhs's CWBVH box test clamps a box's entry distance to at
/// least 1e-4 (absolute), which missed surfaces next to the origin; our own traversal has no
/// such clamp, but the lead stays so that every distance (and every committed fixture and
/// brute-force reference) stays the same to the bit.
const LEAD: f32 = 1e-3;

/// The ray every query traverses and intersects: −0.0 made +0.0, the origin moved [`LEAD`]
/// behind, and the watertight test's per-ray shear. Hits come back at t + LEAD.
#[inline(always)]
fn traced_ray(origin: Vec3, dir: Vec3) -> (Vec3A, Vec3A, Shear) {
    let (o, d) = traced_origin_dir(origin, dir);
    (o, d, Shear::new(o, d))
}

/// [`traced_ray`] without the shear, for queries that make it lazily ([`LazyShear`]).
#[inline(always)]
fn traced_origin_dir(origin: Vec3, dir: Vec3) -> (Vec3A, Vec3A) {
    let d = definite_direction(Vec3A::from(dir));
    (Vec3A::from(origin) - d * LEAD, d)
}

/// The watertight test's kx and ky for each dominant axis kz, swapped for a negative dominant
/// component to keep the winding: `SHEAR_AXES[kz][negative]`.
const SHEAR_AXES: [[(usize, usize); 2]; 3] = [[(1, 2), (2, 1)], [(2, 0), (0, 2)], [(0, 1), (1, 0)]];

impl Shear {
    #[inline(always)]
    fn new(origin: Vec3A, dir: Vec3A) -> Shear {
        // Branch-free: rays of one batch rarely share their dominant axis in a way a branch
        // predictor could learn, and this runs once per ray.
        // Arrays, not glam's `Vec3A` indexing, which matches on the index (branches per ray).
        let d = dir.to_array();
        let a = dir.abs().to_array();
        let not_x = (a[0] < a[1]) | (a[0] < a[2]);
        let kz = not_x as usize * (1 + (a[1] < a[2]) as usize);
        let (kx, ky) = SHEAR_AXES[kz][(d[kz] < 0.0) as usize];
        // One vector division, lane for lane the same as the three scalar ones.
        let s = Vec3A::new(d[kx], d[ky], 1.0) / Vec3A::splat(d[kz]);
        let o = origin.to_array();
        Shear {
            origin,
            o_k: [o[kx], o[ky], o[kz]],
            kx,
            ky,
            kz,
            sx: s.x,
            sy: s.y,
            sz: s.z,
        }
    }
}

/// The watertight test: returns (t, u, v) when the ray meets the triangle with t in (t_min, t_max).
/// Both faces count. Edge functions that come out exactly zero in f32 are recomputed in f64, so a
/// ray through a shared edge or vertex hits at least one of the triangles that share it.
#[inline(always)]
pub(crate) fn intersect_watertight(s: &Shear, tri: &[Vec3A; 3], t_min: f32, t_max: f32) -> Option<(f32, f32, f32)> {
    // Arrays, not `Vec3A`s: glam indexes a `Vec3A` through a `match` on the index, three
    // branches per access and 22% of the camera kernel's instructions.
    let a = (tri[0] - s.origin).to_array();
    let b = (tri[1] - s.origin).to_array();
    let c = (tri[2] - s.origin).to_array();
    let (ax, ay) = (a[s.kx] - s.sx * a[s.kz], a[s.ky] - s.sy * a[s.kz]);
    let (bx, by) = (b[s.kx] - s.sx * b[s.kz], b[s.ky] - s.sy * b[s.kz]);
    let (cx, cy) = (c[s.kx] - s.sx * c[s.kz], c[s.ky] - s.sy * c[s.kz]);
    let mut eu = cx * by - cy * bx;
    let mut ev = ax * cy - ay * cx;
    let mut ew = bx * ay - by * ax;
    if eu == 0.0 || ev == 0.0 || ew == 0.0 {
        let (ax, ay, bx, by, cx, cy) = (ax as f64, ay as f64, bx as f64, by as f64, cx as f64, cy as f64);
        eu = (cx * by - cy * bx) as f32;
        ev = (ax * cy - ay * cx) as f32;
        ew = (bx * ay - by * ax) as f32;
    }
    if (eu < 0.0 || ev < 0.0 || ew < 0.0) && (eu > 0.0 || ev > 0.0 || ew > 0.0) {
        return None;
    }
    let det = eu + ev + ew;
    if det == 0.0 {
        return None;
    }
    let (az, bz, cz) = (s.sz * a[s.kz], s.sz * b[s.kz], s.sz * c[s.kz]);
    let t_scaled = eu * az + ev * bz + ew * cz;
    // Compare before dividing, keeping the sign of det in mind (both faces are hit).
    let inv = 1.0 / det;
    let t = t_scaled * inv;
    if !(t > t_min && t < t_max) {
        return None;
    }
    Some((t, ev * inv, ew * inv))
}

/// A triangle's corners axis by axis, `[xs, ys, zs]`, one corner per lane (the fourth lane
/// zero): the layout [`intersect_columns`] reads.
pub(crate) type Columns = [Vec4; 3];

pub(crate) fn columns(tri: &[Vec3A; 3]) -> Columns {
    [0, 1, 2].map(|axis| Vec4::new(tri[0][axis], tri[1][axis], tri[2][axis], 0.0))
}

/// [`intersect_watertight`] on a triangle stored by axis, the three corners in the lanes of one
/// SSE vector: the same operations in the same order lane by lane, so the same results to the
/// bit, in less than half of the scalar test's instructions (no per-corner indexing by the ray's
/// axes, one branch on the edge signs instead of a chain). For the camera kernel, which tests
/// one triangle against one pixel at a time.
#[inline(always)]
pub(crate) fn intersect_columns(s: &Shear, tri: &Columns, t_min: f32, t_max: f32) -> Option<(f32, f32, f32)> {
    let [ox, oy, oz] = s.o_k;
    let z = tri[s.kz] - Vec4::splat(oz);
    let x = (tri[s.kx] - Vec4::splat(ox)) - Vec4::splat(s.sx) * z;
    let y = (tri[s.ky] - Vec4::splat(oy)) - Vec4::splat(s.sy) * z;
    // Lanes (eu, ev, ew, 0): cx·by − cy·bx, ax·cy − ay·cx, bx·ay − by·ax.
    let mut e = x.zxyw() * y.yzxw() - y.zxyw() * x.yzxw();
    if e.cmpeq(Vec4::ZERO).bitmask() & 7 != 0 {
        let (ax, bx, cx) = (x.x as f64, x.y as f64, x.z as f64);
        let (ay, by, cy) = (y.x as f64, y.y as f64, y.z as f64);
        e = Vec4::new(
            (cx * by - cy * bx) as f32,
            (ax * cy - ay * cx) as f32,
            (bx * ay - by * ax) as f32,
            0.0,
        );
    }
    let negative = e.cmplt(Vec4::ZERO).bitmask() & 7;
    let positive = e.cmpgt(Vec4::ZERO).bitmask() & 7;
    if negative != 0 && positive != 0 {
        return None;
    }
    let det = e.x + e.y + e.z;
    if det == 0.0 {
        return None;
    }
    let scaled = e * (Vec4::splat(s.sz) * z);
    let t_scaled = scaled.x + scaled.y + scaled.z;
    let inv = 1.0 / det;
    let t = t_scaled * inv;
    if !(t > t_min && t < t_max) {
        return None;
    }
    Some((t, e.y * inv, e.z * inv))
}

impl RayCaster {
    /// Builds the BVH over `triangles` (indices into `positions`).
    pub fn build(positions: &[Vec3], triangles: &[[u32; 3]], preset: BvhPreset) -> RayCaster {
        let tris: Vec<Triangle> = triangles
            .iter()
            .map(|t| {
                let [v0, v1, v2] = t.map(|i| Vec3A::from(positions[i as usize]));
                Triangle { v0, v1, v2 }
            })
            .collect();
        let start = std::time::Instant::now();
        let bvh2 = build_padded_bvh2(&tris, preset);
        let corners: Vec<[Vec3A; 3]> = bvh2
            .primitive_indices
            .iter()
            .map(|&i| {
                let t = &tris[i as usize];
                [t.v0, t.v1, t.v2]
            })
            .collect();
        let bvh = wide::Wide::collapse(&bvh2, &corners, &bvh2.primitive_indices);
        RayCaster {
            bvh,
            n_prims: corners.len(),
            avx2: has_avx2(),
            build_time: start.elapsed(),
        }
    }

    /// The BVH's size and expected cost (see [`wide::Stats`]).
    pub fn stats(&self) -> wide::Stats {
        self.bvh.stats()
    }

    pub fn n_primitives(&self) -> usize {
        self.n_prims
    }

    /// The tree's node levels below the root.
    pub fn depth(&self) -> usize {
        self.bvh.depth
    }

    /// The tree as the GPU's shader reads it (`Wide::gpu_words`): nodes and packs as 32-bit
    /// words, 56 a node and 40 a pack.
    pub fn gpu_words(&self) -> (Vec<u32>, Vec<u32>) {
        self.bvh.gpu_words()
    }

    /// The closest hit with t in (0, t_max), or `None`; of hits at the same distance, the one
    /// with the smallest triangle id.
    #[inline]
    pub fn closest(&self, origin: Vec3, dir: Vec3, t_max: f32) -> Option<Hit> {
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: `avx2` is set only where the CPU reports AVX2.
            return unsafe { self.closest_avx2(origin, dir, t_max) };
        }
        self.closest_in::<false>(origin, dir, t_max)
    }

    /// The closest hit of each ray in `rays` (origin and direction, six floats per ray, t in
    /// (0, ∞)) into `out`: the same answers as [`RayCaster::closest`], without a call per ray.
    pub fn closest_rays(&self, rays: &[[f32; 6]], out: &mut [Option<Hit>]) {
        assert_eq!(rays.len(), out.len(), "one output per ray");
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: `avx2` is set only where the CPU reports AVX2.
            return unsafe { self.closest_rays_avx2(rays, out) };
        }
        self.closest_rays_in::<false>(rays, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn closest_rays_avx2(&self, rays: &[[f32; 6]], out: &mut [Option<Hit>]) {
        self.closest_rays_in::<true>(rays, out)
    }

    /// With AVX2, runs of eight rays that share an octant and a dominant axis (a camera's
    /// neighbouring pixels, mostly) are traced as one packet ([`packet`]), the others one by one.
    #[inline(always)]
    fn closest_rays_in<const AVX2: bool>(&self, rays: &[[f32; 6]], out: &mut [Option<Hit>]) {
        let one = |r: &[f32; 6]| Vec3::new(r[0], r[1], r[2]);
        let single = |r: &[f32; 6]| self.closest_in::<AVX2>(one(r), Vec3::new(r[3], r[4], r[5]), f32::INFINITY);
        #[cfg(target_arch = "x86_64")]
        if AVX2 {
            let mut stack = packet::stack(&self.bvh);
            let mut p = packet::Packet::new(LEAD);
            let (runs, rest) = rays.as_chunks::<{ packet::LANES }>();
            let (outs, rest_out) = out.split_at_mut(runs.len() * packet::LANES);
            for (run, outs) in runs.iter().zip(outs.as_chunks_mut::<{ packet::LANES }>().0) {
                // SAFETY: `AVX2` is set only in the AVX2 build of this function.
                if !unsafe { p.fill(run) } {
                    for (r, o) in run.iter().zip(outs) {
                        *o = single(r);
                    }
                    continue;
                }
                let mut best = packet::Best::new(f32::INFINITY);
                // SAFETY: as above.
                unsafe { packet::closest(&self.bvh, &p, &mut best, &mut stack) };
                for (lane, o) in outs.iter_mut().enumerate() {
                    *o = best.hit(lane).map(|h| Hit { t: h.t - LEAD, ..h });
                }
            }
            for (r, o) in rest.iter().zip(rest_out) {
                *o = single(r);
            }
            return;
        }
        for (r, o) in rays.iter().zip(out) {
            *o = single(r);
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn closest_avx2(&self, origin: Vec3, dir: Vec3, t_max: f32) -> Option<Hit> {
        self.closest_in::<true>(origin, dir, t_max)
    }

    #[inline(always)]
    /// `AVX2`: whether the caller runs with AVX2 enabled (the traversal then uses it).
    fn closest_in<const AVX2: bool>(&self, origin: Vec3, dir: Vec3, t_max: f32) -> Option<Hit> {
        let (o, d) = traced_origin_dir(origin, dir);
        let ray = wide::SlabRay::new(o, d);
        let lead = LEAD;
        let mut q = ClosestHit {
            shear: LazyShear::new(o, d),
            t_min: lead,
            best: None,
        };
        self.bvh.traverse::<_, AVX2>(&ray, lead, t_max + lead, &mut q);
        q.best.map(|(t, prim, u, v)| Hit {
            t: t - lead,
            tri: prim,
            u,
            v,
        })
    }

    /// The first `k` distinct hits with t in (0, t_max), ascending, written into `out` (cleared
    /// first). Hits of the same triangle or at the same distance (a ray through a shared edge
    /// meets both triangles) are counted once, the one with the smaller triangle id kept.
    ///
    /// A closest-hit traversal whose leaf handler ([`KHits`]) keeps the k best hits and reports
    /// the k-th distance as the far bound, so the traversal prunes everything beyond it (instead of visiting every
    /// primitive along the ray and sorting).
    pub fn hits(&self, origin: Vec3, dir: Vec3, t_max: f32, k: usize, out: &mut Vec<Hit>) {
        out.clear();
        if k == 0 {
            return;
        }
        if k == 1 {
            out.extend(self.closest(origin, dir, t_max));
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: `avx2` is set only where the CPU reports AVX2.
            return unsafe { self.hits_avx2(origin, dir, t_max, k, out) };
        }
        self.hits_in::<false>(origin, dir, t_max, k, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn hits_avx2(&self, origin: Vec3, dir: Vec3, t_max: f32, k: usize, out: &mut Vec<Hit>) {
        self.hits_in::<true>(origin, dir, t_max, k, out)
    }

    #[inline(always)]
    fn hits_in<const AVX2: bool>(&self, origin: Vec3, dir: Vec3, t_max: f32, k: usize, out: &mut Vec<Hit>) {
        let (o, d) = traced_origin_dir(origin, dir);
        let ray = wide::SlabRay::new(o, d);
        let lead = LEAD;
        let mut q = KHits {
            shear: LazyShear::new(o, d),
            t_min: lead,
            k,
            out,
        };
        self.bvh.traverse::<_, AVX2>(&ray, lead, t_max + lead, &mut q);
    }
}

/// A ray's [`Shear`], made when its first leaf is reached: most camera rays that miss never reach
/// one (0.06 packs per miss ray on the sedan), and for them the setup was a fifth of their
/// instructions.
struct LazyShear {
    origin: Vec3A,
    dir: Vec3A,
    shear: Option<Shear>,
}

impl LazyShear {
    #[inline(always)]
    fn new(origin: Vec3A, dir: Vec3A) -> LazyShear {
        LazyShear {
            origin,
            dir,
            shear: None,
        }
    }

    /// One whose shear is made already.
    #[inline(always)]
    fn made(shear: Shear) -> LazyShear {
        LazyShear {
            origin: shear.origin,
            dir: Vec3A::ZERO,
            shear: Some(shear),
        }
    }

    #[inline(always)]
    fn get(&mut self) -> &Shear {
        let (o, d) = (self.origin, self.dir);
        self.shear.get_or_insert_with(|| Shear::new(o, d))
    }
}

/// The closest-hit query's leaf handler: the nearest (t, triangle id, u, v) so far.
struct ClosestHit {
    shear: LazyShear,
    t_min: f32,
    best: Option<(f32, u32, f32, f32)>,
}

impl wide::Leaves for ClosestHit {
    #[inline(always)]
    fn visit(&mut self, pack: &wide::Pack, mut t_max: f32) -> f32 {
        // Once there is a hit, `t_max` is its distance, and a hit at the same distance must
        // still reach the comparison below.
        let limit = if self.best.is_some() { t_max.next_up() } else { t_max };
        let h = wide::intersect_pack(self.shear.get(), pack, self.t_min, limit);
        let mut m = h.mask;
        while m != 0 {
            let l = m.trailing_zeros() as usize;
            m &= m - 1;
            // Of two hits at the same distance the smaller triangle id wins (as in the k-hit
            // queries and the brute-force reference), so that the answer does not depend on the
            // BVH's shape or the order it is traversed in.
            let prim = pack.prim(l);
            if nearer(h.t[l], prim, self.best.map(|(bt, bp, _, _)| (bt, bp))) {
                t_max = h.t[l];
                self.best = Some((h.t[l], prim, h.u[l], h.v[l]));
            }
        }
        t_max
    }
}

/// Whether a hit at `t` on triangle `prim` beats the closest so far (`best`: its distance and
/// triangle): nearer, or as near with a smaller triangle id. The closest-hit queries' one
/// tie-break, for single rays ([`ClosestHit`]) and packets alike.
#[inline(always)]
fn nearer(t: f32, prim: u32, best: Option<(f32, u32)>) -> bool {
    match best {
        None => true,
        Some((bt, bp)) => t < bt || (t == bt && prim < bp),
    }
}

/// The k-hit query's leaf handler: the k nearest distinct hits so far, in `out`.
struct KHits<'a> {
    shear: LazyShear,
    t_min: f32,
    k: usize,
    out: &'a mut Vec<Hit>,
}

impl wide::Leaves for KHits<'_> {
    #[inline(always)]
    fn visit(&mut self, pack: &wide::Pack, t_max: f32) -> f32 {
        let lead = self.t_min;
        let h = wide::intersect_pack(self.shear.get(), pack, lead, t_max);
        let mut m = h.mask;
        while m != 0 {
            let l = m.trailing_zeros() as usize;
            m &= m - 1;
            let hit = Hit {
                t: h.t[l] - lead,
                tri: pack.prim(l),
                u: h.u[l],
                v: h.v[l],
            };
            insert_distinct(self.out, hit, self.k);
        }
        if self.out.len() == self.k {
            // Slightly beyond the k-th distance, so exact ties still reach the test.
            (self.out[self.k - 1].t + lead) * (1.0 + 8.0 * f32::EPSILON)
        } else {
            t_max
        }
    }
}

/// Whether this CPU runs the AVX2 build of the traversal.
fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Two hits closer than this are one surface seen twice (a shared edge, a split primitive).
#[inline(always)]
fn same_surface(a: &Hit, b: &Hit) -> bool {
    a.tri == b.tri || (a.t - b.t).abs() <= 4.0 * f32::EPSILON * a.t.max(b.t)
}

/// Inserts `h` into the ascending list `out` of at most `k` distinct hits, ordered by
/// (t, triangle id): a duplicate of an earlier entry is dropped, later duplicates of `h` go.
/// The BVH may offer a triangle twice (split primitives); the rest is
/// [`insert_distinct_fixed`].
#[inline]
fn insert_distinct(out: &mut Vec<Hit>, h: Hit, k: usize) {
    let pos = out.partition_point(|x| x.t < h.t || (x.t == h.t && x.tri < h.tri));
    let duplicate = pos > 0 && same_surface(&out[pos - 1], &h);
    if !duplicate && out.iter().any(|x| x.tri == h.tri) {
        // The same triangle further along (a split primitive): keep the nearer copy.
        out.retain(|x| x.tri != h.tri);
    }
    let mut len = out.len() as u8;
    // Slots beyond `len` are never read.
    out.resize(k, h);
    insert_distinct_fixed(out, &mut len, h);
    out.truncate(len as usize);
}

/// Inserts `h` into the ascending list of distinct hits held in the first `len` of k slots,
/// ordered by (t, triangle id): a duplicate of an earlier entry (one surface seen twice, at a
/// shared edge) is dropped, later duplicates of `h` are replaced by it, and the k-th falls off a
/// full list. For callers that never offer the same triangle twice (the camera kernel tests each
/// triangle once per ray; [`insert_distinct`] handles the BVH's split primitives first).
#[inline]
fn insert_distinct_fixed(list: &mut [Hit], len: &mut u8, h: Hit) {
    let (n, k) = (*len as usize, list.len());
    let pos = list[..n].partition_point(|x| x.t < h.t || (x.t == h.t && x.tri < h.tri));
    if pos == k || (pos > 0 && same_surface(&list[pos - 1], &h)) {
        return;
    }
    let mut end = pos;
    while end < n && same_surface(&h, &list[end]) {
        end += 1;
    }
    if end == pos {
        // Nothing merged: shift the tail right by one, the k-th falling off a full list.
        let new_n = (n + 1).min(k);
        list.copy_within(pos..new_n - 1, pos + 1);
        list[pos] = h;
        *len = new_n as u8;
    } else {
        // h stands for the entries [pos, end) it merges with.
        list[pos] = h;
        list.copy_within(end..n, pos + 1);
        *len = (n - (end - pos) + 1) as u8;
    }
}

/// The preset's BVH2 build (obvhs's PLOC as in its `build_cwbvh_from_tris`, or [`sah`]), every
/// primitive box padded by a millionth of the scene's extent before the build. A slab test
/// (ours, as obvhs's) rounds like any float code, so a ray lying (to rounding) in the plane of a
/// box face can be culled from a box that holds the triangle it hits on an edge; the padding
/// makes the box test conservative, so only the watertight triangle test decides. It costs no
/// measurable speed.
fn build_padded_bvh2(tris: &[Triangle], preset: BvhPreset) -> Bvh2 {
    let params = preset.params();
    let mut scene = BvhAabb::empty();
    for t in tris {
        scene = scene.union(&t.aabb());
    }
    let extent = (scene.max - scene.min).max_element();
    let pad = Vec3A::splat(1e-6 * extent.max(f32::MIN_POSITIVE) + 1e-30);
    let mut aabbs: Vec<BvhAabb> = tris.iter().map(|t| t.aabb()).collect();
    let mut indices: Vec<u32> = (0..tris.len() as u32).collect();
    if params.pre_split {
        let half_areas = aabbs.iter().map(|a| a.half_area());
        let largest = half_areas.clone().fold(0.0f32, f32::max);
        let average = half_areas.sum::<f32>() / tris.len().max(1) as f32;
        split_aabbs_preset(&mut aabbs, &mut indices, tris, average, largest);
    }
    for a in &mut aabbs {
        a.min -= pad;
        a.max += pad;
    }
    let sah_sweep_max = preset.sah_sweep_max();
    let mut bvh2 = match sah_sweep_max {
        Some(sweep_max) => sah::build(&aabbs, indices, sweep_max),
        None => PlocBuilder::with_capacity(aabbs.len()).build(
            params.ploc_search_distance,
            &aabbs,
            indices,
            params.sort_precision,
            params.search_depth_threshold,
        ),
    };
    bvh2.uses_spatial_splits = params.pre_split;
    if sah_sweep_max.is_none() {
        // obvhs's presets follow PLOC with reinsertion; after the SAH build it moves almost
        // nothing and gains no speed (BENCHMARKS.md), so it runs for PLOC only.
        ReinsertionOptimizer::default().run(&mut bvh2, params.reinsertion_batch_ratio, None);
    }
    bvh2
}

/// Brute-force reference: every triangle tested with the same watertight test. For tests only.
pub fn brute_force_closest(positions: &[Vec3], triangles: &[[u32; 3]], origin: Vec3, dir: Vec3) -> Option<Hit> {
    let (_, _, shear) = traced_ray(origin, dir);
    let lead = LEAD;
    let mut best: Option<Hit> = None;
    for (i, t) in triangles.iter().enumerate() {
        let c = t.map(|i| Vec3A::from(positions[i as usize]));
        let t_max = best.map_or(f32::INFINITY, |h| h.t + lead);
        if let Some((t, u, v)) = intersect_watertight(&shear, &c, lead, t_max) {
            best = Some(Hit {
                t: t - lead,
                tri: i as u32,
                u,
                v,
            });
        }
    }
    best
}

/// Brute-force reference for [`RayCaster::hits`]: every candidate, sorted, then distinct. For tests.
pub fn brute_force_hits(positions: &[Vec3], triangles: &[[u32; 3]], origin: Vec3, dir: Vec3, k: usize) -> Vec<Hit> {
    let (_, _, shear) = traced_ray(origin, dir);
    let lead = LEAD;
    let mut all: Vec<Hit> = triangles
        .iter()
        .enumerate()
        .filter_map(|(i, t)| {
            let c = t.map(|i| Vec3A::from(positions[i as usize]));
            intersect_watertight(&shear, &c, lead, f32::INFINITY).map(|(t, u, v)| Hit {
                t: t - lead,
                tri: i as u32,
                u,
                v,
            })
        })
        .collect();
    all.sort_unstable_by(|a, b| a.t.total_cmp(&b.t).then(a.tri.cmp(&b.tri)));
    let mut out: Vec<Hit> = Vec::new();
    for h in all {
        if out.last().is_none_or(|p| !same_surface(p, &h)) {
            out.push(h);
        }
    }
    out.truncate(k);
    out
}

#[cfg(test)]
mod tests;
