//! Multi-view aggregation: every source view's hints are reprojected into the reference view.
//!
//! Clean mode (the default): points behind the reference camera or outside its image are
//! dropped; among projected hints on one pixel the nearest wins (ties: lower view, then
//! row-major order), and the reference's own hints always win. Per-view hit lists are built
//! in parallel and merged with an order-independent minimum, so the result does not depend
//! on scheduling.
//!
//! Reference mode reproduces the authors' implementation: border clamping, last writer wins in
//! row-major order within a view, later views overwrite earlier ones and the reference's hints,
//! and non-hint source pixels all land on the source's epipole, erasing what a hint wrote there.

use rayon::prelude::*;

use crate::bits::{for_each_valid, is_valid, RowBits};
use crate::camera::{cameras_from_slices, round_pixel, round_pixel_parts, Camera, Projector};
use crate::dims::{for_each_pair_with, Dims, Exec};
use crate::error::{check_len, HintError};
use crate::filter::{filter_clean, filter_reference, FilterParams};
use crate::map::{HintMap, Hit};

/// Which behaviour to follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Drop out-of-view points, nearest wins, reference priority; the geometric filter.
    Clean,
    /// The authors' public implementation (see the module docs); the Zhao filter.
    Reference,
}

/// Parameters of [`aggregate_hints`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AggregateParams {
    pub mode: Mode,
    /// `None`: no filter.
    pub filter: Option<FilterParams>,
}

/// Camera buffers of a `[batch, views]` stack: 9 intrinsic values and 16 `cam_from_world`
/// values per camera, row-major, in f64.
#[derive(Debug, Clone, Copy)]
pub struct CameraSlices<'a> {
    pub intrinsics: &'a [f64],
    pub cam_from_world: &'a [f64],
}

impl CameraSlices<'_> {
    /// The validated cameras of a `[batch, views]` stack, sample-major.
    pub fn cameras(&self, batch: usize, views: usize) -> Result<Vec<Camera>, HintError> {
        cameras_from_slices(self.intrinsics, self.cam_from_world, batch, views)
    }
}

/// Output buffers: `depth` `[batch, height, width]` and optionally `source` (same size, `-1`
/// none, `0` reference, `v` source view).
pub struct Output<'a> {
    pub depth: &'a mut [f32],
    pub source: Option<&'a mut [i32]>,
}

/// Calls `f` with every hit of one source view (`hints`, one map) that lands inside the
/// reference image in front of the camera, in row-major source order.
#[inline]
fn project_view(hints: &[f32], proj: &Projector, dims: Dims, view: u16, mut f: impl FnMut(Hit)) {
    let (w, h) = (dims.width as i64, dims.height as i64);
    for (row, values) in hints.chunks_exact(dims.width).enumerate() {
        let y = row as f64;
        for_each_valid(values, |col, d| {
            let [x, y, z] = proj.apply(col as f64, y, f64::from(d));
            if !(z > 0.0) {
                return;
            }
            let (u, v) = (x / z, y / z);
            // Rounded (integer, float); NaN, inf and huge values are outside the image.
            let (Some((ui, ur)), Some((vi, vr))) = (round_pixel_parts(u), round_pixel_parts(v))
            else {
                return;
            };
            if !((0..w).contains(&ui) && (0..h).contains(&vi)) {
                return;
            }
            let zf = z as f32;
            if !is_valid(zf) {
                return;
            }
            f(Hit {
                row: vi as u32,
                col: ui as u32,
                z: zf,
                dx: (u - ur) as f32,
                dy: (v - vr) as f32,
                view,
            });
        });
    }
}

/// Offers `hit` to the map under construction (`depth`, holding the reference's hints marked
/// in `references` and `0` where no hint is yet): it takes its pixel unless the pixel holds a
/// reference hint or a projected hint that is at least as near. Takers are recorded in `takers`.
#[inline]
fn offer(references: &RowBits, width: usize, depth: &mut [f32], takers: &mut Vec<Hit>, hit: Hit) {
    if references.contains(hit.row as usize, hit.col as usize) {
        return;
    }
    let t = hit.pixel(width);
    let held = depth[t];
    if held == 0.0 || hit.z < held {
        depth[t] = hit.z;
        takers.push(hit);
    }
}

