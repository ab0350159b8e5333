//! Closest hits of eight rays at a time, one ray per AVX2 lane: for batches of coherent rays,
//! such as a camera's neighbouring pixels, which meet mostly the same nodes and leaves.
//!
//! Embree's "hybrid" packet traversal (Wald, Benthin, Boulos, "Getting Rid of Packets", 2008;
//! Embree's `BVHNIntersectorKHybrid`) on our 8-wide nodes: the packet walks the tree once,
//! each child box tested against all eight rays in one pass, and a leaf's triangles are tested
//! one at a time against all eight rays (where the single-ray path tests one ray against four
//! triangles). Once only a few rays are still active at a node, each of them finishes that
//! subtree with the single-ray traversal ([`SWITCH`]).
//!
//! Every lane runs the single-ray path's operations in the same order (the slab test of
//! [`super::wide`], the watertight test of [`super::intersect_watertight`], ties to the smaller
//! triangle id), and every culling test is the single path's, lane by lane, so each ray's hit is
//! the one [`super::RayCaster::closest`] returns, to the bit; only the order in which boxes and
//! triangles are met differs, and the closest hit does not depend on it.

use std::arch::x86_64::*;

use crate::geom::Vec3A;

use super::wide::{self, SlabRay, Wide, EMPTY, INDEX_MASK, LEAF, PACKS_SHIFT, ROBUST};
use super::{intersect_watertight, nearer, ClosestHit, Hit, LazyShear, Shear};

/// Rays per packet: one per AVX2 lane.
pub(super) const LANES: usize = 8;

/// At this many active rays or fewer, a packet hands a subtree to the single-ray traversal, ray
/// by ray: with most lanes idle, a pass over eight lanes costs more than the rays' own passes.
const SWITCH: u32 = 2;

/// Eight rays that share the near and far planes of every box (their directions lie in one
/// octant) and the watertight test's axes (the same dominant axis), axis by axis and lane by
/// lane: the traced rays of [`super::traced_origin_dir`] with the constants of [`SlabRay`] and
/// [`Shear`], made for all eight lanes at once with the same operations (so the same bits).
pub(super) struct Packet {
    o: [[f32; LANES]; 3],
    inv: [[f32; LANES]; 3],
    /// Rows of [`wide::Node`]'s planes where the rays enter and leave, as [`SlabRay`]'s.
    near: [usize; 3],
    far: [usize; 3],
    /// The watertight test's axes kx, ky, kz, as [`Shear`]'s.
    k: [usize; 3],
    /// The shear of each ray: `sx`, `sy`, `sz`.
    s: [[f32; LANES]; 3],
    /// Per axis, the least and the greatest origin and inverse direction over the lanes: the
    /// bounds of [`closest`]'s test of a whole node against the whole packet.
    o_lo: [f32; 3],
    o_hi: [f32; 3],
    inv_lo: [f32; 3],
    inv_hi: [f32; 3],
    t_min: f32,
}

impl Packet {
    pub(super) fn new(t_min: f32) -> Packet {
        Packet {
            o: [[0.0; LANES]; 3],
            inv: [[0.0; LANES]; 3],
            near: [0; 3],
            far: [0; 3],
            k: [0; 3],
            s: [[0.0; LANES]; 3],
            o_lo: [0.0; 3],
            o_hi: [0.0; 3],
            inv_lo: [0.0; 3],
            inv_hi: [0.0; 3],
            t_min,
        }
    }

