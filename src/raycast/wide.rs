//! The BVH that queries traverse: a binary BVH (by default [`super::sah`]'s build, obvhs's PLOC
//! for the fast presets) collapsed into 8-wide nodes whose child boxes are stored plane by
//! plane, so that one ray tests all eight boxes of a node in a handful of SIMD instructions,
//! with leaves of up to four triangles stored corner by corner, so that one ray meets all four
//! in one pass of the watertight test (Embree's BVH8 + Triangle4 layout).
//!
//! Why not obvhs's own CWBVH traversal: its nodes are quantised (a GPU layout of 80 bytes) and
//! its SSE path rebuilds four children's planes at a time from u8s converted one by one, then
//! calls the triangle closure once per primitive; these nodes take 256 bytes but nothing to
//! decode (BENCHMARKS.md, "Ray casting").

use std::mem::MaybeUninit;

use obvhs::bvh2::Bvh2;

use crate::geom::Vec3A;

use super::{intersect_watertight, Shear};

/// Children per node.
pub const WIDTH: usize = 8;
/// Triangles per leaf pack.
pub const PACK: usize = 4;

/// `child` of an unused lane.
pub(super) const EMPTY: u32 = u32::MAX;
/// `child` of a leaf lane: `LEAF | (packs − 1) << PACKS_SHIFT | first pack`.
pub(super) const LEAF: u32 = 1 << 31;
pub(super) const PACKS_SHIFT: u32 = 28;
const MAX_PACKS: usize = 8;
pub(super) const INDEX_MASK: u32 = (1 << PACKS_SHIFT) - 1;

/// The far side of each box is stretched by this factor: the slab test then never culls a box
/// that a correctly rounded test would enter (Ize, "Robust BVH Ray Traversal", JCGT 2013; the
/// boxes are padded as well, see `build_padded_bvh2`).
pub(super) const ROBUST: f32 = 1.0 + 4.0 * f32::EPSILON;

/// Eight child boxes, plane by plane: rows lo x, lo y, lo z, hi x, hi y, hi z, one lane per
/// child. An unused lane has lo = +∞ and hi = −∞, which no ray enters.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
pub struct Node {
    pub(super) b: [[f32; WIDTH]; 6],
    /// An inner child's node index, a leaf's code (see [`LEAF`]) or [`EMPTY`].
    pub(super) child: [u32; WIDTH],
}

/// Up to four triangles, corner by corner and axis by axis: `v[corner][axis][lane]`. An unused
/// lane's corners are NaN, which no ray hits.
#[repr(C, align(16))]
#[derive(Clone, Copy)]
pub struct Pack {
    pub(super) v: [[[f32; PACK]; 3]; 3],
    /// The caller's id of the lane's triangle (see [`Wide::collapse`]), [`EMPTY`] for an unused
    /// lane. Stored here rather than looked up through the BVH's primitive order, which cost a
    /// cache miss per hit on large meshes (7.6% of the bunny's hit rays in a profile).
    prim: [u32; PACK],
}

/// The collapsed BVH.
pub struct Wide {
    pub(super) nodes: Vec<Node>,
    pub(super) packs: Vec<Pack>,
    /// Node levels below the root, for sizing the traversal stack.
    pub(super) depth: usize,
    /// Whether the traversal prefetches the children it pushes: only for a BVH larger than a
    /// core's L2 cache, where it waits on memory (the bunny's hit rays); on a BVH that stays in
    /// cache the prefetches are instructions spent for nothing.
    pub(super) prefetch: bool,
}

/// Node and pack bytes above which [`Wide::prefetch`] is on: the L2 of one core of the AMD EPYC
/// this was tuned on (1 MiB; the AVX-512 Xeon of BENCHMARKS.md's current numbers has 2 MiB).
const PREFETCH_ABOVE: usize = 1 << 20;

/// Per-ray constants of the slab test.
#[derive(Clone, Copy)]
pub struct SlabRay {
    pub(super) o: [f32; 3],
    pub(super) inv: [f32; 3],
    /// Row of `Node::b` holding each axis's entry plane (lo for a positive direction).
    pub(super) near: [usize; 3],
    pub(super) far: [usize; 3],
}

