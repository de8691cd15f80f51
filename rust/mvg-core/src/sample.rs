//! Sparse hint sampling from dense depth maps: uniform Bernoulli, a ToF-like grid and LiDAR-like
//! scan lines, with optional relative Gaussian noise and outliers.
//!
//! Every draw for view `v` of sample `b` comes from the key `derive_seed(seed, [b, v])`, with
//! one sub-stream per purpose and the pixel index as counter, so results do not depend on
//! threads or on the other views.

#[cfg(not(all(target_arch = "x86_64", target_feature = "sse2")))]
use crate::bits::byte_mask;
use crate::bits::{for_each_set_bit, GROUP_WORDS};
use crate::dims::{for_each_chunk, Dims, Exec};
use crate::error::{check_len, HintError};
use crate::rng::{derive_seed, normal, uniform};

/// Where hints are kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pattern {
    /// Each valid pixel independently with probability `density`.
    Uniform,
    /// A regular lattice of step `1/sqrt(density)` pixels with a random phase (ToF-like).
    Grid,
    /// Horizontal scan lines `sqrt(8/density)` rows apart, sampled every eighth of that along
    /// the line, with a random phase per line (LiDAR-like).
    Lines,
}

/// Parameters of [`sample_hints`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleParams {
    /// Fraction of pixels kept, in `[0, 1]`.
    pub density: f64,
    pub seed: u64,
    pub pattern: Pattern,
    /// Standard deviation of the relative Gaussian noise: `d (1 + noise * n)`, `n ~ N(0, 1)`.
    /// A hint pushed to a depth `<= 0` by the noise is dropped.
    pub noise: f64,
    /// Fraction of kept hints replaced by a depth drawn uniformly in the view's valid range.
    pub outliers: f64,
}

/// Sub-stream indices under a view key.
const STREAM_SELECT: u64 = 0;
const STREAM_NOISE: u64 = 1;
const STREAM_OUTLIER: u64 = 2;
const STREAM_OUTLIER_VALUE: u64 = 3;
const STREAM_PATTERN: u64 = 4;

/// A depth is a hint when it is finite and positive.
#[inline]
pub fn is_valid(d: f32) -> bool {
    d > 0.0 && d.is_finite()
}

/// Whether `d` is a hint, from its bits: a positive sign with bits above `+0.0` and below
/// `+inf` is exactly a finite `d > 0` (the form the compiler vectorises).
#[inline(always)]
fn is_hint_bits(d: f32) -> bool {
    let bits = d.to_bits() as i32;
    (bits > 0) & (bits < 0x7f80_0000)
}

/// Bit `j` set when `block[j]` is a hint (see [`byte_mask`]): the portable form, for targets
/// without SSE2.
#[cfg(not(all(target_arch = "x86_64", target_feature = "sse2")))]
#[inline(always)]
fn valid_mask64(block: &[f32; 64]) -> u64 {
    let bytes: [u8; 64] = std::array::from_fn(|j| u8::from(is_hint_bits(block[j])));
    bytes
        .chunks_exact(8)
        .enumerate()
        .fold(0u64, |mask, (k, eight)| {
            let mut word = [0u8; 8];
            word.copy_from_slice(eight);
            mask | (byte_mask(word) << (8 * k))
        })
}

/// Bit `j` set when `block[j]` is a hint: [`is_hint_bits`] on four values at a time with
/// SSE2 integer compares (unaffected by the denormals-are-zero mode, like the bit test),
/// the lanes narrowed to bytes and their signs gathered sixteen at a time (`pmovmskb`).
#[cfg(all(target_arch = "x86_64", target_feature = "sse2"))]
#[inline(always)]
fn valid_mask64(block: &[f32; 64]) -> u64 {
    use core::arch::x86_64::{
        __m128i, _mm_and_si128, _mm_cmpgt_epi32, _mm_cmplt_epi32, _mm_loadu_si128,
        _mm_movemask_epi8, _mm_packs_epi16, _mm_packs_epi32, _mm_set1_epi32, _mm_setzero_si128,
    };
    let mut mask = 0u64;
    for (k, sixteen) in block.chunks_exact(16).enumerate() {
        let four = |i: usize| -> __m128i {
            let lanes = &sixteen[4 * i..4 * i + 4];
            debug_assert_eq!(lanes.len(), 4);
            // SAFETY: SSE2 is enabled at compile time (the `cfg` of this function), and
            // `lanes` is 4 in-bounds f32 of `block` (16 bytes, the unaligned load's size).
            unsafe {
                let v = _mm_loadu_si128(lanes.as_ptr().cast());
                // Bits above +0.0 and below +inf as i32: exactly a finite d > 0.
                _mm_and_si128(
                    _mm_cmpgt_epi32(v, _mm_setzero_si128()),
                    _mm_cmplt_epi32(v, _mm_set1_epi32(0x7f80_0000)),
                )
            }
        };
        let (a, b, c, d) = (four(0), four(1), four(2), four(3));
        // SAFETY: SSE2 is enabled at compile time; these only combine registers. Lanes are
        // 0 or -1, which saturating packs keep, in order (a, b, c, d).
        let bits = unsafe {
            _mm_movemask_epi8(_mm_packs_epi16(
                _mm_packs_epi32(a, b),
                _mm_packs_epi32(c, d),
            ))
        };
        mask |= u64::from(bits as u16) << (16 * k);
    }
    mask
}

