//! Which values are hints ([`is_valid`]: finite and `> 0`), found 64 at a time without
//! branches ([`valid_mask`], [`for_each_valid`]), and bitmaps of the pixels that hold a hint,
//! so that window scans over sparse maps touch a few words instead of every pixel.
//!
//! [`RowBits`] marks the hints of a whole map row by row; [`Band`] holds the hints of the rows
//! `v - r ..= v + r` around the row `v` being swept, one word per column, so that the hints in
//! a `(2r + 1)`-row window are the set bits of a few consecutive words.

/// Largest side of a window that a [`Band`] can hold (one bit per row in a 64-bit word).
pub const MAX_WINDOW: usize = 63;

/// Bit `j` set when byte `j` of `bytes` (each 0 or 1) is 1: byte `j` times `2^(56 - 7 j)`
/// lands on bit `56 + j`, and no two partial products meet or carry into the top byte. With
/// the bytes computed by a plain loop this is the branch-free form the compiler vectorises.
#[inline(always)]
pub(crate) fn byte_mask(bytes: [u8; 8]) -> u64 {
    u64::from_le_bytes(bytes).wrapping_mul(0x0102_0408_1020_4080) >> 56
}

/// Words per group of [`for_each_set_bit`].
pub(crate) const GROUP_WORDS: usize = 8;

/// Calls `f(position)` for the set bits of `words` (at most [`GROUP_WORDS`]; bit `j` of word
/// `k` is position `64 k + j`), in increasing order. The positions are listed first, each
/// word's first four unconditionally (a slot past the count is overwritten or ignored) and
/// the rare others in a loop, then visited: one data-dependent loop exit per group, not one
/// per word.
#[inline(always)]
pub(crate) fn for_each_set_bit(words: &[u64], mut f: impl FnMut(usize)) {
    let mut found = [0u16; 64 * GROUP_WORDS + 4];
    let mut count = 0;
    for (k, &word) in words.iter().take(GROUP_WORDS).enumerate() {
        let mut word = word;
        // At most 64 * 7 + 64 = 512: fits u16.
        let base = (64 * k) as u16;
        // The word holds `listed` bits: one per non-zero word seen here, plus the loop's.
        let mut listed = 0;
        for slot in &mut found[count..count + 4] {
            *slot = base + word.trailing_zeros() as u16;
            listed += usize::from(word != 0);
            word &= word.wrapping_sub(1);
        }
        while word != 0 {
            found[count + listed] = base + word.trailing_zeros() as u16;
            word &= word - 1;
            listed += 1;
        }
        count += listed;
    }
    for &j in &found[..count] {
        f(usize::from(j));
    }
}