impl SlabRay {
    #[inline(always)]
    pub fn new(o: Vec3A, d: Vec3A) -> SlabRay {
        // A zero component (−0.0 was made +0.0 by the caller) gets a finite huge inverse, so a
        // ray in a box's plane computes 0 · 1e30 = 0 and never 0 · ∞ = NaN.
        let tiny = d.abs().cmplt(Vec3A::splat(1e-30));
        let inv = Vec3A::select(tiny, Vec3A::splat(1e30).copysign(d), Vec3A::ONE / d);
        let neg = inv.is_negative_bitmask() as usize;
        let near = [0, 1, 2].map(|a| a + 3 * ((neg >> a) & 1));
        let far = [0, 1, 2].map(|a| a + 3 - 3 * ((neg >> a) & 1));
        SlabRay {
            o: o.to_array(),
            inv: inv.to_array(),
            near,
            far,
        }
    }
}

#[inline(always)]
fn max(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

#[inline(always)]
fn min(a: f32, b: f32) -> f32 {
    if a < b {
        a
    } else {
        b
    }
}

/// Which of the node's boxes the ray enters within (t_min, t_max), as a bit mask, with each
/// box's entry distance in `dist`.
#[inline(always)]
fn enter(node: &Node, r: &SlabRay, t_min: f32, t_max: f32, dist: &mut [f32; WIDTH]) -> u32 {
    let [nx, ny, nz] = r.near.map(|i| &node.b[i]);
    let [fx, fy, fz] = r.far.map(|i| &node.b[i]);
    let mut near = [0f32; WIDTH];
    let mut far = [0f32; WIDTH];
    for i in 0..WIDTH {
        let t0 = max(
            max((nx[i] - r.o[0]) * r.inv[0], (ny[i] - r.o[1]) * r.inv[1]),
            max((nz[i] - r.o[2]) * r.inv[2], t_min),
        );
        let t1 = min(
            min((fx[i] - r.o[0]) * r.inv[0], (fy[i] - r.o[1]) * r.inv[1]),
            min((fz[i] - r.o[2]) * r.inv[2], t_max),
        ) * ROBUST;
        near[i] = t0;
        far[i] = t1;
    }
    *dist = near;
    le_mask(&near, &far)
}

/// [`enter`] in AVX2, all eight boxes in one pass: `_mm256_max_ps(a, b)` is `a > b ? a : b` and
/// `_mm256_min_ps(a, b)` is `a < b ? a : b`, lane by lane, so with the same subtractions and
/// products in the same order the entry distances and the mask are [`enter`]'s to the bit. The
/// portable loop compiles to two SSE passes with the node's row addresses spilled to the stack.
///
/// Not a `#[target_feature]` function, which LLVM would not inline into the traversal loop
/// (the call cost more than the pass saved): inlined into the AVX2 build of a query, its
/// intrinsics are inlined there too.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn enter_avx2(node: &Node, r: &SlabRay, t_min: f32, t_max: f32, dist: &mut [f32; WIDTH]) -> u32 {
    use std::arch::x86_64::*;
    let row = |i: usize| _mm256_load_ps(node.b[i].as_ptr());
    let axis =
        |a: usize, plane: __m256| _mm256_mul_ps(_mm256_sub_ps(plane, _mm256_set1_ps(r.o[a])), _mm256_set1_ps(r.inv[a]));
    let t0 = _mm256_max_ps(
        _mm256_max_ps(axis(0, row(r.near[0])), axis(1, row(r.near[1]))),
        _mm256_max_ps(axis(2, row(r.near[2])), _mm256_set1_ps(t_min)),
    );
    let t1 = _mm256_mul_ps(
        _mm256_min_ps(
            _mm256_min_ps(axis(0, row(r.far[0])), axis(1, row(r.far[1]))),
            _mm256_min_ps(axis(2, row(r.far[2])), _mm256_set1_ps(t_max)),
        ),
        _mm256_set1_ps(ROBUST),
    );
    _mm256_storeu_ps(dist.as_mut_ptr(), t0);
    _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(t0, t1)) as u32
}

