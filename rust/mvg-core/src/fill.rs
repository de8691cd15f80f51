//! Bilateral hint fill: a dense depth map from sparse hints, guided by the image of the same
//! view (and optionally by another depth map of it, such as an MVS network's).
//!
//! At every pixel `p`, the value at `p` of the plane `z = a + b x + c y` (`x`, `y` the pixel
//! offsets from `p` in units of the mean hint spacing `s = sqrt(H W / n)`) fitted by weighted
//! least squares to the `neighbors` nearest hints `q`, with weights
//!
//! ```text
//! w_q = exp(-|q - p|^2 / (2 (spatial s)^2) - |c_q - c_p|^2 / (2 color^2) - (ln g_q - ln g_p)^2 / (2 guide_sigma^2)) + 1e-12
//! ```
//!
//! (`c` the colour averaged over the `color_window` box around the pixel, clipped to the image;
//! the guide term only where both guide depths are valid), normalised to sum 1, and the slopes
//! pulled towards 0 by `ridge (b^2 + c^2)`. The value is clamped to the range of the hints; hint
//! pixels keep their value. A system that cannot be solved (only without a ridge) gives the
//! weighted mean. No hints: zeros.
//!
//! "Nearest" is a total order: by squared pixel distance, then by the hints' row-major order,
//! so the neighbours of a pixel are one set however the search visits them. The search walks
//! rings of grid cells (about one hint per cell) outwards and stops once no unvisited cell can
//! hold a nearer hint.

use crate::bits::is_valid;
use crate::dims::{for_each_chunk, Dims, Exec};
use crate::error::{check_len, parameter, HintError};

/// Settings of [`bilateral_fill`] (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FillParams {
    /// Hints each plane is fitted to, >= 1.
    pub neighbors: usize,
    /// Spatial scale, a fraction of the mean hint spacing, > 0.
    pub spatial: f64,
    /// Colour scale (image units, e.g. 0-1 RGB), > 0.
    pub color: f64,
    /// Slope penalty (slopes in units of the mean hint spacing), >= 0.
    pub ridge: f64,
    /// Side of the box colours are averaged over, odd, >= 1.
    pub color_window: usize,
    /// Scale of the guide's log-depth differences, > 0 (used only with a guide).
    pub guide_sigma: f64,
}

impl FillParams {
    pub fn validate(&self) -> Result<(), HintError> {
        if self.neighbors == 0 {
            return Err(parameter("neighbors", "an integer >= 1", self.neighbors));
        }
        if self.color_window.is_multiple_of(2) {
            return Err(parameter(
                "color_window",
                "an odd integer >= 1",
                self.color_window,
            ));
        }
        for (arg, v) in [
            ("spatial", self.spatial),
            ("color", self.color),
            ("guide_sigma", self.guide_sigma),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(parameter(arg, "a finite number > 0", v));
            }
        }
        if !(self.ridge >= 0.0 && self.ridge.is_finite()) {
            return Err(parameter("ridge", "a finite number >= 0", self.ridge));
        }
        Ok(())
    }
}

/// The inputs of [`bilateral_fill`]: `hints` `[batch, height, width]`, `image`
/// `[batch, channels, height, width]`, optional `guide` `[batch, height, width]` (a depth that
/// is finite and `> 0` is valid).
#[derive(Debug, Clone, Copy)]
pub struct FillInput<'a> {
    pub hints: &'a [f32],
    pub image: &'a [f32],
    pub channels: usize,
    pub guide: Option<&'a [f32]>,
}

/// `[channels, height, width]` means of `image` over the `window x window` box around each
/// pixel, clipped to the image, by summed-area tables (f64).
fn box_mean(
    image: &[f32],
    channels: usize,
    height: usize,
    width: usize,
    window: usize,
) -> Vec<f64> {
    let r = window / 2;
    let (h1, w1) = (height + 1, width + 1);
    let mut out = vec![0.0; channels * height * width];
    let mut table = vec![0.0f64; h1 * w1];
    for c in 0..channels {
        let plane = &image[c * height * width..(c + 1) * height * width];
        for y in 0..height {
            let mut row = 0.0;
            for x in 0..width {
                row += f64::from(plane[y * width + x]);
                table[(y + 1) * w1 + x + 1] = table[y * w1 + x + 1] + row;
            }
        }
        for y in 0..height {
            let (top, bottom) = (y.saturating_sub(r), (y + r + 1).min(height));
            for x in 0..width {
                let (left, right) = (x.saturating_sub(r), (x + r + 1).min(width));
                let sum = table[bottom * w1 + right]
                    - table[top * w1 + right]
                    - table[bottom * w1 + left]
                    + table[top * w1 + left];
                let count = ((bottom - top) * (right - left)) as f64;
                out[(c * height + y) * width + x] = sum / count;
            }
        }
    }
    out
}

