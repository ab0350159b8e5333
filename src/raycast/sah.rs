//! A top-down SAH build of a binary BVH whose split costs count leaf packs rather than
//! triangles: a side of n triangles costs its box's area times ⌈n / 4⌉, as Embree's builders
//! count Triangle4 blocks (`BinInfoT::best` in Embree's `kernels/builders/heuristic_binning.h`
//! rounds each side's count up by its `blocks_shift`). PLOC (obvhs) merges clusters bottom-up
//! with no notion of the packs the collapse will cut its subtrees into, and [`super::wide`]
//! filled 69% of the pack lanes from it on the subdivided bunny; splits that favour multiples
//! of four fill 97%.
//!
//! Large nodes are split by binning their centroids (32 bins per axis, Wald, "On fast
//! Construction of SAH-based Bounding Volume Hierarchies", 2007); nodes of at most
//! [`SWEEP_MAX`] primitives by a sweep over the sorted centroids, which tries every split.

use obvhs::aabb::Aabb;
use obvhs::bvh2::node::Bvh2Node;
use obvhs::bvh2::{Bvh2, DEFAULT_MAX_STACK_DEPTH};

use crate::geom::Vec3A;

/// Triangles a leaf pack holds (the cost's block).
const BLOCK: usize = super::wide::PACK;
const BINS: usize = 32;
/// Nodes of at most this many primitives are split by a full sweep (see [`build`]).
pub const SWEEP_MAX: usize = 64;

/// Packs a side of `n` primitives fills.
fn blocks(n: usize) -> f32 {
    n.div_ceil(BLOCK) as f32
}

/// Nodes of at least this many primitives split their two subtrees between threads.
const PARALLEL_MIN: usize = 1 << 14;
/// Levels of parallel subtrees at most: below, [`Build::serial`] (no recursion) takes over, so
/// that a chain of lopsided splits (a few huge triangles split off one by one) cannot overflow
/// a thread's stack. A balanced tree needs about log2(n / `PARALLEL_MIN`) levels.
const PARALLEL_DEPTH: u32 = 32;

/// Builds a BVH2 over `aabbs`, primitive i standing for the caller's `indices[i]` (as
/// `PlocBuilder::build` takes them). Leaves hold at most four primitives. `sweep_max` is the
/// largest node split by a full sweep rather than by bins. The tree is the same for any number
/// of threads.
pub fn build(aabbs: &[Aabb], indices: Vec<u32>, sweep_max: usize) -> Bvh2 {
    build_with(aabbs, indices, sweep_max, PARALLEL_DEPTH)
}

/// [`build`] with parallel subtrees down to `parallel_depth` levels at most.
fn build_with(aabbs: &[Aabb], indices: Vec<u32>, sweep_max: usize, parallel_depth: u32) -> Bvh2 {
    assert_eq!(aabbs.len(), indices.len(), "one index per box");
    let n = aabbs.len();
    if n == 0 {
        return Bvh2::default();
    }
    // Twice the centroids: the sum of the corners, halved nowhere, orders the same.
    let cent: Vec<Vec3A> = aabbs.iter().map(|a| a.min + a.max).collect();
    let mut perm: Vec<u32> = (0..n as u32).collect();
    let b = Build {
        aabbs,
        cent: &cent,
        sweep_max,
        parallel_depth,
    };
    let (nodes, levels) = b.subtree(&mut perm, 0, 0);
    Bvh2 {
        nodes,
        primitive_indices: perm.iter().map(|&p| indices[p as usize]).collect(),
        // As obvhs's PLOC sets it, for its own traversals' stacks.
        max_depth: DEFAULT_MAX_STACK_DEPTH.max(levels + 1),
        ..Default::default()
    }
}

struct Build<'a> {
    aabbs: &'a [Aabb],
    /// Each primitive's box centre, doubled.
    cent: &'a [Vec3A],
    sweep_max: usize,
    /// See [`PARALLEL_DEPTH`].
    parallel_depth: u32,
}

