//! The first K hits of every pixel ray of a pinhole view, found object by object: each triangle
//! is projected onto the image, and only the pixels whose centres its footprint covers test it,
//! with the same watertight test and the same rays as [`RayCaster::hits`](super::RayCaster::hits).
//!
//! Why: K hits need the whole ray, not just the way to the first surface, so a BVH query for
//! K = 4 cannot stop early and visits every node the ray pierces (3.4× a closest hit in the bake's
//! profile). A camera's rays all pass through one point, so a triangle's pixels are known from
//! its three projected corners: a bunny of 69k triangles seen at 128² costs a few tests per
//! triangle instead of a full traversal per pixel.
//!
//! The footprint is conservative: its rectangle is widened by a margin that bounds the float
//! error of the rays and of the test (see [`View::bin`]), and a triangle that reaches the plane
//! of the camera centre, where projection breaks down, is tested by every pixel. So the hits are
//! those of the ray caster, to the bit (tested on the shared meshes against it).

use crate::camera::{Intrinsics, PixelRays};
use crate::geom::{DMat3, DVec3, Pose, Vec3, Vec3A};

use super::{columns, insert_distinct_fixed, intersect_columns, traced_ray, Columns, Hit, Shear, LEAD};

/// A mesh as the camera kernel reads it: triangles sorted along a Morton curve of their
/// centroids, vertices renumbered in the order the sorted triangles first use them, and each
/// triangle's corners stored in that order. Neighbouring triangles then project, land in the same
/// bands and are tested one after another, so the kernel streams through memory; in file order
/// (the Stanford bunny's faces are shuffled) every triangle was a cache miss, and the kernel ran
/// at half the speed.
pub struct Scene {
    positions: Vec<Vec3>,
    triangles: Vec<[u32; 3]>,
    /// Each triangle's corners axis by axis ([`intersect_columns`]' layout).
    corners: Vec<Columns>,
    /// The mesh's index of each sorted triangle.
    tri_id: Vec<u32>,
}

impl Scene {
    pub fn new(positions: &[Vec3], triangles: &[[u32; 3]]) -> Scene {
        let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
        for p in positions {
            lo = lo.min(*p);
            hi = hi.max(*p);
        }
        let scale = 1023.0 / (hi - lo).max_element().max(f32::MIN_POSITIVE);
        let mut order: Vec<(u32, u32)> = triangles
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let c = t.iter().map(|&v| positions[v as usize]).sum::<Vec3>() / 3.0;
                let q = ((c - lo) * scale).clamp(Vec3::ZERO, Vec3::splat(1023.0));
                (morton3(q.x as u32, q.y as u32, q.z as u32), i as u32)
            })
            .collect();
        order.sort_unstable();
        let mut renumber = vec![u32::MAX; positions.len()];
        let mut sorted_positions = Vec::with_capacity(positions.len());
        let mut sorted_triangles = Vec::with_capacity(triangles.len());
        for &(_, i) in &order {
            sorted_triangles.push(triangles[i as usize].map(|v| {
                let slot = &mut renumber[v as usize];
                if *slot == u32::MAX {
                    *slot = sorted_positions.len() as u32;
                    sorted_positions.push(positions[v as usize]);
                }
                *slot
            }));
        }
        Scene {
            corners: order
                .iter()
                .map(|&(_, i)| columns(&triangles[i as usize].map(|v| Vec3A::from(positions[v as usize]))))
                .collect(),
            tri_id: order.iter().map(|&(_, i)| i).collect(),
            positions: sorted_positions,
            triangles: sorted_triangles,
        }
    }
}

/// The Morton code of three 10-bit coordinates (their bits interleaved, x lowest).
fn morton3(x: u32, y: u32, z: u32) -> u32 {
    let spread = |mut v: u32| {
        v &= 0x3ff;
        v = (v | (v << 16)) & 0x0300_00ff;
        v = (v | (v << 8)) & 0x0300_f00f;
        v = (v | (v << 4)) & 0x030c_30c3;
        (v | (v << 2)) & 0x0924_9249
    };
    spread(x) | (spread(y) << 1) | (spread(z) << 2)
}

/// A triangle's pixel rectangle, inclusive, clipped to the image.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Footprint {
    /// The triangle's index in the [`Scene`]'s order.
    tri: u32,
    x0: u16,
    x1: u16,
    y0: u16,
    y1: u16,
    /// The margin in pixels, or −1 for a triangle tested by the whole image.
    margin: f32,
}

/// One view's triangles sorted into bands of image rows: a triangle is listed in every band its
/// footprint reaches. Built once per view ([`View::bin`]); each band is then traced on its own
/// ([`BandHits::trace`]), on any thread.
pub struct View {
    width: u32,
    height: u32,
    band_rows: u32,
    bands: Vec<Vec<Footprint>>,
    /// Per-vertex projection scratch: pixel x, pixel y, depth along the camera axis, its inverse.
    projected: Vec<[f64; 4]>,
    /// The footprints of the triangles that cover a pixel, before they go into bands.
    scratch: Vec<Footprint>,
}

