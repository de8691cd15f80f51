//! Pinhole cameras in f64: validation of intrinsics and rigid `cam_from_world` poses, and the
//! source-to-reference pixel mapping used by aggregation.

use nalgebra::{Matrix3, Vector3};

use crate::error::HintError;

/// Tolerance on `R^T R = I`, `det R = 1` and the `[0, 0, 0, 1]` / `[0, 0, 1]` last rows.
/// Loose enough for poses stored with 6 decimals in float32, tight enough to refuse scaled
/// or sheared matrices.
pub const RIGID_TOLERANCE: f64 = 1e-3;

/// One validated camera: pixel intrinsics `k` (pixel centres at integer coordinates) and the
/// world-to-camera pose `x_cam = rotation * x_world + translation`.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub k: Matrix3<f64>,
    pub k_inv: Matrix3<f64>,
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

fn camera_error(arg: &'static str, sample: usize, view: usize, problem: String) -> HintError {
    HintError::Camera {
        arg,
        sample,
        view,
        problem,
    }
}

/// Validates a row-major 3x3 pixel intrinsic matrix and returns it with its inverse.
pub fn intrinsics_from_slice(
    m: &[f64],
    sample: usize,
    view: usize,
) -> Result<(Matrix3<f64>, Matrix3<f64>), HintError> {
    let err = |p: String| camera_error("intrinsics", sample, view, p);
    if m.len() != 9 {
        return Err(err(format!("expected 9 values, got {}", m.len())));
    }
    if m.iter().any(|v| !v.is_finite()) {
        return Err(err("contains NaN or inf; expected finite values".into()));
    }
    let k = Matrix3::from_row_slice(m);
    let last = [k[(2, 0)], k[(2, 1)], k[(2, 2)] - 1.0];
    if last.iter().any(|v| v.abs() > 1e-6) {
        return Err(err(format!(
            "last row is [{}, {}, {}]; expected [0, 0, 1] (a pixel intrinsic matrix)",
            k[(2, 0)],
            k[(2, 1)],
            k[(2, 2)]
        )));
    }
    let scale = k.abs().max();
    let det = k.determinant();
    if !(det.abs() > 1e-12 * scale * scale * scale) {
        return Err(err(format!(
            "is singular or ill-conditioned (determinant {det:e} with entries up to {scale:e}); \
             expected an invertible 3x3 matrix with focal lengths in pixels"
        )));
    }
    let k_inv = k
        .try_inverse()
        .ok_or_else(|| err("is singular; expected an invertible 3x3 matrix".into()))?;
    Ok((k, k_inv))
}

/// Validates a row-major 4x4 rigid world-to-camera matrix and returns `(R, t)`.
pub fn pose_from_slice(
    m: &[f64],
    sample: usize,
    view: usize,
) -> Result<(Matrix3<f64>, Vector3<f64>), HintError> {
    let err = |p: String| camera_error("cam_from_world", sample, view, p);
    if m.len() != 16 {
        return Err(err(format!("expected 16 values, got {}", m.len())));
    }
    if m.iter().any(|v| !v.is_finite()) {
        return Err(err("contains NaN or inf; expected finite values".into()));
    }
    let last = [m[12], m[13], m[14], m[15] - 1.0];
    if last.iter().any(|v| v.abs() > RIGID_TOLERANCE) {
        return Err(err(format!(
            "last row is [{}, {}, {}, {}]; expected [0, 0, 0, 1] (a rigid 4x4 pose)",
            m[12], m[13], m[14], m[15]
        )));
    }
    let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    let t = Vector3::new(m[3], m[7], m[11]);
    let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
    let det = r.determinant();
    if ortho > RIGID_TOLERANCE || (det - 1.0).abs() > RIGID_TOLERANCE {
        return Err(err(format!(
            "is not rigid (max |R^T R - I| = {ortho:.3e}, det R = {det:.6}); expected a rotation \
             and a translation (world-to-camera, no scale or shear)"
        )));
    }
    Ok((r, t))
}