    /// Makes the packet of eight rays (origin, direction, as [`super::RayCaster::closest_rays`]
    /// takes them); false, leaving it unusable, where they do not share their octant and
    /// dominant axis.
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub(super) unsafe fn fill(&mut self, rays: &[[f32; 6]; LANES]) -> bool {
        // No `array::map` here nor below: it is not inlined into a function with other target
        // features, and neither are the intrinsics in its closure.
        let base = rays.as_ptr() as *const f32;
        let idx = _mm256_setr_epi32(0, 6, 12, 18, 24, 30, 36, 42);
        let zero = _mm256_setzero_ps();
        let sign = _mm256_set1_ps(-0.0);
        let lead = _mm256_set1_ps(super::LEAD);
        let mut d = [zero; 3];
        let mut abs = [zero; 3];
        let mut neg = [0u32; 3];
        // Lanes that are not finite (an origin or an inverse) or whose inverse is zero (an
        // infinite direction): such a packet goes ray by ray, since the bounds of
        // `whole_packet` hold only for finite origins and nonzero finite inverses.
        let mut bad = zero;
        let inf = _mm256_set1_ps(f32::INFINITY);
        let mixed = |m: u32| m != 0 && m != 0xff;
        for a in 0..3 {
            // `traced_origin_dir`: −0.0 made +0.0.
            d[a] = _mm256_add_ps(_mm256_i32gather_ps::<4>(base.add(3 + a), idx), zero);
            // The inverse has the direction's sign: rays of mixed octants are turned away
            // before any division (incoherent rays nearly always are).
            neg[a] = _mm256_movemask_ps(d[a]) as u32;
            if mixed(neg[a]) {
                return false;
            }
        }
        for a in 0..3 {
            // `traced_origin_dir`: the origin moved LEAD behind.
            let o = _mm256_sub_ps(_mm256_i32gather_ps::<4>(base.add(a), idx), _mm256_mul_ps(d[a], lead));
            // `SlabRay::new`.
            abs[a] = _mm256_andnot_ps(sign, d[a]);
            let tiny = _mm256_cmp_ps::<_CMP_LT_OQ>(abs[a], _mm256_set1_ps(1e-30));
            let huge = _mm256_or_ps(_mm256_and_ps(sign, d[a]), _mm256_set1_ps(1e30));
            let inv = _mm256_blendv_ps(_mm256_div_ps(_mm256_set1_ps(1.0), d[a]), huge, tiny);
            bad = _mm256_or_ps(bad, _mm256_cmp_ps::<_CMP_NLT_UQ>(_mm256_andnot_ps(sign, o), inf));
            bad = _mm256_or_ps(bad, _mm256_cmp_ps::<_CMP_NLT_UQ>(_mm256_andnot_ps(sign, inv), inf));
            bad = _mm256_or_ps(bad, _mm256_cmp_ps::<_CMP_EQ_UQ>(inv, zero));
            _mm256_storeu_ps(self.o[a].as_mut_ptr(), o);
            _mm256_storeu_ps(self.inv[a].as_mut_ptr(), inv);
            self.o_lo[a] = min_lane(o);
            self.o_hi[a] = max_lane(o);
            self.inv_lo[a] = min_lane(inv);
            self.inv_hi[a] = max_lane(inv);
        }
        if _mm256_movemask_ps(bad) != 0 {
            return false;
        }
        for a in 0..3 {
            let n = (neg[a] & 1) as usize;
            self.near[a] = a + 3 * n;
            self.far[a] = a + 3 - 3 * n;
        }
        // `Shear::new`: the dominant axis, which must be the same in every lane.
        let not_x = _mm256_movemask_ps(_mm256_or_ps(
            _mm256_cmp_ps::<_CMP_LT_OQ>(abs[0], abs[1]),
            _mm256_cmp_ps::<_CMP_LT_OQ>(abs[0], abs[2]),
        ));
        let y_below_z = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(abs[1], abs[2]));
        let kz = match (not_x, y_below_z) {
            (0, _) => 0,
            (0xff, 0) => 1,
            (0xff, 0xff) => 2,
            _ => return false,
        };
        let below = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(d[kz], zero)) as u32;
        if mixed(below) {
            return false;
        }
        let (kx, ky) = super::SHEAR_AXES[kz][(below & 1) as usize];
        self.k = [kx, ky, kz];
        _mm256_storeu_ps(self.s[0].as_mut_ptr(), _mm256_div_ps(d[kx], d[kz]));
        _mm256_storeu_ps(self.s[1].as_mut_ptr(), _mm256_div_ps(d[ky], d[kz]));
        _mm256_storeu_ps(self.s[2].as_mut_ptr(), _mm256_div_ps(_mm256_set1_ps(1.0), d[kz]));
        true
    }

    /// Lane `r` as the single-ray traversal's constants.
    fn slab(&self, r: usize) -> SlabRay {
        SlabRay {
            o: [self.o[0][r], self.o[1][r], self.o[2][r]],
            inv: [self.inv[0][r], self.inv[1][r], self.inv[2][r]],
            near: self.near,
            far: self.far,
        }
    }

    /// Lane `r` as the watertight test's constants.
    fn shear(&self, r: usize) -> Shear {
        let [kx, ky, kz] = self.k;
        Shear {
            origin: Vec3A::new(self.o[0][r], self.o[1][r], self.o[2][r]),
            o_k: [self.o[kx][r], self.o[ky][r], self.o[kz][r]],
            kx,
            ky,
            kz,
            sx: self.s[0][r],
            sy: self.s[1][r],
            sz: self.s[2][r],
        }
    }
}