/// Bit i set where `a[i] <= b[i]`.
#[inline(always)]
fn le_mask(a: &[f32; WIDTH], b: &[f32; WIDTH]) -> u32 {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_cmple_ps, _mm_loadu_ps, _mm_movemask_ps};
        // SAFETY: SSE is part of every x86_64 CPU; the loads read 4 of the 8 floats each.
        unsafe {
            let lo = _mm_movemask_ps(_mm_cmple_ps(_mm_loadu_ps(a.as_ptr()), _mm_loadu_ps(b.as_ptr())));
            let hi = _mm_movemask_ps(_mm_cmple_ps(
                _mm_loadu_ps(a.as_ptr().add(4)),
                _mm_loadu_ps(b.as_ptr().add(4)),
            ));
            (lo | hi << 4) as u32
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let mut mask = 0u32;
        for i in 0..WIDTH {
            mask |= ((a[i] <= b[i]) as u32) << i;
        }
        mask
    }
}

/// One pack's candidates: distance, barycentrics and the primitive of each lane the ray meets
/// within (t_min, t_max); `mask` has a bit per such lane.
pub struct PackHits {
    pub mask: u32,
    pub t: [f32; PACK],
    pub u: [f32; PACK],
    pub v: [f32; PACK],
}

/// The watertight test of `intersect_watertight`, lane by lane on a pack, with the same
/// operations in the same order (so the same results to the bit). A lane whose edge function
/// comes out exactly zero is redone by `intersect_watertight` itself, which refines it in f64.
#[inline(always)]
pub(crate) fn intersect_pack(s: &Shear, p: &Pack, t_min: f32, t_max: f32) -> PackHits {
    let [ox, oy, oz] = s.o_k;
    let (kx, ky, kz) = (s.kx, s.ky, s.kz);
    let mut t = [0f32; PACK];
    let mut u = [0f32; PACK];
    let mut v = [0f32; PACK];
    // Lane masks rather than a branch per lane: whether a lane is hit is data, not a pattern a
    // branch predictor learns.
    let mut good = 0u32;
    let mut zero = 0u32;
    for l in 0..PACK {
        let corner = |c: usize| {
            let (x, y, z) = (p.v[c][kx][l] - ox, p.v[c][ky][l] - oy, p.v[c][kz][l] - oz);
            (x - s.sx * z, y - s.sy * z, s.sz * z)
        };
        let (ax, ay, az) = corner(0);
        let (bx, by, bz) = corner(1);
        let (cx, cy, cz) = corner(2);
        let eu = cx * by - cy * bx;
        let ev = ax * cy - ay * cx;
        let ew = bx * ay - by * ax;
        let is_zero = (eu == 0.0) | (ev == 0.0) | (ew == 0.0);
        let outside = ((eu < 0.0) | (ev < 0.0) | (ew < 0.0)) & ((eu > 0.0) | (ev > 0.0) | (ew > 0.0));
        let det = eu + ev + ew;
        let t_scaled = eu * az + ev * bz + ew * cz;
        let inv = 1.0 / det;
        t[l] = t_scaled * inv;
        u[l] = ev * inv;
        v[l] = ew * inv;
        let hit = !outside & (det != 0.0) & (t[l] > t_min) & (t[l] < t_max);
        good |= (hit as u32) << l;
        zero |= (is_zero as u32) << l;
    }
    // An unused lane's corners are NaN: every comparison above is false for it, so it is
    // neither hit nor redone.
    let mut mask = good & !zero;
    let mut redo = zero;
    while redo != 0 {
        let l = redo.trailing_zeros() as usize;
        redo &= redo - 1;
        let tri = [0, 1, 2].map(|c| Vec3A::new(p.v[c][0][l], p.v[c][1][l], p.v[c][2][l]));
        if let Some((tt, uu, vv)) = intersect_watertight(s, &tri, t_min, t_max) {
            (t[l], u[l], v[l]) = (tt, uu, vv);
            mask |= 1 << l;
        }
    }
    PackHits { mask, t, u, v }
}

/// What a traversal does with the packs of the leaves it enters (a trait rather than a closure,
/// so that the AVX2 build of a query inlines it).
pub trait Leaves {
    /// Meets one pack with the current far distance; returns the new far distance.
    fn visit(&mut self, pack: &Pack, t_max: f32) -> f32;
}

