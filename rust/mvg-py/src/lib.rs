//! PyO3 binding of mvg-core, imported as `mvg._core` by `mvg/hints.py` only.
//!
//! Every entry point goes through [`run`]: arrays are borrowed as slices (zero-copy for
//! C-contiguous inputs of the right dtype; `mvg.hints` converts anything else once), the GIL is
//! released with `Python::detach`, the work runs serially (`num_threads=1`) or on a rayon pool
//! owned by this process, and a core [`HintError`] becomes a Python `ValueError`.

use std::sync::{Arc, Mutex};

use mvg_core::{
    aggregate_hints as core_aggregate, bilateral_fill as core_fill, filter_hints as core_filter,
    points_to_hints as core_points, sample_hints as core_sample, AggregateParams, CameraSlices,
    Dims, Exec, FillInput, FillParams, FilterParams, HintError, MapInput, Mode, Output, Pattern,
    SampleParams, SurfaceParams,
};
use numpy::ndarray::{ArrayD, IxDyn};
use numpy::{IntoPyArray, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// Newtype carrying a core error across the binding; converts into `ValueError`.
struct CoreError(HintError);

impl From<HintError> for CoreError {
    fn from(e: HintError) -> Self {
        Self(e)
    }
}

impl From<CoreError> for PyErr {
    fn from(e: CoreError) -> Self {
        PyValueError::new_err(e.0.to_string())
    }
}

fn value_error(msg: String) -> PyErr {
    PyValueError::new_err(msg)
}

/// The process's rayon pool: rebuilt when the process id changes (a forked child, e.g. a torch
/// DataLoader worker, has none of its parent's threads) or when another size is asked for.
/// A parent's pool seen in a child is leaked, never touched: its threads do not exist there.
struct PoolSlot {
    pid: u32,
    threads: usize,
    pool: Arc<rayon::ThreadPool>,
}

static POOL: Mutex<Option<PoolSlot>> = Mutex::new(None);

fn pool(threads: usize) -> Result<Arc<rayon::ThreadPool>, String> {
    let pid = std::process::id();
    let mut slot = POOL.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(s) = slot.as_ref() {
        if s.pid == pid && s.threads == threads {
            return Ok(Arc::clone(&s.pool));
        }
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("mvg-core-{i}"))
        .build()
        .map_err(|e| format!("num_threads: cannot start {threads} threads: {e}"))?;
    let pool = Arc::new(pool);
    if let Some(old) = slot.replace(PoolSlot {
        pid,
        threads,
        pool: Arc::clone(&pool),
    }) {
        if old.pid != pid {
            std::mem::forget(old);
        }
    }
    Ok(pool)
}

/// Most threads a call may ask for: far above any machine's cores, far below a count whose
/// start would take minutes (a million threads is not refused by the system, it is slow).
const MAX_THREADS: usize = 1024;

/// Threads to use: `None` means all available cores.
fn resolve_threads(num_threads: Option<usize>) -> PyResult<usize> {
    match num_threads {
        Some(n) if n == 0 || n > MAX_THREADS => Err(value_error(format!(
            "num_threads: expected an integer in [1, {MAX_THREADS}] or None, got {n}"
        ))),
        Some(n) => Ok(n),
        None => Ok(std::thread::available_parallelism().map_or(1, |n| n.get())),
    }
}

/// The one path into the core: releases the GIL, picks serial or the pool, maps errors.
fn run<R, F>(py: Python<'_>, num_threads: Option<usize>, job: F) -> PyResult<R>
where
    R: Send,
    F: FnOnce(Exec) -> Result<R, HintError> + Send,
{
    let threads = resolve_threads(num_threads)?;
    let outcome: Result<Result<R, HintError>, String> = py.detach(move || {
        if threads == 1 {
            Ok(job(Exec::Serial))
        } else {
            pool(threads).map(|p| p.install(|| job(Exec::Parallel)))
        }
    });
    match outcome {
        Ok(Ok(r)) => Ok(r),
        Ok(Err(e)) => Err(CoreError(e).into()),
        Err(msg) => Err(value_error(msg)),
    }
}

/// A C-contiguous view of `a` with exactly `ndim` dimensions.
fn view<'a, T: numpy::Element>(
    name: &str,
    a: &'a PyReadonlyArrayDyn<'_, T>,
    ndim: usize,
) -> PyResult<(&'a [T], Vec<usize>)> {
    let shape = a.shape().to_vec();
    if shape.len() != ndim {
        return Err(value_error(format!(
            "{name}: expected {ndim} dimensions, got shape {shape:?}"
        )));
    }
    let slice = a
        .as_slice()
        .map_err(|_| value_error(format!("{name}: expected a C-contiguous array")))?;
    Ok((slice, shape))
}

fn to_numpy<'py, T: numpy::Element>(
    py: Python<'py>,
    data: Vec<T>,
    shape: &[usize],
) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    let array = ArrayD::from_shape_vec(IxDyn(shape), data)
        .map_err(|e| value_error(format!("internal shape error: {e}")))?;
    Ok(array.into_pyarray(py))
}