/// Each ray's closest hit so far.
pub(super) struct Best {
    /// The traversal's far distance, lane by lane: the closest hit's distance once there is one.
    t: [f32; LANES],
    /// The far limit of the triangle test: `t` itself before the first hit, the next float
    /// above it after (a hit at the same distance must still reach the tie-break).
    limit: [f32; LANES],
    prim: [u32; LANES],
    u: [f32; LANES],
    v: [f32; LANES],
}

impl Best {
    pub(super) fn new(t_max: f32) -> Best {
        Best {
            t: [t_max; LANES],
            limit: [t_max; LANES],
            prim: [EMPTY; LANES],
            u: [0.0; LANES],
            v: [0.0; LANES],
        }
    }

    /// Lane `r`'s hit, `t` in the traced ray's units (the caller subtracts the lead).
    pub(super) fn hit(&self, r: usize) -> Option<Hit> {
        (self.prim[r] != EMPTY).then(|| Hit {
            t: self.t[r],
            tri: self.prim[r],
            u: self.u[r],
            v: self.v[r],
        })
    }

    /// Offers lane `r` a hit: kept if [`nearer`] than its closest so far.
    #[inline(always)]
    fn offer(&mut self, r: usize, t: f32, prim: u32, u: f32, v: f32) {
        let so_far = (self.prim[r] != EMPTY).then(|| (self.t[r], self.prim[r]));
        if nearer(t, prim, so_far) {
            (self.t[r], self.prim[r], self.u[r], self.v[r]) = (t, prim, u, v);
            self.limit[r] = t.next_up();
        }
    }
}

/// A subtree the packet still has to visit: a node or a leaf, the rays that entered its box and
/// their entry distances, and the nearest of those (the order of the stack).
#[derive(Clone, Copy)]
pub(super) struct Entry {
    dist: [f32; LANES],
    code: u32,
    mask: u32,
    key: f32,
}

/// A stack for [`closest`] on `w`, reused from packet to packet.
pub(super) fn stack(w: &Wide) -> Vec<Entry> {
    Vec::with_capacity(wide::stack_len(w.depth))
}

/// All ones in the lanes of `mask`'s set bits.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn lanes_of(mask: u32) -> __m256 {
    let bits = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    let m = _mm256_and_si256(_mm256_set1_epi32(mask as i32), bits);
    _mm256_castsi256_ps(_mm256_cmpeq_epi32(m, bits))
}

/// The smallest lane of `x`.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn min_lane(x: __m256) -> f32 {
    let m = _mm_min_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps::<1>(x));
    let m = _mm_min_ps(m, _mm_movehl_ps(m, m));
    let m = _mm_min_ss(m, _mm_shuffle_ps::<0b01>(m, m));
    _mm_cvtss_f32(m)
}

/// Lanes where `a`, `b` or `c` compares with zero as `P` says.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn any_lane<const P: i32>(a: __m256, b: __m256, c: __m256) -> __m256 {
    let zero = _mm256_setzero_ps();
    _mm256_or_ps(
        _mm256_or_ps(_mm256_cmp_ps::<P>(a, zero), _mm256_cmp_ps::<P>(b, zero)),
        _mm256_cmp_ps::<P>(c, zero),
    )
}

