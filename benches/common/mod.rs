//! What the Rust benches share.

use std::time::Instant;

/// Median seconds of `reps` calls of `f` after one warm-up (which compiles a GPU's kernels).
pub fn median(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}
