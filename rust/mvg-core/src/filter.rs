//! Occlusion filtering of an aggregated reference map.
//!
//! Clean mode, [`filter_clean`], runs three tests on every projected hint `p` (measured by
//! source camera `s`; the reference's own hints are direct measurements and are never
//! removed). Neighbours `q` are the hints in the `window x window` box around `p`, and two
//! depths differ when `|d_p - d_q| > max(min_depth_gap, relative_depth_gap * max(d_p, d_q))`.
//!
//! 1. **Angle test** (Zhao et al., as intended): `p` is occluded when a neighbour `q` is nearer
//!    and the order of `p` and `q` in the reference image (column, row) disagrees with their
//!    order in azimuth or elevation about the centre of camera `s` (directions expressed in the
//!    reference camera's axes).
//! 2. **Rounding test**: aggregation rounds each projected point to a pixel, which can push a
//!    point over a depth edge. With `m` the shift rounding applied and `q` a neighbour whose
//!    depth differs, lying a distance `t` ahead of `p`'s true position along `m`, the pixel
//!    centre lies past the edge with a probability of about `|m| / t`; `p` is removed when that
//!    exceeds `rounding_ratio` (default 1: rounding moved `p` past `q` along `m`).
//! 3. **Support test**: `p` must agree (depths within `support_relative_gap`, by default the
//!    relative gap) with at least one reference hint
//!    in its window, or, when the window holds no reference hint, with at least one hint from
//!    another source view. A window without such hints leaves `p` untested.
//!
//! Reference mode, [`filter_reference`], is the authors' port of Zhao's `outlier_removal_mask`.

use rayon::prelude::*;

use crate::camera::{Camera, Projector};
use crate::dims::Exec;
use crate::error::HintError;
use crate::map::{HintMap, NONE, REF};
use crate::sample::{for_each_valid, valid_mask};

/// Parameters of the occlusion filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterParams {
    /// Side of the square neighbourhood, odd and >= 1.
    pub window: usize,
    /// Absolute depth gap in depth units (reference mode: Zhao's epsilon).
    pub min_depth_gap: f64,
    /// Relative depth gap, a fraction of the farther depth (clean mode only).
    pub relative_depth_gap: f64,
    /// Threshold of the rounding test (clean mode); `f64::INFINITY` disables it.
    pub rounding_ratio: f64,
    /// Whether the support test runs (clean mode).
    pub support: bool,
    /// Relative tolerance of the support test: `p` agrees with `q` when
    /// `|d_p - d_q| <= max(min_depth_gap, support_relative_gap * max(d_p, d_q))`.
    pub support_relative_gap: f64,
}

impl FilterParams {
    /// The defaults of clean mode: 7x7 window, 2 % relative gap, no absolute gap.
    pub fn clean_default() -> Self {
        Self {
            window: 7,
            min_depth_gap: 0.0,
            relative_depth_gap: 0.02,
            rounding_ratio: 1.0,
            support: true,
            support_relative_gap: 0.02,
        }
    }

    /// The authors' setting: 7x7 window, epsilon 3 raw depth units.
    pub fn reference_default() -> Self {
        Self {
            window: 7,
            min_depth_gap: 3.0,
            relative_depth_gap: 0.0,
            rounding_ratio: f64::INFINITY,
            support: false,
            support_relative_gap: 0.0,
        }
    }

    pub fn validate(&self) -> Result<(), HintError> {
        if self.window == 0 || self.window.is_multiple_of(2) {
            return Err(HintError::Parameter {
                arg: "window",
                expected: "an odd positive integer (e.g. 7)",
                got: self.window.to_string(),
            });
        }
        if !(self.min_depth_gap >= 0.0 && self.min_depth_gap.is_finite()) {
            return Err(HintError::Parameter {
                arg: "min_depth_gap",
                expected: "a finite number >= 0 in depth units",
                got: self.min_depth_gap.to_string(),
            });
        }
        if !(0.0..1.0).contains(&self.relative_depth_gap) {
            return Err(HintError::Parameter {
                arg: "relative_depth_gap",
                expected: "a fraction of depth in [0, 1)",
                got: self.relative_depth_gap.to_string(),
            });
        }
        if !(self.rounding_ratio > 0.0) {
            return Err(HintError::Parameter {
                arg: "rounding_ratio",
                expected: "a number > 0 (inf disables the rounding test)",
                got: self.rounding_ratio.to_string(),
            });
        }
        if !(0.0..1.0).contains(&self.support_relative_gap) {
            return Err(HintError::Parameter {
                arg: "support_relative_gap",
                expected: "a fraction of depth in [0, 1)",
                got: self.support_relative_gap.to_string(),
            });
        }
        Ok(())
    }