/// Validates every camera of a `[batch, views]` stack (`intrinsics` 9 and `cam_from_world` 16
/// values per camera) and returns them sample-major.
pub fn cameras_from_slices(
    intrinsics: &[f64],
    cam_from_world: &[f64],
    batch: usize,
    views: usize,
) -> Result<Vec<Camera>, HintError> {
    let n = batch * views;
    crate::error::check_len("intrinsics", intrinsics, n * 9)?;
    crate::error::check_len("cam_from_world", cam_from_world, n * 16)?;
    (0..n)
        .map(|i| {
            let (sample, view) = (i / views, i % views);
            let (k, k_inv) = intrinsics_from_slice(&intrinsics[9 * i..9 * i + 9], sample, view)?;
            let (rotation, translation) =
                pose_from_slice(&cam_from_world[16 * i..16 * i + 16], sample, view)?;
            Ok(Camera {
                k,
                k_inv,
                rotation,
                translation,
            })
        })
        .collect()
}

/// Maps source pixels with depth to the reference camera:
/// `[X, Y, Z] = A [x, y, 1] d + b`, where `(X/Z, Y/Z)` is the reference pixel and `Z` the depth
/// in the reference camera (`A = K_ref R_rel K_src^-1`, `b = K_ref t_rel`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projector {
    pub a: [[f64; 3]; 3],
    pub b: [f64; 3],
    /// Centre of the source camera in reference-camera coordinates.
    pub centre: [f64; 3],
}

impl Projector {
    /// The mapping from camera `src` to camera `reference`.
    pub fn new(reference: &Camera, src: &Camera) -> Self {
        // ref_from_src = ref_from_world * (src_from_world)^-1 = [R_ref R^-1, t_ref - R_ref R^-1 t].
        // R^-1, not R^T: poses are rigid only to the validation's tolerance (a pose file with 6
        // decimals is off by 1e-6), and R^T t would then be off by that times |t|, which a world
        // origin far from the cameras (georeferenced poses, |t| ~ 5e6 m) makes metres. R passed
        // the rigidity check, so it is invertible; the fallback is never taken.
        let src_rotation_inv = src
            .rotation
            .try_inverse()
            .unwrap_or_else(|| src.rotation.transpose());
        let r_rel = reference.rotation * src_rotation_inv;
        let t_rel = reference.translation - r_rel * src.translation;
        let a = reference.k * r_rel * src.k_inv;
        let b = reference.k * t_rel;
        Self {
            a: [
                [a[(0, 0)], a[(0, 1)], a[(0, 2)]],
                [a[(1, 0)], a[(1, 1)], a[(1, 2)]],
                [a[(2, 0)], a[(2, 1)], a[(2, 2)]],
            ],
            b: [b[0], b[1], b[2]],
            centre: [t_rel[0], t_rel[1], t_rel[2]],
        }
    }

    /// `[X, Y, Z]` of source pixel `(x, y)` with depth `d` (see the type's docs).
    #[inline]
    pub fn apply(&self, x: f64, y: f64, d: f64) -> [f64; 3] {
        let a = &self.a;
        [
            (a[0][0] * x + a[0][1] * y + a[0][2]) * d + self.b[0],
            (a[1][0] * x + a[1][1] * y + a[1][2]) * d + self.b[1],
            (a[2][0] * x + a[2][1] * y + a[2][2]) * d + self.b[2],
        ]
    }
}

/// 1.5 * 2^52: adding it to a value below 2^51 in magnitude rounds the value to an integer
/// (in the default rounding mode, ties to even as the constant is even), which then sits in
/// the low bits of the sum.
const SHIFT: f64 = 6_755_399_441_055_744.0;
/// 2^51.
const LIMIT: f64 = 2_251_799_813_685_248.0;

