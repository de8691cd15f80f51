//! Counter-based randomness: SplitMix64 mixing, so every draw is a pure function of
//! `(seed, batch index, view index, stream, counter)` and independent of thread count.

const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// One SplitMix64 step: add the golden gamma, then the finaliser. A bijection on `u64`.
pub fn mix64(z: u64) -> u64 {
    let mut z = z.wrapping_add(GOLDEN);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Stable 64-bit seed for `(seed, indices...)`: `h = mix64(seed)`, then `h = mix64(h ^ i)` for
/// each index. `mvg.hints.derive_seed` computes the same value in Python.
pub fn derive_seed(seed: u64, indices: &[u64]) -> u64 {
    indices.iter().fold(mix64(seed), |h, &i| mix64(h ^ i))
}

/// The `counter`-th 64-bit output of the SplitMix64 stream keyed by `key`.
pub fn draw(key: u64, counter: u64) -> u64 {
    mix64(key.wrapping_add(GOLDEN.wrapping_mul(counter)))
}

/// A uniform double in `[0, 1)` with 53 random bits.
pub fn uniform(key: u64, counter: u64) -> f64 {
    (draw(key, counter) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// A standard normal draw (Box-Muller on the counters `2n` and `2n + 1`).
pub fn normal(key: u64, n: u64) -> f64 {
    let u1 = 1.0 - uniform(key, 2 * n); // in (0, 1]
    let u2 = uniform(key, 2 * n + 1);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_matches_the_published_sequence() {
        // SplitMix64 seeded with 0 yields 0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, ...
        assert_eq!(draw(0, 0), 0xE220_A839_7B1D_CDAF);
        assert_eq!(draw(0, 1), 0x6E78_9E6A_A1B9_65F4);
        assert_eq!(mix64(0), 0xE220_A839_7B1D_CDAF);
    }

    #[test]
    fn uniform_is_in_unit_interval_and_normal_has_unit_variance() {
        let n = 20_000;
        let mut sum = 0.0;
        let mut sq = 0.0;
        for i in 0..n {
            let u = uniform(7, i);
            assert!((0.0..1.0).contains(&u));
            let g = normal(7, i);
            sum += g;
            sq += g * g;
        }
        let mean = sum / n as f64;
        let var = sq / n as f64 - mean * mean;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
    }

    #[test]
    fn derived_seeds_differ_per_index() {
        let a = derive_seed(1, &[0, 0]);
        let b = derive_seed(1, &[0, 1]);
        let c = derive_seed(1, &[1, 0]);
        assert!(a != b && a != c && b != c);
        assert_eq!(derive_seed(5, &[]), mix64(5));
    }
}