    /// Whether depths `a` and `b` differ by more than the gap.
    #[inline]
    fn gap(&self, a: f32, b: f32) -> f64 {
        self.min_depth_gap
            .max(self.relative_depth_gap * f64::from(a.max(b)))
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
    if (du > 0 && cx < 0.0) || (du < 0 && cx > 0.0) {
        return true;
    }
    let ha = (a[0] * a[0] + a[2] * a[2]).sqrt();
    let hb = (b[0] * b[0] + b[2] * b[2]).sqrt();
    let cy = a[1] * hb - ha * b[1];
    (dv > 0 && cy < 0.0) || (dv < 0 && cy > 0.0)
}

/// Whether the projected hint at pixel `p` fails one of the three tests.
fn is_outlier(
    map: &HintMap<'_>,
    p: usize,
    k_inv: &[[f64; 3]; 3],
    centres: &[[f64; 3]],
    f: &FilterParams,
) -> bool {
    let (w, h) = (map.width, map.height);
    let hit = map.hits[map.tags[p] as usize];
    let dp = map.depth[p];
    let (up, vp) = ((p % w) as i64, (p / w) as i64);
    let (xp, yp) = map.position(p);
    let (mx, my) = (-f64::from(hit.dx), -f64::from(hit.dy));
    let shift = (mx * mx + my * my).sqrt();
    let centre = centres[hit.view as usize];
    let mut direction_p = None;
    let r = (f.window / 2) as i64;
    let (mut has_ref, mut ref_agrees, mut has_other, mut other_agrees) =
        (false, false, false, false);
    let (u0, u1) = (
        (up - r).max(0) as usize,
        ((up + r + 1).min(w as i64)) as usize,
    );
    for vq in (vp - r).max(0)..(vp + r + 1).min(h as i64) {
        let row = vq as usize * w;
        let mut mask = valid_mask(&map.depth[row + u0..row + u1]);
        while mask != 0 {
            let j = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            let uq = (u0 + j) as i64;
            let q = row + u0 + j;
            let dq = map.depth[q];
            if q == p {
                continue;
            }
            let gap = f.gap(dp, dq);
            let diff = f64::from(dp) - f64::from(dq);
            let differs = diff.abs() > gap;
            // Support bookkeeping, skipped once the answer is known: a reference hint that
            // agrees settles it, and other views only count while no reference hint was seen.
            if f.support && !ref_agrees {
                let agrees = || {
                    diff.abs()
                        <= f.min_depth_gap
                            .max(f.support_relative_gap * f64::from(dp.max(dq)))
                };
                let tag = map.tags[q];
                if tag == REF {
                    has_ref = true;
                    ref_agrees = agrees();
                } else if !has_ref
                    && !other_agrees
                    && tag != NONE
                    && map.hits[tag as usize].view != hit.view
                {
                    has_other = true;
                    other_agrees = agrees();
                }
            }
            if !differs {
                continue;
            }
            let (xq, yq) = map.position(q);
            if diff > gap {
                let a = *direction_p.get_or_insert_with(|| {
                    let pp = back_project(k_inv, xp, yp, f64::from(dp));
                    [pp[0] - centre[0], pp[1] - centre[1], pp[2] - centre[2]]
                });
                let qq = back_project(k_inv, xq, yq, f64::from(dq));
                let b = [qq[0] - centre[0], qq[1] - centre[1], qq[2] - centre[2]];
                if order_disagrees(up - uq, vp - vq, a, b) {
                    return true;
                }
            }
            if shift > 0.0 {
                let ahead = ((xq - xp) * mx + (yq - yp) * my) / shift;
                if ahead > 0.0 && shift > f.rounding_ratio * ahead {
                    return true;
                }
            }
        }
    }
    if has_ref {
        !ref_agrees
    } else {
        has_other && !other_agrees
    }
}

/// Pixels of `map` that the clean filter removes (see the module docs), in row-major order.
pub fn filter_clean(map: &HintMap<'_>, cams: &[Camera], f: &FilterParams, exec: Exec) -> Vec<u32> {
    let k_inv = rows3(&cams[0].k_inv);
    let centres: Vec<[f64; 3]> = cams
        .iter()
        .map(|c| Projector::new(&cams[0], c).centre)
        .collect();
    let row = |y: usize| -> Vec<u32> {
        let start = y * map.width;
        let mut removed = Vec::new();
        for_each_valid(&map.depth[start..start + map.width], |x, _| {
            let p = start + x;
            if map.tags[p] != REF && is_outlier(map, p, &k_inv, &centres, f) {
                removed.push(p as u32);
            }
        });
        removed
    };
    match exec {
        Exec::Serial => (0..map.height).flat_map(row).collect(),
        Exec::Parallel => (0..map.height).into_par_iter().flat_map_iter(row).collect(),
    }
}

/// Zhao's hard-coded KITTI velodyne-to-camera matrix, at float32 precision as in the authors' code.
const KITTI_VELO_TO_CAM: [[f32; 4]; 4] = [
    [0.007, -1.0, 0.0, 0.0],
    [0.0148, 0.0, -1.0, -0.076],
    [1.0, 0.0, 0.0148, -0.271],
    [0.0, 0.0, 0.0, 1.0],
];

/// Camera-to-velodyne transform (inverse of [`KITTI_VELO_TO_CAM`]) in f64.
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
