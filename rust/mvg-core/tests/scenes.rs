//! Hand-built scenes with known answers, and round-trip properties of the camera mapping.

use mvg_core::camera::{cameras_from_slices, round_pixel_parts, Projector};
use mvg_core::rng::{normal, uniform};
use mvg_core::{
    aggregate_hints, filter_hints, sample_hints, AggregateParams, CameraSlices, Dims, Exec,
    FilterParams, HintError, MapInput, Mode, Output, Pattern, SampleParams, SurfaceParams,
};

const W: usize = 64;
const H: usize = 32;
const F: f64 = 100.0;

fn intrinsics() -> [f64; 9] {
    [F, 0.0, 32.0, 0.0, F, 16.0, 0.0, 0.0, 1.0]
}

/// World-to-camera pose of a camera with identity rotation centred at `centre`.
fn translated(centre: [f64; 3]) -> [f64; 16] {
    [
        1.0, 0.0, 0.0, -centre[0], 0.0, 1.0, 0.0, -centre[1], 0.0, 0.0, 1.0, -centre[2], 0.0, 0.0,
        0.0, 1.0,
    ]
}

/// A scene of `poses.len()` views with the given hints `(view, row, col, depth)`.
struct Scene {
    hints: Vec<f32>,
    intrinsics: Vec<f64>,
    poses: Vec<f64>,
    views: usize,
}

impl Scene {
    fn new(poses: &[[f64; 16]], hints: &[(usize, usize, usize, f32)]) -> Self {
        let views = poses.len();
        let mut h = vec![0.0f32; views * H * W];
        for &(v, r, c, d) in hints {
            h[v * H * W + r * W + c] = d;
        }
        Self {
            hints: h,
            intrinsics: (0..views).flat_map(|_| intrinsics()).collect(),
            poses: poses.iter().flatten().copied().collect(),
            views,
        }
    }

    fn run(&self, mode: Mode, filter: Option<FilterParams>) -> (Vec<f32>, Vec<i32>) {
        let dims = Dims {
            batch: 1,
            views: self.views,
            height: H,
            width: W,
        };
        let mut depth = vec![0.0; H * W];
        let mut source = vec![0; H * W];
        for exec in [Exec::Serial, Exec::Parallel] {
            aggregate_hints(
                &self.hints,
                dims,
                CameraSlices {
                    intrinsics: &self.intrinsics,
                    cam_from_world: &self.poses,
                },
                &AggregateParams { mode, filter },
                exec,
                Output {
                    depth: &mut depth,
                    source: Some(&mut source),
                },
            )
            .unwrap();
        }
        (depth, source)
    }
}

fn at(map: &[f32], r: usize, c: usize) -> f32 {
    map[r * W + c]
}

fn count(map: &[f32]) -> usize {
    map.iter().filter(|&&d| d > 0.0).count()
}

const EYE: [f64; 16] = [
    1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
];

#[test]
fn identity_pose_keeps_pixels_and_depths() {
    let scene = Scene::new(&[EYE, EYE], &[(1, 3, 5, 2.5), (1, 20, 60, 7.0)]);
    for mode in [Mode::Clean, Mode::Reference] {
        let (depth, source) = scene.run(mode, None);
        assert_eq!(at(&depth, 3, 5), 2.5);
        assert_eq!(at(&depth, 20, 60), 7.0);
        assert_eq!(count(&depth), 2);
        assert_eq!(source[3 * W + 5], 1);
        assert_eq!(source[0], -1);
    }
}

#[test]
fn fronto_parallel_plane_shifts_by_the_disparity() {
    // Source 0.3 to the left of the reference; a plane at depth 2 gives disparity
    // f * b / Z = 15 px towards the left in the reference.
    let scene = Scene::new(
        &[EYE, translated([-0.3, 0.0, 0.0])],
        &[(1, 7, 40, 2.0), (1, 9, 10, 2.0)],
    );
    let (depth, source) = scene.run(Mode::Clean, None);
    assert!((at(&depth, 7, 25) - 2.0).abs() < 1e-6);
    assert_eq!(source[7 * W + 25], 1);
    // Column 10 - 15 = -5 is outside the image: dropped, never clamped.
    assert_eq!(count(&depth), 1);
    // The authors' code clamps it onto column 0.
    let (depth, _) = scene.run(Mode::Reference, None);
    assert!((at(&depth, 9, 0) - 2.0).abs() < 1e-6);
    assert_eq!(count(&depth), 2);
}

