//! Streaming a baked scene's rays for training: every ray exactly once per epoch, shuffled
//! across views and shards, never more than the buffer in memory, the same order for the same
//! (seed, epoch).

use std::collections::BTreeSet;

use crate::common::*;
use mesh2nerf::train::stream::RayStream;

#[test]
fn every_ray_once_per_epoch_shuffled_across_views_in_bounded_memory() {
    let dir = tempfile::tempdir().unwrap();
    let obj = dir.path().join("c.obj");
    std::fs::write(&obj, "v -1 -1 -1\nv 1 -1 -1\nv 1 1 -1\nv -1 1 -1\nv -1 -1 1\nv 1 -1 1\nv 1 1 1\nv -1 1 1\nf 1 4 3 2\nf 5 6 7 8\nf 1 2 6 5\nf 2 3 7 6\nf 3 4 8 7\nf 4 1 5 8\n").unwrap();
    // 3 views of 32x24 = 2304 rays in three shards of one view each.
    let m = write_manifest(dir.path(), "m", &[("c", &obj)], r#"{"shard_max_rays": 768}"#);
    bake_ok(&m, None, &[]);
    let stream = RayStream::open(&dir.path().join("out/c"), 100, 3, 7).unwrap();
    assert_eq!(stream.n_rays(), 2304);
    assert_eq!(stream.buffer_rays(), 300);
    let collect = |epoch| {
        let mut order = Vec::new();
        let mut sizes = Vec::new();
        stream
            .for_each_batch(epoch, 256, |b| {
                assert_eq!(b.hit_t.len(), b.len() * stream.max_hits);
                sizes.push(b.len());
                order.extend(b.pixel.iter().copied());
            })
            .unwrap();
        (order, sizes)
    };
    let (a, sizes) = collect(0);
    assert_eq!(a.len(), 2304);
    assert!(sizes[..sizes.len() - 1].iter().all(|&s| s == 256));
    let unique: BTreeSet<[u32; 3]> = a.iter().copied().collect();
    assert_eq!(unique.len(), 2304, "every ray exactly once");
    // Shuffled across views: the first batch mixes rays of more than one view.
    let views: BTreeSet<u32> = a[..256].iter().map(|p| p[0]).collect();
    assert!(views.len() > 1, "first batch from views {views:?}");
    // Deterministic for (seed, epoch); a new epoch is a new order.
    assert_eq!(collect(0).0, a);
    assert_ne!(collect(1).0, a);
    // A ray filter keeps exactly the rays it accepts (here: those pointing towards +x), in
    // full batches, in the same order as the unfiltered epoch.
    let mut hits = Vec::new();
    stream
        .for_each_batch(0, 256, |b| {
            for i in 0..b.len() {
                if b.dirs[i][0] > 0.0 {
                    hits.push(b.pixel[i]);
                }
            }
        })
        .unwrap();
    assert!(hits.len() > 256 && hits.len() < 2304, "{} kept", hits.len());
    let filtered = RayStream::open(&dir.path().join("out/c"), 100, 3, 7)
        .unwrap()
        .with_ray_filter(Box::new(|_, d, _| d[0] > 0.0));
    let mut kept = Vec::new();
    let mut sizes = Vec::new();
    filtered
        .for_each_batch(0, 256, |b| {
            sizes.push(b.len());
            kept.extend(b.pixel.iter().copied());
        })
        .unwrap();
    assert_eq!(kept, hits);
    assert!(sizes[..sizes.len() - 1].iter().all(|&s| s == 256));
    // A missing scene says which file.
    let e = RayStream::open(&dir.path().join("nope"), 100, 3, 7)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("nope") && e.contains("scene.json"), "{e}");
}