impl View {
    /// An empty binning for images of `k`'s size cut into bands of `band_rows` rows.
    pub fn new(k: &Intrinsics, band_rows: u32) -> View {
        assert!(band_rows > 0, "a band has at least one row");
        assert!(
            k.width <= u16::MAX as u32 && k.height <= u16::MAX as u32,
            "images up to 65535 pixels a side"
        );
        View {
            width: k.width,
            height: k.height,
            band_rows,
            bands: (0..k.height.div_ceil(band_rows)).map(|_| Vec::new()).collect(),
            projected: Vec::new(),
            scratch: Vec::new(),
        }
    }

    pub fn n_bands(&self) -> usize {
        self.bands.len()
    }

    /// Sorts the triangles of the mesh into the bands of the view from `pose` (the buffers of the
    /// previous view are reused).
    ///
    /// The margin: a hit point projects onto its pixel's centre up to the rounding of the pixel
    /// ray (its f32 origin and direction, about 1e-7 relative) and of the watertight test (a few
    /// ulps of the sheared coordinates, relative to the distance from the camera). In pixels,
    /// that is at most a few 1e-7 · f · (1 + distance / depth) · (1 + tan² of the widest pixel
    /// angle); the margin below takes 1e-5 for those few 1e-7 and adds 0.01 pixel, so a footprint
    /// is wider than needed by about a hundredth of a pixel and never narrower. A triangle with a
    /// corner closer to the camera plane than 1e-4 of the scene's distance (projection blows up
    /// there) is tested by the whole image; one wholly behind the camera cannot be hit (every
    /// pixel ray goes forward) and is skipped.
    pub fn bin(&mut self, scene: &Scene, k: &Intrinsics, pose: &Pose) {
        assert_eq!(
            (k.width, k.height),
            (self.width, self.height),
            "binning sized for this image"
        );
        for b in &mut self.bands {
            b.clear();
        }
        let eye = pose.eye();
        // The inverse, not the transpose: a camera list's rotation is accepted with an
        // orthonormality error up to 1e-4, and the transpose would move a projection by up to
        // 1e-4 · f · tan, an error the margin below is not meant to absorb.
        let camera_from_world = DMat3::from_mat4(pose.world_from_camera).inverse();
        self.projected.clear();
        self.projected.resize(scene.positions.len(), [0.0; 4]);
        let reach = project(&scene.positions, &camera_from_world, eye, k, &mut self.projected);
        let scale = eye.length() + reach + 1.0;
        let near = 1e-4 * scale;
        let (w, h) = (self.width as f64, self.height as f64);
        let tan2 =
            ((k.cx.abs().max((w - k.cx).abs())) / k.fx).powi(2) + ((k.cy.abs().max((h - k.cy).abs())) / k.fy).powi(2);
        let gain = 1e-5 * k.fx.max(k.fy) * (1.0 + tan2);
        let limits = Limits {
            near,
            scale,
            gain,
            last_x: self.width as i32 - 1,
            last_y: self.height as i32 - 1,
        };
        // Pass 1, branch-light: most triangles of a dense mesh cover no pixel centre, and a
        // branch on that is a coin flip the predictor loses; every triangle writes its
        // footprint and the write position advances only for those that cover a pixel.
        self.scratch.clear();
        self.scratch.resize(scene.triangles.len(), Footprint::default());
        let n = footprints(&self.projected, &scene.triangles, &limits, &mut self.scratch);
        // Pass 2: into the bands each footprint reaches.
        for f in &self.scratch[..n] {
            let (first, last) = (f.y0 as u32 / self.band_rows, f.y1 as u32 / self.band_rows);
            self.bands[first as usize].push(*f);
            for band in first + 1..=last {
                self.bands[band as usize].push(*f);
            }
        }
    }
}

/// Projects every vertex into `out` as (pixel x, pixel y, depth along the camera axis, its
/// inverse) and returns the largest distance of a vertex from the origin. The AVX2 build does
/// four vertices per step with glam's operations in glam's order, so the same values to the bit.
fn project(positions: &[Vec3], camera_from_world: &DMat3, eye: DVec3, k: &Intrinsics, out: &mut [[f64; 4]]) -> f64 {
    assert_eq!(positions.len(), out.len(), "a slot per vertex");
    #[cfg(target_arch = "x86_64")]
    if super::has_avx2() {
        // SAFETY: the CPU reports AVX2.
        return unsafe { project_avx2(positions, camera_from_world, eye, k, out) };
    }
    project_portable(positions, 0, camera_from_world, eye, k, out, 0.0)
}

