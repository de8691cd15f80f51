"""Readers and writers for the scene files mvg uses: one implementation of each format.

Every reader raises :class:`mvg.errors.DataError` naming the file and the problem when a file is
missing, truncated or inconsistent; every writer writes atomically (:mod:`mvg.fsutil`).

Formats:

- **MVSNet cam file** (``cams/{id:08d}_cam.txt``): the word ``extrinsic``, a 4x4 ``cam_from_world``
  matrix (world to camera), the word ``intrinsic``, a 3x3 pixel ``intrinsics`` matrix, and a
  depth line with 2, 3 or 4 numbers: ``min max`` (or MVSNet's DTU ``min interval`` when the second
  number is not larger than the first), ``min interval num``, or ``min interval num max``.
- **pair.txt**: the number of views, then for each view a line with its id and a line
  ``n src_0 score_0 ... src_{n-1} score_{n-1}``.
- **PFM**: ``Pf`` (1 channel) or ``PF`` (3 channels), ``W H``, a scale whose sign gives the byte
  order (negative = little-endian), then float32 rows stored bottom-to-top.
- **Images**: 8-bit RGB, any format OpenCV reads (grey images are expanded to RGB).
- **16-bit depth PNG**: ``uint16`` single-channel, ``depth = value / depth_scale``, 0 = invalid.
- **Sparse points** (``hints/{id:08d}.npz``, written by ``mvg sfm``): ``uv [N,2]`` float64 pixels of
  that view's image, ``depth [N]`` float32 (camera z), ``track_length [N]`` int32 and
  ``reproj_error [N]`` float32 pixels.
- **RGB-D sequences**: ``poses.txt`` (one flattened 4x4 per line), Redwood/Open3D trajectory
  ``.log`` files, ``K.txt`` and Open3D-style ``camera_intrinsic.json``.
"""

from __future__ import annotations

import io
import json
import logging
import math
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mvg.errors import DataError
from mvg.fsutil import atomic_write_bytes, atomic_write_text

log = logging.getLogger(__name__)

#: Number of depth planes MVSNet's DTU cam files imply when their depth line is ``min interval``.
MVSNET_DEPTH_NUM = 192

# ----------------------------------------------------------------------------- helpers


def _read_text(path: str | Path) -> str:
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(path, "file does not exist") from None
    except IsADirectoryError:
        raise DataError(path, "expected a file, found a folder") from None
    except UnicodeDecodeError:
        raise DataError(path, "not a text file (not UTF-8)") from None


def _read_bytes(path: str | Path) -> bytes:
    path = Path(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise DataError(path, "file does not exist") from None
    except IsADirectoryError:
        raise DataError(path, "expected a file, found a folder") from None


def _parse_floats(path: Path, tokens: Sequence[str], what: str) -> np.ndarray:
    values = np.empty(len(tokens), dtype=np.float64)
    for k, token in enumerate(tokens):
        try:
            values[k] = float(token)
        except ValueError:
            raise DataError(path, f"{what}: {token!r} is not a number") from None
    if not np.all(np.isfinite(values)):
        raise DataError(path, f"{what}: contains non-finite numbers")
    return values


def _check_rigid(path: Path, matrix: np.ndarray, what: str) -> None:
    """``matrix`` [4,4] must be ``[R t; 0 0 0 1]`` with a rotation ``R``."""
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise DataError(path, f"{what}: last row is {matrix[3].tolist()}, expected [0, 0, 0, 1]")
    rot = matrix[:3, :3]
    err = np.abs(rot @ rot.T - np.eye(3)).max()
    if err > 1e-3 or np.linalg.det(rot) < 0:
        raise DataError(path, f"{what}: not a rigid transform (|R R^T - I| = {err:.2g}, det = {np.linalg.det(rot):.3f})")


def _check_intrinsics(path: Path, intrinsics: np.ndarray) -> None:
    if not np.allclose(intrinsics[2], [0.0, 0.0, 1.0], atol=1e-6):
        raise DataError(path, f"intrinsics: last row is {intrinsics[2].tolist()}, expected [0, 0, 1]")
    if intrinsics[0, 0] <= 0 or intrinsics[1, 1] <= 0 or abs(intrinsics[1, 0]) > 1e-6:
        raise DataError(path, f"intrinsics: expected an upper-triangular matrix with fx, fy > 0, got {intrinsics.tolist()}")


def _encode_image(path: Path, image: np.ndarray) -> bytes:
    ext = path.suffix.lower() or ".png"
    params: list[int] = []
    if ext == ".png":
        params = [cv2.IMWRITE_PNG_COMPRESSION, 3]
    elif ext in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, 95]
    ok, encoded = cv2.imencode(ext, image, params)
    if not ok:
        raise ValueError(f"path: cannot encode an image as {ext!r} ({path})")
    return encoded.tobytes()


