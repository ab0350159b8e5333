//! The one definition of the Mesh2NeRF supervision field (REFERENCE §1, §3): the sample schedule
//! along a ray and the ground-truth alpha of each sample. The baker and every trainer call these
//! functions, so baked `sample_alpha` and freshly drawn samples always agree.
//!
//! A sample at distance t is opaque (α = 1) when |t − t_hit| < h, with h half the shell
//! `thickness` (the whole shell is `thickness` wide: with the paper's 0.005 and its 800 uniform
//! inference samples over the cube, every ray gets a sample inside it).

use serde::{Deserialize, Serialize};

use crate::rng::Stream;

/// Which surfaces along a ray are opaque shells.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlphaMode {
    /// Only the first hit (the practical reading of the paper: later surfaces are occluded).
    #[default]
    FirstHit,
    /// Every recorded hit along the ray.
    AllHits,
}

/// The per-ray sample schedule.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Schedule {
    /// Stratified samples between the ray's entry to and exit from the bounding cube.
    pub n_strat: u32,
    /// Samples uniform in the shell around the first hit (hit rays) or along the ray (misses).
    pub n_shell: u32,
    /// Full shell width 2h.
    pub thickness: f32,
    pub alpha: AlphaMode,
}

impl Schedule {
    pub fn n_samples(&self) -> usize {
        (self.n_strat + self.n_shell) as usize
    }

    pub fn half_thickness(&self) -> f32 {
        0.5 * self.thickness
    }
}

/// Draws the samples of one ray into `out` (cleared first), ascending.
///
/// Both groups are stratified, so each is ascending by construction and every sample is uniform
/// within its own sub-interval (the union covers its interval uniformly, with less variance
/// than independent draws and no sort):
/// - stratified sample i: `t_near + (i + u_i) · (span / n_strat)`, span = t_far − t_near;
/// - shell sample j of a hit ray: `(t_hit − h) + (j + u_j) · (2h / n_shell)`;
/// - shell sample j of a miss: `t_near + (j + u_j) · (span / n_shell)`.
///
/// `u_i` is draw i of the ray's stream and `u_j` draw n_strat + j. A ray that misses the cube
/// (`t_near >= t_far`) gets all samples at t_near.
pub fn draw_samples(s: &Schedule, stream: &Stream, t_near: f32, t_far: f32, t_hit: Option<f32>, out: &mut Vec<f32>) {
    out.clear();
    let span = (t_far - t_near).max(0.0);
    let step = span / s.n_strat.max(1) as f32;
    let (start, shell_step) = shell_strata(s, t_near, t_far, t_hit);
    let strat = |i: u32| t_near + (i as f32 + stream.uniform(i as u64)) * step;
    let shell = |j: u32| shell_sample(s, stream, start, shell_step, j);
    // Merge the two ascending sequences as they are generated: no buffer, no sort.
    let (mut i, mut j) = (0, 0);
    let (mut a, mut b) = (strat(0), shell(0));
    while i < s.n_strat && j < s.n_shell {
        if a <= b {
            out.push(a);
            i += 1;
            a = strat(i);
        } else {
            out.push(b);
            j += 1;
            b = shell(j);
        }
    }
    while i < s.n_strat {
        out.push(a);
        i += 1;
        a = strat(i);
    }
    while j < s.n_shell {
        out.push(b);
        j += 1;
        b = shell(j);
    }
}

/// Where the shell group's strata start and how long each is: the shell around the first hit,
/// or the whole ray for a miss.
fn shell_strata(s: &Schedule, t_near: f32, t_far: f32, t_hit: Option<f32>) -> (f32, f32) {
    match t_hit {
        Some(t) => (t - s.half_thickness(), s.thickness / s.n_shell.max(1) as f32),
        None => (t_near, (t_far - t_near).max(0.0) / s.n_shell.max(1) as f32),
    }
}

/// Appends the shell group of [`draw_samples`] alone (the same values, ascending) to `out`, for
/// trainers that place the stratified group elsewhere.
pub fn draw_shell(s: &Schedule, stream: &Stream, t_near: f32, t_far: f32, t_hit: Option<f32>, out: &mut Vec<f32>) {
    let (start, step) = shell_strata(s, t_near, t_far, t_hit);
    out.extend((0..s.n_shell).map(|j| shell_sample(s, stream, start, step, j)));
}