/// The greatest lane of `x`.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn max_lane(x: __m256) -> f32 {
    let m = _mm_max_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps::<1>(x));
    let m = _mm_max_ps(m, _mm_movehl_ps(m, m));
    let m = _mm_max_ss(m, _mm_shuffle_ps::<0b01>(m, m));
    _mm_cvtss_f32(m)
}

/// The closest hits of the packet's rays into `best`.
///
/// # Safety
/// The CPU must support AVX2.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn closest(w: &Wide, p: &Packet, best: &mut Best, stack: &mut Vec<Entry>) {
    if w.nodes.is_empty() {
        return;
    }
    let load = |a: &[f32; LANES]| _mm256_loadu_ps(a.as_ptr());
    let o = [load(&p.o[0]), load(&p.o[1]), load(&p.o[2])];
    let inv = [load(&p.inv[0]), load(&p.inv[1]), load(&p.inv[2])];
    let t_min = _mm256_set1_ps(p.t_min);
    let robust = _mm256_set1_ps(ROBUST);
    stack.clear();
    stack.push(Entry {
        dist: [p.t_min; LANES],
        code: 0,
        mask: (1 << LANES) - 1,
        key: p.t_min,
    });
    while let Some(e) = stack.pop() {
        // The rays that entered this box and have not found a hit before it since (the single
        // path's `d > t_max * ROBUST`, lane by lane).
        let t_max = load(&best.t);
        let ahead = _mm256_cmp_ps::<_CMP_LE_OQ>(load(&e.dist), _mm256_mul_ps(t_max, robust));
        let active = e.mask & _mm256_movemask_ps(ahead) as u32;
        if active == 0 {
            continue;
        }
        if active.count_ones() <= SWITCH {
            let mut m = active;
            while m != 0 {
                let r = m.trailing_zeros() as usize;
                m &= m - 1;
                single(w, e.code, p, r, best);
            }
            continue;
        }
        if e.code & LEAF != 0 {
            leaf(w, e.code, p, active, best);
            continue;
        }
        let node = &w.nodes[e.code as usize];
        let active_lanes = lanes_of(active);
        let base = stack.len();
        let mut maybe = whole_packet(node, p, t_max);
        while maybe != 0 {
            let i = maybe.trailing_zeros() as usize;
            maybe &= maybe - 1;
            let code = node.child[i];
            let axis =
                |a: usize, row: usize| _mm256_mul_ps(_mm256_sub_ps(_mm256_set1_ps(node.b[row][i]), o[a]), inv[a]);
            // The single path's `enter`, lane by lane.
            let t0 = _mm256_max_ps(
                _mm256_max_ps(axis(0, p.near[0]), axis(1, p.near[1])),
                _mm256_max_ps(axis(2, p.near[2]), t_min),
            );
            let t1 = _mm256_mul_ps(
                _mm256_min_ps(
                    _mm256_min_ps(axis(0, p.far[0]), axis(1, p.far[1])),
                    _mm256_min_ps(axis(2, p.far[2]), t_max),
                ),
                robust,
            );
            let enter = _mm256_and_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(t0, t1), active_lanes);
            let mask = _mm256_movemask_ps(enter) as u32;
            if mask == 0 {
                continue;
            }
            if w.prefetch {
                w.prefetch_child(code);
            }
            let key = min_lane(_mm256_blendv_ps(_mm256_set1_ps(f32::INFINITY), t0, enter));
            let mut entry = Entry {
                dist: [0.0; LANES],
                code,
                mask,
                key,
            };
            _mm256_storeu_ps(entry.dist.as_mut_ptr(), t0);
            // Farthest first, so that the nearest is popped next.
            let mut j = stack.len();
            stack.push(entry);
            while j > base && stack[j - 1].key < key {
                stack[j] = stack[j - 1];
                j -= 1;
            }
            stack[j] = entry;
        }
    }
}