/// Room for the traversal stack of a BVH this deep: each level leaves at most `WIDTH − 1`
/// entries behind.
pub(super) fn stack_len(depth: usize) -> usize {
    (WIDTH - 1) * (depth + 1) + 1
}

const INLINE_STACK: usize = 256;

impl Wide {
    #[inline(always)]
    pub(super) fn visit_leaf<V: Leaves>(&self, code: u32, t_max: f32, leaves: &mut V) -> f32 {
        let first = (code & INDEX_MASK) as usize;
        let n = ((code & !LEAF) >> PACKS_SHIFT) as usize + 1;
        let mut t = t_max;
        for p in &self.packs[first..first + n] {
            t = leaves.visit(p, t);
        }
        t
    }

    /// Asks for the memory of child `code` (a node or a leaf's first pack) ahead of its visit:
    /// on meshes larger than the cache the traversal waits on these loads most of its time.
    #[inline(always)]
    pub(super) fn prefetch_child(&self, code: u32) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            // Four lines either way, unrolled: a node is four lines, and a pack (160 bytes,
            // 16-aligned) spans three or four. A loop over three or four lines cost about 240
            // instructions per bunny hit ray (cachegrind), with a branch per line.
            let ptr = if code & LEAF == 0 {
                self.nodes.as_ptr().wrapping_add(code as usize) as *const i8
            } else {
                self.packs.as_ptr().wrapping_add((code & INDEX_MASK) as usize) as *const i8
            };
            // SAFETY: a prefetch never faults, whatever the address.
            unsafe {
                _mm_prefetch::<_MM_HINT_T0>(ptr);
                _mm_prefetch::<_MM_HINT_T0>(ptr.wrapping_add(64));
                _mm_prefetch::<_MM_HINT_T0>(ptr.wrapping_add(128));
                _mm_prefetch::<_MM_HINT_T0>(ptr.wrapping_add(192));
            }
        }
        // Elsewhere a hint only: nothing to ask for.
        #[cfg(not(target_arch = "x86_64"))]
        let _ = code;
    }

    /// Closest-hit style traversal: boxes nearest first, skipping every box that starts beyond
    /// the current `t_max`; `leaves` meets the packs of every leaf entered.
    ///
    /// `AVX2` must be true only where the CPU supports AVX2 (the node test then uses it).
    #[inline(always)]
    pub fn traverse<V: Leaves, const AVX2: bool>(&self, r: &SlabRay, t_min: f32, t_max: f32, leaves: &mut V) {
        if self.nodes.is_empty() {
            return;
        }
        self.traverse_from::<V, AVX2>(0, r, t_min, t_max, leaves);
    }

    /// [`Wide::traverse`] of the subtree under inner node `start` only (the packet traversal
    /// hands its last few rays over to this, [`super::packet`]).
    #[inline(always)]
    pub(super) fn traverse_from<V: Leaves, const AVX2: bool>(
        &self,
        start: u32,
        r: &SlabRay,
        t_min: f32,
        t_max: f32,
        leaves: &mut V,
    ) {
        let need = stack_len(self.depth);
        if need <= INLINE_STACK {
            let mut stack = [MaybeUninit::<(u32, f32)>::uninit(); INLINE_STACK];
            self.traverse_with::<V, AVX2>(&mut stack, start, r, t_min, t_max, leaves);
        } else {
            let mut stack = vec![MaybeUninit::<(u32, f32)>::uninit(); need];
            self.traverse_with::<V, AVX2>(&mut stack, start, r, t_min, t_max, leaves);
        }
    }

    #[inline(always)]
    fn traverse_with<V: Leaves, const AVX2: bool>(
        &self,
        stack: &mut [MaybeUninit<(u32, f32)>],
        start: u32,
        r: &SlabRay,
        t_min: f32,
        mut t_max: f32,
        leaves: &mut V,
    ) {
        let mut sp = 0usize;
        let mut cur = start;
        let mut dist = [0f32; WIDTH];
        'outer: loop {
            let node = &self.nodes[cur as usize];
            let mut mask = match AVX2 {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `AVX2` is set only where the CPU supports it (see `traverse`).
                true => unsafe { enter_avx2(node, r, t_min, t_max, &mut dist) },
                _ => enter(node, r, t_min, t_max, &mut dist),
            };
            if mask != 0 && mask & (mask - 1) == 0 {
                let i = mask.trailing_zeros() as usize;
                let c = node.child[i];
                if c & LEAF == 0 {
                    cur = c;
                    continue;
                }
                t_max = self.visit_leaf(c, t_max, leaves);
            } else if mask != 0 {
                // Push the entered children farthest first, so the nearest is popped next.
                let base = sp;
                while mask != 0 {
                    let i = mask.trailing_zeros() as usize;
                    mask &= mask - 1;
                    let e = (node.child[i], dist[i]);
                    if self.prefetch {
                        self.prefetch_child(e.0);
                    }
                    let mut j = sp;
                    // Insertion by descending distance among this node's entries.
                    while j > base {
                        // SAFETY: every slot below `sp` was written.
                        let prev = unsafe { stack[j - 1].assume_init() };
                        if prev.1 >= e.1 {
                            break;
                        }
                        stack[j] = MaybeUninit::new(prev);
                        j -= 1;
                    }
                    stack[j] = MaybeUninit::new(e);
                    sp += 1;
                }
            }
            while sp > 0 {
                sp -= 1;
                // SAFETY: every slot below the old `sp` was written.
                let (c, d) = unsafe { stack[sp].assume_init() };
                if d > t_max * ROBUST {
                    continue;
                }
                if c & LEAF == 0 {
                    cur = c;
                    continue 'outer;
                }
                t_max = self.visit_leaf(c, t_max, leaves);
            }
            return;
        }
    }

    /// Collapses `bvh` (whose leaves hold the primitives `first..first + count` of its order,
    /// primitive i having the corners `corners[i]` and the caller's id `ids[i]`) into 8-wide
    /// nodes, each subtree a leaf or a node and each node's lanes chosen to minimise the SAH
    /// cost ([`Plan`]). That fills 87% of the lanes where opening the largest child first, the
    /// collapse before it, filled 50%, and traces hit rays 8–16% faster (BENCHMARKS.md).
    pub fn collapse(bvh: &Bvh2, corners: &[[Vec3A; 3]], ids: &[u32]) -> Wide {
        assert_eq!(corners.len(), ids.len(), "one id per primitive");
        let mut w = Wide {
            nodes: Vec::new(),
            packs: Vec::new(),
            depth: 0,
            prefetch: false,
        };
        if bvh.nodes.is_empty() || corners.is_empty() {
            return w;
        }
        let plan = Plan::new(bvh);
        let mut b = Builder {
            bvh,
            corners,
            ids,
            plan: &plan,
            w: &mut w,
        };
        // The root is always an inner node, even for a single leaf.
        b.w.nodes.push(empty_node());
        let depth = b.fill(0, 0);
        b.w.depth = depth;
        let bytes = w.nodes.len() * std::mem::size_of::<Node>() + w.packs.len() * std::mem::size_of::<Pack>();
        w.prefetch = bytes > PREFETCH_ABOVE;
        w
    }
}