# ----------------------------------------------------------------------------- cam files


@dataclass(frozen=True)
class CamFile:
    """The content of an MVSNet cam file.

    Attributes:
        cam_from_world: ``[4,4]`` float64, world to camera.
        intrinsics: ``[3,3]`` float64 pixel intrinsics.
        depth_min, depth_max: depth range in scene units.
        depth_interval, depth_num: as written in the file, when present.
    """

    cam_from_world: np.ndarray
    intrinsics: np.ndarray
    depth_min: float
    depth_max: float
    depth_interval: float | None = None
    depth_num: int | None = None

    @property
    def has_valid_range(self) -> bool:
        """Whether ``0 < depth_min < depth_max`` (BlendedMVS has a few cams without)."""
        return 0.0 < self.depth_min < self.depth_max


def read_cam_file(path: str | Path) -> CamFile:
    """Read an MVSNet cam file (see the module docstring for the layout)."""
    path = Path(path)
    tokens = _read_text(path).split()
    lowered = [t.lower() for t in tokens]
    if "extrinsic" not in lowered:
        raise DataError(path, f"not an MVSNet cam file: no 'extrinsic' section ({len(tokens)} tokens)")
    if "intrinsic" not in lowered:
        found = len(tokens) - lowered.index("extrinsic") - 1
        raise DataError(path, f"truncated cam file: no 'intrinsic' section ({found} numbers after 'extrinsic', expected 16 + 9 + a depth line)")
    i_ext, i_int = lowered.index("extrinsic"), lowered.index("intrinsic")
    if not i_ext < i_int:
        raise DataError(path, "'extrinsic' must come before 'intrinsic'")
    ext_tokens = tokens[i_ext + 1 : i_int]
    rest = tokens[i_int + 1 :]
    if len(ext_tokens) != 16:
        raise DataError(path, f"extrinsic: expected 16 numbers (4x4), found {len(ext_tokens)}")
    if len(rest) < 9:
        raise DataError(path, f"intrinsic: expected 9 numbers (3x3), found {len(rest)}")
    depth_tokens = rest[9:]
    if len(depth_tokens) not in (2, 3, 4):
        total = 16 + len(rest)
        raise DataError(
            path,
            f"expected 16 + 9 + (2 to 4 depth-range) numbers, found {total}: depth line has {len(depth_tokens)} numbers",
        )
    cam_from_world = _parse_floats(path, ext_tokens, "extrinsic").reshape(4, 4)
    intrinsics = _parse_floats(path, rest[:9], "intrinsic").reshape(3, 3)
    depth = _parse_floats(path, depth_tokens, "depth line")
    _check_rigid(path, cam_from_world, "extrinsic")
    _check_intrinsics(path, intrinsics)
    interval: float | None = None
    num: int | None = None
    if len(depth) == 2:
        if depth[1] > depth[0]:
            dmin, dmax = float(depth[0]), float(depth[1])
        else:  # MVSNet's DTU files: "min interval" with 192 planes
            dmin, interval = float(depth[0]), float(depth[1])
            dmax = dmin + interval * (MVSNET_DEPTH_NUM - 1)
    else:
        dmin, interval = float(depth[0]), float(depth[1])
        if depth[2] != round(depth[2]) or depth[2] < 1:
            raise DataError(path, f"depth line: number of planes must be a positive integer, got {depth[2]}")
        num = int(depth[2])
        dmax = float(depth[3]) if len(depth) == 4 else dmin + interval * (num - 1)
    if not (dmin >= 0 and dmax > dmin):
        raise DataError(path, f"depth line: expected 0 <= depth_min < depth_max, got the range {dmin:g} .. {dmax:g}")
    return CamFile(cam_from_world, intrinsics, dmin, dmax, interval, num)