/// [`project`] of the vertices from `first` on, with the reach so far.
fn project_portable(
    positions: &[Vec3],
    first: usize,
    camera_from_world: &DMat3,
    eye: DVec3,
    k: &Intrinsics,
    out: &mut [[f64; 4]],
    mut reach: f64,
) -> f64 {
    for (p, o) in positions.iter().zip(out.iter_mut()).skip(first) {
        let p = p.as_dvec3();
        reach = reach.max(p.length());
        let q = *camera_from_world * (p - eye);
        let inv_z = 1.0 / q.z;
        *o = [k.fx * q.x * inv_z + k.cx, k.fy * q.y * inv_z + k.cy, q.z, inv_z];
    }
    reach
}

/// [`project_portable`] four vertices at a time: `DMat3 * DVec3` is x_axis · x + y_axis · y,
/// then + z_axis · z, and `length` is the square root of (x² + y²) + z², both as glam rounds
/// them; `maxpd` keeps the reach where a length is NaN, as `f64::max` does.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn project_avx2(positions: &[Vec3], m: &DMat3, eye: DVec3, k: &Intrinsics, out: &mut [[f64; 4]]) -> f64 {
    use std::arch::x86_64::*;
    let splat = _mm256_set1_pd;
    let mut reach = _mm256_setzero_pd();
    let quads = positions.len() / 4;
    let (fx, fy, cx, cy) = (splat(k.fx), splat(k.fy), splat(k.cx), splat(k.cy));
    let (ex, ey, ez) = (splat(eye.x), splat(eye.y), splat(eye.z));
    let axis = |a: DVec3| (splat(a.x), splat(a.y), splat(a.z));
    let (mx, my, mz) = (axis(m.x_axis), axis(m.y_axis), axis(m.z_axis));
    for q in 0..quads {
        let p = &positions[4 * q..4 * q + 4];
        let x = _mm256_cvtps_pd(_mm_set_ps(p[3].x, p[2].x, p[1].x, p[0].x));
        let y = _mm256_cvtps_pd(_mm_set_ps(p[3].y, p[2].y, p[1].y, p[0].y));
        let z = _mm256_cvtps_pd(_mm_set_ps(p[3].z, p[2].z, p[1].z, p[0].z));
        let len2 = _mm256_add_pd(
            _mm256_add_pd(_mm256_mul_pd(x, x), _mm256_mul_pd(y, y)),
            _mm256_mul_pd(z, z),
        );
        reach = _mm256_max_pd(_mm256_sqrt_pd(len2), reach);
        let (rx, ry, rz) = (_mm256_sub_pd(x, ex), _mm256_sub_pd(y, ey), _mm256_sub_pd(z, ez));
        let row = |a: __m256d, b: __m256d, c: __m256d| {
            _mm256_add_pd(
                _mm256_add_pd(_mm256_mul_pd(a, rx), _mm256_mul_pd(b, ry)),
                _mm256_mul_pd(c, rz),
            )
        };
        let (qx, qy, qz) = (row(mx.0, my.0, mz.0), row(mx.1, my.1, mz.1), row(mx.2, my.2, mz.2));
        let inv_z = _mm256_div_pd(splat(1.0), qz);
        let px = _mm256_add_pd(_mm256_mul_pd(_mm256_mul_pd(fx, qx), inv_z), cx);
        let py = _mm256_add_pd(_mm256_mul_pd(_mm256_mul_pd(fy, qy), inv_z), cy);
        // Transposed back to one [x, y, z, 1/z] per vertex.
        // SAFETY: this function runs with AVX2.
        let rows = unsafe { transpose4([px, py, qz, inv_z]) };
        for (o, r) in out[4 * q..4 * q + 4].iter_mut().zip(rows) {
            // SAFETY: writes the four f64 of one output slot.
            unsafe { _mm256_storeu_pd(o.as_mut_ptr(), r) };
        }
    }
    let mut lanes = [0.0f64; 4];
    // SAFETY: writes the four f64 of `lanes`.
    unsafe { _mm256_storeu_pd(lanes.as_mut_ptr(), reach) };
    let reach = lanes.iter().fold(0.0f64, |a, &b| a.max(b));
    project_portable(positions, 4 * quads, m, eye, k, out, reach)
}