/// Shell sample j (draw n_strat + j) of strata starting at `start`, `step` long each.
#[inline(always)]
fn shell_sample(s: &Schedule, stream: &Stream, start: f32, step: f32, j: u32) -> f32 {
    start + (j as f32 + stream.uniform((s.n_strat + j) as u64)) * step
}

/// The opaque samples of a ray whose only surface is its first hit form one contiguous run in
/// ascending order (alpha is 1 exactly on an interval of t). Returns (first index, count) of
/// that run, equal to evaluating [`alpha`] on every sample of [`draw_samples`], but it draws
/// random numbers only for the few strata that straddle the shell's ends: a stratum's sample is
/// bounded by its stratum's ends computed with the same (monotone) rounding, so a stratum that
/// lies wholly inside or outside the shell decides its sample without drawing it.
pub fn first_hit_alpha_run(s: &Schedule, stream: &Stream, t_near: f32, t_far: f32, t_hit: f32) -> (usize, usize) {
    let h = s.half_thickness();
    let inside = |t: f32| (t - t_hit).abs() < h;
    // Counts of (below the shell, inside it) samples for one stratified group. The strata's
    // ends are monotone in i and the shell is an interval, so "wholly below" holds for a prefix
    // of the strata, "wholly above" for a suffix and "wholly inside" for a middle run: binary
    // searches find them, and only the few strata that straddle a shell end are drawn.
    let count = |n: u32, first_draw: u32, origin: f32, step: f32| -> (usize, usize) {
        let lo = |i: u32| origin + i as f32 * step;
        let hi = |i: u32| origin + (i + 1) as f32 * step;
        let wholly_below = |i: u32| hi(i) < t_hit && !inside(hi(i));
        let wholly_above = |i: u32| lo(i) > t_hit && !inside(lo(i));
        let wholly_inside = |i: u32| inside(lo(i)) && inside(hi(i));
        // Where the shell's ends fall among the strata, as a first guess for each search (the
        // searches check it, so a guess off by rounding, or NaN for empty strata, costs only time).
        let guess = |t: f32| ((t - origin) / step).max(0.0) as u32;
        let (g_lo, g_hi) = (guess(t_hit - h), guess(t_hit + h));
        let i0 = first_false_near(0, n, g_lo, wholly_below);
        let i1 = first_false_near(i0, n, g_hi + 1, |i| !wholly_above(i));
        // Within [i0, i1): leading straddlers, a wholly-inside run, trailing straddlers.
        let j0 = first_false_near(i0, i1, g_lo + 1, |i| !wholly_inside(i));
        let j1 = first_false_near(j0, i1, g_hi, wholly_inside);
        let (mut below, mut opaque) = (i0 as usize, (j1 - j0) as usize);
        for i in (i0..j0).chain(j1..i1) {
            let t = origin + (i as f32 + stream.uniform((first_draw + i) as u64)) * step;
            if inside(t) {
                opaque += 1;
            } else if t < t_hit {
                below += 1;
            }
        }
        (below, opaque)
    };
    let span = (t_far - t_near).max(0.0);
    let (b1, o1) = count(s.n_strat, 0, t_near, span / s.n_strat.max(1) as f32);
    let (b2, o2) = count(s.n_shell, s.n_strat, t_hit - h, s.thickness / s.n_shell.max(1) as f32);
    (b1 + b2, o1 + o2)
}

/// [`first_false`], starting from a guess: the answer is found with two tests of `pred` when the
/// guess is right, three when it is one off, and by binary search otherwise.
#[inline(always)]
fn first_false_near(a: u32, b: u32, guess: u32, pred: impl Fn(u32) -> bool) -> u32 {
    let mut g = guess.clamp(a, b);
    if g > a && !pred(g - 1) {
        // The answer is below the guess.
        g -= 1;
        if g > a && !pred(g - 1) {
            return first_false(a, g - 1, pred);
        }
        return g;
    }
    if g < b && pred(g) {
        // The answer is above the guess.
        g += 1;
        if g < b && pred(g) {
            return first_false(g + 1, b, pred);
        }
        return g;
    }
    g
}

/// The first index of [a, b) where `pred` fails, for a `pred` that holds on a prefix of it
/// (binary search).
#[inline(always)]
fn first_false(mut a: u32, mut b: u32, pred: impl Fn(u32) -> bool) -> u32 {
    while a < b {
        let m = a + (b - a) / 2;
        if pred(m) {
            a = m + 1;
        } else {
            b = m;
        }
    }
    a
}