def _exact_numbers(values: Iterable[float]) -> str:
    """``values`` as the shortest decimals that read back to the same float64 (``repr``): a pose
    5e6 m from the origin keeps its 1e-10 m steps, where 12 significant digits would keep 1e-5 m."""
    return " ".join(repr(float(v)) for v in values)


def write_cam_file(
    path: str | Path,
    cam_from_world: np.ndarray,
    intrinsics: np.ndarray,
    depth_min: float,
    depth_max: float,
    *,
    depth_num: int = MVSNET_DEPTH_NUM,
) -> None:
    """Write an MVSNet cam file with the 4-number depth line ``min interval num max``. Every number
    is written so that :func:`read_cam_file` reads back the same float64 (georeferenced poses
    keep their precision).

    Args:
        cam_from_world: ``[4,4]`` world to camera.
        intrinsics: ``[3,3]``.
        depth_min, depth_max: depth range, ``0 < depth_min < depth_max``.
        depth_num: planes written on the depth line (``interval = (max - min) / (num - 1)``).
    """
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    if cam_from_world.shape != (4, 4):
        raise ValueError(f"cam_from_world: expected shape [4, 4], got {list(cam_from_world.shape)}")
    if intrinsics.shape != (3, 3):
        raise ValueError(f"intrinsics: expected shape [3, 3], got {list(intrinsics.shape)}")
    for name, matrix in (("cam_from_world", cam_from_world), ("intrinsics", intrinsics)):
        if not np.all(np.isfinite(matrix)):
            raise ValueError(f"{name}: expected finite values, got {matrix.tolist()}")
    if not (np.isfinite(depth_min) and np.isfinite(depth_max) and 0 < depth_min < depth_max):
        raise ValueError(f"depth_min, depth_max: expected 0 < depth_min < depth_max, got {depth_min}, {depth_max}")
    if depth_num < 2:
        raise ValueError(f"depth_num: expected >= 2, got {depth_num}")
    interval = (depth_max - depth_min) / (depth_num - 1)
    lines = ["extrinsic"]
    lines += [_exact_numbers(row) for row in cam_from_world]
    lines += ["", "intrinsic"]
    lines += [_exact_numbers(row) for row in intrinsics]
    lines += ["", f"{_exact_numbers([depth_min, interval])} {depth_num} {_exact_numbers([depth_max])}", ""]
    atomic_write_text(path, "\n".join(lines))


# ----------------------------------------------------------------------------- pair files


@dataclass(frozen=True)
class ViewPair:
    """One entry of a pair file: a reference view id and its source view ids, best first."""

    ref: int
    sources: tuple[int, ...]
    scores: tuple[float, ...]


