//! Closest hits of a batch of rays on every thread of a pool: the interface for oracles and
//! benchmarks (`mesh2nerf raycast`), timed pass by pass as the native Embree harness is.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use super::{pinhole, Hit, RayCaster};
use crate::camera::{Intrinsics, PixelRays};
use crate::geom::Pose;

/// How the closest hits are found.
pub enum Tracer<'a> {
    /// A BVH traversal per ray (packets of eight where rays are coherent).
    Bvh(&'a RayCaster),
    /// The camera kernel over the pixel rays of the views `poses` at `k`, in view order: each
    /// triangle tests the pixels its projection covers (the rays must be those views' pixel
    /// rays, row by row, view after view).
    Camera {
        scene: &'a pinhole::Scene,
        k: Intrinsics,
        poses: &'a [Pose],
    },
}

/// Every ray's closest hit: distance (+inf for a miss), triangle (−1 for a miss) and the hit's
/// barycentric u, v (Embree's).
pub struct BatchHits {
    pub t: Vec<f32>,
    pub tri: Vec<i64>,
    pub bary: Vec<f32>,
}

/// Traces `rays` (origin and direction, six floats a ray) `repeat` times on `pool`; returns the
/// hits and the fastest pass in seconds. Each thread takes the next job (a view for the camera
/// kernel, 1,024 rays for the BVH) from a shared counter, as the native Embree harness does: the
/// threads then trace neighbouring rays, which meet the same part of the BVH in the shared cache.
/// rayon's halving split gave each thread its own half of the views, each with its own part of
/// the BVH: bunny-sub1's camera rays at 2 threads were 4-6% slower with it (BENCHMARKS.md).
pub fn trace(pool: &rayon::ThreadPool, tracer: &Tracer, rays: &[f32], repeat: usize) -> (BatchHits, f64) {
    assert!(repeat >= 1, "at least one pass");
    let n = rays.len() / 6;
    let mut out = BatchHits {
        t: vec![f32::INFINITY; n],
        tri: vec![-1i64; n],
        bary: vec![0f32; 2 * n],
    };
    // The timed passes write the outputs too, as the native Embree harness writes its distances.
    let write = |hits: &[Option<Hit>], t: &mut [f32], tri: &mut [i64], bary: &mut [f32]| {
        let outs = t.iter_mut().zip(tri.iter_mut()).zip(bary.as_chunks_mut::<2>().0);
        for (h, ((t, tri), bary)) in hits.iter().zip(outs) {
            if let Some(h) = h {
                (*t, *tri, *bary) = (h.t, h.tri as i64, [h.u, h.v]);
            }
        }
    };
    let chunk = match tracer {
        Tracer::Camera { k, .. } => k.n_pixels(),
        Tracer::Bvh(_) => 1024,
    };
    type Job<'j> = Mutex<(&'j mut [f32], &'j mut [i64], &'j mut [f32], &'j [f32])>;
    let jobs: Vec<Job> = out
        .t
        .chunks_mut(chunk)
        .zip(out.tri.chunks_mut(chunk))
        .zip(out.bary.chunks_mut(2 * chunk))
        .zip(rays.chunks(6 * chunk))
        .map(|(((t, tri), bary), rays)| Mutex::new((t, tri, bary, rays)))
        .collect();
    let mut best = f64::INFINITY;
    for _ in 0..repeat {
        let next = AtomicUsize::new(0);
        let start = Instant::now();
        pool.broadcast(|_| {
            let (mut hits, mut bins) = (Vec::new(), None);
            loop {
                let job = next.fetch_add(1, Ordering::Relaxed);
                let Some(slot) = jobs.get(job) else { break };
                let mut slot = slot.lock().unwrap_or_else(|e| e.into_inner());
                let (t, tri, bary, chunk) = &mut *slot;
                let rays = chunk.as_chunks::<6>().0;
                hits.clear();
                hits.resize(rays.len(), None);
                match tracer {
                    Tracer::Camera { scene, k, poses } => {
                        let (view, band) =
                            bins.get_or_insert_with(|| (pinhole::View::new(k, 16), pinhole::BandHits::default()));
                        view.bin(scene, k, &poses[job]);
                        band.closest_view(view, scene, &PixelRays::new(k, &poses[job]), &mut hits);
                    }
                    Tracer::Bvh(caster) => caster.closest_rays(rays, &mut hits),
                }
                write(&hits, t, tri, bary);
            }
        });
        best = best.min(start.elapsed().as_secs_f64());
    }
    drop(jobs);
    (out, best)
}
