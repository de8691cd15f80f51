//! Occlusion filtering of an aggregated reference map.
//!
//! Clean mode (`filter_clean`) tests every projected hint `p` (depth `d_p`, measured by
//! source camera `s`); the reference's own hints are direct measurements and are never
//! removed. All tests see the unfiltered map, so the result does not depend on the order in
//! which hints are visited.
//!
//! 1. **Angle test** (Zhao et al., as intended): `p` is occluded when a neighbour `q` in the
//!    `window x window` box is nearer by more than the gap,
//!    `d_p - d_q > max(min_depth_gap, relative_depth_gap * d_p)`, and the order of `p` and `q`
//!    in the reference image (column, row) disagrees with their order in azimuth or elevation
//!    about the centre of camera `s` (directions in the reference camera's axes, from the
//!    sub-pixel positions of both hints).
//! 2. **Surface test** ([`SurfaceParams`], scale-free): `p` must lie on the surface that the
//!    reference view's own hints describe around it. The reference hints `q` in the
//!    `surface.window` box within `gate` of `p` (`|d_p - d_q| <= gate * max(d_p, d_q)`) are
//!    taken as samples of `p`'s surface; a plane in inverse depth (exact for planar surfaces
//!    under a pinhole camera) is fitted to them by least squares with weights
//!    `1 / (1 + |o|^2 / sigma^2)` (`o` the pixel offset from `p`), or their weighted mean when
//!    fewer than 3 or too close to a line (smallest eigenvalue of the weighted covariance of
//!    their offsets below `min_extent` px^2, or a singular covariance). `p` is removed when
//!    `|d_p * fit(p) - 1| > tolerance + spread_factor * spread`, with `fit(p)` the fitted
//!    inverse depth at `p`'s sub-pixel position and `spread` the fit's weighted RMS residual
//!    relative to the mean inverse depth (a rough surface earns a looser test). A window that
//!    holds reference hints but none within the gate removes `p` (nothing it sees supports
//!    `p`); a window without reference hints leaves `p` untested.
//!
//! The fit's sums run over the window column by column (left to right), top to bottom within
//! a column, and `tests/hints_reference.py` sums in the same order, so the two agree to the
//! bit. Windows hold at most 63 rows: the sweep keeps one bit per window row.
//!
//! Reference mode ([`filter_reference`]) is the authors' port of Zhao's `outlier_removal_mask`.

use rayon::prelude::*;

use crate::bits::{byte_mask, Band, MAX_WINDOW};
use crate::camera::{Camera, Projector};
use crate::dims::Exec;
use crate::error::{parameter, HintError};
use crate::map::{HintMap, Hit};

/// Parameters of the surface test (clean mode; see the module docs). All but `window`,
/// `sigma` and `min_extent` are fractions of depth, so one setting serves every scene unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceParams {
    /// Side of the square neighbourhood searched for reference hints, odd, 1 ..= 63.
    pub window: usize,
    /// Reference hints within this fraction of `d_p` are samples of `p`'s surface.
    pub gate: f64,
    /// Largest relative disagreement with the fitted surface on a smooth surface.
    pub tolerance: f64,
    /// How much the fit's relative RMS residual widens the tolerance.
    pub spread_factor: f64,
    /// Distance (pixels) at which a reference hint weighs half as much as one next to `p`.
    pub sigma: f64,
    /// Smallest weighted covariance eigenvalue (pixels^2) of the samples' offsets for a plane
    /// fit; below it (or with fewer than 3 samples) the weighted mean is used.
    pub min_extent: f64,
}

impl Default for SurfaceParams {
    /// Measured on ICL-NUIM (exact depth) and HoloLens (sensor depth) with
    /// `bench/hint_quality.py`: 15 px window, 10 % gate, 1.5 % tolerance widened by half the
    /// residual spread, 3 px weighting, plane when the samples span half a pixel across.
    fn default() -> Self {
        Self {
            window: 15,
            gate: 0.10,
            tolerance: 0.015,
            spread_factor: 0.5,
            sigma: 3.0,
            min_extent: 0.25,
        }
    }
}

/// Parameters of the occlusion filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterParams {
    /// Side of the square neighbourhood of the angle test, odd, 1 ..= 63.
    pub window: usize,
    /// Absolute depth gap in depth units (reference mode: Zhao's epsilon).
    pub min_depth_gap: f64,
    /// Relative depth gap, a fraction of the farther depth (clean mode only).
    pub relative_depth_gap: f64,
    /// The surface test (clean mode); `None` runs the angle test alone.
    pub surface: Option<SurfaceParams>,
}

fn check_window(arg: &'static str, window: usize) -> Result<(), HintError> {
    if window == 0 || window.is_multiple_of(2) || window > MAX_WINDOW {
        return Err(parameter(arg, "an odd integer in [1, 63] (e.g. 7)", window));
    }
    Ok(())
}

fn check_fraction(arg: &'static str, v: f64) -> Result<(), HintError> {
    if !(0.0..1.0).contains(&v) {
        return Err(parameter(arg, "a fraction of depth in [0, 1)", v));
    }
    Ok(())
}

fn check_finite(arg: &'static str, v: f64, expected: &'static str) -> Result<(), HintError> {
    if !(v >= 0.0 && v.is_finite()) {
        return Err(parameter(arg, expected, v));
    }
    Ok(())
}