impl Build<'_> {
    /// The box of the primitives `range` and the box of their centroids.
    fn bounds(&self, range: &[u32]) -> (Aabb, Aabb) {
        let mut bounds = Aabb::empty();
        let mut cbounds = Aabb::empty();
        for &p in range {
            bounds = bounds.union(&self.aabbs[p as usize]);
            cbounds.extend(self.cent[p as usize]);
        }
        (bounds, cbounds)
    }

    /// Where to split `range` (more than [`BLOCK`] primitives), reordering it so that the
    /// first side comes first: the first side's length.
    fn split(&self, range: &mut [u32], cbounds: &Aabb, scratch: &mut Scratch) -> usize {
        let count = range.len();
        let k = if count <= self.sweep_max {
            sweep(self.aabbs, self.cent, range, cbounds, scratch)
        } else {
            binned(self.aabbs, self.cent, range, cbounds)
        };
        // No split to be had by position (every centroid in one place, or no cost finite):
        // halve by count, the first half a multiple of the pack.
        k.unwrap_or_else(|| (count / 2).next_multiple_of(BLOCK).min(count - 1))
    }

    /// The subtree over `perm`, which holds the primitives at `offset..` of the final order,
    /// `depth` levels below the root: its root first, child indices relative to the returned
    /// list, and its levels below the root. A large node builds its two subtrees in parallel and
    /// places them after it, each subtree's root first.
    fn subtree(&self, perm: &mut [u32], offset: usize, depth: u32) -> (Vec<Bvh2Node>, usize) {
        if perm.len() < PARALLEL_MIN || depth >= self.parallel_depth {
            return self.serial(perm, offset);
        }
        let (bounds, cbounds) = self.bounds(perm);
        let k = self.split(perm, &cbounds, &mut Scratch::default());
        let (l, r) = perm.split_at_mut(k);
        let ((a, levels_a), (b, levels_b)) = rayon::join(
            || self.subtree(l, offset, depth + 1),
            || self.subtree(r, offset + k, depth + 1),
        );
        // Root, the two subtree roots, then the rest of each subtree in its own order.
        let mut nodes = Vec::with_capacity(1 + a.len() + b.len());
        nodes.push(Bvh2Node::new(bounds, 0, 1));
        let (na, nb) = (a.len() as u32, b.len() as u32);
        // Where node i ≥ 1 of each subtree lands (no inner node points at a subtree's root).
        let place_a = |i: u32| {
            debug_assert!(i > 0);
            i + 2
        };
        let place_b = |i: u32| {
            debug_assert!(i > 0);
            i + na + 1
        };
        nodes.push(relocated(a[0], place_a));
        nodes.push(relocated(b[0], place_b));
        nodes.extend(a[1..].iter().map(|&n| relocated(n, place_a)));
        nodes.extend(b[1..].iter().map(|&n| relocated(n, place_b)));
        debug_assert_eq!(nodes.len() as u32, 1 + na + nb);
        (nodes, 1 + levels_a.max(levels_b))
    }

    /// [`Self::subtree`] on one thread: children allocated in pairs, depth first.
    fn serial(&self, perm: &mut [u32], offset: usize) -> (Vec<Bvh2Node>, usize) {
        let mut nodes = vec![Bvh2Node::default()];
        let mut stack = vec![(0usize, 0usize, perm.len(), 0usize)];
        let mut scratch = Scratch::default();
        let mut levels = 0;
        while let Some((at, start, end, level)) = stack.pop() {
            levels = levels.max(level);
            let range = &mut perm[start..end];
            let (bounds, cbounds) = self.bounds(range);
            let count = end - start;
            if count <= BLOCK {
                nodes[at] = Bvh2Node::new(bounds, count as u32, (offset + start) as u32);
                continue;
            }
            let k = self.split(range, &cbounds, &mut scratch);
            let left = nodes.len();
            nodes.push(Bvh2Node::default());
            nodes.push(Bvh2Node::default());
            nodes[at] = Bvh2Node::new(bounds, 0, left as u32);
            // The right child is popped after the left's subtree, so the left's nodes come
            // first.
            stack.push((left + 1, start + k, end, level + 1));
            stack.push((left, start, start + k, level + 1));
        }
        (nodes, levels)
    }
}

/// `node` with its children's index moved by `place` (a leaf's primitive index stays).
fn relocated(mut node: Bvh2Node, place: impl Fn(u32) -> u32) -> Bvh2Node {
    if !node.is_leaf() {
        node.first_index = place(node.first_index);
    }
    node
}

/// The best split offered so far: its cost, then how far its first side is from half (on
/// equal costs the more even split wins, so that boxes alike, a fan of large triangles say, are
/// halved rather than peeled off a few at a time into a deep chain), and where it is.
#[derive(Default)]
struct Best {
    cost: Option<(f32, usize)>,
    /// The axis and the split position along it.
    at: (usize, usize),
}