#[test]
fn depth_in_the_reference_camera_is_stored() {
    // Source 1 unit behind the reference (centre z = -1): its depth 3 is depth 2 in the reference.
    let scene = Scene::new(&[EYE, translated([0.0, 0.0, -1.0])], &[(1, 16, 32, 3.0)]);
    let (depth, _) = scene.run(Mode::Clean, None);
    assert!((at(&depth, 16, 32) - 2.0).abs() < 1e-6);
}

#[test]
fn points_behind_the_reference_camera_are_dropped() {
    // Source 5 units in front of the reference, looking back at it (180 degrees about y):
    // depth 8 lands 3 units behind the reference camera.
    let back = [
        -1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 5.0, 0.0, 0.0, 0.0, 1.0,
    ];
    let scene = Scene::new(&[EYE, back], &[(1, 16, 32, 8.0), (1, 16, 30, 2.0)]);
    let (depth, source) = scene.run(Mode::Clean, None);
    assert_eq!(count(&depth), 1, "only the point 3 units in front survives");
    // Depth 2 from z = 5 looking back: x = 0.04, z = 3 in the reference, column 32 + 4/3 -> 33.
    assert!((at(&depth, 16, 33) - 3.0).abs() < 1e-6);
    assert_eq!(source[16 * W + 33], 1);
}

#[test]
fn two_points_on_one_pixel_keep_the_nearer() {
    let scene = Scene::new(&[EYE, EYE, EYE], &[(1, 4, 4, 3.0), (2, 4, 4, 2.0)]);
    let (depth, source) = scene.run(Mode::Clean, None);
    assert_eq!(at(&depth, 4, 4), 2.0);
    assert_eq!(source[4 * W + 4], 2);
    // Same when the nearer one comes first: no dependence on order.
    let scene = Scene::new(&[EYE, EYE, EYE], &[(1, 4, 4, 2.0), (2, 4, 4, 3.0)]);
    let (depth, source) = scene.run(Mode::Clean, None);
    assert_eq!((at(&depth, 4, 4), source[4 * W + 4]), (2.0, 1));
    // The authors' code keeps the last view's value instead.
    let (depth, source) = scene.run(Mode::Reference, None);
    assert_eq!((at(&depth, 4, 4), source[4 * W + 4]), (3.0, 2));
}

#[test]
fn two_points_of_one_view_on_one_pixel_keep_the_nearer() {
    // A source 0.5 to the right: reference column = source column + 50 / depth, so
    // (row 3, col 30, depth 2.5) and (row 3, col 40, depth 5) both land on column 50.
    let scene = Scene::new(
        &[EYE, translated([0.5, 0.0, 0.0])],
        &[(1, 3, 30, 2.5), (1, 3, 40, 5.0)],
    );
    let (depth, _) = scene.run(Mode::Clean, None);
    assert!((at(&depth, 3, 50) - 2.5).abs() < 1e-6);
    assert_eq!(count(&depth), 1);
    // The authors' code keeps the row-major last writer (column 40, depth 5).
    let (depth, _) = scene.run(Mode::Reference, None);
    assert!((at(&depth, 3, 50) - 5.0).abs() < 1e-6);
}

#[test]
fn reference_hints_have_priority() {
    let scene = Scene::new(&[EYE, EYE], &[(0, 5, 5, 4.0), (1, 5, 5, 2.0)]);
    let (depth, source) = scene.run(Mode::Clean, None);
    assert_eq!((at(&depth, 5, 5), source[5 * W + 5]), (4.0, 0));
    let (depth, source) = scene.run(Mode::Reference, None);
    assert_eq!((at(&depth, 5, 5), source[5 * W + 5]), (2.0, 1));
}

#[test]
fn non_hint_pixels_erase_the_epipole_in_reference_mode() {
    // The source centre (0.2, 0, -1) lies on the reference ray through pixel (row 16, col 12),
    // its epipole. The source hint at (16, 12) with depth 3 sees the point (-0.4, 0, 2) on that
    // ray, so it lands on the epipole too, and the later non-hint pixels of the source (all
    // mapped to the epipole with validity 0) overwrite it in the authors' code.
    let scene = Scene::new(&[EYE, translated([0.2, 0.0, -1.0])], &[(1, 16, 12, 3.0)]);
    let cams = cameras_from_slices(&scene.intrinsics, &scene.poses, 1, 2).unwrap();
    let proj = Projector::new(&cams[0], &cams[1]);
    let [bx, by, bz] = proj.b;
    assert_eq!(((bx / bz).round(), (by / bz).round()), (12.0, 16.0));
    let (clean, _) = scene.run(Mode::Clean, None);
    assert!((at(&clean, 16, 12) - 2.0).abs() < 1e-6);
    assert_eq!(count(&clean), 1);
    let (reference, _) = scene.run(Mode::Reference, None);
    assert_eq!(count(&reference), 0);
}