impl SurfaceParams {
    pub fn validate(&self) -> Result<(), HintError> {
        check_window("surface_window", self.window)?;
        check_fraction("surface_gate", self.gate)?;
        check_fraction("surface_tolerance", self.tolerance)?;
        check_finite(
            "surface_spread_factor",
            self.spread_factor,
            "a finite number >= 0",
        )?;
        if !(self.sigma > 0.0 && self.sigma.is_finite()) {
            return Err(parameter(
                "surface_sigma",
                "a finite distance > 0 in pixels",
                self.sigma,
            ));
        }
        check_finite(
            "surface_min_extent",
            self.min_extent,
            "a finite number >= 0 in pixels^2",
        )
    }

    /// The [`OffsetTerms`] of every offset `(ox, oy)` of the window, at index
    /// `(ox + r) * window + oy + r`, with the weight `1 / (1 + (ox^2 + oy^2) / sigma^2)`.
    fn offset_terms(&self) -> Vec<OffsetTerms> {
        let r = (self.window / 2) as i64;
        let s2 = self.sigma * self.sigma;
        (-r..=r)
            .flat_map(|ox| {
                (-r..=r).map(move |oy| {
                    let w = 1.0 / (1.0 + ((ox * ox + oy * oy) as f64) / s2);
                    OffsetTerms::new(w, ox as f64, oy as f64)
                })
            })
            .collect()
    }
}

impl FilterParams {
    /// The defaults of clean mode: 7x7 angle test with a 2 % relative gap, no absolute gap,
    /// and the default surface test.
    pub fn clean_default() -> Self {
        Self {
            window: 7,
            min_depth_gap: 0.0,
            relative_depth_gap: 0.02,
            surface: Some(SurfaceParams::default()),
        }
    }

    /// The authors' setting: 7x7 window, epsilon 3 raw depth units.
    pub fn reference_default() -> Self {
        Self {
            window: 7,
            min_depth_gap: 3.0,
            relative_depth_gap: 0.0,
            surface: None,
        }
    }

    pub fn validate(&self) -> Result<(), HintError> {
        check_window("window", self.window)?;
        check_finite(
            "min_depth_gap",
            self.min_depth_gap,
            "a finite number >= 0 in depth units",
        )?;
        check_fraction("relative_depth_gap", self.relative_depth_gap)?;
        self.surface
            .as_ref()
            .map_or(Ok(()), SurfaceParams::validate)
    }
}

#[inline]
fn back_project(k_inv: &[[f64; 3]; 3], x: f64, y: f64, d: f64) -> [f64; 3] {
    [
        (k_inv[0][0] * x + k_inv[0][1] * y + k_inv[0][2]) * d,
        (k_inv[1][0] * x + k_inv[1][1] * y + k_inv[1][2]) * d,
        (k_inv[2][0] * x + k_inv[2][1] * y + k_inv[2][2]) * d,
    ]
}