/// A depth is a hint when it is finite and positive.
#[inline]
pub(crate) fn is_valid(d: f32) -> bool {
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

/// One bit per pixel, row by row (set: the pixel holds a hint).
pub(crate) struct RowBits {
    words_per_row: usize,
    bits: Vec<u64>,
}

impl RowBits {
    /// The bitmap of the hints of `values` (`height * width`, row-major), writing them to `out`
    /// (same size) with every value that is not a hint replaced by `0.0`; one pass, no branches.
    pub(crate) fn copy_hints(values: &[f32], width: usize, out: &mut [f32]) -> Self {
        let words_per_row = width.div_ceil(64);
        let mut bits = Vec::with_capacity(words_per_row * (values.len() / width.max(1)));
        for (row, out_row) in values.chunks_exact(width).zip(out.chunks_exact_mut(width)) {
            for (piece, out_piece) in row.chunks(64).zip(out_row.chunks_mut(64)) {
                for (o, &d) in out_piece.iter_mut().zip(piece) {
                    *o = if (d > 0.0) & (d <= f32::MAX) { d } else { 0.0 };
                }
                bits.push(valid_mask(piece));
            }
        }
        Self {
            words_per_row,
            bits,
        }
    }

    /// The bitmap of the pixels `p` of a `height x width` map (row-major) with `keep(p)`.
    pub(crate) fn from_fn(
        height: usize,
        width: usize,
        mut keep: impl FnMut(usize) -> bool,
    ) -> Self {
        let words_per_row = width.div_ceil(64);
        let mut bits = vec![0u64; words_per_row * height];
        for row in 0..height {
            for col in 0..width {
                if keep(row * width + col) {
                    bits[row * words_per_row + col / 64] |= 1u64 << (col % 64);
                }
            }
        }
        Self {
            words_per_row,
            bits,
        }
    }

    /// Whether (row, column) holds a hint.
    #[inline]
    pub(crate) fn contains(&self, row: usize, column: usize) -> bool {
        (self.bits[row * self.words_per_row + column / 64] >> (column % 64)) & 1 != 0
    }

    /// Calls `f(column)` for the hints of `row`, left to right.
    #[inline]
    pub(crate) fn for_each_in_row(&self, row: usize, mut f: impl FnMut(usize)) {
        let words = &self.bits[row * self.words_per_row..(row + 1) * self.words_per_row];
        for (g, group) in words.chunks(GROUP_WORDS).enumerate() {
            for_each_set_bit(group, |j| f(64 * GROUP_WORDS * g + j));
        }
    }
}

/// The hints of a band of at most [`MAX_WINDOW`] consecutive rows: bit `row % 64` of word
/// `column` is set when (row, column) holds a hint and the row is in the band; bit `column % 64`
/// of `occupied[column / 64]` is set when the column's word is not zero.
pub(crate) struct Band {
    columns: Vec<u64>,
    occupied: Vec<u64>,
}

impl Band {
    pub(crate) fn new(width: usize) -> Self {
        Self {
            columns: vec![0; width],
            occupied: vec![0; width.div_ceil(64) + 1],
        }
    }

    #[inline]
    pub(crate) fn insert(&mut self, row: usize, column: usize) {
        self.columns[column] |= 1u64 << (row % 64);
        self.occupied[column / 64] |= 1u64 << (column % 64);
    }

    #[inline]
    pub(crate) fn remove(&mut self, row: usize, column: usize) {
        let word = self.columns[column] & !(1u64 << (row % 64));
        self.columns[column] = word;
        // Without a branch: the column's bit stays set while its word is not zero.
        let bit = 1u64 << (column % 64);
        let occupied = &mut self.occupied[column / 64];
        *occupied = (*occupied & !bit) | (u64::from(word != 0) << (column % 64));
    }

    /// `(column, word)` for the columns `u0 .. u1` (`u1 - u0 <= 64`) that hold a hint, left to
    /// right, where bit `k` of `word` is set when row `first + k` of the column holds one
    /// (`first` is the band's first row).
    #[inline(always)]
    pub(crate) fn words(
        &self,
        first: usize,
        (u0, u1): (usize, usize),
    ) -> impl Iterator<Item = (usize, u64)> + '_ {
        let turn = (first % 64) as u32;
        let (i, s) = (u0 / 64, u0 % 64);
        let len = u1.saturating_sub(u0);
        // Bits u0 .. u1 of `occupied`; `(x << 1) << (63 - s)` is `x << (64 - s)`, also for s = 0.
        let keep = if len >= 64 {
            u64::MAX
        } else {
            (1u64 << len) - 1
        };
        let mut occupied = if len == 0 {
            0
        } else {
            ((self.occupied[i] >> s) | ((self.occupied[i + 1] << 1) << (63 - s))) & keep
        };
        std::iter::from_fn(move || {
            if occupied == 0 {
                return None;
            }
            let column = u0 + occupied.trailing_zeros() as usize;
            occupied &= occupied - 1;
            Some((column, self.columns[column].rotate_right(turn)))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(w: usize, h: usize) -> Vec<f32> {
        (0..w * h)
            .map(|i| match (i * 7919) % 5 {
                0 => 1.5,
                1 => f32::NAN,
                2 => -1.0,
                3 => f32::INFINITY,
                _ => 0.0,
            })
            .collect()
    }

    #[test]
    fn byte_mask_gathers_every_pattern() {
        for pattern in 0u32..256 {
            let bytes: [u8; 8] = std::array::from_fn(|j| ((pattern >> j) & 1) as u8);
            assert_eq!(byte_mask(bytes), u64::from(pattern));
        }
    }

    #[test]
    fn set_bits_are_listed_in_order() {
        // Dense words (more than four bits each), empty ones and single bits.
        let words = [u64::MAX, 0, 1 << 63, 0x8000_0000_0000_0001, 0xF0F0, 0, 0, 5];
        for n in 0..=words.len() {
            let mut got = Vec::new();
            for_each_set_bit(&words[..n], |j| got.push(j));
            let want: Vec<usize> = (0..64 * n)
                .filter(|&j| (words[j / 64] >> (j % 64)) & 1 == 1)
                .collect();
            assert_eq!(got, want, "{n} words");
        }
    }

    #[test]
    fn row_bits_list_the_hints() {
        let (w, h) = (150, 3);
        let values = pattern(w, h);
        let mut copy = vec![-1.0; w * h];
        let bits = RowBits::copy_hints(&values, w, &mut copy);
        for (&v, &c) in values.iter().zip(&copy) {
            assert_eq!(c, if is_valid(v) { v } else { 0.0 });
        }
        let same = RowBits::from_fn(h, w, |p| is_valid(values[p]));
        for row in 0..h {
            let mut got = Vec::new();
            bits.for_each_in_row(row, |c| got.push(c));
            let want: Vec<usize> = (0..w).filter(|&c| is_valid(values[row * w + c])).collect();
            assert_eq!(got, want);
            for c in 0..w {
                assert_eq!(bits.contains(row, c), want.contains(&c));
                assert_eq!(same.contains(row, c), want.contains(&c));
            }
        }
    }

    #[test]
    fn a_sliding_band_lists_its_window_column_by_column() {
        let (w, h, r) = (70, 150, 31);
        let values = pattern(w, h);
        let bits = RowBits::copy_hints(&values, w, &mut vec![0.0; w * h]);
        let mut band = Band::new(w);
        let (mut lo, mut hi) = (0, 0);
        for v in 0..h {
            let (want_lo, want_hi) = (v.saturating_sub(r), (v + r + 1).min(h));
            while hi < want_hi {
                bits.for_each_in_row(hi, |c| band.insert(hi, c));
                hi += 1;
            }
            while lo < want_lo {
                bits.for_each_in_row(lo, |c| band.remove(lo, c));
                lo += 1;
            }
            for (u0, u1) in [(0, 64), (3, 9), (19, 20), (5, 5), (0, 1), (6, 70), (60, 70)] {
                let mut got = Vec::new();
                for (c, mut word) in band.words(lo, (u0, u1)) {
                    while word != 0 {
                        got.push((lo + word.trailing_zeros() as usize, c));
                        word &= word - 1;
                    }
                }
                let want: Vec<(usize, usize)> = (u0..u1)
                    .flat_map(|c| (lo..hi).map(move |row| (row, c)))
                    .filter(|&(row, c)| is_valid(values[row * w + c]))
                    .collect();
                assert_eq!(got, want, "row {v}, columns {u0}..{u1}");
            }
        }
    }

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