/// Reference at the origin; a foreground half-plane `X >= 0` at depth 1 (columns >= 32 in the
/// reference) before a background plane at depth 3; the source sits 0.06 to the left.
/// Background points the source sees at columns 34..37 land on reference columns 32..35,
/// inside the foreground: occluded. Those at columns < 34 stay visible.
fn depth_edge_scene() -> Scene {
    Scene::new(
        &[EYE, translated([-0.06, 0.0, 0.0])],
        &[
            (0, 16, 32, 1.0), // reference: the foreground edge
            (0, 16, 29, 3.0), // reference: background left of it
            (1, 16, 35, 3.0), // occluded background -> (16, 33)
            (1, 16, 33, 3.0), // visible background next to the edge -> (16, 31)
            (1, 16, 44, 1.0), // foreground -> (16, 38)
        ],
    )
}

#[test]
fn occluded_background_is_removed_and_the_visible_edge_kept() {
    let scene = depth_edge_scene();
    let (raw, _) = scene.run(Mode::Clean, None);
    assert!(
        (at(&raw, 16, 33) - 3.0).abs() < 1e-5,
        "occluded point projected"
    );
    assert!((at(&raw, 16, 31) - 3.0).abs() < 1e-5);
    assert!((at(&raw, 16, 38) - 1.0).abs() < 1e-5);
    let (depth, source) = scene.run(Mode::Clean, Some(FilterParams::clean_default()));
    assert_eq!(at(&depth, 16, 33), 0.0, "occluded background removed");
    assert_eq!(source[16 * W + 33], -1);
    assert!(
        (at(&depth, 16, 31) - 3.0).abs() < 1e-5,
        "visible background kept"
    );
    assert!((at(&depth, 16, 38) - 1.0).abs() < 1e-5, "foreground kept");
    assert_eq!((at(&depth, 16, 32), at(&depth, 16, 29)), (1.0, 3.0));
    // A gap larger than the depth step disables the angle test, and every hint lies on a
    // surface the reference sees.
    let wide = FilterParams {
        min_depth_gap: 2.5,
        ..FilterParams::clean_default()
    };
    let (depth, _) = scene.run(Mode::Clean, Some(wide));
    assert_eq!(count(&depth), count(&raw));
}

#[test]
fn reference_filter_is_the_cross_rule() {
    // The authors' filter removes any hint with a nearer one (by more than epsilon) in its row or
    // column, occluded or not: both background hints beside the foreground go.
    let scene = depth_edge_scene();
    let zhao = FilterParams {
        min_depth_gap: 1.0,
        ..FilterParams::reference_default()
    };
    let (depth, _) = scene.run(Mode::Reference, Some(zhao));
    assert_eq!(at(&depth, 16, 33), 0.0);
    assert_eq!(at(&depth, 16, 31), 0.0);
    assert!((at(&depth, 16, 38) - 1.0).abs() < 1e-5);
    assert_eq!(
        at(&depth, 16, 29),
        0.0,
        "even the reference's own hint 3 px away"
    );
    assert_eq!(at(&depth, 16, 32), 1.0);
    // With the default epsilon of 3 raw units nothing differs enough.
    let (depth, _) = scene.run(Mode::Reference, Some(FilterParams::reference_default()));
    assert_eq!(count(&depth), 5);
}

/// The angle test alone.
fn angle_only() -> FilterParams {
    FilterParams {
        surface: None,
        ..FilterParams::clean_default()
    }
}

/// Reference hints `(row, column, depth)` plus source-view hints, with the source camera at
/// the reference's centre (hints land on their own pixel at their own depth).
fn same_camera_scene(reference: &[(usize, usize, f32)], source: &[(usize, usize, f32)]) -> Scene {
    let hints: Vec<(usize, usize, usize, f32)> = reference
        .iter()
        .map(|&(r, c, d)| (0, r, c, d))
        .chain(source.iter().map(|&(r, c, d)| (1, r, c, d)))
        .collect();
    Scene::new(&[EYE, EYE], &hints)
}