impl Wide {
    /// The tree as `shaders/raycast.wgsl` reads it, as 32-bit words: per node its six rows of
    /// eight planes and its eight children (56 words), per pack its corners v[corner][axis][lane]
    /// and its four ids (40 words). The unused lanes' infinite planes and NaN corners become
    /// zeros: WGSL lets a driver assume no value is infinite or NaN, and the shader skips those
    /// lanes by their EMPTY child or id instead.
    pub(super) fn gpu_words(&self) -> (Vec<u32>, Vec<u32>) {
        let mut nodes = Vec::with_capacity(self.nodes.len() * 56);
        for n in &self.nodes {
            for row in &n.b {
                for (lane, &x) in row.iter().enumerate() {
                    let used = n.child[lane] != EMPTY;
                    nodes.push(if used { x.to_bits() } else { 0 });
                }
            }
            nodes.extend_from_slice(&n.child);
        }
        let mut packs = Vec::with_capacity(self.packs.len() * 40);
        for p in &self.packs {
            for corner in &p.v {
                for axis in corner {
                    for (lane, &x) in axis.iter().enumerate() {
                        let used = p.prim[lane] != EMPTY;
                        packs.push(if used { x.to_bits() } else { 0 });
                    }
                }
            }
            packs.extend_from_slice(&p.prim);
        }
        (nodes, packs)
    }
}

