//! Sparse hint sampling from dense depth maps: uniform Bernoulli, a ToF-like grid and LiDAR-like
//! scan lines, with optional relative Gaussian noise and outliers.
//!
//! Every draw for view `v` of sample `b` comes from the key `derive_seed(seed, [b, v])`, with
//! one sub-stream per purpose and the pixel index as counter, so results do not depend on
//! threads or on the other views.

use crate::bits::is_valid;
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