/// A neighbour of a pixel in the search's total order: `squared distance << 32 | index` (the
/// hint's row-major rank), so that one integer comparison orders by distance, then by index.
type Key = u128;

#[inline(always)]
fn key(d2: i64, index: u32) -> Key {
    ((d2 as u128) << 32) | Key::from(index)
}

/// The squared distance and the hint index of a [`Key`].
#[inline(always)]
fn unkey(k: Key) -> (i64, usize) {
    ((k >> 32) as i64, (k as u32) as usize)
}

/// A hint as the search reads it: its pixel and its index (row-major rank).
#[derive(Clone, Copy, Default)]
struct Member {
    row: i64,
    col: i64,
    index: u32,
}

/// The hints of one map, with what the fill reads of each, and a grid of cells over them.
struct Hints {
    rows: Vec<i64>,
    cols: Vec<i64>,
    values: Vec<f64>,
    /// `[n, channels]` colours at the hints.
    colours: Vec<f64>,
    /// Log guide depth at each hint (NaN where the guide is invalid).
    log_guide: Vec<f64>,
    /// Side of a grid cell (pixels).
    cell: usize,
    grid_rows: usize,
    grid_cols: usize,
    /// Hints of cell `i` are `members[start[i]..start[i + 1]]`, in row-major order.
    start: Vec<usize>,
    members: Vec<Member>,
}

impl Hints {
    fn new(
        hints: &[f32],
        colours: &[f64],
        channels: usize,
        log_guide: Option<&[f64]>,
        (height, width): (usize, usize),
        cell: usize,
    ) -> Self {
        let (mut rows, mut cols, mut values) = (Vec::new(), Vec::new(), Vec::new());
        for (p, &d) in hints.iter().enumerate() {
            if is_valid(d) {
                rows.push((p / width) as i64);
                cols.push((p % width) as i64);
                values.push(f64::from(d));
            }
        }
        let pixels = height * width;
        let pixel = |i: usize| (rows[i] as usize) * width + cols[i] as usize;
        let colours: Vec<f64> = (0..values.len())
            .flat_map(|i| (0..channels).map(move |c| (c, i)))
            .map(|(c, i)| colours[c * pixels + pixel(i)])
            .collect();
        let log_guide = (0..values.len())
            .map(|i| log_guide.map_or(f64::NAN, |g| g[pixel(i)]))
            .collect();
        let (grid_rows, grid_cols) = (height.div_ceil(cell), width.div_ceil(cell));
        let cell_of = |i: usize| (rows[i] as usize / cell) * grid_cols + cols[i] as usize / cell;
        let mut start = vec![0usize; grid_rows * grid_cols + 1];
        for i in 0..values.len() {
            start[cell_of(i) + 1] += 1;
        }
        for i in 0..grid_rows * grid_cols {
            start[i + 1] += start[i];
        }
        let mut next = start.clone();
        // Members in cell order (a counting sort), each cell's in row-major order.
        let mut members = vec![Member::default(); values.len()];
        for i in 0..values.len() {
            let c = cell_of(i);
            members[next[c]] = Member {
                row: rows[i],
                col: cols[i],
                index: i as u32,
            };
            next[c] += 1;
        }
        Self {
            rows,
            cols,
            values,
            colours,
            log_guide,
            cell,
            grid_rows,
            grid_cols,
            start,
            members,
        }
    }

    /// Offers the hints of the grid cells `gx0 ..= gx1` of grid row `gy` (both within the
    /// grid) to `best`, the `k` nearest of pixel `(v, u)` so far, ascending.
    #[inline(always)]
    fn offer_cells(
        &self,
        gy: usize,
        (gx0, gx1): (usize, usize),
        (v, u): (i64, i64),
        k: usize,
        best: &mut Vec<Key>,
    ) {
        // The cells of a grid row are consecutive, and so are their members.
        let first = gy * self.grid_cols;
        let members = &self.members[self.start[first + gx0]..self.start[first + gx1 + 1]];
        for m in members {
            let (dv, du) = (m.row - v, m.col - u);
            let key = key(dv * dv + du * du, m.index);
            if best.len() == k {
                if key >= best[k - 1] {
                    continue;
                }
                best.pop();
            }
            // Insertion from the back: `best` is short, and a call to memmove costs more.
            best.push(key);
            let mut j = best.len() - 1;
            while j > 0 && best[j - 1] > key {
                best[j] = best[j - 1];
                j -= 1;
            }
            best[j] = key;
        }
    }