/// Depth on the plane `1 / d = 0.5 + 0.004 (column - 23) + 0.002 (row - 10)`.
fn slanted(r: usize, c: usize) -> f32 {
    (1.0 / (0.5 + 0.004 * (c as f64 - 23.0) + 0.002 * (r as f64 - 10.0))) as f32
}

#[test]
fn surface_test_removes_hints_off_the_reference_surface() {
    let plane = [(6, 23, 2.0), (14, 23, 2.0), (10, 19, 2.0), (10, 27, 2.0)];
    let scene = same_camera_scene(
        &plane,
        &[
            (10, 23, 2.06), // 3 % behind the surface the reference sees
            (11, 24, 2.02), // 1 %: kept
            (12, 22, 1.96), // 2 % in front
            (28, 55, 9.0),  // no reference hint within 7 px: untested, kept
        ],
    );
    let (angle, _) = scene.run(Mode::Clean, Some(angle_only()));
    assert_eq!(count(&angle), 8, "the angle test sees no occlusion here");
    let (depth, source) = scene.run(Mode::Clean, Some(FilterParams::clean_default()));
    assert_eq!(at(&depth, 10, 23), 0.0);
    assert_eq!(source[10 * W + 23], -1);
    assert_eq!(at(&depth, 12, 22), 0.0);
    assert_eq!(at(&depth, 11, 24), 2.02);
    assert_eq!(at(&depth, 28, 55), 9.0);
    assert_eq!(count(&depth), 6, "reference hints stay");
}

#[test]
fn surface_test_fits_a_plane_and_falls_back_to_the_mean_on_a_line() {
    // Reference hints left of the projected hints on a slanted plane: the fit extrapolates to
    // column 25, where the samples' mean (near column 19) is 5 % off.
    let plane: Vec<(usize, usize, f32)> = [(6, 19), (14, 19), (10, 16), (10, 21)]
        .iter()
        .map(|&(r, c)| (r, c, slanted(r, c)))
        .collect();
    let on = slanted(10, 25);
    let scene = same_camera_scene(&plane, &[(10, 25, on), (8, 24, slanted(8, 24) * 1.03)]);
    let (depth, _) = scene.run(Mode::Clean, Some(FilterParams::clean_default()));
    assert_eq!(at(&depth, 10, 25), on, "on the plane: kept");
    assert_eq!(at(&depth, 8, 24), 0.0, "3 % off the plane: removed");
    // Samples on one row span no area: their weighted mean is the surface, and the same hint
    // is now 5 % off it.
    let line: Vec<(usize, usize, f32)> = [16, 18, 20, 21]
        .iter()
        .map(|&c| (10, c, slanted(10, c)))
        .collect();
    let scene = same_camera_scene(&line, &[(10, 25, on)]);
    let (depth, _) = scene.run(Mode::Clean, Some(FilterParams::clean_default()));
    assert_eq!(at(&depth, 10, 25), 0.0);
    let lenient = SurfaceParams {
        tolerance: 0.08,
        ..SurfaceParams::default()
    };
    let (depth, _) = scene.run(
        Mode::Clean,
        Some(FilterParams {
            surface: Some(lenient),
            ..FilterParams::clean_default()
        }),
    );
    assert_eq!(
        at(&depth, 10, 25),
        on,
        "within an 8 % tolerance of the mean"
    );
}

#[test]
fn a_rough_surface_widens_the_tolerance() {
    // Samples alternating 2 % either side of 2.04 (relative spread about 2 %): a hint 2 % off
    // their mean passes 1.5 % + 0.5 * spread, not 1.5 % alone.
    let rough = [(8, 21, 2.0), (8, 25, 2.08), (12, 21, 2.08), (12, 25, 2.0)];
    let mean_depth = 2.0 / (1.0 + 2.0 / 2.08) * 2.0; // 1 / mean of the inverse depths
    let hint = (mean_depth * 1.02) as f32;
    let scene = same_camera_scene(&rough, &[(10, 23, hint)]);
    let (depth, _) = scene.run(Mode::Clean, Some(FilterParams::clean_default()));
    assert_eq!(at(&depth, 10, 23), hint);
    let strict = SurfaceParams {
        spread_factor: 0.0,
        ..SurfaceParams::default()
    };
    let (depth, _) = scene.run(
        Mode::Clean,
        Some(FilterParams {
            surface: Some(strict),
            ..FilterParams::clean_default()
        }),
    );
    assert_eq!(at(&depth, 10, 23), 0.0);
}