fn rows3(m: &nalgebra::Matrix3<f64>) -> [[f64; 3]; 3] {
    [
        [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
        [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
        [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
    ]
}

/// Whether the order of `p` and `q` in the image (`du = u_p - u_q`, `dv = v_p - v_q`) disagrees
/// with the order of directions `a` (to p) and `b` (to q) in azimuth or elevation.
#[inline]
fn order_disagrees(du: i64, dv: i64, a: [f64; 3], b: [f64; 3]) -> bool {
    let cx = a[0] * b[2] - a[2] * b[0];
    let ha = (a[0] * a[0] + a[2] * a[2]).sqrt();
    let hb = (b[0] * b[0] + b[2] * b[2]).sqrt();
    let cy = a[1] * hb - ha * b[1];
    // Both orders at once, without branches: the outcomes are as good as random where views
    // disagree, so a branch per comparison would be mispredicted half the time.
    ((du > 0) & (cx < 0.0))
        | ((du < 0) & (cx > 0.0))
        | ((dv > 0) & (cy < 0.0))
        | ((dv < 0) & (cy > 0.0))
}

/// Two f64 lanes, added and multiplied lane by lane: one SSE2 instruction on x86-64 (where
/// SSE2 is always there), two scalar operations elsewhere; the same bits either way.
#[derive(Clone, Copy)]
struct Pair(
    #[cfg(target_arch = "x86_64")] core::arch::x86_64::__m128d,
    #[cfg(not(target_arch = "x86_64"))] [f64; 2],
);

#[cfg(target_arch = "x86_64")]
impl Pair {
    #[inline(always)]
    fn new(a: f64, b: f64) -> Self {
        // SAFETY (this and the others): SSE2 is part of the x86-64 baseline.
        Self(unsafe { core::arch::x86_64::_mm_set_pd(b, a) })
    }
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        Self(unsafe { core::arch::x86_64::_mm_add_pd(self.0, o.0) })
    }
    #[inline(always)]
    fn scale(self, z: f64) -> Self {
        Self(unsafe { core::arch::x86_64::_mm_mul_pd(self.0, core::arch::x86_64::_mm_set1_pd(z)) })
    }
    /// `(self.0, o.0)`: the first lanes of both.
    #[inline(always)]
    fn firsts(self, o: Self) -> Self {
        Self(unsafe { core::arch::x86_64::_mm_unpacklo_pd(self.0, o.0) })
    }
    #[inline(always)]
    fn lanes(self) -> [f64; 2] {
        let mut out = [0.0; 2];
        unsafe { core::arch::x86_64::_mm_storeu_pd(out.as_mut_ptr(), self.0) };
        out
    }
}

#[cfg(not(target_arch = "x86_64"))]
impl Pair {
    #[inline(always)]
    fn new(a: f64, b: f64) -> Self {
        Self([a, b])
    }
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        Self([self.0[0] + o.0[0], self.0[1] + o.0[1]])
    }
    #[inline(always)]
    fn scale(self, z: f64) -> Self {
        Self([self.0[0] * z, self.0[1] * z])
    }
    #[inline(always)]
    fn firsts(self, o: Self) -> Self {
        Self([self.0[0], o.0[0]])
    }
    #[inline(always)]
    fn lanes(self) -> [f64; 2] {
        self.0
    }
}

impl Default for Pair {
    fn default() -> Self {
        Self::new(0.0, 0.0)
    }
}

/// Weighted sums of the surface samples `(offset x, offset y, inverse depth z)`, in lane pairs
/// `(w, x), (y, xx), (xy, yy)` and `(z, xz), (yz, zz)` (e.g. `xz` is the sum of `w * x * z`).
/// Each sum adds its terms in sample order, so pairing them changes no bit.
#[derive(Default)]
struct Moments {
    count: u32,
    offsets: [Pair; 3],
    depths: [Pair; 2],
}

/// The terms of a surface sample that depend on its offset `(ox, oy)` and weight `w` alone,
/// paired as `(w, w ox), (w oy, (w ox) ox), ((w ox) oy, (w oy) oy)`, computed once per offset.
#[derive(Clone, Copy)]
struct OffsetTerms([Pair; 3]);

impl OffsetTerms {
    fn new(w: f64, ox: f64, oy: f64) -> Self {
        let (wx, wy) = (w * ox, w * oy);
        Self([
            Pair::new(w, wx),
            Pair::new(wy, wx * ox),
            Pair::new(wx * oy, wy * oy),
        ])
    }
}

impl Moments {
    /// Adds the sample of inverse depth `z` at the offset of `terms`.
    #[inline(always)]
    fn add(&mut self, terms: &OffsetTerms, z: f64) {
        self.count += 1;
        let [a, b, c] = terms.0;
        self.offsets[0] = self.offsets[0].add(a);
        self.offsets[1] = self.offsets[1].add(b);
        self.offsets[2] = self.offsets[2].add(c);
        // (w z, wx z), then (wy z, (w z) z).
        let first = a.scale(z);
        self.depths[0] = self.depths[0].add(first);
        self.depths[1] = self.depths[1].add(b.firsts(first).scale(z));
    }

    /// Relative disagreement `|d_p * fit(p) - 1|` of depth `dp` at offset `(dx, dy)` from the
    /// window centre, and the fit's relative spread (see the module docs). Needs `count > 0`.
    #[cfg(test)]
    fn deviation(&self, dp: f64, dx: f64, dy: f64, min_extent: f64) -> (f64, f64) {
        let fit = self.fit(dp, dx, dy, min_extent);
        (fit.deviation(), fit.spread())
    }

    /// The fit at depth `dp`, offset `(dx, dy)` from the window centre (see [`Fit`]). Needs
    /// `count > 0`.
    ///
    /// Without a division: the weighted covariances are kept multiplied by `w^2` (`c_ab =
    /// w ab - a b`), which leaves the plane's slopes `(n_x, n_y) / det` unchanged, and the fitted
    /// inverse depth is kept multiplied by `w det` (`w` alone for the mean). Only a hint outside
    /// the tolerance ([`Fit::within`]) needs the divisions of [`Fit::deviation`] and
    /// [`Fit::spread`].
    #[inline(always)]
    fn fit(&self, dp: f64, dx: f64, dy: f64, min_extent: f64) -> Fit {
        let ([w, x], [y, xx], [xy, yy]) = (
            self.offsets[0].lanes(),
            self.offsets[1].lanes(),
            self.offsets[2].lanes(),
        );
        let ([z, xz], [yz, zz]) = (self.depths[0].lanes(), self.depths[1].lanes());
        let cxx = w * xx - x * x;
        let cxy = w * xy - x * y;
        let cyy = w * yy - y * y;
        let cxz = w * xz - x * z;
        let cyz = w * yz - y * z;
        let half = (cxx - cyy) * 0.5;
        let smallest = (cxx + cyy) * 0.5 - (half * half + cxy * cxy).sqrt();
        let det = cxx * cyy - cxy * cxy;
        let plane = self.count >= 3 && smallest >= min_extent * (w * w) && det > 0.0;
        let (nx, ny, scale) = if plane {
            (cyy * cxz - cxy * cyz, cxx * cyz - cxy * cxz, det)
        } else {
            (0.0, 0.0, 1.0)
        };
        // `norm` times the fitted inverse depth at p.
        let norm = w * scale;
        let scaled = z * scale + nx * (w * dx - x) + ny * (w * dy - y);
        Fit {
            error: (dp * scaled - norm).abs(),
            norm,
            w,
            z,
            zz,
            nx,
            ny,
            scale,
            cxz,
            cyz,
        }
    }
}

/// A fit of [`Moments::fit`]: `error / norm` is `|d_p * fit(p) - 1|`; the rest is what its
/// spread needs, computed only when asked ([`Fit::spread`]).
struct Fit {
    error: f64,
    norm: f64,
    w: f64,
    z: f64,
    zz: f64,
    nx: f64,
    ny: f64,
    scale: f64,
    cxz: f64,
    cyz: f64,
}

impl Fit {
    /// Whether `error <= tolerance * norm`, i.e. the deviation is within `tolerance`, without
    /// dividing (the test a hint must fail before [`Fit::deviation`] is compared).
    #[inline(always)]
    fn within(&self, tolerance: f64) -> bool {
        self.error <= tolerance * self.norm
    }

    /// The relative disagreement `|d_p * fit(p) - 1|`.
    #[inline(always)]
    fn deviation(&self) -> f64 {
        self.error / self.norm
    }

    /// The fit's weighted RMS residual relative to the mean inverse depth (>= 0, inf or NaN):
    /// `sqrt(c_zz - b_x c_xz - b_y c_yz) / z` with the `w^2`-scaled covariances.
    #[inline(always)]
    fn spread(&self) -> f64 {
        let czz = self.w * self.zz - self.z * self.z;
        let (bx, by) = (self.nx / self.scale, self.ny / self.scale);
        // `f64::max` ignores a NaN operand (numpy's `fmax`).
        let residual = (czz - bx * self.cxz - by * self.cyz).max(0.0);
        residual.sqrt() / self.z
    }
}

/// What the clean filter needs for one sample.
struct Clean<'m, 'a> {
    map: &'m HintMap<'a>,
    k_inv: [[f64; 3]; 3],
    /// Camera centres in reference coordinates, by view.
    centres: Vec<[f64; 3]>,
    params: FilterParams,
    /// [`SurfaceParams::offset_terms`] of the surface test, if it runs.
    offset_terms: Vec<OffsetTerms>,
}

/// A [`Band`] kept on the rows `v - r ..= v + r` (clipped to the map) of the row `v` being
/// swept; `lo .. hi` are the rows it holds. `samples` holds, for the reference hint at (row `y`,
/// column `u`) of a row in the band, its depth `d` and inverse depth `1 / d` in f64, at index
/// `(y & mask) * width + u` (a ring of at least `2 r + 1` rows; other entries are stale), so
/// that the surface test divides once per reference hint, not once per visit.
struct Sweep {
    band: Band,
    samples: Vec<[f64; 2]>,
    mask: usize,
    width: usize,
    r: usize,
    lo: usize,
    hi: usize,
}

impl Sweep {
    fn new(width: usize, r: usize, start: usize) -> Self {
        let lo = start.saturating_sub(r);
        let slots = (2 * r + 1).next_power_of_two();
        Self {
            band: Band::new(width),
            samples: vec![[0.0; 2]; slots * width],
            mask: slots - 1,
            width,
            r,
            lo,
            hi: lo,
        }
    }

    /// Moves the band to row `v` of a map of `height` rows; `row(band, samples, y, insert)`
    /// inserts or removes the hints of row `y`, and on insertion writes their [`Sweep`]
    /// samples into `samples` (the ring's row of `y`).
    fn advance(
        &mut self,
        v: usize,
        height: usize,
        mut row: impl FnMut(&mut Band, &mut [[f64; 2]], usize, bool),
    ) {
        let (lo, hi) = (v.saturating_sub(self.r), (v + self.r + 1).min(height));
        let w = self.width;
        while self.hi < hi {
            let slot = self.hi & self.mask;
            let samples = &mut self.samples[slot * w..(slot + 1) * w];
            row(&mut self.band, samples, self.hi, true);
            self.hi += 1;
        }
        while self.lo < lo {
            row(&mut self.band, &mut [], self.lo, false);
            self.lo += 1;
        }
    }

    /// The [`Sweep`] sample `[d, 1 / d]` of the reference hint at (row `y`, column `u`), a row
    /// of the band.
    #[inline(always)]
    fn sample(&self, y: usize, u: usize) -> [f64; 2] {
        self.samples[(y & self.mask) * self.width + u]
    }
}

/// Columns `(start, end)` of the `2 r + 1` wide window around column `u` of a map `width` wide.
#[inline]
fn columns(u: usize, r: usize, width: usize) -> (usize, usize) {
    (u.saturating_sub(r), (u + r + 1).min(width))
}

/// Bit `j` set when `row[u0 + j]` is in `(0, below)`, for the columns `u0 .. u1` (at most
/// 63), without branches (eight at a time where eight can be read, see [`byte_mask`]).
#[inline(always)]
fn below_mask(row: &[f32], (u0, u1): (usize, usize), below: f32) -> u64 {
    let test = |d: f32| u8::from((d > 0.0) & (d < below));
    let mut mask = 0u64;
    let mut u = u0;
    while u < u1 {
        let block: Option<&[f32; 8]> = row.get(u..u + 8).and_then(|b| b.try_into().ok());
        let bits = match block {
            Some(block) => byte_mask(block.map(test)),
            None => row[u..u1]
                .iter()
                .enumerate()
                .fold(0u64, |m, (j, &d)| m | (u64::from(test(d)) << j)),
        };
        let len = (u1 - u).min(8);
        mask |= (bits & ((1u64 << len) - 1)) << (u - u0);
        u += 8;
    }
    mask
}

/// `out[u]` = the smallest hint of `row` (`> 0`; other values count as `+inf`) in the columns
/// `u - r ..= u + r` (clipped to the row), by doubling runs in `run` and `next` (scratch of
/// `row.len() + 2 r` values): exact, as a minimum does not round.
fn window_minima(row: &[f32], r: usize, out: &mut [f32], run: &mut [f32], next: &mut [f32]) {
    let window = 2 * r + 1;
    // The row padded with r values of +inf on each side; `run[u]` = min of `span` values from u.
    let (pad, rest) = run.split_at_mut(r);
    pad.fill(f32::INFINITY);
    rest[row.len()..].fill(f32::INFINITY);
    for (o, &d) in rest.iter_mut().zip(row) {
        *o = if d > 0.0 { d } else { f32::INFINITY };
    }
    let (mut run, mut next) = (run, next);
    let mut span = 1;
    while 2 * span <= window {
        let len = run.len() - span;
        for (o, (&a, &b)) in next[..len].iter_mut().zip(run.iter().zip(&run[span..])) {
            *o = if b < a { b } else { a };
        }
        (run, next) = (&mut next[..len], &mut run[..len]);
        span *= 2;
    }
    // Two runs of `span` cover the window: [u, u + span) and [u + window - span, u + window).
    for (u, o) in out.iter_mut().enumerate() {
        let (a, b) = (run[u], run[u + window - span]);
        *o = if b < a { b } else { a };
    }
}

/// The rows `v - r ..= v + r` of the row `v` being swept, as the angle test needs them: their
/// [`window_minima`], and the sub-pixel offset `(dx, dy)` of the hint at each pixel that holds
/// one (zero for a reference hint; entries of pixels without a hint are stale), so that a
/// neighbour's position is one load however many hints its row holds. Row `y` is kept in slot
/// `y % slots` of rings of `slots >= 2 r + 1` rows.
struct Minima {
    r: usize,
    width: usize,
    mask: usize,
    values: Vec<f32>,
    offsets: Vec<[f32; 2]>,
    /// The next row to compute.
    next_row: usize,
    run: Vec<f32>,
    next: Vec<f32>,
}

impl Minima {
    fn new(width: usize, r: usize, start: usize) -> Self {
        let slots = (2 * r + 1).next_power_of_two();
        Self {
            r,
            width,
            mask: slots - 1,
            values: vec![0.0; slots * width],
            offsets: vec![[0.0; 2]; slots * width],
            next_row: start.saturating_sub(r),
            run: vec![0.0; width + 2 * r],
            next: vec![0.0; width + 2 * r],
        }
    }

    /// Computes the rows `v - r ..= v + r` of `map` not yet computed (clipped to its rows).
    fn advance(&mut self, v: usize, map: &HintMap<'_>) {
        let w = self.width;
        let end = (v + self.r + 1).min(map.height);
        self.next_row = self.next_row.max(v.saturating_sub(self.r));
        while self.next_row < end {
            let (y, slot) = (self.next_row, self.next_row & self.mask);
            let out = &mut self.values[slot * w..(slot + 1) * w];
            window_minima(
                &map.depth[y * w..(y + 1) * w],
                self.r,
                out,
                &mut self.run,
                &mut self.next,
            );
            let offsets = &mut self.offsets[slot * w..(slot + 1) * w];
            map.references.for_each_in_row(y, |u| offsets[u] = [0.0; 2]);
            for hit in map.row_winners(y) {
                offsets[hit.col as usize] = [hit.dx, hit.dy];
            }
            self.next_row += 1;
        }
    }

    /// The window minimum of row `y` at column `u`.
    #[inline]
    fn at(&self, y: usize, u: usize) -> f32 {
        self.values[(y & self.mask) * self.width + u]
    }

    /// Sub-pixel position `(x, y)` of the hint at (row `y`, column `u`), a pixel that holds one:
    /// its pixel centre for a reference hint (`u + 0.0` is `u`), else where the projected hint
    /// landed.
    #[inline]
    fn position(&self, y: usize, u: usize) -> (f64, f64) {
        let [dx, dy] = self.offsets[(y & self.mask) * self.width + u];
        (u as f64 + f64::from(dx), y as f64 + f64::from(dy))
    }
}

/// An `f32` bound above every `dq` with `dp - dq > gap` (in f64): the f32 just above
/// `dp - gap`, raised by two more steps to cover the rounding of both subtractions.
#[inline]
fn nearer_bound(dp: f64, gap: f64) -> f32 {
    let x = (dp - gap) as f32;
    // For +0 and the positive finite floats below the largest, two steps up are two units of
    // the bit pattern (the step from the float below the largest lands on +inf, as
    // `next_up` does); the rest (negative, the largest, inf) take `next_up`.
    if x.to_bits() < f32::MAX.to_bits() {
        f32::from_bits(x.to_bits() + 2)
    } else {
        x.next_up().next_up()
    }
}

impl Clean<'_, '_> {
    /// Inserts (or removes) the reference hints of row `y` into `band`; on insertion writes
    /// each one's `[d, 1 / d]` (f64) to `samples[column]` (see [`Sweep`]).
    fn band_row(&self, band: &mut Band, samples: &mut [[f64; 2]], y: usize, insert: bool) {
        let depth = &self.map.depth[y * self.map.width..(y + 1) * self.map.width];
        if insert {
            self.map.references.for_each_in_row(y, |c| {
                band.insert(y, c);
                let d = f64::from(depth[c]);
                samples[c] = [d, 1.0 / d];
            });
        } else {
            self.map
                .references
                .for_each_in_row(y, |c| band.remove(y, c));
        }
    }

    /// The angle test on the projected hint `hit` (see the module docs). Every hint of the
    /// window is visited, reference or projected: `q` holds one when `depth[q] > 0`, and the
    /// outcome does not depend on the order of the visits.
    fn occluded(&self, hit: &Hit, minima: &Minima) -> bool {
        let map = self.map;
        let (w, h) = (map.width, map.height);
        let (up, vp) = (hit.col as usize, hit.row as usize);
        let dp = f64::from(hit.z);
        let gap = self
            .params
            .min_depth_gap
            .max(self.params.relative_depth_gap * dp);
        let r = self.params.window / 2;
        let (u0, u1) = columns(up, r, w);
        let below = nearer_bound(dp, gap);
        // Bit k: row `lo + k` of the window holds a hint below the bound. One data-dependent
        // branch per hint (is there any), then one per such row, however the rows alternate.
        let lo = vp.saturating_sub(r);
        let mut nearer_rows = (lo..(vp + r + 1).min(h))
            .enumerate()
            .fold(0u64, |bits, (k, vq)| {
                bits | (u64::from(minima.at(vq, up) < below) << k)
            });
        if nearer_rows == 0 {
            return false;
        }
        // The direction to p, needed by nearly every hint with a row below the bound.
        let centre = self.centres[hit.view as usize];
        let pp = back_project(
            &self.k_inv,
            up as f64 + f64::from(hit.dx),
            vp as f64 + f64::from(hit.dy),
            dp,
        );
        let a = [pp[0] - centre[0], pp[1] - centre[1], pp[2] - centre[2]];
        while nearer_rows != 0 {
            let vq = lo + nearer_rows.trailing_zeros() as usize;
            nearer_rows &= nearer_rows - 1;
            let row = &map.depth[vq * w..(vq + 1) * w];
            let mut candidates = below_mask(row, (u0, u1), below);
            while candidates != 0 {
                let uq = u0 + candidates.trailing_zeros() as usize;
                candidates &= candidates - 1;
                let dq = f64::from(row[uq]);
                // p itself never passes.
                if !(dp - dq > gap) {
                    continue;
                }
                let (xq, yq) = minima.position(vq, uq);
                let qq = back_project(&self.k_inv, xq, yq, dq);
                let b = [qq[0] - centre[0], qq[1] - centre[1], qq[2] - centre[2]];
                if order_disagrees(up as i64 - uq as i64, vp as i64 - vq as i64, a, b) {
                    return true;
                }
            }
        }
        false
    }

    /// The surface test on the projected hint `hit`, with `refs` holding the reference hints
    /// of the window's rows (see the module docs). Samples are summed column by column, top
    /// to bottom, as in the numpy reference.
    fn off_surface(&self, hit: &Hit, s: &SurfaceParams, refs: &Sweep) -> bool {
        let w = self.map.width;
        let (up, vp) = (hit.col as usize, hit.row as usize);
        let dp = f64::from(hit.z);
        let r = refs.r;
        let (u0, u1) = columns(up, r, w);
        // Bit k of a band word is row refs.lo + k, at offset k + top - r from p.
        let top = refs.lo + r - vp;
        let mut m = Moments::default();
        let mut seen = false;
        for (uq, mut word) in refs.band.words(refs.lo, (u0, u1)) {
            seen = true;
            let column = &self.offset_terms[(uq + r - up) * s.window + top..];
            while word != 0 {
                let k = word.trailing_zeros() as usize;
                word &= word - 1;
                // The f64 depth and inverse depth of the reference hint (see [`Sweep`]).
                let [zq, inverse] = refs.sample(refs.lo + k, uq);
                // `max(d_p, d_q)`: both are finite, and f64::from(f32) is exact and monotonic,
                // so this is the f64 of the f32 maximum.
                let far = if zq > dp { zq } else { dp };
                if (dp - zq).abs() <= s.gate * far {
                    // Offset (uq - up, k + top - r).
                    m.add(&column[k], inverse);
                }
            }
        }
        if !seen {
            return false;
        }
        if m.count == 0 {
            return true;
        }
        let fit = m.fit(dp, f64::from(hit.dx), f64::from(hit.dy), s.min_extent);
        // p is removed when it is outside the tolerance and outside the widened bound
        // `tolerance + spread_factor * spread` (a NaN bound keeps p); most hints are within
        // the tolerance, found without a division.
        !fit.within(s.tolerance) && fit.deviation() > s.tolerance + s.spread_factor * fit.spread()
    }

    /// Pixels removed among the hints of rows `rows`, row by row.
    fn sweep(&self, rows: std::ops::Range<usize>) -> Vec<u32> {
        let (w, h) = (self.map.width, self.map.height);
        let surface = self.params.surface;
        let mut refs = Sweep::new(w, surface.map_or(0, |s| s.window / 2), rows.start);
        let mut removed = Vec::new();
        let mut minima = Minima::new(w, self.params.window / 2, rows.start);
        for v in rows {
            if surface.is_some() {
                refs.advance(v, h, |band, samples, y, insert| {
                    self.band_row(band, samples, y, insert)
                });
            }
            let winners = self.map.row_winners(v);
            if !winners.is_empty() {
                minima.advance(v, self.map);
            }
            for hit in winners {
                // The surface test first: it removes more hints than the angle test, and costs
                // less on the hints it removes (the outcome is their OR either way).
                if surface.is_some_and(|s| self.off_surface(hit, &s, &refs))
                    || self.occluded(hit, &minima)
                {
                    removed.push(hit.pixel(w) as u32);
                }
            }
        }
        removed
    }
}

/// Rows per task of the parallel sweep: each task first fills its band, so tasks should be
/// much taller than the windows.
const SWEEP_ROWS: usize = 64;

/// Pixels of `map` that the clean filter removes (see the module docs), row by row. The
/// reference's own hints are the map's `references`, with their depths in `map.depth`.
pub(crate) fn filter_clean(
    map: &HintMap<'_>,
    cams: &[Camera],
    f: &FilterParams,
    exec: Exec,
) -> Vec<u32> {
    let clean = Clean {
        map,
        k_inv: rows3(&cams[0].k_inv),
        centres: cams
            .iter()
            .map(|c| Projector::new(&cams[0], c).centre)
            .collect(),
        params: *f,
        offset_terms: f
            .surface
            .as_ref()
            .map_or(Vec::new(), SurfaceParams::offset_terms),
    };
    match exec {
        Exec::Serial => clean.sweep(0..map.height),
        Exec::Parallel => (0..map.height.div_ceil(SWEEP_ROWS))
            .into_par_iter()
            .flat_map_iter(|k| clean.sweep(k * SWEEP_ROWS..((k + 1) * SWEEP_ROWS).min(map.height)))
            .collect(),
    }
}

/// Zhao's hard-coded KITTI velodyne-to-camera matrix, at float32 precision as in the authors' code.
const KITTI_VELO_TO_CAM: [[f32; 4]; 4] = [
    [0.007, -1.0, 0.0, 0.0],
    [0.0148, 0.0, -1.0, -0.076],
    [1.0, 0.0, 0.0148, -0.271],
    [0.0, 0.0, 0.0, 1.0],
];

/// Camera-to-velodyne transform (inverse of `KITTI_VELO_TO_CAM`) in f64.
pub fn kitti_cam_to_velo() -> nalgebra::Matrix4<f64> {
    let m = nalgebra::Matrix4::from_fn(|i, j| f64::from(KITTI_VELO_TO_CAM[i][j]));
    // The matrix is invertible (determinant about -1); the fallback is never taken.
    m.try_inverse().unwrap_or_else(nalgebra::Matrix4::identity)
}

/// Zhao's normalised range-image coordinates `(px, py)` of a hint at pixel `(u, v)`, depth `d`.
pub fn zhao_angles(
    k_inv: &[[f64; 3]; 3],
    c2v: &nalgebra::Matrix4<f64>,
    u: f64,
    v: f64,
    d: f64,
) -> (f64, f64) {
    let c = back_project(k_inv, u, v, d);
    let l = [
        c2v[(0, 0)] * c[0] + c2v[(0, 1)] * c[1] + c2v[(0, 2)] * c[2] + c2v[(0, 3)],
        c2v[(1, 0)] * c[0] + c2v[(1, 1)] * c[1] + c2v[(1, 2)] * c[2] + c2v[(1, 3)],
        c2v[(2, 0)] * c[0] + c2v[(2, 1)] * c[1] + c2v[(2, 2)] * c[2] + c2v[(2, 3)],
    ];
    let range = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt();
    let yaw = -l[1].atan2(l[0]);
    let pitch = (l[2] / range).asin();
    let fov_down = 18.0 / 180.0 * std::f64::consts::PI;
    let fov = fov_down + 3.0 / 180.0 * std::f64::consts::PI;
    (
        0.5 * (yaw / std::f64::consts::PI + 1.0),
        1.0 - (pitch + fov_down) / fov,
    )
}

/// Depth above which a hint takes part in the authors' filter (their second threshold, the
/// centre's `d_p > 0.01`, is implied by it).
const ZHAO_VALID: f32 = 0.1;

/// Pixels the authors' filter removes from `depth` (one map of width `width`), row-major.
///
/// For each hint `p` and each `q` in the window (zero padded): both deeper than 0.1,
/// `d_p - d_q > min_depth_gap` (float32 difference), `d_p > 0.01`, and `q` lies on the "wrong"
/// side in either Zhao coordinate: `(px_p > px_q and u_p <= u_q) or (px_p < px_q and u_p >= u_q)`,
/// or the same with `py` and rows.
pub fn filter_reference(
    depth: &[f32],
    reference: &Camera,
    width: usize,
    f: &FilterParams,
) -> Vec<u32> {
    let k_inv = rows3(&reference.k_inv);
    let c2v = kitti_cam_to_velo();
    let height = depth.len() / width;
    let angles: Vec<(f64, f64)> = depth
        .iter()
        .enumerate()
        .map(|(p, &d)| {
            if d > ZHAO_VALID {
                zhao_angles(
                    &k_inv,
                    &c2v,
                    (p % width) as f64,
                    (p / width) as f64,
                    f64::from(d),
                )
            } else {
                (0.0, 0.0)
            }
        })
        .collect();
    let r = (f.window / 2) as i64;
    let mut removed = Vec::new();
    for (p, &dp) in depth.iter().enumerate() {
        if !(dp > ZHAO_VALID) {
            continue;
        }
        let (up, vp) = ((p % width) as i64, (p / width) as i64);
        let (pxp, pyp) = angles[p];
        let mut outlier = false;
        'window: for vq in (vp - r).max(0)..(vp + r + 1).min(height as i64) {
            for uq in (up - r).max(0)..(up + r + 1).min(width as i64) {
                let q = vq as usize * width + uq as usize;
                let dq = depth[q];
                if !(dq > ZHAO_VALID) || !(f64::from(dp - dq) > f.min_depth_gap) {
                    continue;
                }
                let (pxq, pyq) = angles[q];
                let (du, dv) = (up - uq, vp - vq);
                let inc_x = (pxp > pxq && du <= 0) || (pxp < pxq && du >= 0);
                let inc_y = (pyp > pyq && dv <= 0) || (pyp < pyq && dv >= 0);
                if inc_x || inc_y {
                    outlier = true;
                    break 'window;
                }
            }
        }
        if outlier {
            removed.push(p as u32);
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    fn moments(samples: &[(f64, f64, f64)], sigma: f64) -> Moments {
        let mut m = Moments::default();
        for &(ox, oy, z) in samples {
            let w = 1.0 / (1.0 + (ox * ox + oy * oy) / (sigma * sigma));
            m.add(&OffsetTerms::new(w, ox, oy), z);
        }
        m
    }

    #[test]
    fn window_minima_are_the_brute_force_minima() {
        let row: Vec<f32> = (0..70)
            .map(|i| match (i * 37) % 11 {
                0 => 3.5,
                1 => 0.25 * i as f32,
                2 => f32::MAX,
                _ => 0.0,
            })
            .collect();
        for r in [0, 1, 3, 7, 20, 31] {
            let mut out = vec![0.0; row.len()];
            let mut run = vec![0.0; row.len() + 2 * r];
            let mut next = run.clone();
            window_minima(&row, r, &mut out, &mut run, &mut next);
            for (u, &got) in out.iter().enumerate() {
                let (u0, u1) = columns(u, r, row.len());
                let want = row[u0..u1]
                    .iter()
                    .filter(|&&d| d > 0.0)
                    .fold(f32::INFINITY, |m, &d| m.min(d));
                assert_eq!(got, want, "r {r}, column {u}");
            }
        }
    }

    #[test]
    fn the_nearer_bound_keeps_every_nearer_depth() {
        // Every f32 depth just around the bound, for gaps that are and are not representable.
        for &(dp, gap) in &[
            (1.0f64, 0.02f64),
            (7.3, 0.146),
            (1e-3, 0.0),
            (5e5, 3.0),
            (2.0, 2.5),
        ] {
            let bound = nearer_bound(dp, gap);
            let mut dq = ((dp - gap) as f32).next_down().next_down();
            for _ in 0..8 {
                if dq > 0.0 && dp - f64::from(dq) > gap {
                    assert!(dq < bound, "dp {dp}, gap {gap}, dq {dq}, bound {bound}");
                }
                dq = dq.next_up();
            }
        }
    }

    #[test]
    fn the_nearer_bound_is_two_steps_up() {
        let below_max = f32::MAX.next_down();
        for x in [
            0.0f32,
            -0.0,
            f32::from_bits(1),
            f32::MIN_POSITIVE,
            1.0,
            7.25,
            below_max.next_down(),
            below_max,
            f32::MAX,
            f32::INFINITY,
            -1.0,
            -f32::from_bits(1),
        ] {
            let got = nearer_bound(f64::from(x), 0.0);
            assert_eq!(got.to_bits(), x.next_up().next_up().to_bits(), "{x}");
        }
    }

    #[test]
    fn a_plane_through_the_samples_predicts_the_centre_exactly() {
        let plane = |x: f64, y: f64| 0.5 + 0.01 * x - 0.02 * y;
        let samples: Vec<_> = [(-3.0, 1.0), (2.0, 2.0), (1.0, -4.0), (-1.0, -1.0)]
            .iter()
            .map(|&(x, y)| (x, y, plane(x, y)))
            .collect();
        let m = moments(&samples, 3.0);
        let (deviation, spread) = m.deviation(1.0 / plane(0.3, -0.2), 0.3, -0.2, 0.25);
        assert!(deviation < 1e-12 && spread < 1e-6, "{deviation} {spread}");
        // 2 % farther than the plane at that point.
        let (deviation, _) = m.deviation(1.02 / plane(0.3, -0.2), 0.3, -0.2, 0.25);
        assert!((deviation - 0.02).abs() < 1e-9, "{deviation}");
    }

    #[test]
    fn collinear_or_few_samples_give_their_weighted_mean() {
        // On one row: no plane, the weighted mean of the inverse depths (weights 0.9, 0.9, 0.5).
        let m = moments(&[(-1.0, 0.0, 0.4), (1.0, 0.0, 0.6), (3.0, 0.0, 0.8)], 3.0);
        let mean = (0.9 * 0.4 + 0.9 * 0.6 + 0.5 * 0.8) / 2.3;
        let (deviation, spread) = m.deviation(1.0 / mean, 0.0, 0.0, 0.25);
        assert!(deviation < 1e-12, "{deviation}");
        assert!(spread > 0.2, "{spread}");
        // Two samples in general position: still the mean.
        let m = moments(&[(-2.0, 1.0, 0.5), (2.0, -1.0, 0.5)], 3.0);
        let (deviation, spread) = m.deviation(2.0, 5.0, 5.0, 0.25);
        assert!(deviation < 1e-12 && spread < 1e-12);
    }
}