    /// The `k` nearest hints of pixel `(v, u)` into `best` as [`Key`]s, ascending (see the
    /// module docs for the order).
    fn nearest(&self, v: i64, u: i64, k: usize, best: &mut Vec<Key>) {
        best.clear();
        let c = self.cell as i64;
        let (cy, cx) = (v / c, u / c);
        let (rows, cols) = (self.grid_rows as i64, self.grid_cols as i64);
        let reach = rows.max(cols);
        // Pixels from (v, u) to the nearest pixel outside the cells of rings < ring + 1.
        let margin = (u - cx * c)
            .min(v - cy * c)
            .min((cx + 1) * c - 1 - u)
            .min((cy + 1) * c - 1 - v)
            + 1;
        for ring in 0..=reach {
            // Every hint of ring `ring` or beyond is at least (ring - 1) c + margin px away.
            if ring > 0 && best.len() == k {
                let bound = (ring - 1) * c + margin;
                if unkey(best[k - 1]).0 < bound * bound {
                    break;
                }
            }
            // The ring's cells inside the grid: its top and bottom rows whole, its side
            // columns between them, row by row (the order does not change the result).
            let (gx0, gx1) = ((cx - ring).max(0), (cx + ring).min(cols - 1));
            for gy in (cy - ring).max(0)..=(cy + ring).min(rows - 1) {
                if (gy - cy).abs() == ring {
                    self.offer_cells(gy as usize, (gx0 as usize, gx1 as usize), (v, u), k, best);
                } else {
                    for gx in [cx - ring, cx + ring] {
                        if (0..cols).contains(&gx) {
                            let gx = gx as usize;
                            self.offer_cells(gy as usize, (gx, gx), (v, u), k, best);
                        }
                    }
                }
            }
        }
    }
}

/// The solution's first component of the symmetric 3x3 system `m a = r` by Gaussian
/// elimination with partial pivoting; `None` when a pivot is 0 or not finite.
fn solve_first(mut m: [[f64; 3]; 3], mut r: [f64; 3]) -> Option<f64> {
    for col in 0..3 {
        let pivot = (col..3)
            .max_by(|&a, &b| m[a][col].abs().total_cmp(&m[b][col].abs()))
            .unwrap_or(col);
        m.swap(col, pivot);
        r.swap(col, pivot);
        let p = m[col][col];
        if !(p.abs() > 0.0 && p.is_finite()) {
            return None;
        }
        let (pivot_row, pivot_r) = (m[col], r[col]);
        for (row, ri) in m.iter_mut().zip(r.iter_mut()).skip(col + 1) {
            let f = row[col] / p;
            for (x, &y) in row.iter_mut().zip(&pivot_row).skip(col) {
                *x -= f * y;
            }
            *ri -= f * pivot_r;
        }
    }
    let a2 = r[2] / m[2][2];
    let a1 = (r[1] - m[1][2] * a2) / m[1][1];
    let a0 = (r[0] - m[0][1] * a1 - m[0][2] * a2) / m[0][0];
    a0.is_finite().then_some(a0)
}

/// What one pixel's fit reads: the sample's hints, colours and guide, and the settings.
struct Fit<'a> {
    hints: &'a Hints,
    colours: &'a [f64],
    log_guide: Option<&'a [f64]>,
    channels: usize,
    pixels: usize,
    spacing: f64,
    /// `-1 / (2 (spatial s)^2)`, `-1 / (2 color^2)`, `-1 / (2 guide_sigma^2)`.
    spatial_rate: f64,
    colour_rate: f64,
    guide_rate: f64,
    ridge: f64,
    range: (f64, f64),
}