def read_pair_file(path: str | Path) -> list[ViewPair]:
    """Read an MVSNet ``pair.txt``; returns one :class:`ViewPair` per listed view."""
    path = Path(path)
    lines = [line.split() for line in _read_text(path).splitlines()]
    lines = [line for line in lines if line]
    if not lines:
        raise DataError(path, "empty pair file")
    try:
        count = int(lines[0][0])
    except ValueError:
        raise DataError(path, f"line 1: expected the number of views, got {lines[0][0]!r}") from None
    if len(lines[0]) != 1 or count < 0:
        raise DataError(path, f"line 1: expected one non-negative integer, got {' '.join(lines[0])!r}")
    if len(lines) != 1 + 2 * count:
        raise DataError(path, f"header says {count} views ({1 + 2 * count} lines), found {len(lines)} non-empty lines")
    pairs: list[ViewPair] = []
    for k in range(count):
        ref_line, src_line = lines[1 + 2 * k], lines[2 + 2 * k]
        lineno = 2 + 2 * k
        try:
            if len(ref_line) != 1:
                raise ValueError
            ref = int(ref_line[0])
            num = int(src_line[0])
            sources = tuple(int(t) for t in src_line[1::2])
            scores = tuple(float(t) for t in src_line[2::2])
        except ValueError:
            raise DataError(path, f"lines {lineno}-{lineno + 1}: malformed view entry") from None
        if len(src_line) != 1 + 2 * num:
            raise DataError(path, f"line {lineno + 1}: says {num} sources, expected {1 + 2 * num} numbers, found {len(src_line)}")
        pairs.append(ViewPair(ref, sources, scores))
    return pairs


def write_pair_file(path: str | Path, pairs: Sequence[ViewPair]) -> None:
    """Write ``pairs`` as an MVSNet ``pair.txt``."""
    lines = [str(len(pairs))]
    for pair in pairs:
        if len(pair.sources) != len(pair.scores):
            raise ValueError(f"pairs: view {pair.ref} has {len(pair.sources)} sources but {len(pair.scores)} scores")
        lines.append(str(int(pair.ref)))
        lines.append(" ".join([str(len(pair.sources))] + [f"{int(s)} {float(c):.6g}" for s, c in zip(pair.sources, pair.scores)]))
    atomic_write_text(path, "\n".join(lines) + "\n")


# ----------------------------------------------------------------------------- PFM


def _pfm_header(path: Path, data: bytes) -> tuple[int, int, int, float, int]:
    """``(height, width, channels, scale, data offset)`` of the PFM bytes ``data``."""
    header: list[bytes] = []
    pos = 0
    while len(header) < 3:  # three whitespace-separated header fields per line (W H on one line)
        end = data.find(b"\n", pos)
        if end < 0:
            raise DataError(path, "truncated PFM header")
        line = data[pos:end].strip()
        pos = end + 1
        if line:
            header.append(line)
    kind, dims, scale_text = header
    if kind not in (b"Pf", b"PF"):
        raise DataError(path, f"not a PFM file (header {kind[:8]!r}, expected b'Pf' or b'PF')")
    channels = 3 if kind == b"PF" else 1
    try:
        width, height = (int(v) for v in dims.split())
        scale = float(scale_text)
    except ValueError:
        raise DataError(path, f"malformed PFM header: {dims!r} {scale_text!r}") from None
    if width <= 0 or height <= 0 or not (scale != 0 and math.isfinite(scale)):  # its sign is the byte order
        raise DataError(path, f"malformed PFM header: size {width}x{height}, scale {scale}")
    return height, width, channels, scale, pos


def pfm_shape(path: str | Path) -> tuple[int, ...]:
    """The array shape of a PFM file, ``(H, W)`` or ``(H, W, 3)``, read from its header only."""
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            head = handle.read(256)
    except FileNotFoundError:
        raise DataError(path, "file does not exist") from None
    height, width, channels, _, _ = _pfm_header(path, head)
    return (height, width, 3) if channels == 3 else (height, width)


def read_pfm(path: str | Path) -> np.ndarray:
    """Read a PFM file as ``[H,W]`` (``Pf``) or ``[H,W,3]`` (``PF``) float32, top row first."""
    path = Path(path)
    data = _read_bytes(path)
    height, width, channels, scale, pos = _pfm_header(path, data)
    count = width * height * channels
    payload = data[pos:]
    if len(payload) < 4 * count:
        raise DataError(path, f"truncated PFM: {width}x{height}x{channels} needs {4 * count} data bytes, found {len(payload)}")
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    values = np.frombuffer(payload, dtype=dtype, count=count).astype(np.float32)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(np.flipud(values.reshape(shape)))


