"""Sparse depth hints: sampling, multi-view aggregation, occlusion filtering, their
image-guided fill into dense depth (:func:`bilateral_fill`), and the hint maps of world points
(:func:`points_to_hints`).

The work is done by the Rust core (``mvg._core``); this module is its only importer. It
accepts numpy arrays and torch tensors, with or without a leading batch dimension, converts
them once to C-contiguous float32 (maps) or float64 (cameras), checks shapes and arguments,
and returns the same kind as the main input, on the same device, in float32.

Conventions (see ``docs/architecture.md``): view 0 is the reference; ``intrinsics`` are pixel
intrinsics with pixel centres at integer coordinates; ``cam_from_world`` maps world points to
camera coordinates. A depth that is finite and ``> 0`` is a hint; 0, negative, NaN or inf
means "no hint" (outputs use 0).

Typical use::

    seed = derive_seed(base_seed, epoch, index)
    hints = sample_hints(depth, 0.03, seed=seed)                      # [V,H,W]
    ref = aggregate_hints(hints, intrinsics, cam_from_world, filter="occlusion")  # [H,W]
"""

from __future__ import annotations

import logging
import numbers
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from mvg import _core

if TYPE_CHECKING:
    from mvg._core import FillSettings, FilterSettings, SurfaceSettings

__all__ = [
    "BILATERAL",
    "aggregate_hints",
    "bilateral_fill",
    "derive_seed",
    "filter_hints",
    "hints_density",
    "points_to_hints",
    "reject_outlier_hints",
    "sample_hints",
]

logger = logging.getLogger(__name__)

_U64 = 1 << 64
PATTERNS = ("uniform", "grid", "lines")
#: Relative depth gap of the clean occlusion filter when no gap is given (2 % of the depth).
DEFAULT_RELATIVE_DEPTH_GAP = 0.02
#: Zhao's epsilon in raw depth units, as in the authors' code (``compat="reference"``).
REFERENCE_DEPTH_GAP = 3.0
#: Largest filter window (the core keeps one bit per window row in a 64-bit word).
MAX_WINDOW = 63
#: Most threads a call may ask for (as the core's binding): above it, starting them would take
#: minutes, not fail.
MAX_THREADS = 1024
#: Settings of the clean filter's surface test (see :func:`filter_hints`): a projected hint
#: must agree with a plane (in inverse depth) fitted to the reference view's own hints in the
#: ``window x window`` box around it that lie within ``gate`` of its depth, weighted by
#: ``1 / (1 + r^2 / sigma^2)`` at ``r`` pixels, to within ``tolerance`` plus ``spread_factor``
#: times the fit's relative RMS residual; fewer than 3 samples, or samples spanning less than
#: ``min_extent`` px^2 across (smallest covariance eigenvalue) or on a line, give their
#: weighted mean.
#: Gate and tolerances are fractions of depth, so the setting does not depend on scene units.
#: Chosen on ICL-NUIM (exact depth) and HoloLens (sensor depth) with
#: ``bench/hint_quality.py`` and checked on other frames and seeds there.
SURFACE_TEST: SurfaceSettings = {
    "window": 15,
    "gate": 0.10,
    "tolerance": 0.015,
    "spread_factor": 0.5,
    "sigma": 3.0,
    "min_extent": 0.25,
}

#: :func:`bilateral_fill`'s defaults, chosen on the first 8 of the 25 HoloLens test keyframes
#: (fmvg hints at 0.1 %, 0.5 %, 3 % and 3 % on scan lines, ``err_rel_0.02_nonhint``):
#: ``spatial`` 0.3 suits sparse uniform hints best, 0.5 scan lines; colour 0.1-0.3 all within 1 %.
#: ``guide_sigma`` applies only with a ``guide`` (see :data:`mvg.baselines.BILATERAL_MVS`).
BILATERAL: FillSettings = {"neighbors": 12, "spatial": 0.4, "color": 0.15, "ridge": 1e-2, "color_window": 1, "guide_sigma": 0.07}


# ----------------------------------------------------------------------------- conversions


def _torch_tensor_type() -> Any:
    """``torch.Tensor`` when torch is already imported, else None (never imports torch)."""
    torch = sys.modules.get("torch")
    return getattr(torch, "Tensor", None)


def _is_tensor(x: Any) -> bool:
    tensor = _torch_tensor_type()
    return tensor is not None and isinstance(x, tensor)


def _to_numpy(x: Any, name: str, dtype: type | None) -> np.ndarray:
    """``x`` (array-like or torch tensor) as a C-contiguous array of ``dtype`` (None: its own,
    float32 for a half-precision tensor); copies only when the dtype, layout or device requires
    it. Also :mod:`mvg.infer`'s conversion."""
    if _is_tensor(x):
        t = x.detach()
        if t.dtype in (_torch_dtype("float16"), _torch_dtype("bfloat16")):
            t = t.float()  # numpy has no bfloat16; float32 holds both exactly
        x = t.cpu().numpy()
    try:
        arr = np.asarray(x)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected an array or tensor, got {type(x).__name__}") from exc
    if arr.dtype == np.bool_ or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        raise TypeError(
            f"{name}: expected a real floating-point or integer array, got dtype {arr.dtype}"
        )
    return np.ascontiguousarray(arr, dtype=dtype)