/// The transpose of four rows of four f64: element j of row i becomes element i of row j (two
/// unpacks, then two 128-bit permutes per pair of rows). Shared by [`project_avx2`] (lanes of
/// vertices back to one slot per vertex) and [`footprints_avx2`] (slots of corners to lanes).
///
/// `#[inline(always)]` and no `#[target_feature]`: LLVM does not inline a `#[target_feature]`
/// function into the loops of its callers, and a closure doing this transpose was not inlined
/// (3M instructions a bunny view); inlined into the AVX2 callers, the intrinsics are too.
///
/// # Safety
/// The CPU must support AVX.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn transpose4(r: [std::arch::x86_64::__m256d; 4]) -> [std::arch::x86_64::__m256d; 4] {
    use std::arch::x86_64::*;
    let (t0, t1) = (_mm256_unpacklo_pd(r[0], r[1]), _mm256_unpackhi_pd(r[0], r[1]));
    let (t2, t3) = (_mm256_unpacklo_pd(r[2], r[3]), _mm256_unpackhi_pd(r[2], r[3]));
    [
        _mm256_permute2f128_pd(t0, t2, 0x20),
        _mm256_permute2f128_pd(t1, t3, 0x20),
        _mm256_permute2f128_pd(t0, t2, 0x31),
        _mm256_permute2f128_pd(t1, t3, 0x31),
    ]
}

/// What a view's footprints are clipped and widened by ([`View::bin`]).
struct Limits {
    /// A corner nearer the camera plane than this makes the triangle unbounded.
    near: f64,
    /// The scene's extent seen from the camera (the margin's distance term).
    scale: f64,
    /// The margin's gain per unit of scale / depth.
    gain: f64,
    last_x: i32,
    last_y: i32,
}

/// Writes the footprint of every triangle that covers a pixel centre into `out`, in triangle
/// order, and returns how many; `out` holds one slot per triangle. The AVX2 build does four
/// triangles per step with the same operations in the same order, so the same footprints to
/// the bit (tested against the portable one).
fn footprints(projected: &[[f64; 4]], triangles: &[[u32; 3]], l: &Limits, out: &mut [Footprint]) -> usize {
    assert!(out.len() >= triangles.len(), "a slot per triangle");
    #[cfg(target_arch = "x86_64")]
    if super::has_avx2() {
        // SAFETY: the CPU reports AVX2.
        return unsafe { footprints_avx2(projected, triangles, l, out) };
    }
    footprints_portable(projected, triangles, 0, l, out, 0)
}

/// [`footprints`] of the triangles from `first` on, written from `out[n]` on; returns the new n.
fn footprints_portable(
    projected: &[[f64; 4]],
    triangles: &[[u32; 3]],
    first: usize,
    l: &Limits,
    out: &mut [Footprint],
    mut n: usize,
) -> usize {
    let (max_x, max_y) = (l.last_x as f64, l.last_y as f64);
    let lt = |a: f64, b: f64| if a < b { a } else { b };
    let gt = |a: f64, b: f64| if a > b { a } else { b };
    for (i, tri) in triangles.iter().enumerate().skip(first) {
        let [a, b, c] = tri.map(|v| projected[v as usize]);
        let z_min = lt(lt(a[2], b[2]), c[2]);
        let z_max = gt(gt(a[2], b[2]), c[2]);
        let m = 0.01 + l.gain * (1.0 + l.scale * gt(gt(a[3], b[3]), c[3]));
        // Pixel x's centre is x + 0.5: the pixels whose centres lie in [lo − m, hi + m].
        let x_lo = lt(lt(a[0], b[0]), c[0]) - m - 0.5;
        let x_hi = gt(gt(a[0], b[0]), c[0]) + m - 0.5;
        let y_lo = lt(lt(a[1], b[1]), c[1]) - m - 0.5;
        let y_hi = gt(gt(a[1], b[1]), c[1]) + m - 0.5;
        let (mut x0, mut x1) = (ceil_clamped(x_lo, max_x), floor_clamped(x_hi, max_x));
        let (mut y0, mut y1) = (ceil_clamped(y_lo, max_y), floor_clamped(y_hi, max_y));
        // A corner at infinity or NaN says nothing about the triangle's pixels, and a
        // triangle that reaches the camera plane has no bounded projection: both are tested
        // by the whole image. One wholly behind the camera cannot be hit.
        let unbounded = !(z_min > l.near) || !(x_lo - x_hi + y_lo - y_hi).is_finite();
        let mut margin = m as f32;
        if unbounded {
            (x0, x1, y0, y1) = (0, l.last_x, 0, l.last_y);
            margin = -1.0;
        }
        let covers = (x0 <= x1) & (y0 <= y1) & !(z_max < -l.near);
        out[n] = Footprint {
            tri: i as u32,
            x0: x0 as u16,
            x1: x1 as u16,
            y0: y0 as u16,
            y1: y1 as u16,
            margin,
        };
        n += covers as usize;
    }
    n
}