#[test]
fn the_surface_is_evaluated_where_the_hint_projects_not_at_the_pixel_centre() {
    // Source 0.5 to the left: reference column = source column - 50 / depth. A source hint at
    // column 41 with disparity 20.4 lands at 20.6 and is stored on pixel 21. The reference
    // hints lie on a plane through it, 4.5 % per column, so 1.8 % nearer at column 21.
    let d = (50.0 / 20.4) as f32;
    let slope = 0.045 / f64::from(d);
    let inverse = |c: f64| 1.0 / f64::from(d) + slope * (c - 20.6);
    let reference: Vec<(usize, usize, usize, f32)> = [(8, 19), (12, 20), (8, 22), (12, 23)]
        .iter()
        .map(|&(r, c)| (0, r, c, (1.0 / inverse(c as f64)) as f32))
        .collect();
    let mut hints = reference.clone();
    hints.push((1, 10, 41, d));
    let scene = Scene::new(&[EYE, translated([-0.5, 0.0, 0.0])], &hints);
    let (raw, _) = scene.run(Mode::Clean, None);
    assert!((at(&raw, 10, 21) - d).abs() < 1e-5, "stored on pixel 21");
    assert!(
        (f64::from(at(&raw, 10, 21)) * inverse(21.0) - 1.0).abs() > 0.017,
        "the plane at the pixel centre is 1.8 % off"
    );
    let (depth, _) = scene.run(Mode::Clean, Some(angle_only()));
    assert_eq!(count(&depth), 5, "no occlusion");
    let (depth, _) = scene.run(Mode::Clean, Some(FilterParams::clean_default()));
    assert!(
        at(&depth, 10, 21) > 0.0,
        "on the plane at column 20.6: kept"
    );
    // The same map through filter_hints, which knows no sub-pixel positions, removes it.
    let mut source = vec![-1i32; H * W];
    for &(_, r, c, _) in &reference {
        source[r * W + c] = 0;
    }
    source[10 * W + 21] = 1;
    let mut out = vec![0.0; H * W];
    filter_hints(
        MapInput {
            depth: &raw,
            source: Some(&source),
        },
        Dims {
            batch: 1,
            views: 2,
            height: H,
            width: W,
        },
        CameraSlices {
            intrinsics: &scene.intrinsics,
            cam_from_world: &scene.poses,
        },
        Mode::Clean,
        &FilterParams::clean_default(),
        Exec::Serial,
        Output {
            depth: &mut out,
            source: None,
        },
    )
    .unwrap();
    assert_eq!(out[10 * W + 21], 0.0);
    assert_eq!(count(&out), 4);
}

#[test]
fn unsupported_projected_hints_are_removed() {
    // A projected hint 30 % off the reference hints around it on a smooth surface goes; one
    // agreeing with them stays.
    let scene = Scene::new(
        &[EYE, EYE],
        &[
            (0, 5, 5, 2.0),
            (0, 5, 9, 2.0),
            (1, 5, 7, 2.6),
            (1, 8, 7, 2.01),
        ],
    );
    let (depth, _) = scene.run(Mode::Clean, Some(FilterParams::clean_default()));
    assert_eq!(at(&depth, 5, 7), 0.0);
    assert!(at(&depth, 8, 7) > 0.0);
    assert_eq!(
        (at(&depth, 5, 5), at(&depth, 5, 9)),
        (2.0, 2.0),
        "reference hints stay"
    );
}

/// A conflict-heavy scene: every view holds the same bumpy depth map (a hint on every third
/// pixel of a source, every sixth of the reference), the sources sit at different centres around the reference, so their projected hints
/// crowd the same rows at depths that disagree with each other and with the reference's.
fn disagreeing_scene() -> Scene {
    let depth =
        |r: usize, c: usize| (2.0 + 0.3 * (c as f64 / 5.0).sin() * (r as f64 / 4.0).cos()) as f32;
    let poses = [
        EYE,
        translated([-0.1, 0.0, 0.0]),
        translated([0.1, 0.03, 0.0]),
        translated([0.0, -0.08, 0.05]),
        translated([0.07, 0.07, -0.05]),
    ];
    let hints: Vec<(usize, usize, usize, f32)> = (0..poses.len())
        .flat_map(|v| {
            (0..H).flat_map(move |r| {
                (0..W)
                    .filter(move |&c| (r * 7 + c * 13 + v) % if v == 0 { 6 } else { 3 } == 0)
                    .map(move |c| (v, r, c, depth(r, c)))
            })
        })
        .collect();
    Scene::new(&poses, &hints)
}