fn empty_node() -> Node {
    let mut b = [[0f32; WIDTH]; 6];
    for row in &mut b[..3] {
        *row = [f32::INFINITY; WIDTH];
    }
    for row in &mut b[3..] {
        *row = [f32::NEG_INFINITY; WIDTH];
    }
    Node {
        b,
        child: [EMPTY; WIDTH],
    }
}

struct Builder<'a> {
    bvh: &'a Bvh2,
    corners: &'a [[Vec3A; 3]],
    ids: &'a [u32],
    plan: &'a Plan,
    w: &'a mut Wide,
}

/// Relative costs of the collapse's SAH: testing one 8-wide node, and one pack of 4 triangles.
const NODE_COST: f32 = 1.0;
const PACK_COST: f32 = 1.0;

/// The SAH-optimal collapse of a BVH2 into 8-wide nodes (Ylitie, Karras and Laine, "Efficient
/// incoherent ray traversal on GPUs through compressed wide BVHs", HPG 2017, section 4.1):
/// `cost[n][j − 1]` is the least SAH cost of BVH2 subtree n spread over at most j lanes of a
/// wide node, each lane a leaf (up to [`MAX_PACKS`] packs) or a node of its own. It holds 42
/// bytes per BVH2 node while the collapse runs (about 80 MB for a million triangles).
struct Plan {
    cost: Vec<[f32; WIDTH]>,
    /// Whether subtree n in one lane is a leaf (rather than a node).
    leaf: Vec<bool>,
    /// For j lanes: 0 if j − 1 lanes do as well, else the lanes k given to the first child
    /// (the second gets j − k).
    split: Vec<[u8; WIDTH]>,
    /// For subtree n as a wide node of its own: the lanes its first child gets (the second gets
    /// the rest of the eight).
    node_split: Vec<u8>,
}

impl Plan {
    fn new(bvh: &Bvh2) -> Plan {
        let n_nodes = bvh.nodes.len();
        let mut plan = Plan {
            cost: vec![[f32::INFINITY; WIDTH]; n_nodes],
            leaf: vec![false; n_nodes],
            split: vec![[0; WIDTH]; n_nodes],
            node_split: vec![0; n_nodes],
        };
        let mut order = Vec::with_capacity(n_nodes);
        let mut stack = vec![0usize];
        while let Some(n) = stack.pop() {
            order.push(n);
            let node = &bvh.nodes[n];
            if !node.is_leaf() {
                stack.push(node.first_index as usize);
                stack.push(node.first_index as usize + 1);
            }
        }
        // Children before parents: each node's primitive count and costs from its children's.
        let mut counts = vec![0u32; n_nodes];
        for &n in order.iter().rev() {
            let node = &bvh.nodes[n];
            counts[n] = if node.is_leaf() {
                node.prim_count
            } else {
                counts[node.first_index as usize] + counts[node.first_index as usize + 1]
            };
            let area = node.aabb().half_area();
            let packs = counts[n].div_ceil(PACK as u32);
            let leaf_cost = if node.is_leaf() || packs as usize <= MAX_PACKS {
                area * PACK_COST * packs as f32
            } else {
                f32::INFINITY
            };
            let mut dist = [f32::INFINITY; WIDTH];
            let mut dist_k = [0u8; WIDTH];
            if !node.is_leaf() {
                let (a, b) = (node.first_index as usize, node.first_index as usize + 1);
                for j in 2..=WIDTH {
                    for k in 1..j {
                        let c = plan.cost[a][k - 1] + plan.cost[b][j - k - 1];
                        if c < dist[j - 1] {
                            dist[j - 1] = c;
                            dist_k[j - 1] = k as u8;
                        }
                    }
                }
            }
            let node_cost = area * NODE_COST + dist[WIDTH - 1];
            plan.node_split[n] = dist_k[WIDTH - 1];
            plan.leaf[n] = leaf_cost <= node_cost;
            plan.cost[n][0] = leaf_cost.min(node_cost);
            for j in 2..=WIDTH {
                if dist[j - 1] < plan.cost[n][j - 2] {
                    plan.cost[n][j - 1] = dist[j - 1];
                    plan.split[n][j - 1] = dist_k[j - 1];
                } else {
                    plan.cost[n][j - 1] = plan.cost[n][j - 2];
                }
            }
        }
        plan
    }

