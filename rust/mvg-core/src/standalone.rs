//! The occlusion filter on an already aggregated map (`[batch, height, width]`), for maps that
//! did not come from [`crate::aggregate_hints`] (or were edited since).
//!
//! Clean mode needs the source map (which view measured each hint) and the cameras; the
//! sub-pixel positions lost by rounding are unknown here, so hints are taken at pixel centres,
//! and the surface test reads the reference's hints from the pixels whose source is 0.
//! Reference mode needs only the reference intrinsics.

use crate::aggregate::{CameraSlices, Mode, Output};
use crate::bits::{is_valid, RowBits};
use crate::camera::{cameras_from_slices, intrinsics_from_slice, Camera};
use crate::dims::{for_each_pair, Dims, Exec};
use crate::error::{check_len, HintError};
use crate::filter::{filter_clean, filter_reference, FilterParams};
use crate::map::{HintMap, Hit};

/// An aggregated map stack `[batch, height, width]` and, for clean mode, its source map.
#[derive(Debug, Clone, Copy)]
pub struct MapInput<'a> {
    pub depth: &'a [f32],
    pub source: Option<&'a [i32]>,
}

/// Builds the map of one sample from its depth and source maps, copying `depth` into `out`.
fn map_from_sources<'a>(
    depth: &[f32],
    source: &[i32],
    views: usize,
    dims: Dims,
    sample: usize,
    out: &'a mut [f32],
) -> Result<HintMap<'a>, HintError> {
    let mut winners = Vec::new();
    for (p, ((&d, &s), o)) in depth.iter().zip(source).zip(out.iter_mut()).enumerate() {
        *o = 0.0;
        if !is_valid(d) {
            continue;
        }
        *o = d;
        match s {
            0 => {}
            s if s >= 1 && (s as usize) < views => winners.push(Hit {
                row: (p / dims.width) as u32,
                col: (p % dims.width) as u32,
                z: d,
                dx: 0.0,
                dy: 0.0,
                view: s as u16,
            }),
            s => {
                return Err(HintError::Value {
                    arg: "source",
                    problem: format!(
                        "sample {sample}, pixel (row {}, column {}) holds a hint but source {s}; \
                         expected a view index in [0, {views})",
                        p / dims.width,
                        p % dims.width
                    ),
                })
            }
        }
    }
    let references = RowBits::from_fn(dims.height, dims.width, |p| {
        source[p] == 0 && is_valid(depth[p])
    });
    Ok(HintMap::new(
        dims.height,
        dims.width,
        out,
        references,
        &winners,
    ))
}

/// Filters aggregated maps `depth` (`[batch, height, width]`); `dims.views` is the number of
/// cameras per sample. Clean mode needs `source` and both camera buffers; reference mode only
/// the intrinsics (`cam_from_world` may be empty).
pub fn filter_hints(
    input: MapInput<'_>,
    dims: Dims,
    cameras: CameraSlices<'_>,
    mode: Mode,
    params: &FilterParams,
    exec: Exec,
    out: Output<'_>,
) -> Result<(), HintError> {
    let MapInput { depth, source } = input;
    dims.validate("hints")?;
    params.validate()?;
    let n = dims.pixels();
    check_len("hints", depth, dims.batch * n)?;
    check_len("out", out.depth, dims.batch * n)?;
    if let Some(s) = &out.source {
        check_len("source", s, dims.batch * n)?;
    }
    let cams: Vec<Camera> = match mode {
        Mode::Clean => {
            let Some(src) = source else {
                return Err(HintError::Value {
                    arg: "source",
                    problem: "the clean filter needs the source map (aggregate_hints(..., \
                              return_source=True)) to know which camera measured each hint"
                        .into(),
                });
            };
            check_len("source", src, dims.batch * n)?;
            cameras_from_slices(
                cameras.intrinsics,
                cameras.cam_from_world,
                dims.batch,
                dims.views,
            )?
        }
        Mode::Reference => {
            check_len(
                "intrinsics",
                cameras.intrinsics,
                dims.batch * dims.views * 9,
            )?;
            (0..dims.batch * dims.views)
                .map(|i| {
                    let (k, k_inv) = intrinsics_from_slice(
                        &cameras.intrinsics[9 * i..9 * i + 9],
                        i / dims.views,
                        i % dims.views,
                    )?;
                    let (rotation, translation) =
                        (nalgebra::Matrix3::identity(), nalgebra::Vector3::zeros());
                    Ok(Camera {
                        k,
                        k_inv,
                        rotation,
                        translation,
                    })
                })
                .collect::<Result<_, HintError>>()?
        }
    };
    // Validate every sample's source map before doing any work, so errors are deterministic.
    let mut maps_ok = Ok(());
    if let (Mode::Clean, Some(src)) = (mode, source) {
        for b in 0..dims.batch {
            let mut scratch = vec![0.0; n];
            if let Err(e) = map_from_sources(
                &depth[b * n..(b + 1) * n],
                &src[b * n..(b + 1) * n],
                dims.views,
                dims,
                b,
                &mut scratch,
            ) {
                maps_ok = Err(e);
                break;
            }
        }
    }
    maps_ok?;
    for_each_pair(
        exec,
        out.depth,
        out.source,
        n,
        |b, out_depth, out_source| {
            let sample_cams = &cams[b * dims.views..(b + 1) * dims.views];
            let d = &depth[b * n..(b + 1) * n];
            let mut map = match (mode, source) {
                (Mode::Clean, Some(src)) => {
                    match map_from_sources(
                        d,
                        &src[b * n..(b + 1) * n],
                        dims.views,
                        dims,
                        b,
                        out_depth,
                    ) {
                        Ok(m) => m,
                        Err(_) => return, // unreachable: validated above
                    }
                }
                _ => {
                    let references = RowBits::copy_hints(d, dims.width, out_depth);
                    HintMap::new(dims.height, dims.width, out_depth, references, &[])
                }
            };
            let removed = match mode {
                Mode::Clean => filter_clean(&map, sample_cams, params, exec),
                Mode::Reference => filter_reference(map.depth, &sample_cams[0], dims.width, params),
            };
            map.remove(&removed);
            if let Some(s) = out_source {
                match (mode, source) {
                    (Mode::Clean, _) => map.write_sources(s),
                    // The map alone does not say who measured a hint: report the input's sources.
                    (Mode::Reference, Some(src)) => {
                        for ((o, &i), &d) in s
                            .iter_mut()
                            .zip(&src[b * n..(b + 1) * n])
                            .zip(map.depth.iter())
                        {
                            *o = if d > 0.0 { i } else { -1 };
                        }
                    }
                    (Mode::Reference, None) => map.write_sources(s),
                }
            }
        },
    );
    Ok(())
}
