//! Bitmaps of the pixels that hold a hint, so that window scans over sparse maps touch a
//! few words instead of every pixel.
//!
//! [`RowBits`] marks the hints of a whole map row by row; [`Band`] holds the hints of the rows
//! `v - r ..= v + r` around the row `v` being swept, one word per column, so that the hints in
//! a `(2r + 1)`-row window are the set bits of a few consecutive words.

use crate::sample::valid_mask;

/// Largest side of a window that a [`Band`] can hold (one bit per row in a 64-bit word).
pub const MAX_WINDOW: usize = 63;

/// One bit per pixel, row by row (set: the pixel holds a hint).
pub(crate) struct RowBits {
    words_per_row: usize,
    bits: Vec<u64>,
}

impl RowBits {
    /// The bitmap of `values` (`height * width`, row-major).
    pub(crate) fn of_hints(values: &[f32], width: usize) -> Self {
        let words_per_row = width.div_ceil(64);
        let mut bits = Vec::with_capacity(words_per_row * (values.len() / width.max(1)));
        for row in values.chunks_exact(width) {
            for piece in row.chunks(64) {
                let mut word = 0u64;
                for (k, block) in piece.chunks(16).enumerate() {
                    // Blocks of +0.0 (most of a sparse map) need no mask.
                    if block.iter().fold(0u32, |b, d| b | d.to_bits()) != 0 {
                        word |= u64::from(valid_mask(block)) << (16 * k);
                    }
                }
                bits.push(word);
            }
        }
        Self {
            words_per_row,
            bits,
        }
    }

    /// Calls `f(column)` for the hints of `row`, left to right.
    #[inline]
    pub(crate) fn for_each_in_row(&self, row: usize, mut f: impl FnMut(usize)) {
        let words = &self.bits[row * self.words_per_row..(row + 1) * self.words_per_row];
        for (k, &word) in words.iter().enumerate() {
            let mut word = word;
            while word != 0 {
                f(64 * k + word.trailing_zeros() as usize);
                word &= word - 1;
            }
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
        if word == 0 {
            self.occupied[column / 64] &= !(1u64 << (column % 64));
        }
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

    /// Calls `f(row, column)` for the hints of the band in `columns`, column by column (left
    /// to right) and top to bottom within a column; `first` is the band's first row. Stops and
    /// returns true as soon as `f` does.
    #[inline(always)]
    pub(crate) fn any_in(
        &self,
        first: usize,
        (u0, u1): (usize, usize),
        mut f: impl FnMut(usize, usize) -> bool,
    ) -> bool {
        for (column, mut word) in self.words(first, (u0, u1)) {
            while word != 0 {
                let k = word.trailing_zeros() as usize;
                word &= word - 1;
                if f(first + k, column) {
                    return true;
                }
            }
        }
        false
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
    fn row_bits_list_the_hints() {
        let (w, h) = (150, 3);
        let values = pattern(w, h);
        let bits = RowBits::of_hints(&values, w);
        for row in 0..h {
            let mut got = Vec::new();
            bits.for_each_in_row(row, |c| got.push(c));
            let want: Vec<usize> = (0..w)
                .filter(|&c| crate::sample::is_valid(values[row * w + c]))
                .collect();
            assert_eq!(got, want);
        }
    }

    #[test]
    fn a_sliding_band_lists_its_window_column_by_column() {
        let (w, h, r) = (70, 150, 31);
        let values = pattern(w, h);
        let bits = RowBits::of_hints(&values, w);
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
                band.any_in(lo, (u0, u1), |row, c| {
                    got.push((row, c));
                    false
                });
                let want: Vec<(usize, usize)> = (u0..u1)
                    .flat_map(|c| (lo..hi).map(move |row| (row, c)))
                    .filter(|&(row, c)| crate::sample::is_valid(values[row * w + c]))
                    .collect();
                assert_eq!(got, want, "row {v}, columns {u0}..{u1}");
            }
        }
    }
}