/// [`footprints_portable`] four triangles at a time in AVX2 registers, lane for lane the same
/// IEEE operations: `minpd`/`maxpd` are exactly the portable `lt`/`gt` selects (NaN and signed
/// zeros included), and on the clamped ranges `ceil`/`floor` are what [`ceil_clamped`] and
/// [`floor_clamped`] compute. No FMA: the portable build rounds every product.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn footprints_avx2(projected: &[[f64; 4]], triangles: &[[u32; 3]], l: &Limits, out: &mut [Footprint]) -> usize {
    use std::arch::x86_64::*;
    let splat = _mm256_set1_pd;
    let (zero, half, neg_one, inf) = (splat(0.0), splat(0.5), splat(-1.0), splat(f64::INFINITY));
    let (near, neg_near, scale, gain, hundredth) = (
        splat(l.near),
        splat(-l.near),
        splat(l.scale),
        splat(l.gain),
        splat(0.01),
    );
    let (max_x, max_y) = (splat(l.last_x as f64), splat(l.last_y as f64));
    let (end_x, end_y) = (splat(l.last_x as f64 + 1.0), splat(l.last_y as f64 + 1.0));
    let abs_mask = _mm256_castsi256_pd(_mm256_set1_epi64x(i64::MAX));
    // Corner `c` of triangles i..i + 4 as four vectors: pixel x, pixel y, depth, inverse depth.
    // A macro, not a closure, so that it is inlined into this AVX2 function.
    macro_rules! corner {
        ($i:expr, $c:expr) => {{
            // SAFETY: reads the four f64 of one (bounds-checked) projected vertex.
            let row = |t: usize| unsafe { _mm256_loadu_pd(projected[triangles[$i + t][$c] as usize].as_ptr()) };
            // SAFETY: this function runs with AVX2.
            unsafe { transpose4([row(0), row(1), row(2), row(3)]) }
        }};
    }
    let mut n = 0usize;
    let quads = triangles.len() / 4;
    for q in 0..quads {
        let i = 4 * q;
        let (a, b, c) = (corner!(i, 0), corner!(i, 1), corner!(i, 2));
        let lt = |k: usize| _mm256_min_pd(_mm256_min_pd(a[k], b[k]), c[k]);
        let gt = |k: usize| _mm256_max_pd(_mm256_max_pd(a[k], b[k]), c[k]);
        let (z_min, z_max) = (lt(2), gt(2));
        let m = _mm256_add_pd(
            hundredth,
            _mm256_mul_pd(gain, _mm256_add_pd(splat(1.0), _mm256_mul_pd(scale, gt(3)))),
        );
        let x_lo = _mm256_sub_pd(_mm256_sub_pd(lt(0), m), half);
        let x_hi = _mm256_sub_pd(_mm256_add_pd(gt(0), m), half);
        let y_lo = _mm256_sub_pd(_mm256_sub_pd(lt(1), m), half);
        let y_hi = _mm256_sub_pd(_mm256_add_pd(gt(1), m), half);
        let ceil = |u, end| {
            _mm256_round_pd(
                _mm256_min_pd(_mm256_max_pd(u, zero), end),
                _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC,
            )
        };
        let floor = |u, last| {
            _mm256_round_pd(
                _mm256_min_pd(_mm256_max_pd(u, neg_one), last),
                _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC,
            )
        };
        let (mut x0, mut x1) = (ceil(x_lo, end_x), floor(x_hi, max_x));
        let (mut y0, mut y1) = (ceil(y_lo, end_y), floor(y_hi, max_y));
        let spread = _mm256_sub_pd(_mm256_add_pd(_mm256_sub_pd(x_lo, x_hi), y_lo), y_hi);
        let finite = _mm256_cmp_pd(_mm256_and_pd(spread, abs_mask), inf, _CMP_LT_OQ);
        let bounded = _mm256_and_pd(_mm256_cmp_pd(z_min, near, _CMP_GT_OQ), finite);
        // Unbounded lanes take the whole image and the margin −1.
        x0 = _mm256_blendv_pd(zero, x0, bounded);
        x1 = _mm256_blendv_pd(max_x, x1, bounded);
        y0 = _mm256_blendv_pd(zero, y0, bounded);
        y1 = _mm256_blendv_pd(max_y, y1, bounded);
        let margin = _mm256_cvtpd_ps(_mm256_blendv_pd(neg_one, m, bounded));
        let covers = _mm256_andnot_pd(
            _mm256_cmp_pd(z_max, neg_near, _CMP_LT_OQ),
            _mm256_and_pd(_mm256_cmp_pd(x0, x1, _CMP_LE_OQ), _mm256_cmp_pd(y0, y1, _CMP_LE_OQ)),
        );
        let mask = _mm256_movemask_pd(covers);
        let ints = |v| {
            let mut a = [0i32; 4];
            // SAFETY: writes the four i32 of `a`.
            unsafe { _mm_storeu_si128(a.as_mut_ptr().cast(), _mm256_cvtpd_epi32(v)) };
            a
        };
        let (x0, x1, y0, y1) = (ints(x0), ints(x1), ints(y0), ints(y1));
        let mut margins = [0f32; 4];
        // SAFETY: writes the four f32 of `margins`.
        unsafe { _mm_storeu_ps(margins.as_mut_ptr(), margin) };
        for t in 0..4 {
            out[n] = Footprint {
                tri: (i + t) as u32,
                x0: x0[t] as u16,
                x1: x1[t] as u16,
                y0: y0[t] as u16,
                y1: y1[t] as u16,
                margin: margins[t],
            };
            n += (mask >> t) as usize & 1;
        }
    }
    footprints_portable(projected, triangles, 4 * quads, l, out, n)
}