impl Fit<'_> {
    /// The fitted depth at pixel `p` = `(v, u)` from its neighbours `best`.
    fn at(&self, p: usize, (v, u): (i64, i64), best: &[Key]) -> f64 {
        let h = self.hints;
        let lp = self.log_guide.map_or(f64::NAN, |g| g[p]);
        let mut weights = [0.0f64; 64];
        let mut heap;
        let weights: &mut [f64] = if best.len() <= 64 {
            &mut weights[..best.len()]
        } else {
            heap = vec![0.0; best.len()];
            &mut heap
        };
        let mut total = 0.0;
        for (w, &neighbour) in weights.iter_mut().zip(best) {
            let (d2, i) = unkey(neighbour);
            let gap: f64 = (0..self.channels)
                .map(|c| {
                    let d = h.colours[i * self.channels + c] - self.colours[c * self.pixels + p];
                    d * d
                })
                .sum();
            let mut exponent = self.spatial_rate * d2 as f64 + self.colour_rate * gap;
            let lq = h.log_guide[i];
            if lq.is_finite() && lp.is_finite() {
                exponent += self.guide_rate * (lq - lp) * (lq - lp);
            }
            *w = exponent.exp() + 1e-12;
            total += *w;
        }
        let (mut m, mut r) = ([[0.0f64; 3]; 3], [0.0f64; 3]);
        let mut mean = 0.0;
        for (&w, &neighbour) in weights.iter().zip(best) {
            let (_, i) = unkey(neighbour);
            let w = w / total;
            let x = (h.cols[i] - u) as f64 / self.spacing;
            let y = (h.rows[i] - v) as f64 / self.spacing;
            let z = h.values[i];
            let row = [1.0, x, y];
            for a in 0..3 {
                for b in a..3 {
                    m[a][b] += w * row[a] * row[b];
                }
                r[a] += w * row[a] * z;
            }
            mean += w * z;
        }
        m[1][1] += self.ridge;
        m[2][2] += self.ridge;
        (m[1][0], m[2][0], m[2][1]) = (m[0][1], m[0][2], m[1][2]);
        let value = solve_first(m, r).unwrap_or(mean);
        value.clamp(self.range.0, self.range.1)
    }
}

/// Rows per parallel task.
const FILL_ROWS: usize = 8;

/// Fills each `[height, width]` map of `input.hints` (see the module docs) into `out`
/// (`[batch, height, width]`); `dims.views` must be 1.
pub fn bilateral_fill(
    input: FillInput<'_>,
    dims: Dims,
    params: &FillParams,
    exec: Exec,
    out: &mut [f32],
) -> Result<(), HintError> {
    dims.validate("hints")?;
    params.validate()?;
    if dims.views != 1 {
        return Err(HintError::Size {
            arg: "hints",
            problem: format!("expected one map per sample, got {} views", dims.views),
        });
    }
    if input.channels == 0 {
        return Err(parameter("image", "at least one channel", 0));
    }
    let n = dims.pixels();
    check_len("hints", input.hints, dims.batch * n)?;
    let image_len = dims.batch * n * input.channels;
    check_len("image", input.image, image_len)?;
    check_colours(input.image, input.channels, dims)?;
    if let Some(g) = input.guide {
        check_len("guide", g, dims.batch * n)?;
    }
    check_len("out", out, dims.batch * n)?;
    for b in 0..dims.batch {
        let hints = &input.hints[b * n..(b + 1) * n];
        let image = &input.image[b * n * input.channels..(b + 1) * n * input.channels];
        let guide = input.guide.map(|g| &g[b * n..(b + 1) * n]);
        fill_one(
            hints,
            image,
            input.channels,
            guide,
            dims,
            params,
            exec,
            &mut out[b * n..(b + 1) * n],
        );
    }
    Ok(())
}