/// Packs a run of ones `[first, first + count)` among `n` bits, as [`pack_bits`] would.
pub fn pack_run(first: usize, count: usize, out: &mut Vec<u8>, n: usize) {
    let start = out.len();
    out.resize(start + n.div_ceil(8), 0);
    // A byte at a time: bits [lo, hi) of byte b are the run's part of it.
    let end = (first + count).min(n);
    if end <= first {
        return;
    }
    for b in first / 8..end.div_ceil(8) {
        let lo = first.max(8 * b) - 8 * b;
        let hi = end.min(8 * b + 8) - 8 * b;
        out[start + b] |= ((1u16 << hi) - (1u16 << lo)) as u8;
    }
}

/// The most samples a schedule may have (manifests are checked against it).
pub const MAX_SAMPLES: usize = 4096;

/// Ground-truth alpha of a sample at distance t, given the ray's ascending hit distances
/// (`inf`-padded). Empty or all-`inf` hits: a miss, α = 0.
#[inline]
pub fn alpha(t: f32, hits: &[f32], h: f32, mode: AlphaMode) -> bool {
    match mode {
        AlphaMode::FirstHit => hits.first().is_some_and(|&th| (t - th).abs() < h),
        AlphaMode::AllHits => hits.iter().any(|&th| (t - th).abs() < h),
    }
}