impl Best {
    /// Offers a split at `at` of `nl` primitives under a box of half area `al` from `nr` under
    /// `ar`.
    fn offer(&mut self, al: f32, nl: usize, ar: f32, nr: usize, at: (usize, usize)) {
        let cost = (al * blocks(nl) + ar * blocks(nr), (2 * nl).abs_diff(nl + nr));
        if self
            .cost
            .is_none_or(|b| cost.0 < b.0 || (cost.0 == b.0 && cost.1 < b.1))
        {
            self.cost = Some(cost);
            self.at = at;
        }
    }

    /// Where the best split is, if one was offered at a finite cost.
    fn found(&self) -> Option<(usize, usize)> {
        self.cost.filter(|c| c.0.is_finite()).map(|_| self.at)
    }
}

/// A centroid coordinate as a key whose unsigned order is `f32::total_cmp`'s.
fn ordered(x: f32) -> u32 {
    let b = x.to_bits();
    if b >> 31 == 1 {
        !b
    } else {
        b | 1 << 31
    }
}

/// Reused buffers of [`sweep`].
#[derive(Default)]
struct Scratch {
    keys: Vec<u64>,
    /// The range sorted along each axis.
    order: [Vec<u32>; 3],
    /// Half area of the right side starting at each position.
    right: Vec<f32>,
}

/// The SAH-best split of `range` over every position along every axis on which the centroids
/// differ: sorts `range` along the winning axis (by centroid, then index) and returns the
/// left side's length, or `None` if the centroids are all in one place or no split has a finite
/// cost.
fn sweep(aabbs: &[Aabb], cent: &[Vec3A], range: &mut [u32], cbounds: &Aabb, s: &mut Scratch) -> Option<usize> {
    let n = range.len();
    let extent = cbounds.max - cbounds.min;
    let mut best = Best::default();
    for axis in 0..3 {
        if !(extent[axis] > 0.0) {
            continue;
        }
        // One sort of packed keys rather than of indices compared through the centroids.
        s.keys.clear();
        s.keys.extend(
            range
                .iter()
                .map(|&p| (ordered(cent[p as usize][axis]) as u64) << 32 | p as u64),
        );
        s.keys.sort_unstable();
        let order = &mut s.order[axis];
        order.clear();
        order.extend(s.keys.iter().map(|&k| k as u32));
        s.right.clear();
        s.right.resize(n, 0.0);
        let mut right = Aabb::empty();
        for i in (1..n).rev() {
            right = right.union(&aabbs[order[i] as usize]);
            s.right[i] = right.half_area();
        }
        let mut left = Aabb::empty();
        for i in 1..n {
            left = left.union(&aabbs[order[i - 1] as usize]);
            best.offer(left.half_area(), i, s.right[i], n - i, (axis, i));
        }
    }
    let (axis, k) = best.found()?;
    range.copy_from_slice(&s.order[axis]);
    Some(k)
}