/// Refuses an image with a NaN or infinite value: its colour weights would make every fit
/// that sees the pixel NaN, silently.
fn check_colours(image: &[f32], channels: usize, dims: Dims) -> Result<(), HintError> {
    match image.iter().position(|c| !c.is_finite()) {
        None => Ok(()),
        Some(i) => {
            let n = dims.pixels();
            let (sample, channel, pixel) = (i / (n * channels), (i / n) % channels, i % n);
            Err(HintError::Value {
                arg: "image",
                problem: format!(
                    "expected finite colours, got {} at sample {sample}, channel {channel}, \
                     row {}, column {}",
                    image[i],
                    pixel / dims.width,
                    pixel % dims.width
                ),
            })
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn fill_one(
    hints: &[f32],
    image: &[f32],
    channels: usize,
    guide: Option<&[f32]>,
    dims: Dims,
    params: &FillParams,
    exec: Exec,
    out: &mut [f32],
) {
    let (height, width) = (dims.height, dims.width);
    let count = hints.iter().filter(|&&d| is_valid(d)).count();
    if count == 0 {
        out.fill(0.0);
        return;
    }
    let colours = if params.color_window > 1 {
        box_mean(image, channels, height, width, params.color_window)
    } else {
        image.iter().map(|&c| f64::from(c)).collect()
    };
    let log_guide: Option<Vec<f64>> = guide.map(|g| {
        g.iter()
            .map(|&d| {
                if is_valid(d) {
                    f64::from(d).ln()
                } else {
                    f64::NAN
                }
            })
            .collect()
    });
    let spacing = ((height * width) as f64 / count as f64).sqrt();
    let cell = (spacing.floor() as usize).max(1);
    let set = Hints::new(
        hints,
        &colours,
        channels,
        log_guide.as_deref(),
        (height, width),
        cell,
    );
    let range = set
        .values
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &z| {
            (lo.min(z), hi.max(z))
        });
    let scale = params.spatial * spacing;
    let fit = Fit {
        hints: &set,
        colours: &colours,
        log_guide: log_guide.as_deref(),
        channels,
        pixels: height * width,
        spacing,
        spatial_rate: -0.5 / (scale * scale),
        colour_rate: -0.5 / (params.color * params.color),
        guide_rate: -0.5 / (params.guide_sigma * params.guide_sigma),
        ridge: params.ridge,
        range,
    };
    let k = params.neighbors.min(count);
    for_each_chunk(exec, out, FILL_ROWS * width, |task, rows| {
        let mut best = Vec::with_capacity(k + 1);
        for (j, o) in rows.iter_mut().enumerate() {
            let p = task * FILL_ROWS * width + j;
            if is_valid(hints[p]) {
                *o = hints[p];
                continue;
            }
            let (v, u) = ((p / width) as i64, (p % width) as i64);
            set.nearest(v, u, k, &mut best);
            *o = fit.at(p, (v, u), &best) as f32;
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dims(height: usize, width: usize) -> Dims {
        Dims {
            batch: 1,
            views: 1,
            height,
            width,
        }
    }

    fn params() -> FillParams {
        FillParams {
            neighbors: 12,
            spatial: 0.4,
            color: 0.15,
            ridge: 0.0,
            color_window: 1,
            guide_sigma: 0.07,
        }
    }

    fn fill(
        hints: &[f32],
        image: &[f32],
        guide: Option<&[f32]>,
        d: Dims,
        p: &FillParams,
    ) -> Vec<f32> {
        let mut out = vec![0.0; hints.len()];
        let input = FillInput {
            hints,
            image,
            channels: image.len() / hints.len(),
            guide,
        };
        bilateral_fill(input, d, p, Exec::Serial, &mut out).unwrap();
        out
    }

    /// The k nearest by brute force: every hint sorted by (squared distance, index).
    #[test]
    fn nearest_matches_a_full_sort() {
        let (h, w) = (23, 31);
        let mut hints = vec![0.0f32; h * w];
        let mut state = 7u64;
        for _ in 0..40 {
            state = crate::rng::derive_seed(state, &[1]);
            hints[(state % (h * w) as u64) as usize] = 1.0;
        }
        let colours = vec![0.0; h * w];
        for cell in [1, 2, 5, 40] {
            let set = Hints::new(&hints, &colours, 1, None, (h, w), cell);
            let n = set.values.len();
            let mut best = Vec::new();
            // Every pixel, so that every pruned cell and ring bound is met at some distance.
            for (v, u) in (0..h as i64).flat_map(|v| (0..w as i64).map(move |u| (v, u))) {
                for k in [1, 4, 12, n] {
                    set.nearest(v, u, k, &mut best);
                    let mut all: Vec<(i64, usize)> = (0..n)
                        .map(|i| {
                            let (dv, du) = (set.rows[i] - v, set.cols[i] - u);
                            (dv * dv + du * du, i)
                        })
                        .collect();
                    all.sort();
                    let got: Vec<(i64, usize)> = best.iter().map(|&b| unkey(b)).collect();
                    assert_eq!(got, all[..k], "cell {cell}, pixel ({v}, {u}), k {k}");
                }
            }
        }
    }

    #[test]
    fn exact_on_a_plane_and_across_a_colour_edge() {
        let (h, w) = (20, 32);
        let plane = |v: usize, u: usize| 2.0 + 0.01 * u as f32 - 0.02 * v as f32;
        let mut hints = vec![0.0f32; h * w];
        for v in (1..h).step_by(4) {
            for u in (1..w).step_by(4) {
                hints[v * w + u] = plane(v, u);
            }
        }
        let grey = vec![0.5f32; 3 * h * w];
        let got = fill(&hints, &grey, None, dims(h, w), &params());
        for v in 1..18 {
            for u in 1..30 {
                let want = plane(v, u);
                assert!((got[v * w + u] - want).abs() < 2e-5 * want, "({v}, {u})");
            }
        }
        // Two walls at 1 and 2 meeting at column 16: told apart by colour, or by the guide alone.
        let wall = |p: usize| if p % w < 16 { 1.0f32 } else { 2.0 };
        let depth: Vec<f32> = (0..h * w).map(wall).collect();
        let sparse: Vec<f32> = (0..h * w)
            .map(|p| {
                if (p / w) % 4 == 1 && (p % w) % 4 == 1 {
                    depth[p]
                } else {
                    0.0
                }
            })
            .collect();
        let colour: Vec<f32> = (0..3 * h * w)
            .map(|i| if depth[i % (h * w)] == 1.0 { 0.1 } else { 0.9 })
            .collect();
        let p = FillParams {
            ridge: 0.01,
            ..params()
        };
        assert_eq!(fill(&sparse, &colour, None, dims(h, w), &p), depth);
        let guide: Vec<f32> = depth.iter().map(|d| 1.3 * d).collect();
        assert_eq!(fill(&sparse, &grey, Some(&guide), dims(h, w), &p), depth);
        let blind = fill(&sparse, &grey, None, dims(h, w), &p);
        assert!(blind.iter().zip(&depth).any(|(a, b)| (a - b).abs() > 0.2));
    }

    #[test]
    fn no_hint_one_hint_and_errors() {
        let d = dims(4, 5);
        let grey = vec![0.5f32; 60];
        assert_eq!(fill(&[0.0; 20], &grey, None, d, &params()), vec![0.0; 20]);
        let mut one = vec![0.0f32; 20];
        one[7] = 1.5;
        let p = FillParams {
            ridge: 0.01,
            ..params()
        };
        assert_eq!(fill(&one, &grey, None, d, &p), vec![1.5; 20]);
        let mut out = vec![0.0; 20];
        let input = FillInput {
            hints: &one,
            image: &grey[..50],
            channels: 3,
            guide: None,
        };
        let err = bilateral_fill(input, d, &p, Exec::Serial, &mut out).unwrap_err();
        assert_eq!(
            err.to_string(),
            "image: expected 60 elements for the given sizes, got 50"
        );
        let bad = FillParams {
            color_window: 2,
            ..p
        };
        let input = FillInput {
            image: &grey,
            ..input
        };
        let err = bilateral_fill(input, d, &bad, Exec::Serial, &mut out).unwrap_err();
        assert!(err
            .to_string()
            .starts_with("color_window: expected an odd integer"));
        // A NaN colour is named where it is (channel 1, pixel 13 = row 2, column 3).
        let mut stained = grey.clone();
        stained[20 + 13] = f32::NAN;
        let input = FillInput {
            image: &stained,
            ..input
        };
        let err = bilateral_fill(input, d, &p, Exec::Serial, &mut out).unwrap_err();
        assert_eq!(
            err.to_string(),
            "image: expected finite colours, got NaN at sample 0, channel 1, row 2, column 3"
        );
    }

    #[test]
    fn serial_and_parallel_agree_to_the_bit() {
        let (h, w) = (37, 41);
        let mut hints = vec![0.0f32; h * w];
        let mut image = vec![0.0f32; 3 * h * w];
        let mut state = 3u64;
        for (i, c) in image.iter_mut().enumerate() {
            *c = ((i * 7919) % 101) as f32 / 100.0;
        }
        for i in 0..60 {
            state = crate::rng::derive_seed(state, &[i]);
            hints[(state % (h * w) as u64) as usize] = 1.0 + (state % 1000) as f32 / 500.0;
        }
        let p = FillParams {
            color_window: 3,
            ridge: 0.01,
            ..params()
        };
        let input = FillInput {
            hints: &hints,
            image: &image,
            channels: 3,
            guide: Some(&image[..h * w]),
        };
        let (mut a, mut b) = (vec![0.0; h * w], vec![0.0; h * w]);
        bilateral_fill(input, dims(h, w), &p, Exec::Serial, &mut a).unwrap();
        bilateral_fill(input, dims(h, w), &p, Exec::Parallel, &mut b).unwrap();
        assert_eq!(a, b);
    }
}