/// The sub-pixel position `(x, y)` and view of the projected hint that holds each pixel of the
/// unfiltered map `(depth, source)` of `scene`, found again by projecting every source hint:
/// the first (row-major) hint of the pixel's view that lands there at the pixel's depth.
fn winner_positions(scene: &Scene, depth: &[f32], source: &[i32]) -> Vec<Option<(f64, f64)>> {
    let cams = cameras_from_slices(&scene.intrinsics, &scene.poses, 1, scene.views).unwrap();
    let mut found = vec![None; H * W];
    for v in 1..scene.views {
        let proj = Projector::new(&cams[0], &cams[v]);
        for (i, &d) in scene.hints[v * H * W..(v + 1) * H * W].iter().enumerate() {
            if d == 0.0 {
                continue;
            }
            let [x, y, z] = proj.apply((i % W) as f64, (i / W) as f64, f64::from(d));
            let (u, w) = (x / z, y / z);
            let (Some((ui, ur)), Some((vi, vr))) = (round_pixel_parts(u), round_pixel_parts(w))
            else {
                continue;
            };
            if z > 0.0 && (0..W as i64).contains(&ui) && (0..H as i64).contains(&vi) {
                let p = vi as usize * W + ui as usize;
                if found[p].is_none() && source[p] == v as i32 && depth[p] == z as f32 {
                    let (dx, dy) = ((u - ur) as f32, (w - vr) as f32);
                    found[p] = Some((ui as f64 + f64::from(dx), vi as f64 + f64::from(dy)));
                }
            }
        }
    }
    found
}

#[test]
fn the_angle_test_on_conflicting_views_is_the_plain_window_scan() {
    let scene = disagreeing_scene();
    let (raw, source) = scene.run(Mode::Clean, None);
    let hits = source.iter().filter(|&&s| s > 0).count();
    let references = source.iter().filter(|&&s| s == 0).count();
    assert!(
        hits > 2 * references,
        "{hits} projected, {references} reference hints"
    );
    let positions = winner_positions(&scene, &raw, &source);
    let cams = cameras_from_slices(&scene.intrinsics, &scene.poses, 1, scene.views).unwrap();
    let k = cams[0].k_inv;
    let back = |x: f64, y: f64, d: f64, c: [f64; 3]| {
        [
            (k[(0, 0)] * x + k[(0, 1)] * y + k[(0, 2)]) * d - c[0],
            (k[(1, 0)] * x + k[(1, 1)] * y + k[(1, 2)]) * d - c[1],
            (k[(2, 0)] * x + k[(2, 1)] * y + k[(2, 2)]) * d - c[2],
        ]
    };
    // The module docs' rule, pixel by pixel over the whole window.
    let params = angle_only();
    let r = (params.window / 2) as i64;
    let mut want = raw.clone();
    for p in (0..H * W).filter(|&p| source[p] > 0) {
        let (up, vp) = ((p % W) as i64, (p / W) as i64);
        let dp = f64::from(raw[p]);
        let gap = params.min_depth_gap.max(params.relative_depth_gap * dp);
        let centre = Projector::new(&cams[0], &cams[source[p] as usize]).centre;
        let (xp, yp) = positions[p].expect("every projected hint is found again");
        let a = back(xp, yp, dp, centre);
        let occluded = (vp - r..=vp + r).any(|vq| {
            (up - r..=up + r).any(|uq| {
                if !((0..H as i64).contains(&vq) && (0..W as i64).contains(&uq)) {
                    return false;
                }
                let q = vq as usize * W + uq as usize;
                let dq = f64::from(raw[q]);
                if !(raw[q] > 0.0 && dp - dq > gap) {
                    return false;
                }
                let (xq, yq) = positions[q].unwrap_or((uq as f64, vq as f64));
                let b = back(xq, yq, dq, centre);
                let (du, dv) = (up - uq, vp - vq);
                let cx = a[0] * b[2] - a[2] * b[0];
                let ha = (a[0] * a[0] + a[2] * a[2]).sqrt();
                let hb = (b[0] * b[0] + b[2] * b[2]).sqrt();
                let cy = a[1] * hb - ha * b[1];
                (du > 0 && cx < 0.0)
                    || (du < 0 && cx > 0.0)
                    || (dv > 0 && cy < 0.0)
                    || (dv < 0 && cy > 0.0)
            })
        });
        if occluded {
            want[p] = 0.0;
        }
    }
    let removed = raw.iter().zip(&want).filter(|(a, b)| a != b).count();
    assert!(
        removed * 10 > hits,
        "{removed} of {hits} removed: not conflict-heavy"
    );
    for exec in [Exec::Serial, Exec::Parallel] {
        let dims = Dims {
            batch: 1,
            views: scene.views,
            height: H,
            width: W,
        };
        let mut got = vec![0.0; H * W];
        aggregate_hints(
            &scene.hints,
            dims,
            CameraSlices {
                intrinsics: &scene.intrinsics,
                cam_from_world: &scene.poses,
            },
            &AggregateParams {
                mode: Mode::Clean,
                filter: Some(params),
            },
            exec,
            Output {
                depth: &mut got,
                source: None,
            },
        )
        .unwrap();
        assert_eq!(got, want, "{exec:?}");
    }
    // The full filter removes at least what the angle test does, whatever the threads.
    let (serial, _) = scene.run(Mode::Clean, Some(FilterParams::clean_default()));
    assert!(serial.iter().zip(&want).all(|(&f, &a)| a > 0.0 || f == 0.0));
}