/// Packs booleans little-endian within each byte (bit i of byte i/8), as
/// `numpy.unpackbits(.., bitorder="little")` reads them.
pub fn pack_bits(bits: impl Iterator<Item = bool>, out: &mut Vec<u8>, n: usize) {
    let start = out.len();
    out.resize(start + n.div_ceil(8), 0);
    for (i, b) in bits.enumerate() {
        if b {
            out[start + i / 8] |= 1 << (i % 8);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schedule() -> Schedule {
        Schedule {
            n_strat: 32,
            n_shell: 32,
            thickness: 0.01,
            alpha: AlphaMode::FirstHit,
        }
    }

    #[test]
    fn strata_shell_and_order() {
        let s = schedule();
        let st = Stream::new(1, 2, 3, 4);
        let mut t = Vec::new();
        draw_samples(&s, &st, 1.0, 3.0, Some(2.0), &mut t);
        assert_eq!(t.len(), 64);
        assert!(t.windows(2).all(|w| w[0] <= w[1]));
        let in_shell = t.iter().filter(|&&x| (x - 2.0).abs() < 0.005).count();
        // All 32 shell samples plus whatever strata fall in the shell (at most one or two).
        assert!((32..=34).contains(&in_shell), "{in_shell}");
        // Each stratum holds exactly one stratified sample.
        let mut strat = Vec::new();
        draw_samples(&Schedule { n_shell: 0, ..s }, &st, 1.0, 3.0, Some(2.0), &mut strat);
        for (i, x) in strat.iter().enumerate() {
            let lo = 1.0 + 2.0 * i as f32 / 32.0;
            assert!(*x >= lo && *x < lo + 2.0 / 32.0 + 1e-6);
        }
    }

    #[test]
    fn samples_follow_the_documented_formulas_in_ascending_order() {
        let s = schedule();
        let mut t = Vec::new();
        for pixel in 0..500 {
            let st = Stream::new(3, 1, 4, pixel);
            let hit = (pixel % 3 != 0).then_some(1.0 + (pixel as f32) * 0.003);
            draw_samples(&s, &st, 0.4, 3.1, hit, &mut t);
            let step = (3.1f32 - 0.4f32) / 32.0;
            let mut want: Vec<f32> = (0..32).map(|i| 0.4 + (i as f32 + st.uniform(i)) * step).collect();
            want.extend((0..32u64).map(|j| {
                let u = st.uniform(32 + j);
                match hit {
                    Some(th) => (th - 0.005) + (j as f32 + u) * (0.01 / 32.0),
                    None => 0.4 + (j as f32 + u) * step,
                }
            }));
            want.sort_by(f32::total_cmp);
            assert_eq!(t, want);
        }
    }

    #[test]
    fn the_alpha_run_equals_alpha_of_every_drawn_sample() {
        // Random rays and hits, shells at the cube's edges, thick and thin shells, few and
        // many samples: the shortcut must agree bit for bit with the definition.
        let mut t = Vec::new();
        for (n_strat, n_shell, thickness) in [
            (32, 32, 0.005),
            (8, 3, 0.3),
            (64, 0, 0.01),
            (0, 16, 0.02),
            (128, 64, 1e-4),
        ] {
            let s = Schedule {
                n_strat,
                n_shell,
                thickness,
                alpha: AlphaMode::FirstHit,
            };
            for pixel in 0..3000u64 {
                let st = Stream::new(11, 5, 2, pixel);
                let t_near = st.uniform(900) * 2.0;
                let t_far = t_near + st.uniform(901) * 3.0;
                let th = match pixel % 4 {
                    0 => t_near,
                    1 => t_far,
                    _ => t_near + st.uniform(902) * (t_far - t_near),
                };
                draw_samples(&s, &st, t_near, t_far, Some(th), &mut t);
                let (mut want, mut got) = (Vec::new(), Vec::new());
                pack_bits(
                    t.iter()
                        .map(|&x| alpha(x, &[th], s.half_thickness(), AlphaMode::FirstHit)),
                    &mut want,
                    t.len(),
                );
                let (first, count) = first_hit_alpha_run(&s, &st, t_near, t_far, th);
                pack_run(first, count, &mut got, t.len());
                assert_eq!(got, want, "schedule {s:?} pixel {pixel}");
            }
        }
    }

    #[test]
    fn the_shell_group_alone_is_the_schedules_own() {
        // draw_samples = its stratified group merged with draw_shell's, for a hit and a miss.
        let s = schedule();
        let stream = Stream::new(5, 6, 7, 8);
        for hit in [Some(2.3), None] {
            let mut all = Vec::new();
            draw_samples(&s, &stream, 1.0, 3.0, hit, &mut all);
            let step = 2.0 / s.n_strat as f32;
            let mut parts: Vec<f32> = (0..s.n_strat)
                .map(|i| 1.0 + (i as f32 + stream.uniform(i as u64)) * step)
                .collect();
            draw_shell(&s, &stream, 1.0, 3.0, hit, &mut parts);
            assert_eq!(parts.len(), all.len());
            parts.sort_by(f32::total_cmp);
            assert_eq!(parts, all, "{hit:?}");
        }
    }

    #[test]
    fn misses_sample_along_the_ray_and_are_transparent() {
        let s = schedule();
        let mut t = Vec::new();
        draw_samples(&s, &Stream::new(5, 0, 0, 0), 0.5, 2.5, None, &mut t);
        assert!(t.iter().all(|&x| (0.5..=2.5).contains(&x)));
        assert!(t
            .iter()
            .all(|&x| !alpha(x, &[f32::INFINITY], 0.005, AlphaMode::FirstHit)));
    }

    #[test]
    fn alpha_is_the_open_shell() {
        let h = 0.0025;
        assert!(alpha(1.0, &[1.0], h, AlphaMode::FirstHit));
        assert!(alpha(1.0024, &[1.0], h, AlphaMode::FirstHit));
        assert!(!alpha(1.0026, &[1.0], h, AlphaMode::FirstHit));
        assert!(!alpha(2.0, &[1.0, 2.0], h, AlphaMode::FirstHit));
        assert!(alpha(2.0, &[1.0, 2.0], h, AlphaMode::AllHits));
    }

    #[test]
    fn the_search_from_a_guess_finds_the_boundary_from_any_guess() {
        for a in 0..4u32 {
            for b in a..12 {
                for answer in a..=b {
                    for guess in 0..b + 4 {
                        let got = first_false_near(a, b, guess, |i| i < answer);
                        assert_eq!(got, answer, "[{a}, {b}), guess {guess}");
                    }
                }
            }
        }
    }

    #[test]
    fn a_packed_run_is_its_bits_packed() {
        for n in [0, 1, 7, 8, 9, 17, 64] {
            for first in 0..n + 3 {
                for count in 0..n + 3 {
                    let (mut run, mut bits) = (vec![0xAA], vec![0xAA]);
                    pack_run(first, count, &mut run, n);
                    pack_bits((0..n).map(|i| i >= first && i < first + count), &mut bits, n);
                    assert_eq!(run, bits, "n {n}, first {first}, count {count}");
                }
            }
        }
    }

    #[test]
    fn bits_pack_little_endian() {
        let mut out = Vec::new();
        pack_bits(
            [true, false, false, true, false, false, false, false, true].into_iter(),
            &mut out,
            9,
        );
        assert_eq!(out, vec![0b0000_1001, 0b0000_0001]);
    }
}
