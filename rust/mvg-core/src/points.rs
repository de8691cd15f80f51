//! Hint maps of world points: a LiDAR scan, a SLAM map or any sparse 3-D measurement, seen by
//! each camera of a sample.
//!
//! Point `p` (world coordinates) lands in camera `c` at `x = R p + t` (camera coordinates); it
//! is a hint of depth `x_z` at pixel `round(K x / x_z)` (pixel centres at integer coordinates,
//! half to even, as aggregation rounds) when `x_z > 0` and the pixel lies in the image. Where
//! several points land on one pixel the nearest is kept (a z-buffer; the first in point order
//! among equal f32 depths). A point that is not finite is no point, and a depth that is not a
//! finite `f32 > 0` is dropped. Nothing here removes a point that a nearer surface hides
//! without a nearer point on the same pixel: where the points come from sensors of known pose,
//! project them into those views and aggregate with the occlusion filter instead.

use crate::aggregate::CameraSlices;
use crate::camera::{round_pixel_parts, Camera};
use crate::dims::{for_each_chunk, Dims, Exec};
use crate::error::{check_len, HintError};

/// Writes the hint maps `[batch, views, height, width]` of `points` (`[batch, count, 3]`,
/// world coordinates, f64) seen by `cameras` (`[batch, views]`) into `out` (see the module
/// docs); pixels without a point are 0.
pub fn points_to_hints(
    points: &[f64],
    count: usize,
    dims: Dims,
    cameras: CameraSlices<'_>,
    exec: Exec,
    out: &mut [f32],
) -> Result<(), HintError> {
    dims.validate("size")?;
    let per_sample = count.saturating_mul(3);
    // A saturated count cannot match any slice's length, so check_len refuses it.
    check_len("points", points, dims.batch.saturating_mul(per_sample))?;
    check_len("out", out, dims.stack_len()?)?;
    let cams = cameras.cameras(dims.batch, dims.views)?;
    for_each_chunk(exec, out, dims.pixels(), |map, depth| {
        let sample = map / dims.views;
        let cloud = &points[sample * per_sample..(sample + 1) * per_sample];
        render(cloud, &cams[map], dims.height, dims.width, depth);
    });
    Ok(())
}

/// The z-buffered hint map `[height, width]` of the points `cloud` (`[n, 3]`) in `camera`.
fn render(cloud: &[f64], camera: &Camera, height: usize, width: usize, depth: &mut [f32]) {
    depth.fill(0.0);
    let (k, r, t) = (&camera.k, &camera.rotation, &camera.translation);
    for p in cloud.chunks_exact(3) {
        let x = [
            r[(0, 0)] * p[0] + r[(0, 1)] * p[1] + r[(0, 2)] * p[2] + t[0],
            r[(1, 0)] * p[0] + r[(1, 1)] * p[1] + r[(1, 2)] * p[2] + t[1],
            r[(2, 0)] * p[0] + r[(2, 1)] * p[1] + r[(2, 2)] * p[2] + t[2],
        ];
        let z = x[2];
        // NaN fails this too.
        if !(z > 0.0) {
            continue;
        }
        let u = (k[(0, 0)] * x[0] + k[(0, 1)] * x[1] + k[(0, 2)] * z) / z;
        let v = (k[(1, 0)] * x[0] + k[(1, 1)] * x[1] + k[(1, 2)] * z) / z;
        let (Some((col, _)), Some((row, _))) = (round_pixel_parts(u), round_pixel_parts(v)) else {
            continue;
        };
        if col < 0 || row < 0 || col >= width as i64 || row >= height as i64 {
            continue;
        }
        let d = z as f32;
        if !(d > 0.0 && d.is_finite()) {
            continue;
        }
        let slot = &mut depth[row as usize * width + col as usize];
        if *slot == 0.0 || d < *slot {
            *slot = d;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const K: [f64; 9] = [10.0, 0.0, 4.0, 0.0, 10.0, 3.0, 0.0, 0.0, 1.0];

    fn pose(tx: f64) -> [f64; 16] {
        [
            1., 0., 0., tx, 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
        ]
    }

    fn render_all(points: &[f64], views: &[[f64; 16]], exec: Exec) -> Vec<f32> {
        let dims = Dims {
            batch: 1,
            views: views.len(),
            height: 6,
            width: 8,
        };
        let intrinsics: Vec<f64> = views.iter().flat_map(|_| K).collect();
        let poses: Vec<f64> = views.iter().flat_map(|p| *p).collect();
        let mut out = vec![-1.0; dims.views * 48];
        points_to_hints(
            points,
            points.len() / 3,
            dims,
            CameraSlices {
                intrinsics: &intrinsics,
                cam_from_world: &poses,
            },
            exec,
            &mut out,
        )
        .unwrap();
        out
    }

    #[test]
    fn nearest_point_per_pixel_and_nothing_behind_or_outside() {
        // At depth 2 a point (X, Y) lands on (4 + 5 X, 3 + 5 Y).
        let points = [
            0.2,
            0.0,
            2.0, // (5, 3), depth 2
            0.3,
            0.0,
            3.0, // (5, 3) too, farther: dropped
            -0.4,
            -0.2,
            2.0, // (2, 2)
            0.0,
            0.0,
            -2.0, // behind the camera
            1.0,
            0.0,
            2.0, // column 9: outside the 8-wide image
            f64::NAN,
            0.0,
            2.0, // no point
            0.1,
            0.1,
            2.0, // (4.5, 3.5): half to even, (4, 4)
        ];
        let out = render_all(&points, &[pose(0.0)], Exec::Serial);
        let mut want = vec![0.0f32; 48];
        want[3 * 8 + 5] = 2.0;
        want[2 * 8 + 2] = 2.0;
        want[4 * 8 + 4] = 2.0;
        assert_eq!(out, want);
    }

    #[test]
    fn each_view_sees_the_points_from_its_pose() {
        // cam_from_world translation tx shifts camera coordinates by tx: the point (0, 0, 2)
        // lands on column 4 + 5 tx.
        let out = render_all(
            &[0.0, 0.0, 2.0],
            &[pose(0.0), pose(0.4), pose(-0.2)],
            Exec::Parallel,
        );
        for (view, col) in [(0, 4), (1, 6), (2, 3)] {
            let map = &out[view * 48..(view + 1) * 48];
            assert_eq!(map[3 * 8 + col], 2.0, "view {view}");
            assert_eq!(map.iter().filter(|&&d| d > 0.0).count(), 1, "view {view}");
        }
    }

    #[test]
    fn sizes_are_checked() {
        let dims = Dims {
            batch: 2,
            views: 1,
            height: 6,
            width: 8,
        };
        let cams = CameraSlices {
            intrinsics: &[K, K].concat(),
            cam_from_world: &[pose(0.0), pose(0.0)].concat(),
        };
        let mut out = vec![0.0; 96];
        let err = points_to_hints(&[0.0; 9], 2, dims, cams, Exec::Serial, &mut out).unwrap_err();
        assert_eq!(
            err.to_string(),
            "points: expected 12 elements for the given sizes, got 9"
        );
    }
}