/// Buffers that one worker reuses across the samples it aggregates (their contents never
/// outlive a sample): fewer allocations, and no fresh pages to fault in for each sample.
#[derive(Default)]
struct Scratch {
    hits: Vec<Hit>,
    takers: Vec<Hit>,
}

/// Clean aggregation of one sample into `depth` (one map), returning the map.
///
/// Hits are offered view by view in row-major source order and only a strictly nearer one
/// replaces a holder, so the winner of a pixel is the minimum over (depth, view, source
/// index) whatever the scheduling; the parallel path projects the views concurrently and
/// offers their hits in the same order. The depths of a pixel's takers strictly decrease, so
/// its winner is the one taker whose depth it still holds.
fn aggregate_clean<'a>(
    hints: &[f32],
    cams: &[Camera],
    dims: Dims,
    exec: Exec,
    depth: &'a mut [f32],
    scratch: &mut Scratch,
) -> HintMap<'a> {
    let (n, w) = (dims.pixels(), dims.width);
    let Scratch { hits, takers } = scratch;
    hits.clear();
    takers.clear();
    let source = |v: usize| &hints[v * n..(v + 1) * n];
    let project = |v: usize, out: &mut Vec<Hit>| {
        let proj = Projector::new(&cams[0], &cams[v]);
        project_view(source(v), &proj, dims, v as u16, |hit| out.push(hit));
    };
    // Every view's hits are listed before the reference's hints are copied into `depth` and
    // the hits offered: the offers' loads of `depth` then find it in the cache instead of
    // behind the source views streamed since, and are independent of each other.
    match exec {
        Exec::Serial => {
            for v in 1..dims.views {
                project(v, hits);
            }
        }
        Exec::Parallel => {
            let per_view: Vec<Vec<Hit>> = (1..dims.views)
                .into_par_iter()
                .map(|v| {
                    let mut out = Vec::new();
                    project(v, &mut out);
                    out
                })
                .collect();
            for view_hits in per_view {
                hits.extend_from_slice(&view_hits);
            }
        }
    }
    let references = RowBits::copy_hints(&hints[..n], w, depth);
    // At most one taker per hit.
    takers.reserve(hits.len());
    for &hit in hits.iter() {
        offer(&references, w, depth, takers, hit);
    }
    takers.retain(|hit| depth[hit.pixel(w)] == hit.z);
    HintMap::new(dims.height, w, depth, references, takers)
}

/// Pixel index the authors' code computes: round half to even, cast to int64 the way x86 does
/// (NaN and out-of-range values become `i64::MIN`), then clamp into `[0, n - 1]`.
pub fn reference_index(v: f64, n: usize) -> usize {
    let r = round_pixel(v);
    // 2^63 is exactly representable; every f64 in [-2^63, 2^63) converts exactly.
    const LIMIT: f64 = 9_223_372_036_854_775_808.0;
    let i = if (-LIMIT..LIMIT).contains(&r) {
        r as i64
    } else {
        i64::MIN
    };
    i.clamp(0, n as i64 - 1) as usize
}

/// Tags of the pixels of the authors' aggregation: none, a reference hint, else an index into
/// its hits.
const NONE: u32 = u32::MAX;
const REF: u32 = u32::MAX - 1;

