//! The aggregated reference map of one sample: depth per pixel, the bitmap of the pixels that
//! hold one of the reference's own hints, and the projected hints that hold their pixel (with
//! their source view and the sub-pixel offset lost by rounding), grouped by row.

use crate::bits::RowBits;

/// A hint projected from a source view into the reference view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Hit {
    /// Reference pixel it landed on: row and column.
    pub row: u32,
    pub col: u32,
    /// Depth in the reference camera.
    pub z: f32,
    /// Sub-pixel offset `projected - rounded` in x (columns) and y (rows), each in `[-0.5, 0.5]`.
    pub dx: f32,
    pub dy: f32,
    /// Index of the view that measured it (>= 1).
    pub view: u16,
}

impl Hit {
    /// Row-major index of its pixel in a map `width` wide.
    #[inline]
    pub fn pixel(&self, width: usize) -> usize {
        self.row as usize * width + self.col as usize
    }
}

/// One sample's aggregated map. `depth[p] > 0` exactly where `p` holds a reference hint (a bit
/// of `references`) or a projected hint (one of `winners`), never both.
pub(crate) struct HintMap<'a> {
    pub height: usize,
    pub width: usize,
    pub depth: &'a mut [f32],
    pub references: RowBits,
    /// The projected hints that hold their pixel, grouped by row: those of row `v` are
    /// `winners[starts[v]..starts[v + 1]]`.
    pub winners: Vec<Hit>,
    pub starts: Vec<usize>,
}

impl<'a> HintMap<'a> {
    /// The map of `depth` with the reference hints `references` and the projected hints
    /// `winners` (any order; grouped by row here with a stable counting sort).
    pub fn new(
        height: usize,
        width: usize,
        depth: &'a mut [f32],
        references: RowBits,
        winners: &[Hit],
    ) -> Self {
        let mut starts = vec![0usize; height + 1];
        for hit in winners {
            starts[hit.row as usize + 1] += 1;
        }
        for v in 0..height {
            starts[v + 1] += starts[v];
        }
        let mut next = starts.clone();
        let mut grouped = winners.to_vec();
        for hit in winners {
            let slot = &mut next[hit.row as usize];
            grouped[*slot] = *hit;
            *slot += 1;
        }
        Self {
            height,
            width,
            depth,
            references,
            winners: grouped,
            starts,
        }
    }

    /// The projected hints that hold a pixel of row `v`.
    #[inline]
    pub fn row_winners(&self, v: usize) -> &[Hit] {
        &self.winners[self.starts[v]..self.starts[v + 1]]
    }

    /// Removes the hints at the given pixels.
    pub fn remove(&mut self, pixels: &[u32]) {
        for &p in pixels {
            self.depth[p as usize] = 0.0;
        }
    }

    /// Writes the source map (`-1` none, `0` reference, `v` source view).
    pub fn write_sources(&self, out: &mut [i32]) {
        for (o, &d) in out.iter_mut().zip(self.depth.iter()) {
            *o = if d > 0.0 { 0 } else { -1 };
        }
        for hit in &self.winners {
            let p = hit.pixel(self.width);
            if self.depth[p] > 0.0 {
                out[p] = i32::from(hit.view);
            }
        }
    }
}