/// ⌈u⌉ clamped to [0, last + 1], the first pixel of a footprint (past the image when it lies
/// right of it; NaN gives 0, and the caller treats a NaN corner separately). Written out
/// because the portable build has no rounding instruction and libm's `ceil` was 2% of a bake.
#[inline(always)]
fn ceil_clamped(u: f64, last: f64) -> i32 {
    let u = if u > 0.0 { u } else { 0.0 };
    let u = if u < last + 1.0 { u } else { last + 1.0 };
    let i = u as i32;
    i + ((i as f64) < u) as i32
}

/// ⌊u⌋ clamped to [−1, last], the last pixel of a footprint (before the image when it lies left
/// of it), as [`ceil_clamped`].
#[inline(always)]
fn floor_clamped(u: f64, last: f64) -> i32 {
    let u = if u > -1.0 { u } else { -1.0 };
    let u = if u < last { u } else { last };
    let i = u as i32;
    i - ((i as f64) > u) as i32
}

/// The x-range, widened by `m`, of the points of the projected triangle (corners' pixel x, y
/// first) within `m` of the line at height `yc`: the triangle clipped to the strip
/// [yc − m, yc + m], whose extreme x lie at corners inside the strip or where edges cross its
/// borders. An empty strip gives (∞, −∞).
#[inline]
fn span(p: &[[f64; 4]; 3], yc: f64, m: f64) -> (f64, f64) {
    let (ylo, yhi) = (yc - m, yc + m);
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut take = |x: f64| {
        lo = lo.min(x);
        hi = hi.max(x);
    };
    for i in 0..3 {
        let (a, b) = (p[i], p[(i + 1) % 3]);
        if a[1] >= ylo && a[1] <= yhi {
            take(a[0]);
        }
        // Where the edge crosses each border of the strip (strictly between its ends).
        for yb in [ylo, yhi] {
            if (a[1] < yb) != (b[1] < yb) {
                take(a[0] + (yb - a[1]) * (b[0] - a[0]) / (b[1] - a[1]));
            }
        }
    }
    (lo - m, hi + m)
}

/// The first `k` distinct hits of every pixel of one band: what [`RayCaster::hits`]
/// (super::RayCaster::hits) returns for the pixel's ray with t in (0, ∞).
#[derive(Default)]
pub struct BandHits {
    k: usize,
    width: usize,
    hits: Vec<Hit>,
    count: Vec<u8>,
    /// Every pixel's ray direction ([`PixelRays::ray`]'s, made once here for the caller too).
    dirs: Vec<Vec3>,
    shears: Vec<Shear>,
    /// Per-column camera-space x of the pixel centres ([`PixelRays::column`]).
    columns: Vec<f64>,
}

impl BandHits {
    /// Traces band `band` of `view` (binned for the same pose as `rays`).
    pub fn trace(&mut self, view: &View, band: usize, scene: &Scene, rays: &PixelRays, k: usize) {
        assert!((1..=u8::MAX as usize).contains(&k), "1 to 255 hits per ray");
        let y0 = band as u32 * view.band_rows;
        let y1 = (y0 + view.band_rows).min(view.height);
        let width = view.width as usize;
        let n = width * (y1 - y0) as usize;
        self.k = k;
        self.width = width;
        // The rays of the band, made row by row without a division per pixel (the same
        // directions as `rays.ray(x, y)`, to the bit).
        self.columns.clear();
        self.columns.extend((0..view.width).map(|x| rays.column(x)));
        let origin = rays.origin();
        let shear0 = traced_ray(origin, Vec3::Z).2;
        self.dirs.resize(n, Vec3::ZERO);
        self.shears.resize(n, shear0);
        let rows = self
            .dirs
            .chunks_exact_mut(width)
            .zip(self.shears.chunks_exact_mut(width));
        for (y, (dirs, shears)) in (y0..y1).zip(rows) {
            let v = rays.row(y);
            for ((&u, d), s) in self.columns.iter().zip(dirs).zip(shears) {
                *d = rays.dir_through(u, v);
                *s = traced_ray(origin, *d).2;
            }
        }
        self.count.clear();
        self.count.resize(n, 0);
        let unset = Hit {
            t: f32::INFINITY,
            tri: u32::MAX,
            u: 0.0,
            v: 0.0,
        };
        self.hits.clear();
        self.hits.resize(n * k, unset);
        for f in &view.bands[band] {
            let (fy0, fy1) = ((f.y0 as u32).max(y0), (f.y1 as u32).min(y1 - 1));
            let corners = &scene.corners[f.tri as usize];
            // A footprint three pixels wide or more is cut row by row to the triangle's span
            // (a thin diagonal triangle covers a small part of its rectangle); smaller ones
            // are cheaper to test whole.
            let spans = f.margin >= 0.0 && f.x1 - f.x0 >= 2;
            let projected = match spans {
                true => scene.triangles[f.tri as usize].map(|v| view.projected[v as usize]),
                false => [[0.0; 4]; 3],
            };
            for y in fy0..fy1 + 1 {
                let row = (y - y0) as usize * width;
                let (mut sx0, mut sx1) = (f.x0 as i32, f.x1 as i32);
                if spans {
                    let (lo, hi) = span(&projected, y as f64 + 0.5, f.margin as f64);
                    sx0 = sx0.max(ceil_clamped(lo - 0.5, f.x1 as f64));
                    sx1 = sx1.min(floor_clamped(hi - 0.5, f.x1 as f64));
                }
                for x in sx0.max(0) as usize..(sx1 + 1).max(0) as usize {
                    let p = row + x;
                    if let Some((t, u, v)) = intersect_columns(&self.shears[p], corners, LEAD, f32::INFINITY) {
                        let hit = Hit {
                            t: t - LEAD,
                            tri: scene.tri_id[f.tri as usize],
                            u,
                            v,
                        };
                        let list = &mut self.hits[p * k..(p + 1) * k];
                        insert_distinct_fixed(list, &mut self.count[p], hit);
                    }
                }
            }
        }
    }