#: Float rounding of poses or world points, as a fraction of the cameras' (points') spread, above
#: which they get a warning (float32 coordinates 5e6 units from the origin round in steps of 0.5).
POSE_ROUNDING_WARNING = 1e-4


def _warn_if_rounded(name: str, given: np.ndarray, extent: Callable[[], tuple[float, float]]) -> None:
    """Warn when ``given`` came in a float type narrower than float64 whose rounding at its
    largest magnitude is a visible part of its spread (``extent() -> (magnitude, spread)``, only
    computed for narrow types): the precision was lost before mvg saw it."""
    if not (np.issubdtype(given.dtype, np.floating) and given.dtype.itemsize < 8):
        return
    magnitude, spread = extent()
    step = magnitude * float(np.finfo(given.dtype).eps)
    if spread > 0 and step > POSE_ROUNDING_WARNING * spread:
        logger.warning(
            "%s: %s values up to %.3g are rounded in steps of %.2g, with a spread of %.2g; pass "
            "float64 (coordinates far from the origin lose their precision in float32)",
            name, given.dtype, magnitude, step, spread,
        )


def _camera_matrices(x: Any, name: str) -> np.ndarray:
    """``x`` as float64 (also :mod:`mvg.infer`'s conversion of cameras); poses (``[..,4,4]``) that
    came in a narrower float type far from the world's origin get :func:`_warn_if_rounded`'s
    warning, with the camera centres' spread."""
    given = _to_numpy(x, name, None)
    arr = np.ascontiguousarray(given, dtype=np.float64)
    if arr.ndim >= 3 and arr.shape[-2:] == (4, 4):

        def extent() -> tuple[float, float]:
            if not np.isfinite(arr).all():
                return 0.0, 0.0  # refused later, with the camera named
            translation = arr[..., :3, 3]
            centres = -np.einsum("...ji,...j->...i", arr[..., :3, :3], translation).reshape(-1, 3)
            return float(np.abs(translation).max()), float(np.ptp(centres, axis=0).max())

        _warn_if_rounded(name, given, extent)
    return arr


def _torch_dtype(name: str) -> Any:
    return getattr(sys.modules["torch"], name)


def _like(out: np.ndarray, template: Any) -> Any:
    """``out`` as the kind of ``template``: a torch tensor on its device, or the numpy array."""
    if _is_tensor(template):
        torch = sys.modules["torch"]
        return torch.from_numpy(out).to(template.device)
    return out


def _shape_str(shape: tuple[Any, ...]) -> str:
    return "[" + ", ".join(str(s) for s in shape) + "]"


# ----------------------------------------------------------------------------- argument checks


def _check_fraction(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected a number in [0, 1], got {type(value).__name__}")
    value = float(value)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name}: expected a number in [0, 1], got {value}")
    return value


