"""Type stubs of the Rust extension ``mvg._core`` (PyO3 binding of ``rust/mvg-core``).

Private: only :mod:`mvg.hints` calls it, after converting and checking the arguments. Maps are
C-contiguous float32, cameras C-contiguous float64; errors are ``ValueError``.
"""

from typing import TypedDict, type_check_only

import numpy as np
import numpy.typing as npt

__all__ = ["sample_hints", "aggregate_hints", "filter_hints", "bilateral_fill", "points_to_hints", "derive_seed", "__version__"]

__version__: str

@type_check_only  # the dicts the binding reads; no such class at runtime
class SurfaceSettings(TypedDict):
    window: int
    gate: float
    tolerance: float
    spread_factor: float
    sigma: float
    min_extent: float

@type_check_only  # the dicts the binding reads; no such class at runtime
class FilterSettings(TypedDict):
    window: int
    min_depth_gap: float
    relative_depth_gap: float
    surface: SurfaceSettings | None

def sample_hints(
    depth: npt.NDArray[np.float32],  # [B, V, H, W]
    density: float,
    seed: int,
    pattern: str,
    noise: float,
    outliers: float,
    num_threads: int | None,
) -> npt.NDArray[np.float32]: ...  # [B, V, H, W]
def aggregate_hints(
    hints: npt.NDArray[np.float32],  # [B, V, H, W]
    intrinsics: npt.NDArray[np.float64],  # [B, V, 3, 3]
    cam_from_world: npt.NDArray[np.float64],  # [B, V, 4, 4]
    compat: str | None,
    filter: FilterSettings | None,
    return_source: bool,
    num_threads: int | None,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int32] | None]: ...  # [B, H, W] each
def filter_hints(
    hints: npt.NDArray[np.float32],  # [B, H, W]
    source: npt.NDArray[np.int32] | None,  # [B, H, W]
    intrinsics: npt.NDArray[np.float64],  # [B, V, 3, 3]
    cam_from_world: npt.NDArray[np.float64] | None,  # [B, V, 4, 4]
    compat: str | None,
    filter: FilterSettings,
    return_source: bool,
    num_threads: int | None,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int32] | None]: ...
@type_check_only  # the dicts the binding reads; no such class at runtime
class FillSettings(TypedDict):
    neighbors: int
    spatial: float
    color: float
    ridge: float
    color_window: int
    guide_sigma: float

def bilateral_fill(
    hints: npt.NDArray[np.float32],  # [B, H, W]
    image: npt.NDArray[np.float32],  # [B, C, H, W]
    guide: npt.NDArray[np.float32] | None,  # [B, H, W]
    settings: FillSettings,
    num_threads: int | None,
) -> npt.NDArray[np.float32]: ...  # [B, H, W]
def derive_seed(seed: int, indices: list[int]) -> int: ...

def points_to_hints(
    points: npt.NDArray[np.float64],  # [B, N, 3] world coordinates
    intrinsics: npt.NDArray[np.float64],  # [B, V, 3, 3]
    cam_from_world: npt.NDArray[np.float64],  # [B, V, 4, 4]
    height: int,
    width: int,
    num_threads: int | None,
) -> npt.NDArray[np.float32]: ...  # [B, V, height, width]