/// Round half to even (as numpy's `round`), the pixel a projected point lands on.
///
/// Below 2^51 in magnitude this adds and subtracts `SHIFT`, without a libm call on CPUs
/// without SSE4.1; larger values, NaN and inf take `f64::round_ties_even`.
#[inline]
pub fn round_pixel(v: f64) -> f64 {
    if v.abs() < LIMIT {
        (v + SHIFT) - SHIFT
    } else {
        v.round_ties_even()
    }
}

/// `(round_pixel(v) as i64, round_pixel(v))` when `|v| < 2^51`, else `None` (NaN, inf, or far
/// outside any image): the integer is read from the bits of `v + SHIFT`, with no float-to-int
/// conversion.
#[inline]
pub fn round_pixel_parts(v: f64) -> Option<(i64, f64)> {
    if !(v.abs() < LIMIT) {
        return None;
    }
    let t = v + SHIFT;
    Some(((t.to_bits() as i64) - (SHIFT.to_bits() as i64), t - SHIFT))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn eye4() -> [f64; 16] {
        [
            1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
        ]
    }

    #[test]
    fn refuses_singular_and_nonfinite_intrinsics() {
        let k = [500., 0., 320., 0., 500., 240., 0., 0., 1.];
        assert!(intrinsics_from_slice(&k, 0, 0).is_ok());
        let singular = [500., 0., 320., 0., 0., 240., 0., 0., 1.];
        let e = intrinsics_from_slice(&singular, 1, 2).unwrap_err();
        assert!(
            e.to_string().contains("intrinsics (sample 1, view 2)"),
            "{e}"
        );
        assert!(e.to_string().contains("singular"), "{e}");
        // A focal length of 1e30 px: the determinant is large, the matrix ill-conditioned.
        let huge = [1e30, 0., 320., 0., 1e30, 240., 0., 0., 1.];
        let e = intrinsics_from_slice(&huge, 0, 0).unwrap_err().to_string();
        assert!(
            e.contains(
                "ill-conditioned (determinant 1.0000000000000001e60 with entries up to 1e30)"
            ),
            "{e}"
        );
        let nan = [f64::NAN, 0., 320., 0., 500., 240., 0., 0., 1.];
        assert!(intrinsics_from_slice(&nan, 0, 0)
            .unwrap_err()
            .to_string()
            .contains("NaN"));
    }

    #[test]
    fn refuses_scaled_or_nonfinite_poses() {
        assert!(pose_from_slice(&eye4(), 0, 0).is_ok());
        let mut scaled = eye4();
        scaled[0] = 2.0;
        let e = pose_from_slice(&scaled, 0, 3).unwrap_err().to_string();
        assert!(
            e.contains("not rigid") && e.contains("cam_from_world"),
            "{e}"
        );
        let mut mirrored = eye4();
        mirrored[0] = -1.0;
        assert!(pose_from_slice(&mirrored, 0, 0).is_err());
        let mut inf = eye4();
        inf[3] = f64::INFINITY;
        assert!(pose_from_slice(&inf, 0, 0).is_err());
    }

    #[test]
    fn round_pixel_is_round_half_to_even() {
        let cases = [
            (0.5, 0.0),
            (1.5, 2.0),
            (2.5, 2.0),
            (-0.5, 0.0),
            (-1.5, -2.0),
            (-2.5, -2.0),
            (0.49999999999999994, 0.0),
            (639.5, 640.0),
            (638.5, 638.0),
            (1e300, 1e300),
            (-4503599627370497.0, -4503599627370497.0),
        ];
        for (v, want) in cases {
            assert_eq!(round_pixel(v), want, "{v}");
            assert_eq!(round_pixel(v), v.round_ties_even(), "{v}");
        }
        for (v, _) in cases {
            match round_pixel_parts(v) {
                Some((i, r)) => {
                    assert_eq!((i as f64, r), (v.round_ties_even(), v.round_ties_even()))
                }
                None => assert!(v.abs() >= 2f64.powi(51)),
            }
        }
        assert_eq!(round_pixel_parts(-2.5), Some((-2, -2.0)));
        assert_eq!(round_pixel_parts(f64::NAN), None);
        assert!(round_pixel(f64::NAN).is_nan());
        assert_eq!(round_pixel(f64::INFINITY), f64::INFINITY);
        let mut x = -3000.0;
        while x < 3000.0 {
            assert_eq!(round_pixel(x), x.round_ties_even(), "{x}");
            assert_eq!(
                round_pixel_parts(x).map(|(i, _)| i as f64),
                Some(x.round_ties_even())
            );
            x += 0.123_456_789;
        }
    }

    /// A world origin 5e6 units from the cameras, with rotations off by 4e-6 (as the HoloLens
    /// poses are, within the rigidity tolerance): a point lands where the poses as given take
    /// it, and where it lands with the world near the origin.
    #[test]
    fn a_far_world_origin_with_slightly_skewed_rotations_maps_points_as_given() {
        let k = [500., 0., 320., 0., 500., 240., 0., 0., 1.];
        let (angle, skew) = (0.2f64, 1.0 + 4e-6);
        let (c, s) = (angle.cos(), angle.sin());
        // Reference: identity; source: turned about y and moved 0.5 along x, rotation scaled.
        let near = [
            eye4(),
            [
                c * skew,
                0.,
                s * skew,
                -0.5,
                0.,
                skew,
                0.,
                0.,
                -s * skew,
                0.,
                c * skew,
                0.1,
                0.,
                0.,
                0.,
                1.,
            ],
        ];
        // The same cameras in a world whose origin is `offset` away: t' = t - R offset.
        let offset = [4.5e5, 5.0e6, 100.0];
        let far: Vec<[f64; 16]> = near
            .iter()
            .map(|m| {
                let mut f = *m;
                for row in 0..3 {
                    f[4 * row + 3] -= (0..3).map(|j| m[4 * row + j] * offset[j]).sum::<f64>();
                }
                f
            })
            .collect();
        let project = |poses: &[[f64; 16]]| {
            let cams = cameras_from_slices(&[k, k].concat(), &poses.concat(), 1, 2).unwrap();
            let [x, y, z] = Projector::new(&cams[0], &cams[1]).apply(100.0, 200.0, 3.0);
            (x / z, y / z, z)
        };
        let (u, v, z) = project(&near);
        // As given: source camera point -> world through the general inverse -> reference.
        let src = nalgebra::Matrix4::from_row_slice(&near[1]);
        let kk = Matrix3::from_row_slice(&k);
        let ray = kk.try_inverse().unwrap() * Vector3::new(100.0, 200.0, 1.0) * 3.0;
        let world =
            src.try_inverse().unwrap() * nalgebra::Vector4::new(ray[0], ray[1], ray[2], 1.0);
        let want = kk * Vector3::new(world[0], world[1], world[2]);
        assert!((u - want[0] / want[2]).abs() < 1e-9 && (v - want[1] / want[2]).abs() < 1e-9);
        assert!((z - want[2]).abs() < 1e-12);
        let (uf, vf, zf) = project(&far);
        // R^T in place of R^-1 would move it by about 4e-6 * 5e6 = 20 units.
        assert!(
            (uf - u).abs() < 1e-3 && (vf - v).abs() < 1e-3,
            "{uf} {u} {vf} {v}"
        );
        assert!((zf - z).abs() < 1e-6, "{zf} {z}");
    }

    #[test]
    fn identity_projector_keeps_pixels_and_depth() {
        let k = [500., 0., 320., 0., 500., 240., 0., 0., 1.];
        let cams = cameras_from_slices(&[k, k].concat(), &[eye4(), eye4()].concat(), 1, 2).unwrap();
        let p = Projector::new(&cams[0], &cams[1]);
        let [x, y, z] = p.apply(17.0, 33.0, 2.5);
        assert!((x / z - 17.0).abs() < 1e-12 && (y / z - 33.0).abs() < 1e-12);
        assert!((z - 2.5).abs() < 1e-12);
    }
}