fn parse_mode(compat: Option<&str>) -> PyResult<Mode> {
    match compat {
        None => Ok(Mode::Clean),
        Some("reference") => Ok(Mode::Reference),
        Some(other) => Err(value_error(format!(
            "compat: expected None or \"reference\", got {other:?}"
        ))),
    }
}

fn parse_pattern(pattern: &str) -> PyResult<Pattern> {
    match pattern {
        "uniform" => Ok(Pattern::Uniform),
        "grid" => Ok(Pattern::Grid),
        "lines" => Ok(Pattern::Lines),
        other => Err(value_error(format!(
            "pattern: expected \"uniform\", \"grid\" or \"lines\", got {other:?}"
        ))),
    }
}

/// `depth` `[B, V, H, W]` float32 -> hints, same shape.
#[pyfunction]
#[pyo3(signature = (depth, density, seed, pattern, noise, outliers, num_threads))]
#[allow(clippy::too_many_arguments)]
fn sample_hints<'py>(
    py: Python<'py>,
    depth: PyReadonlyArrayDyn<'py, f32>,
    density: f64,
    seed: u64,
    pattern: &str,
    noise: f64,
    outliers: f64,
    num_threads: Option<usize>,
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let (depth, shape) = view("depth", &depth, 4)?;
    let dims = Dims {
        batch: shape[0],
        views: shape[1],
        height: shape[2],
        width: shape[3],
    };
    let params = SampleParams {
        density,
        seed,
        pattern: parse_pattern(pattern)?,
        noise,
        outliers,
    };
    let out = run(py, num_threads, |exec| {
        let mut out = vec![0.0f32; depth.len()];
        core_sample(depth, dims, &params, exec, &mut out)?;
        Ok(out)
    })?;
    to_numpy(py, out, &shape)
}

/// Filter settings as passed by `mvg.hints` (`None`: no filter).
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct FilterArgs {
    window: usize,
    min_depth_gap: f64,
    relative_depth_gap: f64,
    /// `None`: the angle test alone.
    surface: Option<SurfaceArgs>,
}

/// Settings of the surface test, as `mvg.hints.SURFACE_TEST`.
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct SurfaceArgs {
    window: usize,
    gate: f64,
    tolerance: f64,
    spread_factor: f64,
    sigma: f64,
    min_extent: f64,
}

impl From<FilterArgs> for FilterParams {
    fn from(a: FilterArgs) -> Self {
        Self {
            window: a.window,
            min_depth_gap: a.min_depth_gap,
            relative_depth_gap: a.relative_depth_gap,
            surface: a.surface.map(|s| SurfaceParams {
                window: s.window,
                gate: s.gate,
                tolerance: s.tolerance,
                spread_factor: s.spread_factor,
                sigma: s.sigma,
                min_extent: s.min_extent,
            }),
        }
    }
}

type MapResult<'py> = (
    Bound<'py, PyArrayDyn<f32>>,
    Option<Bound<'py, PyArrayDyn<i32>>>,
);

fn maps_to_numpy<'py>(
    py: Python<'py>,
    (depth, source): (Vec<f32>, Option<Vec<i32>>),
    shape: &[usize],
) -> PyResult<MapResult<'py>> {
    let depth = to_numpy(py, depth, shape)?;
    let source = source.map(|s| to_numpy(py, s, shape)).transpose()?;
    Ok((depth, source))
}

