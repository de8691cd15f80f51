"""Scene folders on disk: the MVSNet layout (also DTU test and BlendedMVS/BlendedMVG low-res),
the DTU training layout, and discovery of the scenes of a dataset root.

**MVSNet scene** (what ``mvg synth`` and ``mvg sfm`` write)::

    SCENE/images/{id:08d}.{png,jpg}     # or blended_images/ (BlendedMVS; *_masked.jpg ignored)
    SCENE/cams/{id:08d}_cam.txt         # or cams_1/ (DTU test)
    SCENE/pair.txt                      # or cams/pair.txt (BlendedMVS)
    SCENE/depths/{id:08d}.pfm           # optional GT depth; or rendered_depth_maps/ (BlendedMVS)
    SCENE/hints/{id:08d}.npz            # optional SfM points (mvg.data.io.read_sparse_points)
    SCENE/view_index.txt                # optional: "{id} {image path}" when images are named otherwise

**DTU training set** (the MVSNet-preprocessed ``dtu_training`` with full-resolution cameras and
depth, as the paper's authors use it)::

    ROOT/Cameras_1/{vid:08d}_cam.txt          # shared by all scans, intrinsics of the 1600x1200 images
    ROOT/Cameras_1/pair.txt
    ROOT/Rectified/{scan}_train/rect_{vid+1:03d}_{light}_r5000.png   # 640x512
    ROOT/Depths_raw/{scan}/depth_map_{vid:04d}.pfm                    # 1600x1200
    ROOT/Depths_raw/{scan}/depth_visual_{vid:04d}.png                 # mask, > 10 = valid

The rectified images are the 1600x1200 images halved and centre-cropped, so depth is brought to
the image grid by the same map (nearest) and the intrinsics by ``scale_intrinsics(K, 0.5)`` then
``crop_intrinsics(K, 44, 80)``: the principal point is shifted by the crop, not scaled (the
authors' loader scales it, an error of about 2 px that mvg does not reproduce).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvg.data import io
from mvg.data.sample import RawView
from mvg.data.splits import blended_scenes, dtu_scans
from mvg.data.transforms import ViewTransform, resample_depth
from mvg.errors import DataError

log = logging.getLogger(__name__)

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
_IMAGE_DIRS = ("images", "blended_images")
_CAM_DIRS = ("cams", "cams_1")
_DEPTH_DIRS = ("depths", "rendered_depth_maps")
_BLENDED_ID = re.compile(r"^[0-9a-f]{24}$")
_DTU_SCAN = re.compile(r"^scan\d+$")

DTU_MASK_THRESHOLD = 10


def _first_dir(root: Path, names: tuple[str, ...]) -> Path | None:
    for name in names:
        if (root / name).is_dir():
            return root / name
    return None


def _numbered_files(folder: Path, suffixes: tuple[str, ...], strip: str = "") -> dict[int, Path]:
    """``{int(stem): path}`` of the files in ``folder`` whose stem (minus ``strip``) is a number."""
    files: dict[int, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.suffix.lower() not in suffixes:
            continue
        stem = path.stem[: -len(strip)] if strip and path.stem.endswith(strip) else (None if strip else path.stem)
        if stem is not None and stem.isdigit():
            files.setdefault(int(stem), path)
    return files


def is_mvsnet_scene(path: Path) -> bool:
    """Whether ``path`` looks like a scene folder (a cams folder and an images folder)."""
    return _first_dir(path, _CAM_DIRS) is not None and _first_dir(path, _IMAGE_DIRS) is not None


def is_dtu_train_root(path: Path) -> bool:
    return (path / "Cameras_1").is_dir() and (path / "Rectified").is_dir()


class MVSNetScene:
    """A scene folder in the MVSNet layout (module docstring).

    Args:
        root: the scene folder.
        name: the scene's name (default: the folder name).
        depth_root: DTU test only: the training set's ``Depths_raw`` folder, whose
            ``{name}/depth_map_{vid:04d}.pfm`` and ``depth_visual_{vid:04d}.png`` give the GT depth.
    """

    def __init__(self, root: str | Path, name: str | None = None, *, depth_root: str | Path | None = None) -> None:
        self.root = Path(root)
        self.name = name or self.root.name
        if not self.root.is_dir():
            raise DataError(self.root, "scene folder does not exist")
        cam_dir = _first_dir(self.root, _CAM_DIRS)
        image_dir = _first_dir(self.root, _IMAGE_DIRS)
        if cam_dir is None or image_dir is None:
            raise DataError(self.root, f"not an MVSNet scene: expected a {'/'.join(_CAM_DIRS)} folder and a {'/'.join(_IMAGE_DIRS)} folder")
        self.cam_dir, self.image_dir = cam_dir, image_dir
        pair_path = self.root / "pair.txt" if (self.root / "pair.txt").is_file() else cam_dir / "pair.txt"
        self.pairs = io.read_pair_file(pair_path)
        self.pair_path = pair_path
        self.cam_paths = {vid: path for vid, path in _numbered_files(cam_dir, (".txt",), strip="_cam").items()}
        if (self.root / "view_index.txt").is_file():
            self.image_paths = {}
            for vid, rel in io.read_view_index(self.root / "view_index.txt").items():
                candidates = [self.root / rel, image_dir / rel]
                self.image_paths[vid] = next((c for c in candidates if c.is_file()), candidates[-1])
        else:
            self.image_paths = _numbered_files(image_dir, _IMAGE_SUFFIXES)
        depth_dir = _first_dir(self.root, _DEPTH_DIRS)
        self.depth_dir = depth_dir
        self.depth_root = Path(depth_root) / self.name if depth_root is not None else None
        if self.depth_root is not None and not self.depth_root.is_dir():
            raise DataError(self.depth_root, "DTU depth folder of this scan does not exist")
        hint_dir = self.root / "hints"
        self.hint_dir = hint_dir if hint_dir.is_dir() else None
        self._cams: dict[int, io.CamFile] = {}

    # -- file names
    def cam_path(self, vid: int) -> Path:
        return self.cam_paths.get(vid, self.cam_dir / f"{vid:08d}_cam.txt")

    def image_path(self, vid: int) -> Path:
        return self.image_paths.get(vid, self.image_dir / f"{vid:08d}.png")

    def depth_path(self, vid: int) -> Path | None:
        if self.depth_root is not None:
            return self.depth_root / f"depth_map_{vid:04d}.pfm"
        if self.depth_dir is not None:
            return self.depth_dir / f"{vid:08d}.pfm"
        return None

    def hint_path(self, vid: int) -> Path | None:
        return self.hint_dir / f"{vid:08d}.npz" if self.hint_dir is not None else None

    @property
    def has_depth(self) -> bool:
        return self.depth_dir is not None or self.depth_root is not None

    @property
    def has_points(self) -> bool:
        return self.hint_dir is not None

    def check_views(self, view_ids: set[int]) -> None:
        """DataError naming the first missing cam, image or depth file of ``view_ids``."""
        for vid in sorted(view_ids):
            if vid not in self.cam_paths:
                raise DataError(self.cam_path(vid), f"missing cam file of view {vid} (listed in {self.pair_path.name})")
            if vid not in self.image_paths or not self.image_paths[vid].is_file():
                raise DataError(self.image_path(vid), f"missing image of view {vid} (listed in {self.pair_path.name})")
            depth = self.depth_path(vid)
            if depth is not None and not depth.is_file():
                raise DataError(depth, f"missing depth map of view {vid}")

    def cam(self, vid: int) -> io.CamFile:
        if vid not in self._cams:
            self._cams[vid] = io.read_cam_file(self.cam_path(vid))
        return self._cams[vid]

    def read_view(self, vid: int, *, light: int | None = None, depth: bool = True, points: bool = False) -> RawView:
        """Read view ``vid`` (``light`` is for the DTU training layout only)."""
        cam = self.cam(vid)
        image_path = self.image_path(vid)
        image = io.read_image(image_path)
        depth_map = None
        depth_path = self.depth_path(vid)
        if depth and depth_path is not None:
            depth_map = io.read_pfm(depth_path)
            if depth_map.ndim != 2:
                raise DataError(depth_path, f"expected a 1-channel depth map, got shape {list(depth_map.shape)}")
            if depth_map.shape != image.shape[:2]:
                raise DataError(depth_path, f"depth map is {depth_map.shape[1]}x{depth_map.shape[0]} but image {image_path.name} is {image.shape[1]}x{image.shape[0]}")
            if self.depth_root is not None:
                mask_path = self.depth_root / f"depth_visual_{vid:04d}.png"
                mask = io.read_mask_png(mask_path, DTU_MASK_THRESHOLD)
                if mask.shape != depth_map.shape:
                    raise DataError(mask_path, f"mask is {mask.shape[1]}x{mask.shape[0]} but the depth map is {depth_map.shape[1]}x{depth_map.shape[0]}")
                depth_map = np.where(mask, depth_map, 0.0).astype(np.float32)
            depth_map = np.where(np.isfinite(depth_map) & (depth_map > 0), depth_map, 0.0).astype(np.float32)
        sparse = None
        hint_path = self.hint_path(vid)
        if points and hint_path is not None and hint_path.is_file():
            sparse = io.read_sparse_points(hint_path)
        return RawView(image, cam.intrinsics, cam.cam_from_world, depth_map, sparse, vid, image_path)


class DTUTrainScan:
    """One scan of the DTU training layout (module docstring); all scans share ``cameras``."""

    def __init__(self, root: Path, scan: str, cameras: dict[int, io.CamFile], cam_dir: Path, pairs: list[io.ViewPair], pair_path: Path) -> None:
        self.root, self.name = root, scan
        self.image_dir = root / "Rectified" / f"{scan}_train"
        self.depth_dir = root / "Depths_raw" / scan
        for folder in (self.image_dir, self.depth_dir):
            if not folder.is_dir():
                raise DataError(folder, f"missing folder of DTU scan {scan}")
        self.cameras, self.cam_dir, self.pairs, self.pair_path = cameras, cam_dir, pairs, pair_path
        self.has_depth, self.has_points = True, False

    def image_path(self, vid: int, light: int) -> Path:
        return self.image_dir / f"rect_{vid + 1:03d}_{light}_r5000.png"

    def check_views(self, view_ids: set[int], lights: tuple[int, ...]) -> None:
        for vid in sorted(view_ids):
            if vid not in self.cameras:
                raise DataError(self.cam_dir / f"{vid:08d}_cam.txt", f"missing cam file of view {vid} (listed in {self.pair_path.name})")
            for light in lights:
                if not self.image_path(vid, light).is_file():
                    raise DataError(self.image_path(vid, light), f"missing image of view {vid}, light {light}")
            if not (self.depth_dir / f"depth_map_{vid:04d}.pfm").is_file():
                raise DataError(self.depth_dir / f"depth_map_{vid:04d}.pfm", f"missing depth map of view {vid}")

    def cam(self, vid: int) -> io.CamFile:
        return self.cameras[vid]

    def _to_image_grid(self, full_height: int, full_width: int, height: int, width: int, path: Path) -> ViewTransform:
        top2, left2 = full_height - 2 * height, full_width - 2 * width  # 2x the crop offsets
        if top2 < 0 or left2 < 0 or top2 % 4 or left2 % 4:
            raise DataError(path, f"{full_width}x{full_height} depth does not match the {width}x{height} image (expected the image to be the depth grid halved and centre-cropped)")
        return ViewTransform(0.5, top2 // 4, left2 // 4, height, width)

    def read_view(self, vid: int, *, light: int | None = None, depth: bool = True, points: bool = False) -> RawView:
        if light is None:
            raise ValueError("light: required for the DTU training layout")
        cam = self.cam(vid)
        image_path = self.image_path(vid, light)
        image = io.read_image(image_path)
        depth_path = self.depth_dir / f"depth_map_{vid:04d}.pfm"
        full = io.read_pfm(depth_path) if depth else None
        full_shape = full.shape if full is not None else io.pfm_shape(depth_path)
        if len(full_shape) != 2:
            raise DataError(depth_path, f"expected a 1-channel depth map, got shape {list(full_shape)}")
        full_h, full_w = full_shape
        transform = self._to_image_grid(full_h, full_w, image.shape[0], image.shape[1], depth_path)
        cx, cy = cam.intrinsics[0, 2], cam.intrinsics[1, 2]
        if not (full_w / 4 < cx < 3 * full_w / 4 and full_h / 4 < cy < 3 * full_h / 4):
            raise DataError(self.cam_dir / f"{vid:08d}_cam.txt", f"principal point ({cx:.1f}, {cy:.1f}) is not that of the {full_w}x{full_h} images (the DTU layout expects full-resolution cameras)")
        depth_map = None
        if full is not None:
            mask_path = self.depth_dir / f"depth_visual_{vid:04d}.png"
            mask = io.read_mask_png(mask_path, DTU_MASK_THRESHOLD)
            if mask.shape != full.shape:
                raise DataError(mask_path, f"mask is {mask.shape[1]}x{mask.shape[0]} but the depth map is {full.shape[1]}x{full.shape[0]}")
            depth_map = resample_depth(np.where(mask, full, 0.0).astype(np.float32), transform)
        return RawView(image, transform.intrinsics(cam.intrinsics), cam.cam_from_world, depth_map, None, vid, image_path)


def load_dtu_train(root: Path, scans: list[str]) -> list[DTUTrainScan]:
    cam_dir = root / "Cameras_1"
    pair_path = cam_dir / "pair.txt"
    pairs = io.read_pair_file(pair_path)
    cam_files = {vid: path for vid, path in _numbered_files(cam_dir, (".txt",), strip="_cam").items()}
    cameras = {vid: io.read_cam_file(path) for vid, path in cam_files.items()}
    return [DTUTrainScan(root, scan, cameras, cam_dir, pairs, pair_path) for scan in scans]


@dataclass(frozen=True)
class RootInfo:
    """What :func:`discover` found: the layout and the scene names (in order)."""

    layout: str
    names: list[str]


def _list_scene_dirs(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.is_dir() and is_mvsnet_scene(p))


def discover(root: Path, *, split: str | None, scenes: list[str] | None, layout: str, benchmark: str) -> RootInfo:
    """Find the layout of ``root`` and the names of the scenes to use.

    ``layout``: "auto", "scene" (``root`` is one scene), "scenes" (a folder of scenes) or
    "dtu_train". The scenes of a split come from ``{split}.txt`` in the root if present, else from
    the standard lists (:mod:`mvg.data.splits`) when the scene names are DTU's ``scanN`` or
    BlendedMVS ids; an explicit ``scenes`` list wins over both.
    """
    if not root.is_dir():
        raise DataError(root, "dataset folder does not exist")
    if layout == "auto":
        layout = "dtu_train" if is_dtu_train_root(root) else ("scene" if is_mvsnet_scene(root) else "scenes")
    if layout == "scene":
        if split is not None or scenes is not None:
            raise ValueError(f"split/scenes: {root} is a single scene; give a folder of scenes to select a split")
        return RootInfo("scene", [root.name])
    if scenes is not None:
        return RootInfo(layout, list(scenes))
    if layout == "dtu_train":
        if split is None:
            found = sorted(p.name[: -len("_train")] for p in (root / "Rectified").iterdir() if p.is_dir() and p.name.endswith("_train"))
            return RootInfo(layout, found)
        return RootInfo(layout, dtu_scans(split))
    if layout != "scenes":
        raise ValueError(f"layout: expected 'auto', 'scene', 'scenes' or 'dtu_train', got {layout!r}")
    on_disk = _list_scene_dirs(root)
    if split is None:
        if not on_disk:
            raise DataError(root, "no scene folders found (a scene has cams/ and images/)")
        return RootInfo(layout, on_disk)
    list_path = root / f"{split}.txt"
    if list_path.is_file():
        return RootInfo(layout, io.read_scene_list(list_path))
    if on_disk and all(_DTU_SCAN.match(n) for n in on_disk):
        return RootInfo(layout, dtu_scans(split))
    if on_disk and all(_BLENDED_ID.match(n) for n in on_disk):
        return RootInfo(layout, blended_scenes(root, split, benchmark))
    raise DataError(list_path, f"no scene list for split {split!r} (write {split}.txt with one scene name per line, or pass scenes=)")


__all__ = [
    "DTUTrainScan",
    "MVSNetScene",
    "RootInfo",
    "discover",
    "is_dtu_train_root",
    "is_mvsnet_scene",
    "load_dtu_train",
]