/// Bit `j` set when `values[j]` is a hint (at most 64 values), computed without branches.
#[inline]
pub(crate) fn valid_mask(values: &[f32]) -> u64 {
    match values.try_into() {
        Ok(block) => valid_mask64(block),
        Err(_) => values.iter().enumerate().fold(0u64, |mask, (j, &d)| {
            mask | (u64::from(is_hint_bits(d)) << j)
        }),
    }
}

/// Calls `f(index, value)` for every hint of `values`, in increasing index order, without a
/// data-dependent branch per block (see [`for_each_set_bit`]).
#[inline]
pub(crate) fn for_each_valid(values: &[f32], mut f: impl FnMut(usize, f32)) {
    const GROUP: usize = 64 * GROUP_WORDS;
    let mut masks = [0u64; GROUP_WORDS];
    for (g, group) in values.chunks(GROUP).enumerate() {
        let words = group.len().div_ceil(64);
        for (mask, word_values) in masks.iter_mut().zip(group.chunks(64)) {
            *mask = valid_mask(word_values);
        }
        for_each_set_bit(&masks[..words], |j| f(g * GROUP + j, group[j]));
    }
}

fn check_fraction(arg: &'static str, v: f64) -> Result<(), HintError> {
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(HintError::Parameter {
            arg,
            expected: "a number in [0, 1]",
            got: v.to_string(),
        })
    }
}

impl SampleParams {
    pub fn validate(&self) -> Result<(), HintError> {
        check_fraction("density", self.density)?;
        check_fraction("outliers", self.outliers)?;
        if !(self.noise >= 0.0 && self.noise.is_finite()) {
            return Err(HintError::Parameter {
                arg: "noise",
                expected: "a finite number >= 0 (relative standard deviation)",
                got: self.noise.to_string(),
            });
        }
        Ok(())
    }
}

/// Rows (or columns) `floor(phase + k * step)` for `k = 0, 1, ...` below `n`, as a mask.
fn lattice(n: usize, phase: f64, step: f64) -> Vec<bool> {
    let mut mask = vec![false; n];
    let mut k = 0.0;
    loop {
        let i = (phase + k * step).floor();
        if !(i < n as f64) {
            break;
        }
        mask[i as usize] = true;
        k += 1.0;
    }
    mask
}

/// Line spacing `(rows, columns)` of the "lines" pattern for a density in `(0, 1]`.
pub fn line_steps(density: f64) -> (f64, f64) {
    let rows = (8.0 / density).sqrt();
    let cols = rows / 8.0;
    if cols < 1.0 {
        (1.0 / density, 1.0)
    } else {
        (rows, cols)
    }
}

/// Whether each pixel of one view is selected by the pattern (before the validity test).
fn selection(params: &SampleParams, key: u64, height: usize, width: usize) -> Vec<bool> {
    let n = height * width;
    if params.density <= 0.0 {
        return vec![false; n];
    }
    let select = derive_seed(key, &[STREAM_SELECT]);
    let phase_key = derive_seed(key, &[STREAM_PATTERN]);
    match params.pattern {
        Pattern::Uniform => (0..n as u64)
            .map(|i| uniform(select, i) < params.density)
            .collect(),
        Pattern::Grid => {
            let step = 1.0 / params.density.sqrt();
            let rows = lattice(height, uniform(phase_key, 0) * step, step);
            let cols = lattice(width, uniform(phase_key, 1) * step, step);
            (0..n).map(|i| rows[i / width] && cols[i % width]).collect()
        }
        Pattern::Lines => {
            let (row_step, col_step) = line_steps(params.density);
            let rows = lattice(height, uniform(phase_key, 0) * row_step, row_step);
            let mut mask = vec![false; n];
            let lines = rows.iter().enumerate().filter(|(_, &on)| on);
            for (line, (r, _)) in lines.enumerate() {
                let phase = uniform(phase_key, 1 + line as u64) * col_step;
                let cols = lattice(width, phase, col_step);
                for (c, &on) in cols.iter().enumerate() {
                    mask[r * width + c] = on;
                }
            }
            mask
        }
    }
}