/// `hints` `[B, V, H, W]` float32, `intrinsics` `[B, V, 3, 3]` and `cam_from_world`
/// `[B, V, 4, 4]` float64 -> (`depth` `[B, H, W]`, optional `source` `[B, H, W]` int32).
#[pyfunction]
#[pyo3(signature = (hints, intrinsics, cam_from_world, compat, filter, return_source, num_threads))]
#[allow(clippy::too_many_arguments)]
fn aggregate_hints<'py>(
    py: Python<'py>,
    hints: PyReadonlyArrayDyn<'py, f32>,
    intrinsics: PyReadonlyArrayDyn<'py, f64>,
    cam_from_world: PyReadonlyArrayDyn<'py, f64>,
    compat: Option<&str>,
    filter: Option<FilterArgs>,
    return_source: bool,
    num_threads: Option<usize>,
) -> PyResult<MapResult<'py>> {
    let (hints, shape) = view("hints", &hints, 4)?;
    let (intrinsics, _) = view("intrinsics", &intrinsics, 4)?;
    let (cam_from_world, _) = view("cam_from_world", &cam_from_world, 4)?;
    let dims = Dims {
        batch: shape[0],
        views: shape[1],
        height: shape[2],
        width: shape[3],
    };
    let params = AggregateParams {
        mode: parse_mode(compat)?,
        filter: filter.map(FilterParams::from),
    };
    let out_shape = [shape[0], shape[2], shape[3]];
    let maps = run(py, num_threads, |exec| {
        let n = dims.batch * dims.pixels();
        let mut depth = vec![0.0f32; n];
        let mut source = return_source.then(|| vec![-1i32; n]);
        core_aggregate(
            hints,
            dims,
            CameraSlices {
                intrinsics,
                cam_from_world,
            },
            &params,
            exec,
            Output {
                depth: &mut depth,
                source: source.as_deref_mut(),
            },
        )?;
        Ok((depth, source))
    })?;
    maps_to_numpy(py, maps, &out_shape)
}

/// Filters aggregated maps `hints` `[B, H, W]` float32; `intrinsics` `[B, V, 3, 3]` float64,
/// `cam_from_world` `[B, V, 4, 4]` float64 (clean mode), `source` `[B, H, W]` int32 (clean).
#[pyfunction]
#[pyo3(signature = (hints, source, intrinsics, cam_from_world, compat, filter, return_source, num_threads))]
#[allow(clippy::too_many_arguments)]
fn filter_hints<'py>(
    py: Python<'py>,
    hints: PyReadonlyArrayDyn<'py, f32>,
    source: Option<PyReadonlyArrayDyn<'py, i32>>,
    intrinsics: PyReadonlyArrayDyn<'py, f64>,
    cam_from_world: Option<PyReadonlyArrayDyn<'py, f64>>,
    compat: Option<&str>,
    filter: FilterArgs,
    return_source: bool,
    num_threads: Option<usize>,
) -> PyResult<MapResult<'py>> {
    let (hints, shape) = view("hints", &hints, 3)?;
    let source = source.as_ref().map(|s| view("source", s, 3)).transpose()?;
    let (intrinsics, kshape) = view("intrinsics", &intrinsics, 4)?;
    let poses = cam_from_world
        .as_ref()
        .map(|c| view("cam_from_world", c, 4))
        .transpose()?;
    let dims = Dims {
        batch: shape[0],
        views: kshape[1],
        height: shape[1],
        width: shape[2],
    };
    let mode = parse_mode(compat)?;
    let params = FilterParams::from(filter);
    let source = source.map(|(s, _)| s);
    let poses: &[f64] = poses.map_or(&[], |(p, _)| p);
    let maps = run(py, num_threads, |exec| {
        let n = dims.batch * dims.pixels();
        let mut depth = vec![0.0f32; n];
        let mut out_source = return_source.then(|| vec![-1i32; n]);
        core_filter(
            MapInput {
                depth: hints,
                source,
            },
            dims,
            CameraSlices {
                intrinsics,
                cam_from_world: poses,
            },
            mode,
            &params,
            exec,
            Output {
                depth: &mut depth,
                source: out_source.as_deref_mut(),
            },
        )?;
        Ok((depth, out_source))
    })?;
    maps_to_numpy(py, maps, &shape)
}