def _check_nonnegative(name: str, value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected {what}, got {type(value).__name__}")
    value = float(value)
    if not (np.isfinite(value) and value >= 0.0):
        raise ValueError(f"{name}: expected {what}, got {value}")
    return value


def _check_u64(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name}: expected an integer in [0, 2**64), got {type(value).__name__}")
    value = int(value)
    if not 0 <= value < _U64:
        raise ValueError(f"{name}: expected an integer in [0, 2**64), got {value}")
    return value


def _check_threads(num_threads: Any) -> int | None:
    if num_threads is None:
        return None
    if isinstance(num_threads, bool) or not isinstance(num_threads, numbers.Integral):
        raise TypeError(
            f"num_threads: expected an integer in [1, {MAX_THREADS}] or None, got {type(num_threads).__name__}"
        )
    if not 1 <= int(num_threads) <= MAX_THREADS:
        raise ValueError(f"num_threads: expected an integer in [1, {MAX_THREADS}] or None, got {num_threads}")
    return int(num_threads)


def _check_window(window: Any) -> int:
    if isinstance(window, bool) or not isinstance(window, numbers.Integral):
        raise TypeError(f"window: expected an odd positive integer, got {type(window).__name__}")
    window = int(window)
    if window < 1 or window % 2 == 0 or window > MAX_WINDOW:
        raise ValueError(
            f"window: expected an odd integer in [1, {MAX_WINDOW}] (e.g. 7), got {window}"
        )
    return window


def _check_choice(name: str, value: Any, choices: tuple[Any, ...]) -> Any:
    if value not in choices:
        raise ValueError(f"{name}: expected one of {choices!r}, got {value!r}")
    return value


def _filter_settings(
    compat: str | None,
    window: Any,
    min_depth_gap: Any,
    relative_depth_gap: Any,
    surface_test: Any,
) -> FilterSettings:
    """The filter settings the core expects, with the defaults of each mode."""
    window = _check_window(window)
    if not isinstance(surface_test, bool):
        raise TypeError(f"surface_test: expected True or False, got {type(surface_test).__name__}")
    if min_depth_gap is not None:
        min_depth_gap = _check_nonnegative(
            "min_depth_gap", min_depth_gap, "a finite depth gap >= 0 in depth units"
        )
    if relative_depth_gap is not None:
        relative_depth_gap = _check_nonnegative(
            "relative_depth_gap", relative_depth_gap, "a fraction of depth in [0, 1)"
        )
        if relative_depth_gap >= 1.0:
            raise ValueError(
                f"relative_depth_gap: expected a fraction of depth in [0, 1), got {relative_depth_gap}"
            )
    if compat == "reference":
        if relative_depth_gap is not None:
            raise ValueError(
                "relative_depth_gap: compat='reference' uses the authors' absolute gap only; "
                "pass min_depth_gap (default 3.0 raw depth units) instead"
            )
        return {
            "window": window,
            "min_depth_gap": REFERENCE_DEPTH_GAP if min_depth_gap is None else min_depth_gap,
            "relative_depth_gap": 0.0,
            "surface": None,
        }
    if min_depth_gap is None and relative_depth_gap is None:
        relative_depth_gap = DEFAULT_RELATIVE_DEPTH_GAP
    return {
        "window": window,
        "min_depth_gap": 0.0 if min_depth_gap is None else min_depth_gap,
        "relative_depth_gap": 0.0 if relative_depth_gap is None else relative_depth_gap,
        "surface": SURFACE_TEST.copy() if surface_test else None,
    }


def _views_stack(x: np.ndarray, name: str) -> tuple[np.ndarray, tuple[int, ...]]:
    """``[..,V,H,W]`` (or ``[H,W]``) as ``[B,V,H,W]``, with the leading shape to restore."""
    if x.ndim == 2:
        return x[None, None], ()
    if x.ndim == 3:
        return x[None], (x.shape[0],)
    if x.ndim == 4:
        return x, x.shape[:2]
    raise ValueError(
        f"{name}: expected shape [H, W], [V, H, W] or [B, V, H, W], got {_shape_str(x.shape)}"
    )


def _cameras(
    x: Any, name: str, lead: tuple[int, ...], size: int, what: str
) -> np.ndarray:
    """Camera matrices ``[*lead, size, size]`` as float64 ``[B, V, size, size]``."""
    arr = _camera_matrices(x, name)
    expected = (*lead, size, size)
    if arr.shape != expected:
        raise ValueError(
            f"{name}: expected {what} of shape {_shape_str(expected)}, got {_shape_str(arr.shape)}"
        )
    return arr.reshape(-1, lead[-1], size, size)


# ----------------------------------------------------------------------------- public API


def derive_seed(seed: int, *indices: int) -> int:
    """A stable 64-bit seed for ``(seed, *indices)`` (SplitMix64 mixing).

    ``derive_seed(seed, epoch, index)`` gives each sample of each epoch its own stream; the
    core then draws view ``v`` of batch entry ``b`` from ``derive_seed(seed, b, v)``. All
    arguments are integers in ``[0, 2**64)``.
    """
    seed = _check_u64("seed", seed)
    checked = [_check_u64(f"indices[{i}]", v) for i, v in enumerate(indices)]
    return int(_core.derive_seed(seed, checked))


def sample_hints(
    depth: Any,
    density: float,
    *,
    seed: int,
    pattern: str = "uniform",
    noise: float = 0.0,
    outliers: float = 0.0,
    num_threads: int | None = None,
) -> Any:
    """Samples sparse hints from dense depth maps.

    Args:
        depth: ``[H,W]``, ``[V,H,W]`` or ``[B,V,H,W]`` depth (numpy or torch); values that are
            not finite and positive are never kept.
        density: fraction of pixels to keep, in ``[0, 1]``. ``"uniform"`` keeps each valid
            pixel with this probability; ``"grid"`` keeps a regular lattice of step
            ``1/sqrt(density)`` (ToF-like); ``"lines"`` keeps horizontal scan lines
            ``sqrt(8/density)`` rows apart, sampled 8 times more densely along the line
            (LiDAR-like). Grid and lines keep only the valid pixels of the lattice.
        seed: integer in ``[0, 2**64)``. Results depend only on ``(seed, batch index, view
            index)``, not on the thread count.
        noise: relative standard deviation of Gaussian noise, ``d * (1 + noise * N(0,1))``; a
            hint pushed to ``<= 0`` is dropped.
        outliers: fraction of kept hints replaced by a depth drawn uniformly between the
            view's smallest and largest valid depth.
        num_threads: worker threads (None: all cores; 1: serial; at most 1024).

    Returns:
        Hints with the shape of ``depth``, float32, 0 where there is no hint.
    """
    density = _check_fraction("density", density)
    seed = _check_u64("seed", seed)
    pattern = _check_choice("pattern", pattern, PATTERNS)
    noise = _check_nonnegative("noise", noise, "a finite relative standard deviation >= 0")
    outliers = _check_fraction("outliers", outliers)
    num_threads = _check_threads(num_threads)
    arr = _to_numpy(depth, "depth", np.float32)
    stack, _ = _views_stack(arr, "depth")
    out = _core.sample_hints(stack, density, seed, pattern, noise, outliers, num_threads)
    return _like(out.reshape(arr.shape), depth)


def aggregate_hints(
    hints: Any,
    intrinsics: Any,
    cam_from_world: Any,
    *,
    filter: str | None = None,
    window: int = 7,
    min_depth_gap: float | None = None,
    relative_depth_gap: float | None = None,
    surface_test: bool = True,
    compat: str | None = None,
    num_threads: int | None = None,
    return_source: bool = False,
) -> Any:
    """Reprojects every view's hints into the reference view (view 0).

    Each source hint ``d`` at pixel ``q`` becomes the 3-D point ``d K_v^-1 q`` in camera ``v``,
    goes to world and then to the reference camera; its value is the depth there, at the
    nearest pixel (round half to even). Points behind the reference camera or outside its
    image are dropped; among projected hints on one pixel the nearest wins; the reference's
    own hints always win. Camera math is f64, and the result does not depend on threads.

    Args:
        hints: ``[V,H,W]`` or ``[B,V,H,W]`` per-view hints (numpy or torch).
        intrinsics: ``[..,V,3,3]`` pixel intrinsics.
        cam_from_world: ``[..,V,4,4]`` rigid world-to-camera poses.
        filter: None, or ``"occlusion"`` to remove hints occluded in the reference view (see
            :func:`filter_hints` for the tests and parameters).
        window: odd side (at most 63) of the occlusion test's neighbourhood.
        min_depth_gap: absolute depth gap of the occlusion test in depth units. Clean mode
            default: none. ``compat="reference"`` default: 3.0 (the authors' epsilon).
        relative_depth_gap: the occlusion test's depth gap as a fraction of the farther depth
            (clean mode). When neither gap is given it is 2 %, which works in any scene unit;
            when both are given the larger applies.
        surface_test: clean mode: also run the surface test (:data:`SURFACE_TEST`, relative
            to depth); False leaves the occlusion test alone. Ignored by
            ``compat="reference"``.
        compat: None, or ``"reference"`` to reproduce the authors' implementation: projected
            points are clamped onto the image border, the last writer in row-major order wins
            within a view, later views overwrite earlier ones and the reference's own hints,
            non-hint source pixels erase the pixel of their epipole, and the filter is their
            7x7 Zhao test (KITTI extrinsics, epsilon in raw depth units, thresholds 0.1/0.01).
            Camera math stays f64, so values can differ from their float32 ones in the last bit.
        num_threads: worker threads (None: all cores; 1: serial; at most 1024).
        return_source: also return the view index of every hint (``-1`` none, 0 reference).

    Returns:
        ``[..,H,W]`` float32 hints of the reference view, and with ``return_source`` a tuple
        ``(hints, source)`` with ``source`` ``[..,H,W]`` int32.
    """
    compat = _check_choice("compat", compat, (None, "reference"))
    filter = _check_choice("filter", filter, (None, "occlusion"))
    settings = _filter_settings(compat, window, min_depth_gap, relative_depth_gap, surface_test)
    num_threads = _check_threads(num_threads)
    arr = _to_numpy(hints, "hints", np.float32)
    if arr.ndim not in (3, 4):
        raise ValueError(
            f"hints: expected shape [V, H, W] or [B, V, H, W], got {_shape_str(arr.shape)}"
        )
    if arr.shape[-3] == 0:
        raise ValueError(
            f"hints: expected at least one view (V >= 1, view 0 is the reference), got shape "
            f"{_shape_str(arr.shape)}"
        )
    stack, _ = _views_stack(arr, "hints")
    lead = arr.shape[:-2]
    k = _cameras(intrinsics, "intrinsics", lead, 3, "pixel intrinsics")
    e = _cameras(cam_from_world, "cam_from_world", lead, 4, "world-to-camera poses")
    depth, source = _core.aggregate_hints(
        stack, k, e, compat, settings if filter else None, bool(return_source), num_threads
    )
    out_shape = arr.shape[:-3] + arr.shape[-2:]
    out = _like(depth.reshape(out_shape), hints)
    if return_source:
        assert source is not None  # the core returns it when asked
        return out, _like(source.reshape(out_shape), hints)
    return out


def filter_hints(
    hints: Any,
    intrinsics: Any,
    cam_from_world: Any = None,
    *,
    source: Any = None,
    window: int = 7,
    min_depth_gap: float | None = None,
    relative_depth_gap: float | None = None,
    surface_test: bool = True,
    compat: str | None = None,
    num_threads: int | None = None,
    return_source: bool = False,
) -> Any:
    """Removes hints of an aggregated reference map that the reference camera cannot see.

    Clean mode (after Zhao et al., as the paper intends), on each hint ``p`` measured by a
    source camera (the reference's own hints are direct measurements and are never removed);
    both tests see the unfiltered map.

    1. Occlusion (angle) test: ``p`` is removed when a neighbour ``q`` in the
       ``window x window`` box is nearer by more than the gap (see :func:`aggregate_hints`)
       and lies on the other side of ``p`` in the reference image (column or row) than in
       azimuth or elevation about the centre of the camera that measured ``p``.
    2. Surface test (``surface_test``, settings :data:`SURFACE_TEST`): the reference's own
       hints in a 15 x 15 box that lie within 10 % of ``p``'s depth describe ``p``'s surface;
       a plane in inverse depth fitted to them (distance-weighted; their mean when fewer
       than 3 or collinear) must predict ``p``'s depth at its sub-pixel position to within
       1.5 % plus half the fit's residual spread. A box holding reference hints of which none
       lies within 10 % also removes ``p``; a box without reference hints leaves it alone.
       It catches what the occlusion test cannot see: hints a few percent off the surface
       the reference sees around them (sensor or pose noise on smooth surfaces) and
       occluded points without a nearer neighbour in the occlusion window. Sub-pixel
       positions are known only inside :func:`aggregate_hints`; a map passed here is taken
       at pixel centres.

    ``compat="reference"`` runs the authors' variant instead (see :func:`aggregate_hints`),
    which needs only the reference intrinsics and may remove any hint.

    Args:
        hints: ``[H,W]`` or ``[B,H,W]`` aggregated hints.
        intrinsics: ``[..,V,3,3]`` (clean) or ``[..,3,3]`` / ``[..,V,3,3]`` (reference; view 0
            is used).
        cam_from_world: ``[..,V,4,4]`` (clean mode only).
        source: ``[..,H,W]`` integer view index of each hint, as returned by
            ``aggregate_hints(..., return_source=True)`` (clean mode; optional in reference
            mode, where it is only passed through).
        window, min_depth_gap, relative_depth_gap, surface_test, compat, num_threads,
            return_source: as in :func:`aggregate_hints`.

    Returns:
        Filtered ``[..,H,W]`` float32 hints, and with ``return_source`` ``(hints, source)``.
    """
    compat = _check_choice("compat", compat, (None, "reference"))
    settings = _filter_settings(compat, window, min_depth_gap, relative_depth_gap, surface_test)
    num_threads = _check_threads(num_threads)
    arr = _to_numpy(hints, "hints", np.float32)
    if arr.ndim not in (2, 3):
        raise ValueError(f"hints: expected shape [H, W] or [B, H, W], got {_shape_str(arr.shape)}")
    lead = arr.shape[:-2]
    stack = arr.reshape(-1, *arr.shape[-2:])
    k_arr = _to_numpy(intrinsics, "intrinsics", np.float64)
    if compat == "reference" and k_arr.shape == (*lead, 3, 3):
        k_arr = k_arr[..., None, :, :]
    if k_arr.ndim != len(lead) + 3 or k_arr.shape[: len(lead)] != lead or k_arr.shape[-2:] != (3, 3):
        expected = f"{_shape_str((*lead, 'V', 3, 3))}" if compat is None else (
            f"{_shape_str((*lead, 3, 3))} or {_shape_str((*lead, 'V', 3, 3))}"
        )
        raise ValueError(
            f"intrinsics: expected pixel intrinsics of shape {expected}, got "
            f"{_shape_str(k_arr.shape)}"
        )
    views = k_arr.shape[-3]
    if views == 0:
        raise ValueError("intrinsics: expected at least one view (V >= 1), got V = 0")
    k = np.ascontiguousarray(k_arr.reshape(-1, views, 3, 3))
    src = None
    if source is not None:
        src_arr = _to_numpy(source, "source", np.int64)
        if src_arr.shape != arr.shape:
            raise ValueError(
                f"source: expected shape {_shape_str(arr.shape)} (that of hints), got "
                f"{_shape_str(src_arr.shape)}"
            )
        if src_arr.size and (src_arr.min() < -1 or src_arr.max() >= views):
            raise ValueError(f"source: expected view indices in [-1, {views}), got values "
                             f"in [{src_arr.min()}, {src_arr.max()}]")
        src = np.ascontiguousarray(src_arr.reshape(stack.shape), dtype=np.int32)
    e = None
    if compat is None:
        if cam_from_world is None:
            raise ValueError(
                "cam_from_world: the clean filter needs the poses of every view; "
                "pass compat='reference' for the authors' filter, which needs none"
            )
        if src is None:
            raise ValueError(
                "source: the clean filter needs the view index of every hint "
                "(aggregate_hints(..., return_source=True))"
            )
        e = _cameras(cam_from_world, "cam_from_world", (*lead, views), 4, "world-to-camera poses")
    depth, out_source = _core.filter_hints(
        stack, src, k, e, compat, settings, bool(return_source), num_threads
    )
    out = _like(depth.reshape(arr.shape), hints)
    if return_source:
        assert out_source is not None  # the core returns it when asked
        return out, _like(out_source.reshape(arr.shape), hints)
    return out


def _check_positive(name: str, value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (0 < float(value) < float("inf")):
        raise ValueError(f"{name}: expected {what}, got {value!r}")
    return float(value)


def _check_count(name: str, value: Any, what: str, *, minimum: int = 1, odd: bool = False) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum or (odd and value % 2 == 0):
        raise ValueError(f"{name}: expected {what}, got {value!r}")
    return int(value)


def bilateral_fill(
    hints: Any,
    image: Any,
    *,
    guide: Any = None,
    neighbors: int = BILATERAL["neighbors"],
    spatial: float = BILATERAL["spatial"],
    color: float = BILATERAL["color"],
    ridge: float = BILATERAL["ridge"],
    color_window: int = BILATERAL["color_window"],
    guide_sigma: float = BILATERAL["guide_sigma"],
    num_threads: int | None = None,
) -> Any:
    """Dense depth from sparse hints, guided by the image of the same view (Rust core).

    At every pixel ``p``, the value at ``p`` of the plane (depth over pixel offsets) fitted by
    weighted least squares to its ``neighbors`` nearest hints ``q`` (by pixel distance, ties by
    the hints' row-major order), with weights ``exp(-|q - p|^2 / (2 (spatial s)^2))
    exp(-|c_q - c_p|^2 / (2 color^2))`` (``s`` the mean hint spacing ``sqrt(H W / n)``, ``c`` the
    colour averaged over the ``color_window`` box around the pixel, clipped to the image), and the
    slopes (in units of ``s``) pulled towards 0 by ``ridge``; clamped to the range of the hints;
    hint pixels keep their value. Depth edges mostly follow colour edges, so the fill does not
    average across them. Zeros without hints, the hint's value with one; a system that cannot be
    solved (only with ``ridge=0``) gives the weighted mean.

    ``guide``: an optional depth map of the same view (e.g. an MVS network's), whose depth edges
    the fill should follow too: each weight is further multiplied by ``exp(-(ln g_q - ln g_p)^2 /
    (2 guide_sigma^2))`` where both guide depths are valid (finite, ``> 0``; a pair with an
    invalid one keeps its weight). Only relative changes matter, so a guide wrong in scale, or by
    tens of per cent, still separates a foreground from what lies behind it.

    Args:
        hints: ``[H,W]`` or ``[B,H,W]`` (numpy or torch); finite values ``> 0`` are hints.
        image: ``[3,H,W]`` or ``[B,3,H,W]`` RGB (0-1) of the hints' view.
        guide: ``None``, or a depth map shaped like ``hints``.
        neighbors: hints per fit (>= 1); spatial, color, guide_sigma: scales (> 0);
        ridge: slope penalty (>= 0); color_window: odd box side (>= 1).
        num_threads: ``None`` (all cores) or an integer in [1, 1024] (1: no pool); the result is
            the same either way.

    Returns:
        Float32 like ``hints`` (a torch tensor on its device for torch input).
    """
    neighbors = _check_count("neighbors", neighbors, "an integer >= 1")
    color_window = _check_count("color_window", color_window, "an odd integer >= 1", odd=True)
    spatial = _check_positive("spatial", spatial, "a finite number > 0 (a fraction of the hint spacing)")
    color = _check_positive("color", color, "a finite number > 0 (image units)")
    guide_sigma = _check_positive("guide_sigma", guide_sigma, "a finite number > 0 (log depth)")
    ridge = _check_nonnegative("ridge", ridge, "a finite number >= 0")
    threads = _check_threads(num_threads)
    maps = _to_numpy(hints, "hints", np.float32)
    if maps.ndim not in (2, 3) or 0 in maps.shape:
        raise ValueError(f"hints: expected a non-empty [H, W] or [B, H, W] map, got shape {_shape_str(maps.shape)}")
    batched = maps.ndim == 3
    stack = maps if batched else maps[None]
    b, height, width = stack.shape
    want = (b, 3, height, width) if batched else (3, height, width)
    pictures = _to_numpy(image, "image", np.float32)
    if pictures.shape != want:
        raise ValueError(f"image: expected {_shape_str(want)} (RGB of the hints' view), got {_shape_str(pictures.shape)}")
    guides = None
    if guide is not None:
        guides = _to_numpy(guide, "guide", np.float32)
        if guides.shape != maps.shape:
            raise ValueError(f"guide: expected a depth map shaped like the hints {_shape_str(maps.shape)}, got {_shape_str(guides.shape)}")
        guides = guides.reshape(stack.shape)
    settings: FillSettings = {"neighbors": neighbors, "spatial": spatial, "color": color, "ridge": ridge,
                "color_window": color_window, "guide_sigma": guide_sigma}  # fmt: skip
    out = _core.bilateral_fill(stack, pictures.reshape(b, 3, height, width), guides, settings, threads)
    return _like(np.ascontiguousarray(out.reshape(maps.shape)), hints)


def points_to_hints(
    points: Any,
    intrinsics: Any,
    cam_from_world: Any,
    size: tuple[int, int],
    *,
    num_threads: int | None = None,
) -> Any:
    """Hint maps of world points (a LiDAR scan, a SLAM map, any sparse 3-D measurement) in
    every camera of a sample (Rust core).

    Point ``p`` lands in a camera at ``x = R p + t`` and becomes a hint of depth ``x_z`` (along
    the optical axis, as depth maps are) at the pixel nearest to ``K x / x_z`` (pixel centres at
    integer coordinates) when ``x_z > 0`` and that pixel is in the image. Where several points
    land on one pixel the nearest is kept; points that are not finite are skipped (an organised
    cloud's missing returns). A point hidden behind a surface stays when no nearer point lands
    on its pixel: for points measured from known sensor poses, project them into those views and
    use :func:`aggregate_hints` with ``filter="occlusion"``.

    Args:
        points: ``[N, 3]`` (or ``[B, N, 3]``, one cloud per sample) world coordinates.
        intrinsics: ``[3, 3]``, ``[V, 3, 3]`` or ``[B, V, 3, 3]`` pixel intrinsics at ``size``.
        cam_from_world: like ``intrinsics`` with ``4 x 4`` world-to-camera poses.
        size: ``(height, width)`` of the maps.
        num_threads: ``None`` (all cores) or an integer in [1, 1024].

    Returns:
        ``[H, W]``, ``[V, H, W]`` or ``[B, V, H, W]`` float32 (0 = no hint), following the
        cameras' shape; a torch tensor on ``points``' device for torch input.
    """
    threads = _check_threads(num_threads)
    if not (isinstance(size, (tuple, list)) and len(size) == 2):
        raise ValueError(f"size: expected (height, width), got {size!r}")
    height = _check_count("size", size[0], "(height, width) of positive integers")
    width = _check_count("size", size[1], "(height, width) of positive integers")
    given = _to_numpy(points, "points", None)
    cloud = np.ascontiguousarray(given, dtype=np.float64)
    if cloud.ndim not in (2, 3) or cloud.shape[-1] != 3:
        raise ValueError(f"points: expected [N, 3] or [B, N, 3] world coordinates, got shape {_shape_str(cloud.shape)}")

    def extent() -> tuple[float, float]:
        finite = cloud[np.isfinite(cloud).all(axis=-1)]
        return (float(np.abs(finite).max()), float(np.ptp(finite, axis=0).max())) if len(finite) else (0.0, 0.0)

    _warn_if_rounded("points", given, extent)
    batched = cloud.ndim == 3
    k = _to_numpy(intrinsics, "intrinsics", np.float64)
    lead = k.shape[:-2]  # (), (V,) or (B, V)
    fits = k.ndim == 4 and lead[0] == cloud.shape[0] if batched else k.ndim in (2, 3)
    if not fits or k.shape[-2:] != (3, 3) or 0 in lead[-1:]:
        want = f"[{cloud.shape[0]}, V, 3, 3] for [B, N, 3] points" if batched else "[3, 3] or [V, 3, 3] for [N, 3] points"
        raise ValueError(f"intrinsics: expected pixel intrinsics {want}, got shape {_shape_str(k.shape)}")
    poses = _camera_matrices(cam_from_world, "cam_from_world")
    if poses.shape != (*lead, 4, 4):
        raise ValueError(
            f"cam_from_world: expected world-to-camera poses of shape {_shape_str((*lead, 4, 4))}, got {_shape_str(poses.shape)}"
        )
    samples, views = (cloud.shape[0] if batched else 1), (lead[-1] if lead else 1)
    out = _core.points_to_hints(
        cloud.reshape(samples, -1, 3), k.reshape(samples, views, 3, 3), poses.reshape(samples, views, 4, 4), height, width, threads
    )
    return _like(out.reshape(*lead, height, width), points)


def hints_density(hints: Any) -> Any:
    """Fraction of pixels holding a hint (finite and ``> 0``) in each ``[H,W]`` map.

    Args:
        hints: ``[..,H,W]`` (numpy or torch).

    Returns:
        ``[..]`` float densities (a Python float for a single map; a float32 tensor on the
        input's device for torch input).
    """
    arr = _to_numpy(hints, "hints", np.float32)
    if arr.ndim < 2:
        raise ValueError(f"hints: expected shape [..., H, W], got {_shape_str(arr.shape)}")
    if arr.shape[-1] * arr.shape[-2] == 0:
        raise ValueError(f"hints: expected a non-empty image, got shape {_shape_str(arr.shape)}")
    valid = np.isfinite(arr) & (arr > 0)
    density = valid.mean(axis=(-2, -1))
    if _is_tensor(hints):
        return _like(np.ascontiguousarray(density, dtype=np.float32), hints)
    return float(density) if density.ndim == 0 else density


def _reject_outliers_one(
    hints: np.ndarray, neighbors: int, tolerance: float, mad_factor: float, min_agree: int, iterations: int
) -> np.ndarray:
    """One ``[H,W]`` map of :func:`reject_outlier_hints` (float32, a copy)."""
    from scipy.spatial import cKDTree

    out = hints.copy()
    out[~(np.isfinite(out) & (out > 0))] = 0.0
    for _ in range(iterations):
        v, u = np.nonzero(out > 0)
        if len(v) <= neighbors:
            break
        log_depth = np.log(out[v, u].astype(np.float64))
        pixels = np.stack([v, u], 1)
        _, index = cKDTree(pixels).query(pixels, neighbors + 1)
        around = log_depth[index[:, 1:]]  # [N, neighbors]: the nearest other hints
        median = np.median(around, axis=1)
        spread = np.median(np.abs(around - median[:, None]), axis=1)
        agree = np.count_nonzero(np.abs(around - log_depth[:, None]) <= tolerance, axis=1)
        bad = (np.abs(log_depth - median) > tolerance + mad_factor * spread) & (agree < min_agree)
        if not bad.any():
            break
        out[v[bad], u[bad]] = 0.0
    return out


def reject_outlier_hints(
    hints: Any,
    *,
    neighbors: int = 8,
    tolerance: float = 0.1,
    mad_factor: float = 3.0,
    min_agree: int = 2,
    iterations: int = 2,
) -> Any:
    """Drops hints that disagree with the hints around them (sensor outliers, flying pixels).

    A hint of depth ``d`` is dropped when ``|log d - m| > tolerance + mad_factor * s`` and fewer
    than ``min_agree`` of its neighbours lie within ``tolerance`` of ``log d``, where ``m`` is the
    median log depth of its ``neighbors`` nearest other hints (pixel distance) and ``s`` their
    median absolute deviation from ``m``. On a smooth surface ``s`` is small and a hint
    ``tolerance`` (relative, 0.1: about 10 %) off its neighbours goes; across a depth edge the
    neighbours disagree among themselves (``s`` is large) or some of them, on the hint's own side,
    agree with it, and the hint stays. Repeated ``iterations`` times (an outlier among the
    neighbours widens ``s`` in the first pass).
    Scale-free (log depth), so the setting does not depend on scene units. Maps with at most
    ``neighbors`` hints are returned as they are.

    On the HoloLens test frames (3 % fmvg hints with 1 % noise and 5 % outliers) it takes the
    error rate of the hints' linear interpolation from 0.141 to 0.078 (``err_rel_0.02`` on
    non-hint pixels), and changes exact hints little (docs/results/density.md).

    Args:
        hints: ``[..., H, W]`` depths (numpy or torch); only finite values ``> 0`` are hints.
        neighbors: hints each one is compared with (>= 2).
        tolerance: allowed log-depth difference on a smooth surface (>= 0).
        mad_factor: allowed multiple of the neighbours' spread (>= 0).
        min_agree: neighbours within ``tolerance`` that keep a hint (>= 1).
        iterations: passes (>= 1).

    Returns:
        The hints with the rejected ones set to 0 (and non-hints 0), float32, like ``hints``
        (a torch tensor on its device for torch input).
    """
    neighbors = _check_count("neighbors", neighbors, "an integer >= 2", minimum=2)
    min_agree = _check_count("min_agree", min_agree, "an integer >= 1")
    iterations = _check_count("iterations", iterations, "an integer >= 1")
    tolerance = _check_nonnegative("tolerance", tolerance, "a finite log-depth tolerance >= 0")
    mad_factor = _check_nonnegative("mad_factor", mad_factor, "a finite factor >= 0")
    arr = _to_numpy(hints, "hints", np.float32)
    if arr.ndim < 2:
        raise ValueError(f"hints: expected shape [..., H, W], got {_shape_str(arr.shape)}")
    maps = arr.reshape(-1, *arr.shape[-2:])
    out = np.stack([_reject_outliers_one(m, neighbors, tolerance, mad_factor, min_agree, iterations) for m in maps])
    return _like(np.ascontiguousarray(out.reshape(arr.shape)), hints)