/// Samples one view: `out` receives the kept hints and zeros elsewhere.
fn sample_view(depth: &[f32], out: &mut [f32], params: &SampleParams, key: u64, dims: Dims) {
    let selected = selection(params, key, dims.height, dims.width);
    let (lo, hi) = if params.outliers > 0.0 {
        depth
            .iter()
            .filter(|&&d| is_valid(d))
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &d| {
                (lo.min(d as f64), hi.max(d as f64))
            })
    } else {
        (0.0, 0.0)
    };
    let noise_key = derive_seed(key, &[STREAM_NOISE]);
    let outlier_key = derive_seed(key, &[STREAM_OUTLIER]);
    let value_key = derive_seed(key, &[STREAM_OUTLIER_VALUE]);
    for (i, (o, (&d, &sel))) in out.iter_mut().zip(depth.iter().zip(&selected)).enumerate() {
        *o = 0.0;
        if !(sel && is_valid(d)) {
            continue;
        }
        let i = i as u64;
        let value = if params.outliers > 0.0 && uniform(outlier_key, i) < params.outliers {
            lo + (hi - lo) * uniform(value_key, i)
        } else if params.noise > 0.0 {
            d as f64 * (1.0 + params.noise * normal(noise_key, i))
        } else {
            d as f64
        };
        let value = value as f32;
        if is_valid(value) {
            *o = value;
        }
    }
}

/// Samples hints from `depth` (`[batch, views, height, width]`, row-major) into `out` (same
/// size). Invalid depths (`<= 0`, NaN, inf) never become hints.
pub fn sample_hints(
    depth: &[f32],
    dims: Dims,
    params: &SampleParams,
    exec: Exec,
    out: &mut [f32],
) -> Result<(), HintError> {
    dims.validate("depth")?;
    params.validate()?;
    let len = dims.stack_len()?;
    check_len("depth", depth, len)?;
    check_len("out", out, len)?;
    let n = dims.pixels();
    for_each_chunk(exec, out, n, |i, view_out| {
        let (b, v) = ((i / dims.views) as u64, (i % dims.views) as u64);
        let key = derive_seed(params.seed, &[b, v]);
        sample_view(&depth[i * n..(i + 1) * n], view_out, params, key, dims);
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn valid_mask_agrees_with_is_valid_on_any_bits() {
        // Pseudo-random bit patterns (every sign, exponent and NaN payload) and the edges of
        // the hint range, in every lane of a 64-value block.
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let edges = [
            0u32,
            1,
            0x7f7f_ffff,
            0x7f80_0000,
            0x7f80_0001,
            0x8000_0000,
            0xffff_ffff,
        ];
        for round in 0..200 {
            let block: Vec<f32> = (0..64)
                .map(|j| {
                    state = state
                        .wrapping_mul(6_364_136_223_846_793_005)
                        .wrapping_add(1_442_695_040_888_963_407);
                    let bits = if (round + j) % 5 == 0 {
                        edges[(state >> 40) as usize % edges.len()]
                    } else {
                        (state >> 32) as u32
                    };
                    f32::from_bits(bits)
                })
                .collect();
            let want = block
                .iter()
                .enumerate()
                .fold(0u64, |m, (j, &d)| m | (u64::from(is_valid(d)) << j));
            assert_eq!(valid_mask(&block), want, "round {round}");
        }
    }

    #[test]
    fn for_each_valid_visits_exactly_the_hints_in_order() {
        let specials = [
            0.0,
            -0.0,
            1.5,
            f32::NAN,
            -f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN_POSITIVE,
            1e-45,
            -2.0,
        ];
        // Lengths around the word and group sizes, sparse and dense.
        for len in [0, 1, 7, 63, 64, 65, 511, 512, 513, 1100] {
            for step in [1, 3, 17] {
                let values: Vec<f32> = (0..len)
                    .map(|i| {
                        if i % step == 0 {
                            specials[(i * 7 / step) % specials.len()]
                        } else {
                            0.0
                        }
                    })
                    .collect();
                let mut got = Vec::new();
                for_each_valid(&values, |i, d| got.push((i, d.to_bits())));
                let want: Vec<(usize, u32)> = values
                    .iter()
                    .enumerate()
                    .filter(|(_, &d)| is_valid(d))
                    .map(|(i, d)| (i, d.to_bits()))
                    .collect();
                assert_eq!(got, want, "len {len}, step {step}");
            }
        }
    }
}
