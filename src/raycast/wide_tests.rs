//! Tests of `wide.rs`.

use obvhs::aabb::Aabb;
use obvhs::bvh2::node::Bvh2Node;

use super::super::{traced_origin_dir, ClosestHit, LazyShear, LEAD};
use super::*;
use crate::geom::Vec3;

#[test]
fn the_avx2_node_test_is_the_portable_one_to_the_bit() {
    if !super::super::has_avx2() {
        return;
    }
    let mut next = super::super::tests::draws(11);
    // Mostly ordinary values, often the ones SIMD and scalar code can part ways on.
    let value = |r: u64, scale: f32| {
        let u = (r >> 40) as f32 / (1u64 << 24) as f32;
        match r % 12 {
            0 => f32::INFINITY,
            1 => f32::NEG_INFINITY,
            2 => 0.0,
            3 => -0.0,
            4 => f32::NAN,
            5 => 1e-31 * (u - 0.5),
            _ => scale * (u - 0.5),
        }
    };
    let (mut n_entered, mut n_missed) = (0, 0);
    for _ in 0..20_000 {
        let mut node = empty_node();
        for lane in 0..WIDTH {
            if next() % 8 == 0 {
                continue; // an unused lane: lo = +∞, hi = −∞
            }
            for a in 0..3 {
                let (lo, hi) = (value(next(), 4.0), value(next(), 4.0));
                (node.b[a][lane], node.b[a + 3][lane]) = (lo.min(hi), lo.max(hi));
            }
        }
        let o = Vec3A::new(value(next(), 6.0), value(next(), 6.0), value(next(), 6.0));
        let d = Vec3A::new(value(next(), 2.0), value(next(), 2.0), value(next(), 2.0)) + Vec3A::ZERO;
        let r = SlabRay::new(o, d);
        let (t_min, t_max) = (value(next(), 1.0).abs(), value(next(), 20.0).abs());
        let (mut da, mut db) = ([0f32; WIDTH], [0f32; WIDTH]);
        let ma = enter(&node, &r, t_min, t_max, &mut da);
        // SAFETY: checked above that the CPU has AVX2.
        let mb = unsafe { enter_avx2(&node, &r, t_min, t_max, &mut db) };
        // Bits, except that any NaN equals any other (Rust leaves a NaN's bits unspecified).
        let bits = |v: &[f32; WIDTH]| v.map(|x| if x.is_nan() { u32::MAX } else { x.to_bits() });
        assert_eq!(
            (ma, bits(&da)),
            (mb, bits(&db)),
            "node {:?}, ray {o} {d}, t in ({t_min}, {t_max})",
            node.b
        );
        n_entered += ma.count_ones();
        n_missed += WIDTH as u32 - ma.count_ones();
    }
    // The draw reaches both outcomes often.
    assert!(
        n_entered > 10_000 && n_missed > 10_000,
        "{n_entered} entered, {n_missed} missed"
    );
}

#[test]
fn a_leaf_too_big_for_one_code_becomes_a_node_of_leaves() {
    // Neither BVH2 build makes leaves this big, so `RayCaster::build` never reaches this
    // path: a BVH2 whose root is a single leaf of 100 triangles, more than one leaf code
    // holds (8 packs of 4). Every triangle must still be found, each by the ray aimed at it.
    let n = 100u32;
    let corners: Vec<[Vec3A; 3]> = (0..n)
        .map(|i| {
            let x = i as f32 * 0.1;
            [
                Vec3A::new(x, 0.0, 0.0),
                Vec3A::new(x + 0.05, 0.0, 0.0),
                Vec3A::new(x, 0.05, 0.0),
            ]
        })
        .collect();
    let mut aabb = Aabb::empty();
    for p in corners.iter().flatten() {
        aabb.extend(*p);
    }
    let bvh = Bvh2 {
        nodes: vec![Bvh2Node::new(aabb, n, 0)],
        primitive_indices: (0..n).collect(),
        ..Default::default()
    };
    let w = Wide::collapse(&bvh, &corners, &(0..n).collect::<Vec<_>>());
    assert_eq!(w.nodes.len(), 2, "the root and one node of leaves");
    // Seven lanes of 13 triangles (4 packs each) and one of 9 (3 packs).
    assert_eq!(w.packs.len(), 7 * 4 + 3);
    for i in 0..n {
        let target = Vec3::new(i as f32 * 0.1 + 0.01, 0.01, 0.0);
        let (o, d) = traced_origin_dir(target + Vec3::Z, -Vec3::Z);
        let mut q = ClosestHit {
            shear: LazyShear::new(o, d),
            t_min: LEAD,
            best: None,
        };
        w.traverse::<_, false>(&SlabRay::new(o, d), LEAD, f32::INFINITY, &mut q);
        let (t, prim, _, _) = q.best.unwrap_or_else(|| panic!("triangle {i} missed"));
        assert_eq!(prim, i);
        assert!((t - LEAD - 1.0).abs() < 1e-6, "t {t}");
    }
}