/// The children of `node` that some ray of the packet may enter, as a bit mask: the slab test
/// of all eight boxes at once against the bounds of the packet's origins and inverse
/// directions. Every operation of the per-ray test is monotonic in each of its arguments (a
/// correctly rounded subtraction, a product of fixed-sign factors, min and max), so each ray's
/// entry distance is at least the bound `t0` and its exit distance at most `t1`: where
/// `t0 > t1`, no ray of the packet enters the box, and the lane-by-lane tests are skipped.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn whole_packet(node: &wide::Node, p: &Packet, t_max: __m256) -> u32 {
    let row = |i: usize| _mm256_load_ps(node.b[i].as_ptr());
    let splat = _mm256_set1_ps;
    // The entry distance's lower bound on axis a: the product's least corner, with the origin
    // bound that makes the offset least (most) for a positive (negative) inverse.
    let entry = |a: usize| {
        let o = if p.near[a] == a { p.o_hi[a] } else { p.o_lo[a] };
        let x = _mm256_sub_ps(row(p.near[a]), splat(o));
        _mm256_min_ps(
            _mm256_mul_ps(x, splat(p.inv_lo[a])),
            _mm256_mul_ps(x, splat(p.inv_hi[a])),
        )
    };
    let exit = |a: usize| {
        let o = if p.near[a] == a { p.o_lo[a] } else { p.o_hi[a] };
        let y = _mm256_sub_ps(row(p.far[a]), splat(o));
        _mm256_max_ps(
            _mm256_mul_ps(y, splat(p.inv_lo[a])),
            _mm256_mul_ps(y, splat(p.inv_hi[a])),
        )
    };
    // The greatest far distance over the lanes.
    let t_far = _mm256_max_ps(t_max, _mm256_permute2f128_ps::<1>(t_max, t_max));
    let t_far = _mm256_max_ps(t_far, _mm256_permute_ps::<0b01_00_11_10>(t_far));
    let t_far = _mm256_max_ps(t_far, _mm256_permute_ps::<0b10_11_00_01>(t_far));
    let t0 = _mm256_max_ps(
        _mm256_max_ps(entry(0), entry(1)),
        _mm256_max_ps(entry(2), splat(p.t_min)),
    );
    let t1 = _mm256_mul_ps(
        _mm256_min_ps(_mm256_min_ps(exit(0), exit(1)), _mm256_min_ps(exit(2), t_far)),
        splat(ROBUST),
    );
    _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(t0, t1)) as u32
}

/// Ray `r` finishes the subtree `code` alone, with the single-ray traversal.
#[target_feature(enable = "avx2")]
#[inline]
fn single(w: &Wide, code: u32, p: &Packet, r: usize, best: &mut Best) {
    let mut q = ClosestHit {
        shear: LazyShear::made(p.shear(r)),
        t_min: p.t_min,
        best: (best.prim[r] != EMPTY).then(|| (best.t[r], best.prim[r], best.u[r], best.v[r])),
    };
    if code & LEAF != 0 {
        w.visit_leaf(code, best.t[r], &mut q);
    } else {
        w.traverse_from::<_, true>(code, &p.slab(r), p.t_min, best.t[r], &mut q);
    }
    if let Some((t, prim, u, v)) = q.best {
        best.offer(r, t, prim, u, v);
    }
}

/// A corner `v` (along kx, ky, kz) in each ray's sheared frame: `intersect_pack`'s operations.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn sheared(v: [f32; 3], o_k: &[__m256; 3], [sx, sy, sz]: [__m256; 3]) -> (__m256, __m256, __m256) {
    let x = _mm256_sub_ps(_mm256_set1_ps(v[0]), o_k[0]);
    let y = _mm256_sub_ps(_mm256_set1_ps(v[1]), o_k[1]);
    let z = _mm256_sub_ps(_mm256_set1_ps(v[2]), o_k[2]);
    (
        _mm256_sub_ps(x, _mm256_mul_ps(sx, z)),
        _mm256_sub_ps(y, _mm256_mul_ps(sy, z)),
        _mm256_mul_ps(sz, z),
    )
}