def write_pfm(path: str | Path, array: np.ndarray) -> None:
    """Write ``array`` (``[H,W]`` or ``[H,W,3]``) as a little-endian PFM (rows bottom-to-top)."""
    array = np.asarray(array)
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3) or 0 in array.shape:
        raise ValueError(f"array: expected shape [H, W] or [H, W, 3], got {list(array.shape)}")
    kind = b"PF" if array.ndim == 3 else b"Pf"
    height, width = array.shape[:2]
    body = np.ascontiguousarray(np.flipud(array.astype("<f4")))
    atomic_write_bytes(path, kind + f"\n{width} {height}\n-1.0\n".encode() + body.tobytes())


# ----------------------------------------------------------------------------- images


def read_image(path: str | Path) -> np.ndarray:
    """Read an image as ``[H,W,3]`` uint8 RGB."""
    path = Path(path)
    buffer = np.frombuffer(_read_bytes(path), dtype=np.uint8)
    image = cv2.imdecode(buffer, cv2.IMREAD_COLOR) if buffer.size else None
    if image is None:
        raise DataError(path, "cannot decode the image (corrupt or not an image)")
    return np.ascontiguousarray(image[:, :, ::-1])


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Write ``[H,W,3]`` (RGB) or ``[H,W]`` uint8 ``image``; the format follows the suffix."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise TypeError(f"image: expected uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 3:
        image = image[:, :, ::-1]
    elif image.ndim != 2:
        raise ValueError(f"image: expected shape [H, W, 3] or [H, W], got {list(image.shape)}")
    path = Path(path)
    atomic_write_bytes(path, _encode_image(path, np.ascontiguousarray(image)))


def read_mask_png(path: str | Path, threshold: int = 10) -> np.ndarray:
    """Read a grey or colour mask image; returns ``[H,W]`` bool ``value > threshold`` (first channel)."""
    path = Path(path)
    buffer = np.frombuffer(_read_bytes(path), dtype=np.uint8)
    image = cv2.imdecode(buffer, cv2.IMREAD_GRAYSCALE) if buffer.size else None
    if image is None:
        raise DataError(path, "cannot decode the mask image")
    return image > threshold


def read_depth_png(path: str | Path, depth_scale: float) -> np.ndarray:
    """Read a 16-bit depth PNG as ``[H,W]`` float32 ``value / depth_scale`` (0 = invalid)."""
    if not depth_scale > 0:
        raise ValueError(f"depth_scale: expected > 0, got {depth_scale}")
    path = Path(path)
    buffer = np.frombuffer(_read_bytes(path), dtype=np.uint8)
    raw = cv2.imdecode(buffer, cv2.IMREAD_UNCHANGED) if buffer.size else None
    if raw is None:
        raise DataError(path, "cannot decode the depth image")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        channels = 1 if raw.ndim == 2 else raw.shape[2]
        raise DataError(path, f"expected a 16-bit single-channel depth PNG, got {raw.dtype} with {channels} channels")
    return (raw.astype(np.float32) / np.float32(depth_scale)).astype(np.float32)


def write_depth_png(path: str | Path, depth: np.ndarray, depth_scale: float) -> None:
    """Write ``depth`` [H,W] as a 16-bit PNG storing ``round(depth * depth_scale)``; invalid -> 0."""
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth: expected shape [H, W], got {list(depth.shape)}")
    if not depth_scale > 0:
        raise ValueError(f"depth_scale: expected > 0, got {depth_scale}")
    valid = np.isfinite(depth) & (depth > 0)
    scaled = np.where(valid, np.rint(np.where(valid, depth, 0.0) * depth_scale), 0.0)
    if scaled.max(initial=0.0) > 65535:
        raise ValueError(f"depth: max {depth[valid].max():.6g} * depth_scale {depth_scale} does not fit in 16 bits")
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"path: 16-bit depth must be written as .png, got {path.name!r}")
    atomic_write_bytes(path, _encode_image(path, scaled.astype(np.uint16)))