/// The SAH-best split of `range` between [`BINS`] bins of its centroids along each axis:
/// partitions `range` and returns the left side's length, or `None` if every centroid falls in
/// one bin or no split has a finite cost.
fn binned(aabbs: &[Aabb], cent: &[Vec3A], range: &mut [u32], cbounds: &Aabb) -> Option<usize> {
    let extent = cbounds.max - cbounds.min;
    let scale: [f32; 3] = std::array::from_fn(|a| BINS as f32 / extent[a]);
    let live: [bool; 3] = std::array::from_fn(|a| extent[a] > 0.0);
    let bin_of = |p: u32, axis: usize| -> usize {
        (((cent[p as usize][axis] - cbounds.min[axis]) * scale[axis]) as usize).min(BINS - 1)
    };
    // All three axes in one pass over the boxes.
    let mut count = [[0usize; BINS]; 3];
    let mut boxes = [[Aabb::empty(); BINS]; 3];
    for &p in range.iter() {
        let a = &aabbs[p as usize];
        for axis in (0..3).filter(|&axis| live[axis]) {
            let b = bin_of(p, axis);
            count[axis][b] += 1;
            boxes[axis][b] = boxes[axis][b].union(a);
        }
    }
    let mut best = Best::default();
    for axis in (0..3).filter(|&axis| live[axis]) {
        let (count, boxes) = (&count[axis], &boxes[axis]);
        let mut right_area = [0f32; BINS];
        let mut right_count = [0usize; BINS];
        let (mut rb, mut rc) = (Aabb::empty(), 0);
        for b in (1..BINS).rev() {
            rb = rb.union(&boxes[b]);
            rc += count[b];
            right_area[b] = rb.half_area();
            right_count[b] = rc;
        }
        let (mut lb, mut lc) = (Aabb::empty(), 0);
        for b in 1..BINS {
            lb = lb.union(&boxes[b - 1]);
            lc += count[b - 1];
            if lc == 0 || right_count[b] == 0 {
                continue;
            }
            best.offer(lb.half_area(), lc, right_area[b], right_count[b], (axis, b));
        }
    }
    let (axis, split) = best.found()?;
    // Partition: bins below `split` to the front.
    let mut i = 0;
    let mut j = range.len();
    while i < j {
        if bin_of(range[i], axis) < split {
            i += 1;
        } else {
            j -= 1;
            range.swap(i, j);
        }
    }
    Some(i)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every primitive in exactly one leaf, leaves of at most four, every box exactly the union
    /// of its children's (or its primitives'), children stored in pairs after their parent,
    /// and every node reached. Returns the tree's depth.
    fn check(bvh: &Bvh2, aabbs: &[Aabb], indices: &[u32]) -> u32 {
        let position: std::collections::HashMap<u32, usize> =
            indices.iter().enumerate().map(|(p, &id)| (id, p)).collect();
        let mut seen = vec![0u32; aabbs.len()];
        let mut reached = 0;
        let mut deepest = 0;
        let mut stack = vec![(0usize, 0u32)];
        let same = |a: &Aabb, b: &Aabb| a.min == b.min && a.max == b.max;
        while let Some((n, depth)) = stack.pop() {
            reached += 1;
            deepest = deepest.max(depth);
            let node = &bvh.nodes[n];
            let mut union = Aabb::empty();
            if node.is_leaf() {
                assert!(node.prim_count as usize <= BLOCK);
                for i in node.first_index..node.first_index + node.prim_count {
                    let p = position[&bvh.primitive_indices[i as usize]];
                    seen[p] += 1;
                    union = union.union(&aabbs[p]);
                }
            } else {
                let c = node.first_index as usize;
                assert!(c > n);
                for k in [c, c + 1] {
                    union = union.union(bvh.nodes[k].aabb());
                    stack.push((k, depth + 1));
                }
            }
            assert!(same(node.aabb(), &union), "node {n}: its box is not its contents'");
        }
        assert!(seen.iter().all(|&s| s == 1), "each primitive once");
        assert_eq!(reached, bvh.nodes.len(), "every node reached");
        assert_eq!(bvh.max_depth, DEFAULT_MAX_STACK_DEPTH.max(deepest as usize + 1));
        deepest
    }

    /// The sweep thresholds the presets use, and none (bins only).
    const SWEEPS: [usize; 3] = [0, SWEEP_MAX, usize::MAX];

    /// `n` boxes of seed `seed`: centres uniform in [0, 10)³, half-sizes uniform in [0, half)³.
    fn random_boxes(seed: u64, n: usize, half: f32) -> Vec<Aabb> {
        let mut next = super::super::tests::draws(seed);
        let mut unit = || (next() >> 40) as f32 / (1u64 << 24) as f32;
        (0..n)
            .map(|_| {
                let c = Vec3A::new(unit(), unit(), unit()) * 10.0;
                let h = Vec3A::new(unit(), unit(), unit()) * half;
                Aabb::new(c - h, c + h)
            })
            .collect()
    }

    #[test]
    fn every_primitive_lands_in_one_small_leaf() {
        for n in [1usize, 2, 4, 5, 9, 63, 64, 65, 1000, 5000] {
            let aabbs = random_boxes(5 + n as u64, n, 0.3);
            let indices: Vec<u32> = (0..n as u32).map(|i| i * 3 + 7).collect();
            for sweep_max in SWEEPS {
                check(&build(&aabbs, indices.clone(), sweep_max), &aabbs, &indices);
            }
        }
    }

    #[test]
    fn a_large_build_is_the_same_on_one_thread_and_on_two() {
        // Large enough for parallel subtrees three levels deep, each placed after its root.
        let n = 5 * PARALLEL_MIN;
        let aabbs = random_boxes(9, n, 0.05);
        let indices: Vec<u32> = (0..n as u32).rev().collect();
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| build(&aabbs, indices.clone(), SWEEP_MAX))
        };
        let (one, two) = (on(1), on(2));
        check(&two, &aabbs, &indices);
        let key = |b: &Bvh2| -> Vec<_> {
            b.nodes
                .iter()
                .map(|n| {
                    (
                        n.aabb().min.to_array(),
                        n.aabb().max.to_array(),
                        n.prim_count,
                        n.first_index,
                    )
                })
                .collect()
        };
        assert_eq!(key(&one), key(&two));
        assert_eq!(one.primitive_indices, two.primitive_indices);
        // Splits that count packs fill them: nearly every leaf holds four.
        let leaves: Vec<u32> = two.nodes.iter().filter(|n| n.is_leaf()).map(|n| n.prim_count).collect();
        let full = leaves.iter().filter(|&&c| c == 4).count();
        assert!(
            full as f64 > 0.8 * leaves.len() as f64,
            "{full} of {} leaves full",
            leaves.len()
        );
    }

    /// The tree node by node, depth first, without the node indices (which depend on where the
    /// parallel build placed each subtree).
    fn canonical(bvh: &Bvh2) -> Vec<([f32; 3], [f32; 3], Vec<u32>)> {
        let mut out = Vec::new();
        let mut stack = vec![0usize];
        while let Some(n) = stack.pop() {
            let node = &bvh.nodes[n];
            let prims = if node.is_leaf() {
                bvh.primitive_indices[node.first_index as usize..(node.first_index + node.prim_count) as usize].to_vec()
            } else {
                stack.extend([node.first_index as usize + 1, node.first_index as usize]);
                Vec::new()
            };
            out.push((node.aabb().min.to_array(), node.aabb().max.to_array(), prims));
        }
        out
    }

    #[test]
    fn the_tree_is_the_same_however_deep_the_parallel_levels_go() {
        // Below `PARALLEL_DEPTH` levels the build goes on serially (a guard against a chain of
        // lopsided splits); the tree must not change with where that happens. Outliers ever
        // farther along x make the top splits lopsided: each peels a few off.
        let mut next = super::super::tests::draws(3);
        let mut unit = || (next() >> 40) as f32 / (1u64 << 24) as f32;
        let mut aabbs: Vec<Aabb> = (0..3 * PARALLEL_MIN)
            .map(|_| {
                let c = Vec3A::new(unit(), unit(), unit());
                Aabb::new(c - 0.001, c + 0.001)
            })
            .collect();
        for i in 0..48 {
            let c = Vec3A::new(4f32.powi(i + 1), 0.5, 0.5);
            aabbs.push(Aabb::new(c - 0.001, c + 0.001));
        }
        let indices: Vec<u32> = (0..aabbs.len() as u32).collect();
        let full = build(&aabbs, indices.clone(), SWEEP_MAX);
        // The chain formed: a balanced tree over these boxes would be about 14 levels deep.
        // (It stays short of `PARALLEL_DEPTH` itself, whose value f32's range keeps such a chain
        // from reaching; the caps below take the same path.)
        let depth = check(&full, &aabbs, &indices);
        assert!(depth >= 24, "depth {depth}: the chain did not form");
        let want = canonical(&full);
        for depth in [0, 1, 3] {
            let capped = build_with(&aabbs, indices.clone(), SWEEP_MAX, depth);
            check(&capped, &aabbs, &indices);
            assert!(canonical(&capped) == want, "parallel depth {depth}");
        }
    }

    #[test]
    fn coincident_centroids_still_split_evenly() {
        // Boxes around one point (no axis separates their centroids), and one box many times
        // over: either way the splits halve, and the tree stays shallow.
        let nested: Vec<Aabb> = (0..2000)
            .map(|i| Aabb::new(Vec3A::splat(-1.0 - i as f32), Vec3A::splat(1.0 + i as f32)))
            .collect();
        let same = vec![Aabb::new(Vec3A::ZERO, Vec3A::ONE); 2000];
        let indices: Vec<u32> = (0..2000).collect();
        for aabbs in [nested, same] {
            for sweep_max in SWEEPS {
                let depth = check(&build(&aabbs, indices.clone(), sweep_max), &aabbs, &indices);
                assert!(depth <= 10, "depth {depth} with sweeps up to {sweep_max}");
            }
        }
    }
}
