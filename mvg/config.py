"""Typed configuration of a training run: frozen dataclasses, YAML files, flag overrides.

A run is an :class:`ExperimentConfig` with three sections, ``model``, ``data`` and ``train``.
It is read from YAML (:func:`load_config`), overridden by command-line flags
(:func:`apply_overrides` with dotted keys such as ``"train.lr"``), and stored as a plain dict in
every checkpoint (:func:`to_dict` / :func:`from_dict`), so that ``--resume`` and ``mvg eval``
rebuild exactly the same run.

Example YAML::

    model:
      name: cas_mvsnet
      options: {num_depths: [48, 32, 8]}
      stages: all            # or [1, 3]
    data:
      root: data/synthetic
      guidance: fmvg
      density: 0.03
      num_views: 3
    train:
      iters: 2000
      lr: 0.001
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from mvg.errors import DataError

#: Hint modes: none, ``g`` (reference-view hints only), ``mvg`` (multi-view aggregated),
#: ``fmvg`` (multi-view aggregated and occlusion-filtered).
GUIDANCE_MODES: tuple[str, ...] = ("none", "g", "mvg", "fmvg")
LAYOUTS: tuple[str, ...] = ("mvsnet", "rgbd")
POSE_CONVENTIONS: tuple[str, ...] = ("cam_from_world", "world_from_cam")
HINT_SOURCES: tuple[str, ...] = ("gt", "sfm")


def _check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name}: expected one of {list(choices)}, got {value!r}")


def parse_stages(value: Any) -> tuple[int, ...] | None:
    """``"all"`` / None -> None (every stage); ``"1,3"``, ``3`` or ``[1, 3]`` -> ``(1, 3)``."""
    if value is None or (isinstance(value, str) and value.strip().lower() == "all"):
        return None
    parts: list[Any]
    if isinstance(value, str):
        parts = [p for p in value.replace(" ", "").split(",") if p]
    elif isinstance(value, int) and not isinstance(value, bool):
        parts = [value]
    elif isinstance(value, (list, tuple)):
        parts = list(value)
    else:
        raise ValueError(f"stages: expected 'all' or 1-based stage indices like '1,3', got {value!r}")
    try:
        stages = tuple(sorted({int(p) for p in parts}))
    except (TypeError, ValueError):
        raise ValueError(f"stages: expected 'all' or 1-based stage indices like '1,3', got {value!r}") from None
    if not stages or any(s < 1 for s in stages):
        raise ValueError(f"stages: expected 'all' or 1-based stage indices like '1,3', got {value!r}")
    return stages


@dataclass(frozen=True)
class ModelConfig:
    """Which network and how hints modulate it.

    Attributes:
        name: a name of :data:`mvg.models.MODELS`.
        options: fields of the network's ``Config`` (passed to ``build_model``).
        k, c, c_units, downsample: the :class:`mvg.modulation.GuidanceConfig` of a guided model.
        stages: 1-based guided stage indices, None = all.
    """

    name: str = "mvsnet"
    options: Mapping[str, Any] = field(default_factory=dict)
    k: float = 10.0
    c: float = 1.0
    c_units: str = "interval"
    downsample: str = "sparse"
    stages: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "stages", parse_stages(self.stages))
        object.__setattr__(self, "options", dict(self.options))
        self.guidance_config()  # validates k, c, c_units, downsample

    def guidance_config(self):  # -> mvg.modulation.GuidanceConfig (torch import deferred)
        # lazy: torch (mvg.config reads and checks configs without it)
        from mvg.modulation import GuidanceConfig

        return GuidanceConfig(k=self.k, c=self.c, c_units=self.c_units, downsample=self.downsample, stages=self.stages)


@dataclass(frozen=True)
class DataConfig:
    """The training (or evaluation) data and its hints.

    Attributes:
        root: a scene folder or a dataset root (see docs/architecture.md).
        layout: ``"mvsnet"`` (MVSDataset) or ``"rgbd"`` (RGBDSequenceDataset).
        guidance: hint mode, one of :data:`GUIDANCE_MODES`; a model is guided unless ``"none"``.
        density: fraction of valid-depth pixels that become hints, in [0, 1].
        num_views: views per sample (reference + sources).
        split: ``train.txt`` / ``val.txt`` / ``test.txt`` of a dataset root, or None (all).
        seed: seed of the hint sampling.
        hint_source: ``"gt"`` (sample the ground-truth depth) or ``"sfm"`` (the scene's
            ``hints/*.npz`` SfM points; MVSNet layout only).
        poses: RGB-D layout: the pose file's convention (required there: the files do not say).
        depth_scale: RGB-D layout: depth PNG units per scene unit.
        options: further keyword arguments of the dataset class.
    """

    root: str = ""
    layout: str = "mvsnet"
    guidance: str = "none"
    density: float = 0.03
    num_views: int = 3
    split: str | None = None
    seed: int = 0
    hint_source: str = "gt"
    poses: str | None = None
    depth_scale: float = 1000.0
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_choice("layout", self.layout, LAYOUTS)
        _check_choice("guidance", self.guidance, GUIDANCE_MODES)
        _check_choice("hint_source", self.hint_source, HINT_SOURCES)
        if self.poses is not None:
            _check_choice("poses", self.poses, POSE_CONVENTIONS)
        if self.seed < 0:
            raise ValueError(f"seed: expected >= 0, got {self.seed}")
        if not (0.0 <= self.density <= 1.0):
            raise ValueError(f"density: expected a fraction in [0, 1], got {self.density}")
        if self.num_views < 2:
            raise ValueError(f"num_views: expected >= 2 (a reference and at least one source), got {self.num_views}")
        if not (self.depth_scale > 0):
            raise ValueError(f"depth_scale: expected > 0, got {self.depth_scale}")
        object.__setattr__(self, "options", dict(self.options))

    @property
    def guided(self) -> bool:
        return self.guidance != "none"


@dataclass(frozen=True)
class TrainConfig:
    """The optimisation loop.

    Attributes:
        iters: total optimisation steps.
        lr, weight_decay: Adam (betas 0.9, 0.999, as the authors).
        batch_size: samples per step and process.
        workers: DataLoader worker processes (they produce the hints).
        device: ``"auto"`` (CUDA if available), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.
        amp: mixed precision; None = on CUDA only.
        checkpoint_every: steps between checkpoints (one is always written at the end).
        log_every: steps between rows of ``metrics.csv``.
        seed: seed of model initialisation and data order.
        out: output folder (``last.pt``, ``metrics.csv``, ``config.yaml``).
        tensorboard: also log to TensorBoard (needs the ``tensorboard`` package).
        freeze: names of submodules whose weights stay as initialised (e.g. ``["feature",
            "regularizer"]`` to train only an MVSNet ``hint_branch`` on top of a ``--init``
            network); their normalisation layers also keep their running statistics.
    """

    iters: int = 1000
    lr: float = 1e-3
    weight_decay: float = 0.0
    batch_size: int = 1
    workers: int = 0
    device: str = "auto"
    amp: bool | None = None
    checkpoint_every: int = 100
    log_every: int = 10
    seed: int = 0
    out: str = "runs/train"
    tensorboard: bool = False
    freeze: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if any(not isinstance(name, str) or not name for name in self.freeze):
            raise ValueError(f"freeze: expected submodule names, got {list(self.freeze)!r}")
        for name in ("iters", "batch_size", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.workers < 0:
            raise ValueError(f"workers: expected >= 0, got {self.workers}")
        if not (self.lr > 0):
            raise ValueError(f"lr: expected > 0, got {self.lr}")
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay: expected >= 0, got {self.weight_decay}")
        if not (self.device in ("auto", "cpu", "cuda") or self.device.startswith("cuda:")):
            raise ValueError(f"device: expected 'auto', 'cpu', 'cuda' or 'cuda:N', got {self.device!r}")


@dataclass(frozen=True)
class ExperimentConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


_SECTIONS: dict[str, type] = {"model": ModelConfig, "data": DataConfig, "train": TrainConfig}


def _coerce(value: Any, annotation: Any, name: str) -> Any:
    """Check ``value`` against a field annotation, converting YAML/flag values where lossless."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(annotation)
        if value is None:
            if type(None) in args:
                return None
            raise ValueError(f"{name}: expected a value, got null")
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, name)
            except (TypeError, ValueError) as exc:
                errors.append(str(exc))
        raise ValueError(errors[0] if len(errors) == 1 else f"{name}: {value!r} does not match {annotation}")
    if annotation is Any:
        return value
    if annotation is bool:
        if isinstance(value, bool):
            return value
        raise ValueError(f"{name}: expected true or false, got {value!r}")
    if annotation is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ValueError(f"{name}: expected an integer, got {value!r}")
    if annotation is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ValueError(f"{name}: expected a number, got {value!r}")
    if annotation is str:
        if isinstance(value, str):
            return value
        if isinstance(value, Path):
            return str(value)
        raise ValueError(f"{name}: expected a string, got {value!r}")
    if origin is tuple:
        if isinstance(value, str):  # stages: "1,3" / "all"
            return value
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{name}: expected a list, got {value!r}")
        (item_type, _ellipsis) = typing.get_args(annotation)
        return tuple(_coerce(v, item_type, name) for v in value)
    if origin is Mapping or annotation is Mapping:
        if not isinstance(value, Mapping):
            raise ValueError(f"{name}: expected a mapping, got {value!r}")
        return dict(value)
    raise TypeError(f"{name}: unsupported config annotation {annotation!r}")  # pragma: no cover


def _section_from_dict(cls: type, data: Mapping[str, Any], section: str) -> Any:
    if not isinstance(data, Mapping):
        raise ValueError(f"{section}: expected a mapping of settings, got {data!r}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"{section}: unknown settings {sorted(unknown)}; expected a subset of {sorted(known)}")
    kwargs = {key: _coerce(value, hints[key], f"{section}.{key}") for key, value in data.items()}
    return cls(**kwargs)


def from_dict(data: Mapping[str, Any]) -> ExperimentConfig:
    """Build an :class:`ExperimentConfig` from ``{"model": {...}, "data": {...}, "train": {...}}``."""
    if not isinstance(data, Mapping):
        raise ValueError(f"config: expected a mapping with sections {sorted(_SECTIONS)}, got {type(data).__name__}")
    unknown = set(data) - set(_SECTIONS)
    if unknown:
        raise ValueError(f"config: unknown sections {sorted(unknown)}; expected a subset of {sorted(_SECTIONS)}")
    sections = {name: _section_from_dict(cls, data.get(name) or {}, name) for name, cls in _SECTIONS.items()}
    return ExperimentConfig(**sections)


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def to_dict(config: ExperimentConfig) -> dict[str, Any]:
    """Plain nested dict (lists, not tuples) suitable for YAML, JSON and checkpoints."""
    return {
        name: {f.name: _plain(getattr(getattr(config, name), f.name)) for f in dataclasses.fields(cls)}
        for name, cls in _SECTIONS.items()
    }


def load_config(path: str | Path) -> ExperimentConfig:
    """Read a YAML config file (sections ``model``, ``data``, ``train``; all optional)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "config file not found")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise DataError(path, f"not valid YAML: {exc}") from None
    try:
        return from_dict(data or {})
    except ValueError as exc:
        raise DataError(path, str(exc)) from None


def dump_config(config: ExperimentConfig) -> str:
    """The YAML text of ``config`` (round-trips through :func:`load_config`)."""
    return yaml.safe_dump(to_dict(config), sort_keys=False)


def apply_overrides(config: ExperimentConfig, overrides: Mapping[str, Any]) -> ExperimentConfig:
    """A copy with dotted-key overrides applied, e.g. ``{"train.lr": 1e-4, "data.guidance": "fmvg"}``.

    ``model.options.<key>`` / ``data.options.<key>`` set one entry of an options mapping.
    Values are checked against the field types (ints are accepted for floats).
    """
    data = to_dict(config)
    for key, value in overrides.items():
        parts = key.split(".")
        if len(parts) < 2 or parts[0] not in data:
            raise ValueError(f"override {key!r}: expected 'section.setting' with a section of {sorted(_SECTIONS)}")
        section = data[parts[0]]
        if parts[1] not in section:
            raise ValueError(f"override {key!r}: unknown setting {parts[1]!r}; expected one of {sorted(section)}")
        if len(parts) == 2:
            section[parts[1]] = _plain(value)
        elif len(parts) == 3 and parts[1] == "options":
            section["options"] = {**section["options"], parts[2]: _plain(value)}
        else:
            raise ValueError(f"override {key!r}: only '<section>.options.<key>' may have three parts")
    return from_dict(data)


def parse_assignment(text: str) -> tuple[str, Any]:
    """``"train.lr=1e-4"`` -> ``("train.lr", 0.0001)``; the value is parsed as YAML."""
    if "=" not in text:
        raise ValueError(f"--set: expected KEY=VALUE (e.g. train.lr=1e-4), got {text!r}")
    key, raw = text.split("=", 1)
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        value = raw
    if isinstance(value, str):  # YAML reads "1e-4" as a string; accept it as a number
        try:
            value = float(value) if any(c in value for c in ".eE") else int(value)
        except ValueError:
            pass
    return key.strip(), value


__all__ = [
    "GUIDANCE_MODES",
    "HINT_SOURCES",
    "LAYOUTS",
    "POSE_CONVENTIONS",
    "DataConfig",
    "ExperimentConfig",
    "ModelConfig",
    "TrainConfig",
    "apply_overrides",
    "dump_config",
    "from_dict",
    "load_config",
    "parse_assignment",
    "parse_stages",
]