# ----------------------------------------------------------------------------- sparse points


@dataclass(frozen=True)
class SparsePoints:
    """Sparse SfM points seen in one view (the content of ``hints/{id:08d}.npz``).

    Attributes:
        uv: ``[N,2]`` float64 pixel coordinates (column, row) in that view's image.
        depth: ``[N]`` float32 depth in that camera.
        track_length: ``[N]`` int32 number of images that observe the point.
        reproj_error: ``[N]`` float32 mean reprojection error in pixels.
    """

    uv: np.ndarray
    depth: np.ndarray
    track_length: np.ndarray
    reproj_error: np.ndarray

    def __len__(self) -> int:
        return int(self.depth.shape[0])

    def select(self, *, min_track: int = 0, max_reproj_error: float | None = None) -> SparsePoints:
        """The points with ``track_length >= min_track``, ``reproj_error <= max_reproj_error`` and depth > 0."""
        keep = (self.track_length >= min_track) & np.isfinite(self.depth) & (self.depth > 0)
        if max_reproj_error is not None:
            keep &= self.reproj_error <= max_reproj_error
        return SparsePoints(self.uv[keep], self.depth[keep], self.track_length[keep], self.reproj_error[keep])


_SPARSE_FIELDS = {"uv": np.float64, "depth": np.float32, "track_length": np.int32, "reproj_error": np.float32}


def write_sparse_points(
    path: str | Path,
    uv: np.ndarray,
    depth: np.ndarray,
    track_length: np.ndarray,
    reproj_error: np.ndarray,
) -> None:
    """Write the sparse points of one view to ``path`` (``.npz``).

    Args:
        uv: ``[N,2]`` pixel coordinates (column, row) in the view's image.
        depth: ``[N]`` depth in the view's camera (> 0).
        track_length: ``[N]`` integer track lengths (>= 1).
        reproj_error: ``[N]`` reprojection errors in pixels (>= 0).
    """
    arrays: dict[str, np.ndarray] = {
        "uv": np.asarray(uv, dtype=np.float64),
        "depth": np.asarray(depth, dtype=np.float32),
        "track_length": np.asarray(track_length),
        "reproj_error": np.asarray(reproj_error, dtype=np.float32),
    }
    n = arrays["depth"].shape[0] if arrays["depth"].ndim == 1 else -1
    if arrays["uv"].shape != (n, 2):
        raise ValueError(f"uv: expected shape [N, 2] with N = len(depth), got {list(arrays['uv'].shape)} for depth {list(arrays['depth'].shape)}")
    for name in ("depth", "track_length", "reproj_error"):
        if arrays[name].shape != (n,):
            raise ValueError(f"{name}: expected shape [{n}], got {list(arrays[name].shape)}")
    if not np.issubdtype(arrays["track_length"].dtype, np.integer) and n > 0:
        if not np.all(arrays["track_length"] == np.round(arrays["track_length"])):
            raise TypeError(f"track_length: expected integers, got {arrays['track_length'].dtype}")
    arrays["track_length"] = arrays["track_length"].astype(np.int32)
    if not np.all(np.isfinite(arrays["uv"])):
        raise ValueError("uv: expected finite pixel coordinates")
    if not np.all(np.isfinite(arrays["depth"]) & (arrays["depth"] > 0)):
        raise ValueError("depth: expected finite depths > 0")
    if np.any(arrays["track_length"] < 1):
        raise ValueError("track_length: expected >= 1")
    if not np.all(np.isfinite(arrays["reproj_error"]) & (arrays["reproj_error"] >= 0)):
        raise ValueError("reproj_error: expected finite values >= 0")
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)  # type: ignore[arg-type]  # the stub reads ** as allow_pickle too
    atomic_write_bytes(path, buffer.getvalue())