    /// The BVH2 subtrees that fill the lanes of subtree n spread over at most j lanes.
    fn lanes(&self, bvh: &Bvh2, n: usize, mut j: usize, out: &mut Vec<usize>) {
        while j > 1 && self.split[n][j - 1] == 0 {
            j -= 1;
        }
        if j == 1 {
            out.push(n);
            return;
        }
        let k = self.split[n][j - 1] as usize;
        let a = bvh.nodes[n].first_index as usize;
        self.lanes(bvh, a, k, out);
        self.lanes(bvh, a + 1, j - k, out);
    }
}

impl Builder<'_> {
    /// Whether BVH2 subtree n, as one lane, is a leaf.
    fn is_leaf_lane(&self, n: usize) -> bool {
        self.plan.leaf[n]
    }

    /// Fills the wide node `at` with BVH2 subtree `root`'s children, spread over its lanes as
    /// the [`Plan`] says, and returns the depth of the wide subtree below it.
    fn fill(&mut self, at: usize, root: usize) -> usize {
        let node = &self.bvh.nodes[root];
        let mut kids = Vec::with_capacity(WIDTH);
        if node.is_leaf() {
            kids.push(root);
        } else {
            let plan = self.plan;
            let a = node.first_index as usize;
            let k = plan.node_split[root] as usize;
            plan.lanes(self.bvh, a, k, &mut kids);
            plan.lanes(self.bvh, a + 1, WIDTH - k, &mut kids);
        }
        self.fill_lanes(at, &kids)
    }

    fn fill_lanes(&mut self, at: usize, kids: &[usize]) -> usize {
        let mut depth = 0;
        for (lane, &k) in kids.iter().enumerate() {
            let aabb = *self.bvh.nodes[k].aabb();
            for a in 0..3 {
                self.w.nodes[at].b[a][lane] = aabb.min[a];
                self.w.nodes[at].b[a + 3][lane] = aabb.max[a];
            }
            let code = if self.is_leaf_lane(k) {
                let mut prims = Vec::new();
                self.gather(k, &mut prims);
                self.leaf(&prims, &mut depth)
            } else {
                let child = self.w.nodes.len();
                self.w.nodes.push(empty_node());
                depth = depth.max(1 + self.fill(child, k));
                child as u32
            };
            self.w.nodes[at].child[lane] = code;
        }
        depth
    }

    /// The primitives (BVH order) under BVH2 node `n`.
    fn gather(&self, n: usize, out: &mut Vec<u32>) {
        let node = &self.bvh.nodes[n];
        if node.is_leaf() {
            out.extend(node.first_index..node.first_index + node.prim_count);
        } else {
            self.gather(node.first_index as usize, out);
            self.gather(node.first_index as usize + 1, out);
        }
    }

    /// A leaf code for `prims`; a BVH2 leaf too big for one code (never made by either build:
    /// PLOC puts one primitive in each leaf, [`super::sah`] at most four) gets a node of leaves
    /// under the same box.
    fn leaf(&mut self, prims: &[u32], depth: &mut usize) -> u32 {
        if prims.len() <= MAX_PACKS * PACK {
            let first = self.w.packs.len();
            for chunk in prims.chunks(PACK) {
                let mut p = Pack {
                    v: [[[f32::NAN; PACK]; 3]; 3],
                    prim: [EMPTY; PACK],
                };
                for (l, &prim) in chunk.iter().enumerate() {
                    let c = &self.corners[prim as usize];
                    for (k, corner) in c.iter().enumerate() {
                        for a in 0..3 {
                            p.v[k][a][l] = corner[a];
                        }
                    }
                    p.prim[l] = self.ids[prim as usize];
                }
                self.w.packs.push(p);
            }
            let n = self.w.packs.len() - first;
            assert!(first as u32 <= INDEX_MASK, "more than 2^28 leaf packs");
            return LEAF | ((n as u32 - 1) << PACKS_SHIFT) | first as u32;
        }
        let node = self.w.nodes.len();
        self.w.nodes.push(empty_node());
        let chunk = prims.len().div_ceil(WIDTH);
        let mut sub = 0;
        for (lane, part) in prims.chunks(chunk).enumerate() {
            let mut lo = [f32::INFINITY; 3];
            let mut hi = [f32::NEG_INFINITY; 3];
            for &prim in part {
                for corner in &self.corners[prim as usize] {
                    for a in 0..3 {
                        lo[a] = lo[a].min(corner[a]);
                        hi[a] = hi[a].max(corner[a]);
                    }
                }
            }
            for a in 0..3 {
                self.w.nodes[node].b[a][lane] = lo[a];
                self.w.nodes[node].b[a + 3][lane] = hi[a];
            }
            let code = self.leaf(part, &mut sub);
            self.w.nodes[node].child[lane] = code;
        }
        *depth = (*depth).max(1 + sub);
        node as u32
    }
}