    /// The closest hit of every pixel of the view that `view` was binned for (the pose of
    /// `rays`), row by row into `out` (one slot per pixel): what
    /// [`RayCaster::closest`](super::RayCaster::closest) returns for the pixel's ray
    /// ([`PixelRays::ray`]) with t in (0, ∞), to the bit, ties included (the smallest triangle
    /// id).
    pub fn closest_view(&mut self, view: &View, scene: &Scene, rays: &PixelRays, out: &mut [Option<Hit>]) {
        let width = view.width as usize;
        assert_eq!(out.len(), width * view.height as usize, "one slot per pixel");
        for band in 0..view.n_bands() {
            self.trace(view, band, scene, rays, 1);
            let first = band * view.band_rows as usize * width;
            for (p, o) in out[first..first + self.count.len()].iter_mut().enumerate() {
                *o = (self.count[p] > 0).then(|| self.hits[p]);
            }
        }
    }

    /// The ray direction of pixel x of the band's row `row`: `PixelRays::ray(x, y).dir`.
    #[inline]
    pub fn dir(&self, row: usize, x: usize) -> Vec3 {
        self.dirs[row * self.width + x]
    }

    /// The hits of pixel x of the band's row `row` (0 for its first), closest first.
    #[inline]
    pub fn pixel(&self, row: usize, x: usize) -> &[Hit] {
        let p = row * self.width + x;
        &self.hits[p * self.k..p * self.k + self.count[p] as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raycast::{BvhPreset, RayCaster};

    fn check(positions: &[Vec3], triangles: &[[u32; 3]], k_hits: usize, poses: &[Pose], intr: &Intrinsics) {
        let caster = RayCaster::build(positions, triangles, BvhPreset::MediumBuild);
        let mut view = View::new(intr, 5);
        let mut band = BandHits::default();
        let mut expected = Vec::new();
        let mut n_hit = 0;
        let scene = Scene::new(positions, triangles);
        for pose in poses {
            view.bin(&scene, intr, pose);
            let rays = PixelRays::new(intr, pose);
            for b in 0..view.n_bands() {
                band.trace(&view, b, &scene, &rays, k_hits);
                for row in 0..5usize {
                    let y = b as u32 * 5 + row as u32;
                    if y >= intr.height {
                        break;
                    }
                    for x in 0..intr.width {
                        let r = rays.ray(x, y);
                        caster.hits(r.origin, r.dir, f32::INFINITY, k_hits.max(2), &mut expected);
                        expected.truncate(k_hits);
                        assert_eq!(band.dir(row, x as usize), r.dir, "pixel ({x}, {y})'s ray");
                        let got = band.pixel(row, x as usize);
                        assert_eq!(got, &expected[..], "pixel ({x}, {y})");
                        n_hit += !got.is_empty() as usize;
                    }
                }
            }
        }
        assert!(n_hit > 0, "the views see the mesh");
    }

    /// A value drawn from `r`: mostly ordinary pixel coordinates and depths, often one of the
    /// values where SIMD and scalar code part ways if written carelessly (NaN, ±∞, ±0, a depth
    /// at or behind the camera plane, a coordinate far outside the image).
    fn awkward(r: u64) -> f64 {
        let u = (r >> 11) as f64 / (1u64 << 53) as f64;
        match r % 16 {
            0 => f64::NAN,
            1 => f64::INFINITY,
            2 => f64::NEG_INFINITY,
            3 => 0.0,
            4 => -0.0,
            5 => 1e-9 * (u - 0.5),
            6 => 1e12 * (u - 0.5),
            7 => (u * 40.0).round() - 10.0,
            _ => 300.0 * u - 100.0,
        }
    }

    #[test]
    fn the_avx2_footprints_and_projections_are_the_portable_ones_to_the_bit() {
        if !crate::raycast::has_avx2() {
            return;
        }
        let mut next = crate::raycast::tests::draws(7);
        let limits = Limits {
            near: 1e-3,
            scale: 4.0,
            gain: 3e-3,
            last_x: 63,
            last_y: 47,
        };
        for n_tri in [0, 1, 3, 4, 5, 1003] {
            let projected: Vec<[f64; 4]> = (0..97).map(|_| [0; 4].map(|_| awkward(next()))).collect();
            let triangles: Vec<[u32; 3]> = (0..n_tri).map(|_| [0; 3].map(|_| (next() % 97) as u32)).collect();
            let (mut a, mut b) = (vec![Footprint::default(); n_tri], vec![Footprint::default(); n_tri]);
            let na = footprints_portable(&projected, &triangles, 0, &limits, &mut a, 0);
            // SAFETY: checked above that the CPU has AVX2.
            let nb = unsafe { footprints_avx2(&projected, &triangles, &limits, &mut b) };
            assert_eq!((na, &a[..na]), (nb, &b[..nb]), "{n_tri} triangles");
            if n_tri == 1003 {
                // The draw reaches every outcome: no pixel, a bounded footprint, the whole image.
                let whole = a[..na].iter().filter(|f| f.margin < 0.0).count();
                assert!(
                    na < n_tri && whole > 0 && whole < na,
                    "{na} of {n_tri} cover, {whole} the whole image"
                );
            }
        }
        let intr = Intrinsics::from_fov(64, 48, 55.0);
        let pose = Pose::look_at(DVec3::new(0.3, 2.0, -1.7), DVec3::new(0.1, 0.0, 0.2), DVec3::Y);
        let m = DMat3::from_mat4(pose.world_from_camera).inverse();
        for n_vert in [0, 1, 4, 7, 1001] {
            let positions: Vec<Vec3> = (0..n_vert)
                .map(|_| {
                    let mut c = || match next() % 8 {
                        0 => awkward(next()) as f32,
                        _ => ((next() >> 40) as f32 / (1 << 24) as f32) * 4.0 - 2.0,
                    };
                    Vec3::new(c(), c(), c())
                })
                .collect();
            let (mut a, mut b) = (vec![[0.0; 4]; n_vert], vec![[0.0; 4]; n_vert]);
            let ra = project_portable(&positions, 0, &m, pose.eye(), &intr, &mut a, 0.0);
            // SAFETY: checked above that the CPU has AVX2.
            let rb = unsafe { project_avx2(&positions, &m, pose.eye(), &intr, &mut b) };
            // Bits, except that any NaN equals any other: Rust leaves a NaN's sign and payload
            // unspecified (LLVM may commute an operation), and a NaN corner only ever makes its
            // triangle unbounded, whatever its bits.
            let bits = |v: &[[f64; 4]]| {
                v.iter()
                    .flatten()
                    .map(|x| if x.is_nan() { u64::MAX } else { x.to_bits() })
                    .collect::<Vec<_>>()
            };
            assert_eq!(ra.to_bits(), rb.to_bits(), "{n_vert} vertices: reach");
            assert_eq!(bits(&a), bits(&b), "{n_vert} vertices");
        }
    }

    #[test]
    fn the_camera_kernel_finds_the_ray_casters_hits_from_outside_and_inside() {
        let (p, t) = crate::raycast::tests::sphere(24, 48);
        let intr = Intrinsics::from_fov(33, 21, 60.0);
        let poses = [
            Pose::look_at(DVec3::new(0.3, 0.4, 3.0), DVec3::ZERO, DVec3::Y),
            Pose::look_at(DVec3::new(2.0, -1.0, 0.5), DVec3::new(0.1, 0.0, 0.0), DVec3::Y),
            // Inside the sphere: every triangle straddles or faces the camera plane somewhere.
            Pose::look_at(DVec3::new(0.1, 0.2, 0.0), DVec3::new(1.0, 0.0, 0.0), DVec3::Y),
            // On the sphere's surface, so triangles pass through the camera plane.
            Pose::look_at(DVec3::new(0.0, 0.0, 1.0), DVec3::new(0.0, 0.0, 0.0), DVec3::Y),
        ];
        check(&p, &t, 4, &poses, &intr);
        check(&p, &t, 2, &poses, &intr);
    }
}