def read_sparse_points(path: str | Path) -> SparsePoints:
    """Read the sparse points of one view (see :func:`write_sparse_points`)."""
    path = Path(path)
    data = _read_bytes(path)
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            missing = [k for k in _SPARSE_FIELDS if k not in npz.files]
            if missing:
                raise DataError(path, f"missing arrays {missing} (found {sorted(npz.files)})")
            arrays = {k: npz[k] for k in _SPARSE_FIELDS}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        if isinstance(exc, DataError):
            raise
        raise DataError(path, f"not a readable .npz file ({exc})") from None
    n = arrays["depth"].shape[0] if arrays["depth"].ndim == 1 else -1
    if n < 0 or arrays["uv"].shape != (n, 2):
        raise DataError(path, f"inconsistent shapes: uv {list(arrays['uv'].shape)}, depth {list(arrays['depth'].shape)}")
    for name in ("track_length", "reproj_error"):
        if arrays[name].shape != (n,):
            raise DataError(path, f"inconsistent shapes: {name} {list(arrays[name].shape)}, depth [{n}]")
    for name, dtype in _SPARSE_FIELDS.items():
        arrays[name] = arrays[name].astype(dtype, copy=False)
    return SparsePoints(**arrays)


# ----------------------------------------------------------------------------- RGB-D sequences


def read_matrix_rows(path: str | Path, columns: int) -> np.ndarray:
    """Read a text file of numbers as ``[N, columns]`` float64 (whitespace or comma separated, ``#`` comments)."""
    path = Path(path)
    rows: list[list[str]] = []
    for line in _read_text(path).splitlines():
        line = line.split("#", 1)[0].replace(",", " ").strip()
        if line:
            rows.append(line.split())
    tokens = [t for row in rows for t in row]
    if not tokens or len(tokens) % columns:
        raise DataError(path, f"expected a multiple of {columns} numbers, found {len(tokens)}")
    return _parse_floats(path, tokens, "matrix").reshape(-1, columns)


def read_pose_list(path: str | Path) -> np.ndarray:
    """Read ``poses.txt``: one row-major flattened 4x4 rigid transform per line; returns ``[N,4,4]``."""
    path = Path(path)
    rows = read_matrix_rows(path, 16)
    poses = rows.reshape(-1, 4, 4)
    for k, pose in enumerate(poses):
        _check_rigid(path, pose, f"pose {k}")
    return poses


