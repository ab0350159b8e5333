//! Counter-based random numbers: every value is a pure function of its coordinates
//! (seed, scene, view, pixel, sample), never of thread scheduling (pbrt-v4's `StartPixelSample`
//! idea). Recorded in shard metadata as [`RNG_NAME`] so consumers can redraw the same samples.

/// The name written into shard metadata; change it whenever the values change.
pub const RNG_NAME: &str = "splitmix64-chain-v1";

/// splitmix64's finaliser (Steele, Lea, Flood 2014): a bijective 64-bit mixer.
#[inline(always)]
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A stream of random numbers for one (seed, scene, view, pixel) key; the n-th draw is
/// `mix64(key ^ n)`, so any sample can be recomputed alone.
#[derive(Clone, Copy, Debug)]
pub struct Stream {
    key: u64,
}

impl Stream {
    pub fn new(seed: u64, scene: u64, view: u64, pixel: u64) -> Stream {
        let mut h = mix64(seed);
        h = mix64(h ^ scene);
        h = mix64(h ^ view);
        h = mix64(h ^ pixel);
        Stream { key: h }
    }

    /// Uniform in [0, 1) with 24 bits, so the value is exact in f32.
    #[inline(always)]
    pub fn uniform(&self, n: u64) -> f32 {
        (mix64(self.key ^ n) >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }

    /// Uniform in [0, 1) with 53 bits.
    #[inline(always)]
    pub fn uniform_f64(&self, n: u64) -> f64 {
        (mix64(self.key ^ n) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal (Box-Muller on draws 2n and 2n + 1, the cosine branch), in f64 and
    /// rounded once to f32; exactly reproducible, like every draw here.
    #[inline(always)]
    pub fn normal(&self, n: u64) -> f32 {
        // 1 − u ∈ (0, 1]: the logarithm is finite.
        let u1 = 1.0 - self.uniform_f64(2 * n);
        let u2 = self.uniform_f64(2 * n + 1);
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }
}

/// FNV-1a of a name, used to turn a scene name into the `scene` coordinate.
pub fn name_hash(name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01B3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_is_in_range_and_roughly_flat() {
        let s = Stream::new(1, 2, 3, 4);
        let mut bins = [0u32; 10];
        for n in 0..100_000 {
            let u = s.uniform(n);
            assert!((0.0..1.0).contains(&u));
            bins[(u * 10.0) as usize] += 1;
        }
        assert!(bins.iter().all(|&b| (9_500..10_500).contains(&b)), "{bins:?}");
    }

    #[test]
    fn keys_are_independent_of_each_other() {
        assert_ne!(Stream::new(1, 2, 3, 4).uniform(0), Stream::new(1, 2, 4, 3).uniform(0));
        assert_eq!(Stream::new(9, 8, 7, 6).uniform(5), Stream::new(9, 8, 7, 6).uniform(5));
        assert_eq!(name_hash(""), 0xcbf2_9ce4_8422_2325);
    }

    #[test]
    fn normal_has_the_first_four_moments_of_a_standard_normal() {
        let s = Stream::new(3, 1, 4, 1);
        let n = 200_000;
        let x: Vec<f64> = (0..n).map(|i| s.normal(i) as f64).collect();
        let m = |k: i32| x.iter().map(|v| v.powi(k)).sum::<f64>() / n as f64;
        // Standard errors at 2e5 draws: mean 0.0022, variance 0.0032, E x³ 0.0087, E x⁴ 0.022.
        assert!(m(1).abs() < 0.01, "mean {}", m(1));
        assert!((m(2) - 1.0).abs() < 0.015, "variance {}", m(2));
        assert!(m(3).abs() < 0.04, "third moment {}", m(3));
        assert!((m(4) - 3.0).abs() < 0.1, "fourth moment {}", m(4));
        assert!(x.iter().all(|v| v.is_finite()));
    }
}