/// Settings of the bilateral fill, as passed by `mvg.hints.bilateral_fill`.
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct FillArgs {
    neighbors: usize,
    spatial: f64,
    color: f64,
    ridge: f64,
    color_window: usize,
    guide_sigma: f64,
}

/// `hints` `[B, H, W]` float32, `image` `[B, C, H, W]` float32, optional `guide` `[B, H, W]`
/// float32 -> the filled `[B, H, W]` float32.
#[pyfunction]
#[pyo3(signature = (hints, image, guide, settings, num_threads))]
fn bilateral_fill<'py>(
    py: Python<'py>,
    hints: PyReadonlyArrayDyn<'py, f32>,
    image: PyReadonlyArrayDyn<'py, f32>,
    guide: Option<PyReadonlyArrayDyn<'py, f32>>,
    settings: FillArgs,
    num_threads: Option<usize>,
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let (hints, shape) = view("hints", &hints, 3)?;
    let (image, image_shape) = view("image", &image, 4)?;
    let guide = guide.as_ref().map(|g| view("guide", g, 3)).transpose()?;
    let dims = Dims {
        batch: shape[0],
        views: 1,
        height: shape[1],
        width: shape[2],
    };
    let params = FillParams {
        neighbors: settings.neighbors,
        spatial: settings.spatial,
        color: settings.color,
        ridge: settings.ridge,
        color_window: settings.color_window,
        guide_sigma: settings.guide_sigma,
    };
    let input = FillInput {
        hints,
        image,
        channels: image_shape[1],
        guide: guide.map(|(g, _)| g),
    };
    let out = run(py, num_threads, |exec| {
        let mut out = vec![0.0f32; hints.len()];
        core_fill(input, dims, &params, exec, &mut out)?;
        Ok(out)
    })?;
    to_numpy(py, out, &shape)
}

/// `mvg_core::derive_seed` (SplitMix64 mixing of a seed and indices).
#[pyfunction]
fn derive_seed(seed: u64, indices: Vec<u64>) -> u64 {
    mvg_core::derive_seed(seed, &indices)
}

/// `points` `[B, N, 3]` float64 (world), `intrinsics` `[B, V, 3, 3]` and `cam_from_world`
/// `[B, V, 4, 4]` float64 -> hint maps `[B, V, height, width]` float32.
#[pyfunction]
#[pyo3(signature = (points, intrinsics, cam_from_world, height, width, num_threads))]
#[allow(clippy::too_many_arguments)]
fn points_to_hints<'py>(
    py: Python<'py>,
    points: PyReadonlyArrayDyn<'py, f64>,
    intrinsics: PyReadonlyArrayDyn<'py, f64>,
    cam_from_world: PyReadonlyArrayDyn<'py, f64>,
    height: usize,
    width: usize,
    num_threads: Option<usize>,
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let (points, pshape) = view("points", &points, 3)?;
    let (intrinsics, kshape) = view("intrinsics", &intrinsics, 4)?;
    let (cam_from_world, _) = view("cam_from_world", &cam_from_world, 4)?;
    let dims = Dims {
        batch: pshape[0],
        views: kshape[1],
        height,
        width,
    };
    let out = run(py, num_threads, |exec| {
        dims.validate("size")?; // before the output is allocated
        let mut out = vec![0.0f32; dims.stack_len()?];
        core_points(
            points,
            pshape[1],
            dims,
            CameraSlices {
                intrinsics,
                cam_from_world,
            },
            exec,
            &mut out,
        )?;
        Ok(out)
    })?;
    to_numpy(py, out, &[dims.batch, dims.views, height, width])
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(sample_hints, m)?)?;
    m.add_function(wrap_pyfunction!(aggregate_hints, m)?)?;
    m.add_function(wrap_pyfunction!(filter_hints, m)?)?;
    m.add_function(wrap_pyfunction!(bilateral_fill, m)?)?;
    m.add_function(wrap_pyfunction!(points_to_hints, m)?)?;
    m.add_function(wrap_pyfunction!(derive_seed, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
