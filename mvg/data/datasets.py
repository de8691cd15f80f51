"""The torch datasets: :class:`MVSDataset` (MVSNet, DTU, BlendedMVS/BlendedMVG layouts and the
output of ``mvg synth``) and :class:`RGBDSequenceDataset` (RGB-D video: DeepVideoMVS/HoloLens and
ICL-NUIM/Redwood folders). Both return the sample dict of docs/architecture.md.

Randomness is explicit: the hints of sample ``index`` in epoch ``epoch`` are drawn with seed
``mvg.hints.derive_seed(seed, epoch, index)`` (the core draws each view from it), the random source
views with ``derive_seed(seed, epoch, index, 1)`` and the colour jitter with
``derive_seed(seed, epoch, index, 2)``. Nothing depends on the DataLoader worker, so a loader with
any number of workers gives the same samples. With ``fixed_hints=True`` (the default for the "val"
and "test" splits) hints are always those of epoch 0, so evaluation runs are comparable.
:meth:`set_epoch` must be called before the DataLoader workers start (non-persistent workers copy
the dataset at the start of every epoch).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import Dataset

from mvg.data import io
from mvg.data.sample import (
    HINT_AUGMENT_STREAM, JITTER_STREAM, NUM_DEPTHS, RANGE_MARGIN, RANGE_PERCENTILES, SOURCE_SAMPLING_STREAM, HintAugment,
    HintOptions, RawView, build_sample, depth_range_from,
)  # fmt: skip
from mvg.config import DataConfig
from mvg.data.frames import select_frames
from mvg.data.scenes import DTUTrainScan, MVSNetScene, discover, load_dtu_train
from mvg.errors import DataError
from mvg.hints import derive_seed

log = logging.getLogger(__name__)

SOURCE_SAMPLING = ("first", "random")
POSE_CONVENTIONS = ("cam_from_world", "world_from_cam")


@dataclass(frozen=True)
class SampleRef:
    """One sample: ``scene`` (index into the dataset's scenes), reference ``ref``, candidate
    ``sources`` (best first), and the DTU light index (or None)."""

    scene: int
    ref: int
    sources: tuple[int, ...]
    light: int | None = None


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


class _ViewDataset(Dataset):
    """What both datasets share: options, seeds, epochs and sample assembly."""

    def __init__(
        self,
        *,
        guidance: str,
        density: float,
        num_views: int,
        height: int | None,
        width: int | None,
        stride: int,
        num_depths: int,
        depth_range: tuple[float, float] | None,
        hint_pattern: str,
        hint_noise: float,
        hint_outliers: float,
        hint_source: str,
        min_track: int,
        max_reproj_error: float | None,
        seed: int,
        fixed_hints: bool,
        source_sampling: str,
        color_jitter: float,
        hint_compat: str | None,
        hint_augment: HintAugment | Mapping[str, Any] | None,
    ) -> None:
        self.hint_options = HintOptions(
            guidance, float(density), hint_pattern, float(hint_noise), float(hint_outliers), hint_source, int(min_track),
            max_reproj_error, hint_compat, HintAugment.from_value(hint_augment),
        )  # fmt: skip
        self.num_views = _check_int("num_views", num_views, 1)
        self.stride = _check_int("stride", stride, 8)
        if self.stride % 8:
            raise ValueError(f"stride: expected a multiple of 8 (the coarsest stage is 1/8), got {stride}")
        for name, value in (("height", height), ("width", width)):
            if value is not None and (_check_int(name, value, 1) % self.stride):
                raise ValueError(f"{name}: expected a multiple of stride {self.stride}, got {value}")
        if (height is None) != (width is None):
            raise ValueError(f"height, width: give both or neither, got height={height}, width={width}")
        self.height, self.width = height, width
        self.num_depths = _check_int("num_depths", num_depths, 1)
        if depth_range is not None:
            lo, hi = (float(v) for v in depth_range)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
                raise ValueError(f"depth_range: expected (min, max) with 0 < min < max, got {depth_range}")
            depth_range = (lo, hi)
        self.depth_range = depth_range
        self.seed = _check_int("seed", seed, 0)
        self.fixed_hints = bool(fixed_hints)
        if source_sampling not in SOURCE_SAMPLING:
            raise ValueError(f"source_sampling: expected one of {SOURCE_SAMPLING}, got {source_sampling!r}")
        self.source_sampling = source_sampling
        if not (0.0 <= color_jitter < 1.0):
            raise ValueError(f"color_jitter: expected a strength in [0, 1), got {color_jitter}")
        self.color_jitter = float(color_jitter)
        self.epoch = 0
        self.samples: list[SampleRef] = []

    # -- epochs and seeds
    def set_epoch(self, epoch: int) -> None:
        """Draw the hints (unless ``fixed_hints``), source views and jitter of ``epoch``."""
        self.epoch = _check_int("epoch", epoch, 0)

    def _seed(self, index: int, *streams: int, fixed: bool = False) -> int:
        return int(derive_seed(self.seed, 0 if fixed else self.epoch, index, *streams))

    def __len__(self) -> int:
        return len(self.samples)

    def _view_ids(self, index: int, ref: SampleRef) -> list[int]:
        count = self.num_views - 1
        if self.source_sampling == "random" and len(ref.sources) > count:
            rng = np.random.default_rng(self._seed(index, SOURCE_SAMPLING_STREAM))
            picked = np.sort(rng.choice(len(ref.sources), size=count, replace=False))
            return [ref.ref] + [ref.sources[i] for i in picked]
        return [ref.ref, *ref.sources[:count]]

    def _check_index(self, index: int) -> int:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"index: expected an integer, got {type(index).__name__}")
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for a dataset of {len(self)} samples")
        return int(index) % len(self)

    def _finish(self, index: int, views: list[RawView], scene: str, depth_range: tuple[float, float]) -> dict[str, Any]:
        jitter_rng = np.random.default_rng(self._seed(index, JITTER_STREAM)) if self.color_jitter > 0 else None
        hint_rng = None
        if self.hint_options.augment is not None:
            hint_rng = np.random.default_rng(self._seed(index, HINT_AUGMENT_STREAM, fixed=self.fixed_hints))
        return build_sample(
            views,
            scene=scene,
            depth_range=self.depth_range or depth_range,
            height=self.height,
            width=self.width,
            stride=self.stride,
            num_depths=self.num_depths,
            hints=self.hint_options,
            hint_seed=self._seed(index, fixed=self.fixed_hints) if self.hint_options.guided else 0,
            jitter=self.color_jitter,
            jitter_rng=jitter_rng,
            hint_rng=hint_rng,
        )

    def _needs(self, position: int) -> tuple[bool, bool]:
        """Whether view ``position`` of a sample needs its (depth, SfM points)."""
        opts = self.hint_options
        uses_view = opts.guided and (position == 0 or opts.needs_all_views)
        depth = position == 0 or (uses_view and opts.source == "gt")
        return depth, uses_view and opts.source == "sfm"


class MVSDataset(_ViewDataset):
    """Multi-view stereo samples from scenes in the MVSNet layout, DTU or BlendedMVS/BlendedMVG.

    One sample per (scene, reference view listed in pair.txt with at least ``num_views - 1``
    sources and a valid depth range[, DTU light]). See :mod:`mvg.data.scenes` for the layouts.

    Args:
        root: a scene folder, a folder of scenes (with optional ``train.txt``/``val.txt``/``test.txt``,
            DTU test ``scanN`` folders, or BlendedMVS/BlendedMVG scene folders), or the DTU
            training root (``Cameras_1``, ``Rectified``, ``Depths_raw``).
        guidance: "none", "g", "mvg" or "fmvg" (see :class:`mvg.data.sample.HintOptions`).
        density: fraction of valid-depth pixels that become hints.
        num_views: views per sample (reference + sources).
        split: "train", "val", "test" or None (every scene found).
        scenes: explicit scene names (overrides ``split``'s list).
        frames: optional view selection by view id (:mod:`mvg.data.frames`, e.g. ``"3:7"``), in
            every scene: the other views are absent (neither references nor sources; a pair.txt
            line keeps its selected sources).
        layout: "auto", "scene", "scenes" or "dtu_train".
        benchmark: "blendedmvg" (487/8/7 scenes) or "blendedmvs" (98/8/7) for BlendedMVS roots.
        dtu_lights: DTU training layout: light indices, one sample each.
        dtu_depth_root: DTU test layout: the training set's ``Depths_raw`` folder for GT depth.
        height, width: output size, multiples of ``stride``; None keeps the native size,
            centre-cropped to a multiple of ``stride``.
        stride: 8, 16, 32, ...: the sizes the network needs.
        num_depths: depth hypotheses D.
        depth_range: ``(min, max)`` overriding the cam files' depth lines.
        hint_pattern, hint_noise, hint_outliers: passed to :func:`mvg.hints.sample_hints`.
        hint_source: "gt" (sample GT depth) or "sfm" (the scene's ``hints/*.npz`` SfM points).
        min_track, max_reproj_error: filters of the SfM points.
        seed: base seed of hints, source sampling and jitter.
        fixed_hints: always draw epoch 0's hints; default: True for "val"/"test", else False.
        source_sampling: "first" (the best ``num_views - 1`` sources of pair.txt) or "random"
            (that many drawn from the first ``source_pool`` listed sources, per epoch).
        source_pool: candidates of random source sampling.
        color_jitter: strength of per-view brightness/contrast/saturation jitter (0 = off).
        hint_compat: "reference" aggregates/filters the hints as the authors' code does (or None).
        hint_augment: per-sample random hint density (including none), noise and outliers:
            a :class:`mvg.data.sample.HintAugment` or a mapping of its fields.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        guidance: str = "none",
        density: float = 0.03,
        num_views: int = 5,
        split: str | None = None,
        scenes: Sequence[str] | None = None,
        frames: str | Sequence[str] | None = None,
        layout: str = "auto",
        benchmark: str = "blendedmvg",
        dtu_lights: Sequence[int] = tuple(range(7)),
        dtu_depth_root: str | Path | None = None,
        height: int | None = None,
        width: int | None = None,
        stride: int = 32,
        num_depths: int = NUM_DEPTHS,
        depth_range: tuple[float, float] | None = None,
        hint_pattern: str = "uniform",
        hint_noise: float = 0.0,
        hint_outliers: float = 0.0,
        hint_source: str = "gt",
        min_track: int = 2,
        max_reproj_error: float | None = None,
        seed: int = 0,
        fixed_hints: bool | None = None,
        source_sampling: str = "first",
        source_pool: int = 10,
        color_jitter: float = 0.0,
        hint_compat: str | None = None,
        hint_augment: HintAugment | Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(
            guidance=guidance, density=density, num_views=num_views, height=height, width=width, stride=stride,
            num_depths=num_depths, depth_range=depth_range, hint_pattern=hint_pattern, hint_noise=hint_noise,
            hint_outliers=hint_outliers, hint_source=hint_source, min_track=min_track, max_reproj_error=max_reproj_error,
            seed=seed, fixed_hints=(split in ("val", "test")) if fixed_hints is None else fixed_hints,
            source_sampling=source_sampling, color_jitter=color_jitter,
            hint_compat=hint_compat, hint_augment=hint_augment,
        )  # fmt: skip
        self.root = Path(root)
        self.split = split
        self.source_pool = _check_int("source_pool", source_pool, 1)
        info = discover(self.root, split=split, scenes=list(scenes) if scenes is not None else None, layout=layout, benchmark=benchmark)
        self.layout = info.layout
        self.lights: tuple[int | None, ...] = (None,)
        if info.layout == "dtu_train":
            self.lights = tuple(_check_int("dtu_lights", light, 0) for light in dtu_lights)
            if not self.lights:
                raise ValueError("dtu_lights: expected at least one light index")
            self.scenes: list[MVSNetScene | DTUTrainScan] = list(load_dtu_train(self.root, info.names))
        elif info.layout == "scene":
            self.scenes = [MVSNetScene(self.root, depth_root=dtu_depth_root)]
        else:
            missing = [n for n in info.names if not (self.root / n).is_dir()]
            if missing:
                raise DataError(self.root / missing[0], f"scene folder of split {split!r} is missing ({len(missing)} of {len(info.names)} listed scenes missing)")
            self.scenes = [MVSNetScene(self.root / n, n, depth_root=dtu_depth_root) for n in info.names]
        self._check_guidance()
        self.frames = frames
        self.samples = self._collect_samples()
        if not self.samples:
            raise DataError(self.root, f"no samples: no reference view has {self.num_views - 1} source views and a valid depth range")
        log.info("%s: %d scenes, %d samples", self.root, len(self.scenes), len(self.samples))

    def _check_guidance(self) -> None:
        opts = self.hint_options
        if not opts.guided:
            return
        for scene in self.scenes:
            if opts.source == "gt" and not scene.has_depth:
                raise ValueError(f"guidance: {opts.guidance!r} with hint_source='gt' needs ground-truth depth, but scene {scene.name} has no depth folder; use hint_source='sfm' for scenes with hints/")
            if opts.source == "sfm" and not scene.has_points:
                raise ValueError(f"hint_source: 'sfm' needs SfM points, but scene {scene.name} has no hints/ folder (write it with `mvg sfm`)")

    def _collect_samples(self) -> list[SampleRef]:
        samples: list[SampleRef] = []
        needed_sources = self.num_views - 1
        for k, scene in enumerate(self.scenes):
            pairs = scene.pairs if self.frames is None else selected_pairs(scene.pairs, self.frames)
            entries = [p for p in pairs if len(p.sources) >= needed_sources]
            if len(entries) < len(pairs):
                log.debug("%s: %d reference views have fewer than %d sources", scene.name, len(pairs) - len(entries), needed_sources)
            pool = self.source_pool if self.source_sampling == "random" else needed_sources
            used = {vid for p in entries for vid in (p.ref, *p.sources[: max(pool, needed_sources)])}
            if isinstance(scene, DTUTrainScan):
                scene.check_views(used, tuple(light for light in self.lights if light is not None))
            else:
                scene.check_views(used)
            invalid = [p.ref for p in entries if self.depth_range is None and not scene.cam(p.ref).has_valid_range]
            if invalid:
                log.warning("%s: skipping %d reference views whose cam file has no valid depth range (e.g. view %d)", scene.name, len(invalid), invalid[0])
            for pair in entries:
                if pair.ref in invalid:
                    continue
                sources = tuple(pair.sources[: max(pool, needed_sources)])
                for light in self.lights:
                    samples.append(SampleRef(k, pair.ref, sources, light))
        return samples

    @staticmethod
    def frame_name(view_id: int) -> str:
        """The name of view ``view_id``: its id as the scene's files spell it, ``00000003``."""
        return f"{view_id:08d}"

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = self._check_index(index)
        ref = self.samples[index]
        scene = self.scenes[ref.scene]
        views = []
        for position, vid in enumerate(self._view_ids(index, ref)):
            depth, points = self._needs(position)
            views.append(scene.read_view(vid, light=ref.light, depth=depth and scene.has_depth, points=points))
        cam = scene.cam(ref.ref)
        return self._finish(index, views, scene.name, (cam.depth_min, cam.depth_max))


def selected_pairs(pairs: Sequence[io.ViewPair], frames: str | Sequence[str]) -> list[io.ViewPair]:
    """The entries of a pair file whose reference view ``frames`` selects (:mod:`mvg.data.frames`,
    views named by :meth:`MVSDataset.frame_name`), each with its selected sources only."""
    ids = sorted({p.ref for p in pairs} | {s for p in pairs for s in p.sources})
    keep = {ids[k] for k in select_frames([MVSDataset.frame_name(v) for v in ids], frames)}
    out = []
    for pair in pairs:
        if pair.ref in keep:
            chosen = [k for k, s in enumerate(pair.sources) if s in keep]
            out.append(replace(pair, sources=tuple(pair.sources[k] for k in chosen), scores=tuple(pair.scores[k] for k in chosen)))
    return out


# ----------------------------------------------------------------------------- RGB-D sequences


def _image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))


def rank_sources_by_pose(
    world_from_cam: np.ndarray, *, min_baseline: float = 0.0, max_view_angle_deg: float = 45.0
) -> list[list[int]]:
    """For every frame, the other frames whose baseline is at least ``min_baseline`` (pose units)
    and whose optical axis is within ``max_view_angle_deg`` of its own, nearest (camera-centre
    distance) first.

    Args:
        world_from_cam: ``[N,4,4]``.

    Returns:
        ``N`` lists of frame indices.
    """
    centres = world_from_cam[:, :3, 3]
    axes = world_from_cam[:, :3, 2]
    cos_limit = math.cos(math.radians(max_view_angle_deg))
    result = []
    for i in range(world_from_cam.shape[0]):
        dist = np.linalg.norm(centres - centres[i], axis=1)
        ok = (dist >= min_baseline) & (axes @ axes[i] >= cos_limit)
        ok[i] = False
        candidates = np.flatnonzero(ok)
        result.append([int(j) for j in candidates[np.argsort(dist[candidates], kind="stable")]])
    return result


def select_sources_by_pose(
    world_from_cam: np.ndarray, count: int, *, min_baseline: float = 0.0, max_view_angle_deg: float = 45.0
) -> list[tuple[int, tuple[int, ...]]]:
    """For every frame, the ``count`` nearest other frames of :func:`rank_sources_by_pose`.

    Returns:
        ``[(ref, sources)]`` for the frames that have ``count`` such neighbours, nearest first.
    """
    ranked = rank_sources_by_pose(world_from_cam, min_baseline=min_baseline, max_view_angle_deg=max_view_angle_deg)
    return [(i, tuple(others[:count])) for i, others in enumerate(ranked) if len(others) >= count]


class RGBDSequenceDataset(_ViewDataset):
    """Multi-view samples from an RGB-D sequence with known poses.

    Layouts (detected from the files present):

    - DeepVideoMVS/HoloLens: ``images/*.png``, ``depth/*.png`` (same names), ``poses.txt`` (one
      flattened 4x4 per line, in sorted-file order) and ``K.txt`` (one 3x3 for all frames, or one per frame).
    - ICL-NUIM/Redwood (Open3D): ``image/*.jpg``, ``depth/*.png``, a trajectory ``*.log`` (frame id
      = the file number) and ``camera_intrinsic.json``.

    Args:
        root: the sequence folder.
        poses: the convention of the pose file, "world_from_cam" (camera-to-world, both layouts
            above) or "cam_from_world". Required: the files do not say.
        depth_scale: depth PNG value per unit of the poses (1000 for mm depth and metric poses);
            None: ``camera_intrinsic.json``'s ``depth_scale`` if present, else 1000.
        keyframes: optional view selection: a DeepVideoMVS keyframe file (lines "ref src1 src2 ..."
            of image names) or an MVSNet ``pair.txt`` (ids = positions in the sorted frame list);
            relative paths are taken from ``root``. Lines with fewer than ``num_views - 1`` sources
            are skipped. Without it, every frame is a reference and its sources are the nearest frames
            (:func:`select_sources_by_pose` with ``min_baseline``/``max_view_angle_deg``).
        frames: optional frame selection by image stem (:mod:`mvg.data.frames`, e.g. ``"00087:"``):
            the other frames are absent, as if the folder held only these: neither references nor
            sources (a keyframe line naming one is skipped; a ``pair.txt`` line keeps its selected
            sources). View ids are then positions in the selected frames' list.
        poses_file, intrinsics_file: override the detected file names.
        depth_range: fixed ``(min, max)``; None: per sample, the ``depth_percentiles`` of the
            reference depth widened by ``depth_margin`` (relative).
        Other arguments as :class:`MVSDataset`; ``fixed_hints`` defaults to False.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        poses: str,
        depth_scale: float | None = None,
        keyframes: str | Path | None = None,
        frames: str | Sequence[str] | None = None,
        poses_file: str | Path | None = None,
        intrinsics_file: str | Path | None = None,
        min_baseline: float = 0.0,
        max_view_angle_deg: float = 45.0,
        depth_percentiles: tuple[float, float] = RANGE_PERCENTILES,
        depth_margin: float = RANGE_MARGIN,
        guidance: str = "none",
        density: float = 0.03,
        num_views: int = 5,
        height: int | None = None,
        width: int | None = None,
        stride: int = 32,
        num_depths: int = NUM_DEPTHS,
        depth_range: tuple[float, float] | None = None,
        hint_pattern: str = "uniform",
        hint_noise: float = 0.0,
        hint_outliers: float = 0.0,
        seed: int = 0,
        fixed_hints: bool = False,
        source_sampling: str = "first",
        color_jitter: float = 0.0,
        hint_compat: str | None = None,
        hint_augment: HintAugment | Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(
            guidance=guidance, density=density, num_views=num_views, height=height, width=width, stride=stride,
            num_depths=num_depths, depth_range=depth_range, hint_pattern=hint_pattern, hint_noise=hint_noise,
            hint_outliers=hint_outliers, hint_source="gt", min_track=0, max_reproj_error=None, seed=seed,
            fixed_hints=fixed_hints, source_sampling=source_sampling, color_jitter=color_jitter,
            hint_compat=hint_compat, hint_augment=hint_augment,
        )  # fmt: skip
        if poses not in POSE_CONVENTIONS:
            raise ValueError(f"poses: expected one of {POSE_CONVENTIONS} (the convention of the pose file), got {poses!r}")
        lo, hi = depth_percentiles
        if not (0 <= lo < hi <= 100):
            raise ValueError(f"depth_percentiles: expected 0 <= low < high <= 100, got {depth_percentiles}")
        if not (0 <= depth_margin < 1):
            raise ValueError(f"depth_margin: expected a fraction in [0, 1), got {depth_margin}")
        self.depth_percentiles, self.depth_margin = (float(lo), float(hi)), float(depth_margin)
        self.root = Path(root)
        self.name = self.root.name
        if not self.root.is_dir():
            raise DataError(self.root, "sequence folder does not exist")
        image_dir = next((self.root / n for n in ("images", "image", "color", "rgb") if (self.root / n).is_dir()), None)
        depth_dir = self.root / "depth"
        if image_dir is None or not depth_dir.is_dir():
            raise DataError(self.root, "not an RGB-D sequence: expected images/ (or image/) and depth/ folders")
        self.image_paths = _image_files(image_dir)
        if not self.image_paths:
            raise DataError(image_dir, "no images (.png/.jpg) found")
        self.depth_paths = []
        for path in self.image_paths:
            depth_path = depth_dir / f"{path.stem}.png"
            if not depth_path.is_file():
                raise DataError(depth_path, f"missing depth map of frame {path.name}")
            self.depth_paths.append(depth_path)
        world_from_cam_or_inverse = self._read_poses(poses_file)
        self.cam_from_world = world_from_cam_or_inverse if poses == "cam_from_world" else np.linalg.inv(world_from_cam_or_inverse)
        self.cam_from_world[:, 3] = (0.0, 0.0, 0.0, 1.0)
        self.intrinsics, json_scale, self._intrinsics_path = self._read_intrinsics(intrinsics_file)
        if depth_scale is None:
            depth_scale = json_scale if json_scale is not None else 1000.0
        elif json_scale is not None and not math.isclose(depth_scale, json_scale):
            raise ValueError(f"depth_scale: {depth_scale} disagrees with depth_scale {json_scale} in {self._intrinsics_path}")
        if not depth_scale > 0:
            raise ValueError(f"depth_scale: expected > 0, got {depth_scale}")
        self.depth_scale = float(depth_scale)
        every_frame = [p.name for p in self.image_paths]
        if frames is not None:
            self._keep_frames(select_frames([p.stem for p in self.image_paths], frames))
        self.samples = self._select(keyframes, float(min_baseline), float(max_view_angle_deg), every_frame)
        if not self.samples:
            raise DataError(self.root, f"no samples: no reference frame has {self.num_views - 1} source frames")

    # -- files
    def _read_poses(self, poses_file: str | Path | None) -> np.ndarray:
        count = len(self.image_paths)
        logs = sorted(self.root.glob("*.log"))
        if poses_file is not None:
            path = Path(poses_file) if Path(poses_file).is_absolute() else self.root / poses_file
        elif (self.root / "poses.txt").is_file():
            path = self.root / "poses.txt"
        elif logs:
            frame_ids = {int(p.stem) for p in self.image_paths if p.stem.isdigit()}
            exact = [p for p in logs if set(io.read_trajectory_log(p)[0].tolist()) == frame_ids]
            if len(logs) > 1 and len(exact) != 1:
                raise ValueError(f"poses_file: {len(logs)} trajectory .log files in {self.root} and none lists exactly the frames; name the one to use")
            path = exact[0] if exact else logs[0]
        else:
            raise DataError(self.root, "no poses: expected poses.txt or a trajectory .log file")
        if path.suffix == ".log":
            ids, matrices = io.read_trajectory_log(path)
            by_id = dict(zip(ids.tolist(), matrices))
            out = []
            for image in self.image_paths:
                if not image.stem.isdigit() or int(image.stem) not in by_id:
                    raise DataError(path, f"no pose for frame {image.name} (frame id {image.stem})")
                out.append(by_id[int(image.stem)])
            return np.stack(out)
        matrices = io.read_pose_list(path)
        if matrices.shape[0] != count:
            raise DataError(path, f"{matrices.shape[0]} poses for {count} frames")
        return matrices

    def _read_intrinsics(self, intrinsics_file: str | Path | None) -> tuple[np.ndarray, float | None, Path]:
        count = len(self.image_paths)
        if intrinsics_file is not None:
            path = Path(intrinsics_file) if Path(intrinsics_file).is_absolute() else self.root / intrinsics_file
        else:
            path = next((self.root / n for n in ("K.txt", "camera_intrinsic.json", "intrinsics.txt") if (self.root / n).is_file()), self.root / "K.txt")
        if path.suffix == ".json":
            info = io.read_intrinsics_json(path)
            first = io.read_image(self.image_paths[0])
            if first.shape[:2] != (info.height, info.width):
                raise DataError(path, f"intrinsics are for {info.width}x{info.height} images, {self.image_paths[0].name} is {first.shape[1]}x{first.shape[0]}")
            return np.repeat(info.intrinsics[None], count, axis=0), info.depth_scale, path
        matrices = io.read_intrinsics_txt(path)
        if matrices.shape[0] == 1:
            return np.repeat(matrices, count, axis=0), None, path
        if matrices.shape[0] != count:
            raise DataError(path, f"{matrices.shape[0]} intrinsics matrices for {count} frames (expected 1 or {count})")
        return matrices, None, path

    def _keep_frames(self, positions: list[int]) -> None:
        """Keep only the frames at ``positions`` (of the sorted frame list)."""
        self.image_paths = [self.image_paths[k] for k in positions]
        self.depth_paths = [self.depth_paths[k] for k in positions]
        self.cam_from_world = self.cam_from_world[positions]
        self.intrinsics = self.intrinsics[positions]

    def frame_name(self, view_id: int) -> str:
        """The name of frame ``view_id`` (a position in the frame list): its image's stem."""
        return self.image_paths[view_id].stem

    def _select(
        self, keyframes: str | Path | None, min_baseline: float, max_view_angle_deg: float, every_frame: Sequence[str]
    ) -> list[SampleRef]:
        """The samples: of a keyframe file, or every frame with its nearest frames as sources.
        ``every_frame``: the sequence's image names before a frame selection."""
        count = self.num_views - 1
        if keyframes is None:
            pairs = select_sources_by_pose(np.linalg.inv(self.cam_from_world), count, min_baseline=min_baseline, max_view_angle_deg=max_view_angle_deg)
            return [SampleRef(0, ref, sources) for ref, sources in pairs]
        path = Path(keyframes) if Path(keyframes).is_absolute() else self.root / keyframes
        lines = [line.split() for line in io.read_scene_list(path)]
        if not lines:
            raise DataError(path, "empty keyframe file")
        kept = {name: k for k, name in enumerate(p.name for p in self.image_paths)}  # name -> view id
        if len(lines[0]) == 1 and lines[0][0].isdigit():  # MVSNet pair.txt of frame positions
            entries = []
            for pair in io.read_pair_file(path):
                for pos in (pair.ref, *pair.sources):
                    if not 0 <= pos < len(every_frame):
                        raise DataError(path, f"frame index {pos} out of range (the sequence has {len(every_frame)} frames)")
                if every_frame[pair.ref] in kept:  # a ranked list: the selected sources stay
                    entries.append((kept[every_frame[pair.ref]], [kept[every_frame[s]] for s in pair.sources if every_frame[s] in kept]))
        else:
            known = set(every_frame)
            entries = []
            for lineno, tokens in enumerate(lines, 1):
                unknown = [t for t in tokens if t not in known]
                if unknown:
                    raise DataError(path, f"line {lineno}: unknown frame {unknown[0]!r}")
                if all(t in kept for t in tokens):  # a fixed group of frames: all selected, or skipped
                    entries.append((kept[tokens[0]], [kept[t] for t in tokens[1:]]))
        return [SampleRef(0, ref, tuple(sources)) for ref, sources in entries if len(sources) >= count]

    def read_frame(self, position: int, *, depth: bool = True) -> RawView:
        """Frame ``position`` (in the sorted frame list) at its native resolution."""
        image_path = self.image_paths[position]
        image = io.read_image(image_path)
        depth_map = None
        if depth:
            depth_map = io.read_depth_png(self.depth_paths[position], self.depth_scale)
            if depth_map.shape != image.shape[:2]:
                raise DataError(self.depth_paths[position], f"depth is {depth_map.shape[1]}x{depth_map.shape[0]} but image {image_path.name} is {image.shape[1]}x{image.shape[0]}")
        return RawView(image, self.intrinsics[position], self.cam_from_world[position], depth_map, None, position, image_path)

    def _depth_range(self, views: list[RawView]) -> tuple[float, float]:
        for view in views:
            found = None if view.depth is None else depth_range_from(view.depth, self.depth_percentiles, self.depth_margin)
            if found is not None:
                return found
        raise DataError(self.depth_paths[views[0].view_id], "no valid depth in the sample's views to set the depth range (pass depth_range=)")

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = self._check_index(index)
        ref = self.samples[index]
        views = [self.read_frame(pos, depth=self._needs(k)[0]) for k, pos in enumerate(self._view_ids(index, ref))]
        depth_range = self.depth_range or self._depth_range(views)
        return self._finish(index, views, self.name, depth_range)


def build_dataset(data: DataConfig, *, split: str | None = None) -> MVSDataset | RGBDSequenceDataset:
    """The dataset a :class:`DataConfig` describes.

    ``split`` is used when ``data.split`` is None and the root has that list (``train.txt``...):
    training passes ``"train"`` so that a dataset root's val/test scenes stay out of training.

    ``layout="mvsnet"``: :class:`mvg.data.MVSDataset`; ``"rgbd"``: :class:`mvg.data.RGBDSequenceDataset`.
    """
    root = Path(data.root)
    if not data.root:
        raise ValueError("data.root: expected a scene folder or dataset root, got nothing (use --data DIR)")
    if not root.exists():
        raise DataError(root, "data folder not found")
    common: dict[str, Any] = {
        "guidance": data.guidance,
        "density": data.density,
        "num_views": data.num_views,
        "seed": data.seed,
        **data.options,
    }
    if data.layout == "rgbd":
        if data.poses is None:
            raise ValueError("poses: the rgbd layout needs the pose file's convention (--poses cam_from_world or world_from_cam)")
        if data.hint_source != "gt":
            raise ValueError(f"hint_source: the rgbd layout samples hints from its depth maps, got {data.hint_source!r}")
        return RGBDSequenceDataset(root, poses=data.poses, depth_scale=data.depth_scale, **common)
    if data.split is None and split is not None and not (root / f"{split}.txt").is_file():
        split = None
    return MVSDataset(root, split=data.split or split, hint_source=data.hint_source, **common)


def set_epoch(dataset: Any, epoch: int) -> None:
    """Tell a dataset (or a Subset / ConcatDataset of them) which epoch is drawn."""
    if hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)
    for inner in getattr(dataset, "datasets", ()):  # ConcatDataset
        set_epoch(inner, epoch)
    if hasattr(dataset, "dataset"):  # Subset
        set_epoch(dataset.dataset, epoch)


__all__ = [
    "POSE_CONVENTIONS",
    "SOURCE_SAMPLING",
    "MVSDataset",
    "RGBDSequenceDataset",
    "SampleRef",
    "build_dataset",
    "rank_sources_by_pose",
    "select_sources_by_pose",
    "set_epoch",
]