/// The active rays of the packet meet every triangle of leaf `code`, one triangle at a time.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn leaf(w: &Wide, code: u32, p: &Packet, active: u32, best: &mut Best) {
    let load = |a: &[f32; LANES]| _mm256_loadu_ps(a.as_ptr());
    let [kx, ky, kz] = p.k;
    let o_k = [load(&p.o[p.k[0]]), load(&p.o[p.k[1]]), load(&p.o[p.k[2]])];
    let [sx, sy, sz] = [load(&p.s[0]), load(&p.s[1]), load(&p.s[2])];
    let t_min = _mm256_set1_ps(p.t_min);
    let zero = _mm256_setzero_ps();
    let active_lanes = lanes_of(active);
    let first = (code & INDEX_MASK) as usize;
    let n = ((code & !LEAF) >> PACKS_SHIFT) as usize + 1;
    for pack in &w.packs[first..first + n] {
        for l in 0..wide::PACK {
            let prim = pack.prim(l);
            if prim == EMPTY {
                continue;
            }
            // `intersect_pack`'s operations, lane by lane over the rays.
            let [a, b, c] = &pack.v;
            let (ax, ay, az) = sheared([a[kx][l], a[ky][l], a[kz][l]], &o_k, [sx, sy, sz]);
            let (bx, by, bz) = sheared([b[kx][l], b[ky][l], b[kz][l]], &o_k, [sx, sy, sz]);
            let (cx, cy, cz) = sheared([c[kx][l], c[ky][l], c[kz][l]], &o_k, [sx, sy, sz]);
            let edge =
                |a: __m256, b: __m256, c: __m256, d: __m256| _mm256_sub_ps(_mm256_mul_ps(a, b), _mm256_mul_ps(c, d));
            let eu = edge(cx, by, cy, bx);
            let ev = edge(ax, cy, ay, cx);
            let ew = edge(bx, ay, by, ax);
            let is_zero = any_lane::<_CMP_EQ_OQ>(eu, ev, ew);
            let outside = _mm256_and_ps(any_lane::<_CMP_LT_OQ>(eu, ev, ew), any_lane::<_CMP_GT_OQ>(eu, ev, ew));
            let det = _mm256_add_ps(_mm256_add_ps(eu, ev), ew);
            let t_scaled = _mm256_add_ps(
                _mm256_add_ps(_mm256_mul_ps(eu, az), _mm256_mul_ps(ev, bz)),
                _mm256_mul_ps(ew, cz),
            );
            let inv = _mm256_div_ps(_mm256_set1_ps(1.0), det);
            let t = _mm256_mul_ps(t_scaled, inv);
            let inside = _mm256_andnot_ps(outside, _mm256_cmp_ps::<_CMP_NEQ_UQ>(det, zero));
            let within = _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_GT_OQ>(t, t_min),
                _mm256_cmp_ps::<_CMP_LT_OQ>(t, load(&best.limit)),
            );
            let hit = _mm256_and_ps(_mm256_and_ps(inside, within), active_lanes);
            let redo = _mm256_movemask_ps(_mm256_and_ps(is_zero, active_lanes)) as u32;
            let mut good = _mm256_movemask_ps(hit) as u32 & !redo;
            if good == 0 && redo == 0 {
                continue;
            }
            let mut ts = [0f32; LANES];
            let mut us = [0f32; LANES];
            let mut vs = [0f32; LANES];
            _mm256_storeu_ps(ts.as_mut_ptr(), t);
            _mm256_storeu_ps(us.as_mut_ptr(), _mm256_mul_ps(ev, inv));
            _mm256_storeu_ps(vs.as_mut_ptr(), _mm256_mul_ps(ew, inv));
            while good != 0 {
                let r = good.trailing_zeros() as usize;
                good &= good - 1;
                best.offer(r, ts[r], prim, us[r], vs[r]);
            }
            // An edge function that came out exactly zero: the scalar test refines it in f64.
            let mut redo = redo;
            while redo != 0 {
                let r = redo.trailing_zeros() as usize;
                redo &= redo - 1;
                let tri = [0, 1, 2].map(|c| Vec3A::new(pack.v[c][0][l], pack.v[c][1][l], pack.v[c][2][l]));
                if let Some((t, u, v)) = intersect_watertight(&p.shear(r), &tri, p.t_min, best.limit[r]) {
                    best.offer(r, t, prim, u, v);
                }
            }
        }
    }
}