def read_trajectory_log(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a Redwood/Open3D trajectory ``.log``: per frame a header ``id id n`` and a 4x4 matrix.

    Returns:
        ``(frame_ids [N] int64, poses [N,4,4] float64)`` (the poses as stored, normally
        ``world_from_cam``).
    """
    path = Path(path)
    lines = [line.split() for line in _read_text(path).splitlines() if line.strip()]
    if not lines or len(lines) % 5:
        raise DataError(path, f"expected blocks of 5 lines (header + 4x4 matrix), found {len(lines)} lines")
    ids, poses = [], []
    for k in range(0, len(lines), 5):
        header = lines[k]
        if len(header) != 3:
            raise DataError(path, f"line {k + 1}: expected a header of 3 integers, got {' '.join(header)!r}")
        try:
            ids.append(int(header[0]))
        except ValueError:
            raise DataError(path, f"line {k + 1}: frame id {header[0]!r} is not an integer") from None
        rows = lines[k + 1 : k + 5]
        if any(len(r) != 4 for r in rows):
            raise DataError(path, f"lines {k + 2}-{k + 5}: expected 4 rows of 4 numbers")
        pose = _parse_floats(path, [t for r in rows for t in r], f"matrix of frame {ids[-1]}").reshape(4, 4)
        _check_rigid(path, pose, f"pose of frame {ids[-1]}")
        poses.append(pose)
    return np.asarray(ids, dtype=np.int64), np.stack(poses)


def read_intrinsics_txt(path: str | Path) -> np.ndarray:
    """Read ``K.txt``: one 3x3 matrix (shared by all frames) or N of them; returns ``[N,3,3]``."""
    path = Path(path)
    rows = read_matrix_rows(path, 9)
    matrices = rows.reshape(-1, 3, 3)
    for matrix in matrices:
        _check_intrinsics(path, matrix)
    return matrices


@dataclass(frozen=True)
class IntrinsicsJson:
    """An Open3D-style ``camera_intrinsic.json``: ``intrinsics [3,3]``, image size, optional depth scale."""

    intrinsics: np.ndarray
    width: int
    height: int
    depth_scale: float | None


def read_intrinsics_json(path: str | Path) -> IntrinsicsJson:
    """Read ``{"width", "height", "fx", "fy", "cx", "cy"[, "depth_scale"]}`` or Open3D's
    ``{"width", "height", "intrinsic_matrix": [9 numbers, column-major]}``."""
    path = Path(path)
    try:
        content = json.loads(_read_text(path))
    except json.JSONDecodeError as exc:
        raise DataError(path, f"invalid JSON ({exc})") from None
    if not isinstance(content, dict):
        raise DataError(path, "expected a JSON object")
    try:
        width, height = int(content["width"]), int(content["height"])
        if "intrinsic_matrix" in content:
            values = np.asarray(content["intrinsic_matrix"], dtype=np.float64)
            if values.size != 9:
                raise DataError(path, f"intrinsic_matrix: expected 9 numbers, found {values.size}")
            matrix = values.reshape(3, 3).T  # Open3D stores it column-major
        else:
            fx, fy, cx, cy = (float(content[k]) for k in ("fx", "fy", "cx", "cy"))
            matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        depth_scale = float(content["depth_scale"]) if "depth_scale" in content else None
    except KeyError as exc:
        raise DataError(path, f"missing key {exc.args[0]!r}") from None
    except (TypeError, ValueError):
        raise DataError(path, "width/height/intrinsics must be numbers") from None
    if not np.all(np.isfinite(matrix)):
        raise DataError(path, "intrinsics contain non-finite numbers")
    _check_intrinsics(path, matrix)
    if width <= 0 or height <= 0:
        raise DataError(path, f"image size must be positive, got {width}x{height}")
    if depth_scale is not None and not (math.isfinite(depth_scale) and depth_scale > 0):
        raise DataError(path, f"depth_scale must be > 0, got {depth_scale}")
    return IntrinsicsJson(matrix, width, height, depth_scale)


def read_view_index(path: str | Path) -> dict[int, str]:
    """Read ``view_index.txt``: lines ``{id} {image path} ...``; returns ``{id: image path}``."""
    path = Path(path)
    index: dict[int, str] = {}
    for lineno, line in enumerate(_read_text(path).splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) < 2:
            raise DataError(path, f"line {lineno}: expected '<id> <image path>'")
        try:
            index[int(parts[0])] = parts[1]
        except ValueError:
            raise DataError(path, f"line {lineno}: view id {parts[0]!r} is not an integer") from None
    return index


def read_scene_list(path: str | Path) -> list[str]:
    """Read a list of scene names, one per line (blank lines and ``#`` comments skipped)."""
    names = []
    for line in _read_text(path).splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            names.append(line)
    return names


def write_scene_list(path: str | Path, names: Sequence[str]) -> None:
    """Write scene names, one per line."""
    atomic_write_text(path, "".join(f"{n}\n" for n in names))


__all__ = [
    "MVSNET_DEPTH_NUM",
    "CamFile",
    "IntrinsicsJson",
    "SparsePoints",
    "ViewPair",
    "read_cam_file",
    "read_depth_png",
    "read_image",
    "read_intrinsics_json",
    "read_intrinsics_txt",
    "read_mask_png",
    "read_matrix_rows",
    "read_pair_file",
    "pfm_shape",
    "read_pfm",
    "read_pose_list",
    "read_scene_list",
    "read_sparse_points",
    "read_trajectory_log",
    "read_view_index",
    "write_cam_file",
    "write_depth_png",
    "write_image",
    "write_pair_file",
    "write_pfm",
    "write_scene_list",
    "write_sparse_points",
]