#[test]
fn round_trip_a_to_b_to_a() {
    let mut n = 0u64;
    let mut draw = |s: f64| {
        n += 1;
        normal(99, n) * s
    };
    for case in 0..500u64 {
        let rot = nalgebra::Rotation3::from_scaled_axis(nalgebra::Vector3::new(
            draw(0.1),
            draw(0.1),
            draw(0.1),
        ));
        let t = [draw(0.2), draw(0.2), draw(0.2)];
        let r = rot.matrix();
        let pose_b = [
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            t[0],
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            t[1],
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)],
            t[2],
            0.0,
            0.0,
            0.0,
            1.0,
        ];
        let k = intrinsics();
        let cams = cameras_from_slices(&[k, k].concat(), &[EYE, pose_b].concat(), 1, 2).unwrap();
        let a_to_b = Projector::new(&cams[1], &cams[0]);
        let b_to_a = Projector::new(&cams[0], &cams[1]);
        let (x, y) = (uniform(7, 2 * case) * 63.0, uniform(7, 2 * case + 1) * 31.0);
        let d = 1.0 + 4.0 * uniform(8, case);
        let [xb, yb, zb] = a_to_b.apply(x, y, d);
        assert!(zb > 0.0);
        let [xa, ya, za] = b_to_a.apply(xb / zb, yb / zb, zb);
        assert!(
            (xa / za - x).abs() < 1e-9 && (ya / za - y).abs() < 1e-9,
            "case {case}"
        );
        assert!((za - d).abs() < 1e-9 * d);
        // Through the rounded pixel of B, back in A the point is within 0.5 px scaled by the
        // local magnification (close to 1 for these small motions).
        let (ub, vb) = ((xb / zb).round(), (yb / zb).round());
        let [xa, ya, za] = b_to_a.apply(ub, vb, zb);
        let err = ((xa / za - x).powi(2) + (ya / za - y).powi(2)).sqrt();
        assert!(err < 0.5 * 2f64.sqrt() * 1.3, "case {case}: {err}");
    }
}