/// The authors' aggregation of one sample (see the module docs).
fn aggregate_reference<'a>(
    hints: &[f32],
    cams: &[Camera],
    dims: Dims,
    depth: &'a mut [f32],
) -> HintMap<'a> {
    let (w, h, n) = (dims.width, dims.height, dims.pixels());
    let mut tags = vec![NONE; n];
    let mut hits: Vec<Hit> = Vec::new();
    for (o, &r) in depth.iter_mut().zip(&hints[..n]) {
        *o = if is_valid(r) { r } else { 0.0 };
    }
    for_each_valid(&hints[..n], |p, _| tags[p] = REF);
    // Last writer per target pixel for the current view: (source pixel index, z, valid).
    let mut writer: Vec<Option<(usize, f32, bool)>> = vec![None; n];
    let mut touched: Vec<usize> = Vec::new();
    for v in 1..dims.views {
        let proj = Projector::new(&cams[0], &cams[v]);
        let src = &hints[v * n..(v + 1) * n];
        let last_invalid = src.iter().rposition(|&d| !is_valid(d));
        for_each_valid(src, |i, d| {
            let [x, y, z] = proj.apply((i % w) as f64, (i / w) as f64, f64::from(d));
            let t = reference_index(y / z, h) * w + reference_index(x / z, w);
            if writer[t].is_none() {
                touched.push(t);
            }
            writer[t] = Some((i, z as f32, z as f32 > 0.0));
        });
        // Every non-hint pixel has depth 0 and lands on the epipole b, with validity 0.
        if let Some(last) = last_invalid {
            let [bx, by, bz] = proj.b;
            let e = reference_index(by / bz, h) * w + reference_index(bx / bz, w);
            match writer[e] {
                Some((i, _, _)) if i > last => {}
                Some(_) => writer[e] = Some((last, 0.0, false)),
                None => {
                    touched.push(e);
                    writer[e] = Some((last, 0.0, false));
                }
            }
        }
        for &t in &touched {
            if let Some((_, z, true)) = writer[t] {
                depth[t] = z;
                tags[t] = hits.len() as u32;
                hits.push(Hit {
                    row: (t / w) as u32,
                    col: (t % w) as u32,
                    z,
                    dx: 0.0,
                    dy: 0.0,
                    view: v as u16,
                });
            }
            writer[t] = None;
        }
        touched.clear();
    }
    let references = RowBits::from_fn(h, w, |p| tags[p] == REF);
    let winners: Vec<Hit> = tags
        .iter()
        .filter(|&&t| t != NONE && t != REF)
        .map(|&t| hits[t as usize])
        .collect();
    HintMap::new(h, w, depth, references, &winners)
}

/// Aggregates `hints` (`[batch, views, height, width]`) into the reference view of each sample
/// and optionally filters the result (see the module docs and [`crate::filter`]).
pub fn aggregate_hints(
    hints: &[f32],
    dims: Dims,
    cameras: CameraSlices<'_>,
    params: &AggregateParams,
    exec: Exec,
    out: Output<'_>,
) -> Result<(), HintError> {
    dims.validate("hints")?;
    check_len("hints", hints, dims.stack_len()?)?;
    let n = dims.pixels();
    check_len("out", out.depth, dims.batch * n)?;
    if let Some(src) = &out.source {
        check_len("source", src, dims.batch * n)?;
    }
    if let Some(f) = &params.filter {
        f.validate()?;
    }
    let cams = cameras.cameras(dims.batch, dims.views)?;
    let per_sample = |scratch: &mut Scratch,
                      b: usize,
                      depth: &mut [f32],
                      source: Option<&mut [i32]>| {
        let sample_hints = &hints[b * dims.views * n..(b + 1) * dims.views * n];
        let sample_cams = &cams[b * dims.views..(b + 1) * dims.views];
        let mut map = match params.mode {
            Mode::Clean => aggregate_clean(sample_hints, sample_cams, dims, exec, depth, scratch),
            Mode::Reference => aggregate_reference(sample_hints, sample_cams, dims, depth),
        };
        if let Some(f) = &params.filter {
            let removed = match params.mode {
                Mode::Clean => filter_clean(&map, sample_cams, f, exec),
                Mode::Reference => filter_reference(map.depth, &sample_cams[0], map.width, f),
            };
            map.remove(&removed);
        }
        if let Some(source) = source {
            map.write_sources(source);
        }
    };
    for_each_pair_with(exec, out.depth, out.source, n, Scratch::default, per_sample);
    Ok(())
}