/// Size and expected cost of a [`Wide`] BVH, in the units of Embree's build statistics (its
/// `verbose=2` output), so that the two trees can be compared: each node's and leaf's box area
/// over the root box's. By Crofton's formula that ratio is the chance that a random line through
/// the root box meets the box, so `node_sah` is the number of nodes a ray visits and `pack_sah`
/// the number of packs it tests, if it never stopped at a hit.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Stats {
    pub nodes: usize,
    pub packs: usize,
    /// Leaves (lanes that hold packs).
    pub leaves: usize,
    /// Used lanes of all packs over `PACK` × `packs`.
    pub pack_fill: f64,
    /// Used lanes of all nodes over `WIDTH` × `nodes`.
    pub node_fill: f64,
    pub node_sah: f64,
    pub pack_sah: f64,
}

fn half_area(lo: [f32; 3], hi: [f32; 3]) -> f64 {
    let d = [0, 1, 2].map(|a| (hi[a] - lo[a]).max(0.0) as f64);
    d[0] * d[1] + d[1] * d[2] + d[2] * d[0]
}

impl Wide {
    /// See [`Stats`].
    pub fn stats(&self) -> Stats {
        let mut s = Stats {
            nodes: self.nodes.len(),
            packs: self.packs.len(),
            ..Stats::default()
        };
        if self.nodes.is_empty() {
            return s;
        }
        let lane_box = |n: &Node, l: usize| ([0, 1, 2].map(|a| n.b[a][l]), [0, 1, 2].map(|a| n.b[a + 3][l]));
        let node_box = |n: &Node| {
            let mut lo = [f32::INFINITY; 3];
            let mut hi = [f32::NEG_INFINITY; 3];
            for l in (0..WIDTH).filter(|&l| n.child[l] != EMPTY) {
                let (a, b) = lane_box(n, l);
                for k in 0..3 {
                    lo[k] = lo[k].min(a[k]);
                    hi[k] = hi[k].max(b[k]);
                }
            }
            (lo, hi)
        };
        let (lo, hi) = node_box(&self.nodes[0]);
        let root = half_area(lo, hi).max(f64::MIN_POSITIVE);
        let mut used_lanes = 0usize;
        let mut used_prims = 0usize;
        for n in &self.nodes {
            let (lo, hi) = node_box(n);
            s.node_sah += half_area(lo, hi) / root;
            for l in 0..WIDTH {
                let c = n.child[l];
                if c == EMPTY {
                    continue;
                }
                used_lanes += 1;
                if c & LEAF != 0 {
                    let packs = ((c & !LEAF) >> PACKS_SHIFT) as usize + 1;
                    let (a, b) = lane_box(n, l);
                    s.leaves += 1;
                    s.pack_sah += half_area(a, b) / root * packs as f64;
                    let first = (c & INDEX_MASK) as usize;
                    used_prims += self.packs[first..first + packs]
                        .iter()
                        .map(|p| p.prim.iter().filter(|&&id| id != EMPTY).count())
                        .sum::<usize>();
                }
            }
        }
        s.node_fill = used_lanes as f64 / (WIDTH * s.nodes) as f64;
        s.pack_fill = used_prims as f64 / (PACK * s.packs.max(1)) as f64;
        s
    }
}

impl Pack {
    #[inline(always)]
    pub fn prim(&self, lane: usize) -> u32 {
        self.prim[lane]
    }
}

#[cfg(test)]
#[path = "wide_tests.rs"]
mod tests;