#[test]
fn sampling_is_deterministic_and_thread_independent() {
    let dims = Dims {
        batch: 2,
        views: 3,
        height: H,
        width: W,
    };
    let depth: Vec<f32> = (0..dims.stack_len().unwrap())
        .map(|i| {
            if i % 7 == 0 {
                0.0
            } else {
                1.0 + (i % 13) as f32
            }
        })
        .collect();
    for pattern in [Pattern::Uniform, Pattern::Grid, Pattern::Lines] {
        let params = SampleParams {
            density: 0.1,
            seed: 42,
            pattern,
            noise: 0.01,
            outliers: 0.1,
        };
        let mut a = vec![0.0; depth.len()];
        let mut b = vec![0.0; depth.len()];
        sample_hints(&depth, dims, &params, Exec::Serial, &mut a).unwrap();
        sample_hints(&depth, dims, &params, Exec::Parallel, &mut b).unwrap();
        assert_eq!(a, b);
        let kept = a.iter().filter(|&&d| d > 0.0).count() as f64 / a.len() as f64;
        assert!((kept - 0.1 * 6.0 / 7.0).abs() < 0.03, "{pattern:?}: {kept}");
        // Invalid pixels never become hints.
        assert!(a.iter().zip(&depth).all(|(&h, &d)| d > 0.0 || h == 0.0));
        // Views differ.
        let n = H * W;
        assert_ne!(&a[..n], &a[n..2 * n]);
    }
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let dims = Dims {
        batch: 1,
        views: 2,
        height: H,
        width: W,
    };
    let scene = depth_edge_scene();
    let mut depth = vec![0.0; H * W];
    let run = |dims: Dims, k: &[f64], e: &[f64], f: Option<FilterParams>, out: &mut [f32]| {
        aggregate_hints(
            &scene.hints,
            dims,
            CameraSlices {
                intrinsics: k,
                cam_from_world: e,
            },
            &AggregateParams {
                mode: Mode::Clean,
                filter: f,
            },
            Exec::Serial,
            Output {
                depth: out,
                source: None,
            },
        )
    };
    let zero_views = Dims { views: 0, ..dims };
    assert!(matches!(
        run(
            zero_views,
            &scene.intrinsics,
            &scene.poses,
            None,
            &mut depth
        ),
        Err(HintError::Size { .. })
    ));
    let e = run(dims, &scene.intrinsics[..9], &scene.poses, None, &mut depth).unwrap_err();
    assert!(e.to_string().starts_with("intrinsics:"), "{e}");
    let mut singular = scene.intrinsics.clone();
    singular[9] = 0.0;
    let e = run(dims, &singular, &scene.poses, None, &mut depth).unwrap_err();
    assert!(e.to_string().contains("singular"), "{e}");
    let mut scaled = scene.poses.clone();
    scaled[16] = 3.0;
    let e = run(dims, &scene.intrinsics, &scaled, None, &mut depth).unwrap_err();
    assert!(e.to_string().contains("not rigid"), "{e}");
    let even = FilterParams {
        window: 4,
        ..FilterParams::clean_default()
    };
    let e = run(
        dims,
        &scene.intrinsics,
        &scene.poses,
        Some(even),
        &mut depth,
    )
    .unwrap_err();
    assert!(e.to_string().starts_with("window:"), "{e}");
    let bad_surfaces = [
        (
            SurfaceParams {
                window: 65,
                ..SurfaceParams::default()
            },
            "surface_window",
        ),
        (
            SurfaceParams {
                gate: 1.0,
                ..SurfaceParams::default()
            },
            "surface_gate",
        ),
        (
            SurfaceParams {
                tolerance: f64::NAN,
                ..SurfaceParams::default()
            },
            "surface_tolerance",
        ),
        (
            SurfaceParams {
                spread_factor: -1.0,
                ..SurfaceParams::default()
            },
            "surface_spread_factor",
        ),
        (
            SurfaceParams {
                sigma: 0.0,
                ..SurfaceParams::default()
            },
            "surface_sigma",
        ),
        (
            SurfaceParams {
                min_extent: f64::INFINITY,
                ..SurfaceParams::default()
            },
            "surface_min_extent",
        ),
    ];
    for (surface, arg) in bad_surfaces {
        let f = FilterParams {
            surface: Some(surface),
            ..FilterParams::clean_default()
        };
        let e = run(dims, &scene.intrinsics, &scene.poses, Some(f), &mut depth).unwrap_err();
        assert!(e.to_string().starts_with(arg), "{e}");
    }
    let e = run(
        dims,
        &scene.intrinsics,
        &scene.poses,
        None,
        &mut depth[..10],
    )
    .unwrap_err();
    assert!(matches!(e, HintError::Length { .. }));
    let params = SampleParams {
        density: 1.5,
        seed: 0,
        pattern: Pattern::Uniform,
        noise: 0.0,
        outliers: 0.0,
    };
    let mut out = vec![0.0; scene.hints.len()];
    let e = sample_hints(&scene.hints, dims, &params, Exec::Serial, &mut out).unwrap_err();
    assert!(e.to_string().starts_with("density:"), "{e}");
}
