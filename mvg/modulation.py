"""Gaussian modulation of plane-sweep volumes at hint pixels (paper Eq. 4 and 6).

One implementation for every network. With ``v`` the hint validity, ``z*`` the hint depth, ``z``
a hypothesis and ``g = exp(-(z - z*)^2 / (2 c^2))``:

- variance volumes (low = good match; MVSNet, CAS-MVSNet, UCSNet, D2HC-RMVSNet):
  ``V'(z) = [1 - v + v k (1 - g)] V(z)``;
- similarity volumes (high = good match; PatchmatchNet): ``S'(z) = [1 - v + v k g] S(z)``.

Without hints the factor is exactly 1, so a guided network equals its unguided self.

**The width c.** The paper states ``c = 0.01``; the authors' code uses ``c = 1`` in raw depth
units (mm on DTU, arbitrary units on BlendedMVS) with no normalisation. :class:`GuidanceConfig`
makes the unit explicit: ``c_units="depth"`` (raw units, the authors' code), ``"interval"``
(multiples of the stage's hypothesis spacing; the default, and what mvg's own checkpoints use:
``c = 1`` interval), or ``"range"`` (a fraction of the depth range, e.g. the paper's 0.01).

**Hints at a stage's resolution.** ``downsample="nearest"`` keeps only the ``(s i, s j)`` lattice,
as in the paper and the authors' code (15/16 of the hints are discarded at 1/4 resolution);
``"sparse"`` (default) keeps, from every ``s x s`` block, its nearest valid hint.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F

Form = Literal["variance", "similarity"]
WidthUnits = Literal["depth", "interval", "range"]
DownsampleMode = Literal["nearest", "sparse"]

_FORMS = ("variance", "similarity")
_UNITS = ("depth", "interval", "range")
_DOWNSAMPLE = ("nearest", "sparse")


@dataclass(frozen=True)
class GuidanceConfig:
    """How hints modulate a network's cost volumes.

    Attributes:
        k: peak height of the modulation (paper: 10).
        c: Gaussian width, in ``c_units``.
        c_units: ``"depth"`` (raw depth units), ``"interval"`` (the stage's hypothesis spacing)
            or ``"range"`` (fraction of ``depth_max - depth_min``).
        downsample: ``"nearest"`` (paper) or ``"sparse"`` (nearest valid hint of each block).
        stages: 1-based stage indices to guide, coarse to fine (paper Table 3); None = all.
    """

    k: float = 10.0
    c: float = 1.0
    c_units: WidthUnits = "interval"
    downsample: DownsampleMode = "sparse"
    stages: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if not (self.k > 0):
            raise ValueError(f"k: expected a positive peak height, got {self.k}")
        if not (self.c > 0):
            raise ValueError(f"c: expected a positive Gaussian width, got {self.c}")
        if self.c_units not in _UNITS:
            raise ValueError(f"c_units: expected one of {_UNITS}, got {self.c_units!r}")
        if self.downsample not in _DOWNSAMPLE:
            raise ValueError(f"downsample: expected one of {_DOWNSAMPLE}, got {self.downsample!r}")
        if self.stages is not None:
            stages = tuple(int(s) for s in self.stages)
            if not stages or any(s < 1 for s in stages):
                raise ValueError(f"stages: expected 1-based stage indices or None (all), got {self.stages!r}")
            object.__setattr__(self, "stages", tuple(sorted(set(stages))))

    @classmethod
    def reference(cls) -> GuidanceConfig:
        """The authors' public code: k = 10, c = 1 raw depth unit, nearest lattice downsampling."""
        return cls(k=10.0, c=1.0, c_units="depth", downsample="nearest")

    def guides(self, stage: int) -> bool:
        """Whether 1-based ``stage`` is modulated."""
        return self.stages is None or stage in self.stages

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["stages"] = None if self.stages is None else list(self.stages)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> GuidanceConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"guidance: unknown keys {sorted(unknown)}; expected a subset of {sorted(known)}")
        kwargs = dict(data)
        if kwargs.get("stages") is not None:
            kwargs["stages"] = tuple(kwargs["stages"])
        return cls(**kwargs)


def downsample_hints(hints: torch.Tensor, size: tuple[int, int], mode: DownsampleMode = "sparse") -> torch.Tensor:
    """Bring a hint map to a stage's resolution.

    Args:
        hints: ``[B, 1, H, W]``, 0 = no hint.
        size: ``(h, w)`` with ``H = s h`` and ``W = s w`` for an integer factor ``s``.
        mode: ``"nearest"`` keeps pixel ``(s i, s j)`` (what ``F.interpolate(mode="nearest")`` does);
            ``"sparse"`` keeps the nearest valid hint of each ``s x s`` block.

    Returns:
        ``[B, 1, h, w]``.
    """
    if hints.dim() != 4 or hints.shape[1] != 1:
        raise ValueError(f"hints: expected [B, 1, H, W], got {list(hints.shape)}")
    height, width = hints.shape[-2:]
    h, w = size
    if h <= 0 or w <= 0 or height % h or width % w or height // h != width // w:
        raise ValueError(f"size: expected {tuple(hints.shape[-2:])} divided by one integer factor, got {size}")
    factor = height // h
    if factor == 1:
        return hints
    if mode == "nearest":
        return hints[..., ::factor, ::factor]
    if mode != "sparse":
        raise ValueError(f"mode: expected one of {_DOWNSAMPLE}, got {mode!r}")
    valid = hints > 0
    far = torch.where(valid, hints, torch.full_like(hints, float("inf")))
    nearest = -F.max_pool2d(-far, kernel_size=factor, stride=factor)
    return torch.where(torch.isfinite(nearest), nearest, torch.zeros_like(nearest))


def _gaussian(hypotheses: torch.Tensor, hints: torch.Tensor, width: float | torch.Tensor) -> torch.Tensor:
    """``g = exp(-(z - z*)^2 / (2 c^2))``, ``[B, D, h, w]`` (detached), computed in one full-size
    buffer updated in place (each temporary of that size costs as much as the math)."""
    hypotheses = hypotheses.detach()
    hints = hints.detach().to(hypotheses.dtype)
    scale: torch.Tensor | float
    if isinstance(width, torch.Tensor):
        scale = -0.5 / width.detach().to(hypotheses.dtype).square()
    else:
        scale = -0.5 / float(width) ** 2
    return (hypotheses - hints).square_().mul_(scale).exp_()


def hint_volume(hypotheses: torch.Tensor, hints: torch.Tensor, *, width: float | torch.Tensor) -> torch.Tensor:
    """The hints as a volume: ``v g`` (the Gaussian of Eq. 4 at hint pixels, exactly 0 elsewhere).

    Args:
        hypotheses: ``[B, D, h, w]`` hypothesis depths (or broadcastable, e.g. ``[B, D, 1, 1]``).
        hints: ``[B, 1, h, w]`` hint depths, 0 = no hint.
        width: Gaussian width ``c`` in depth units (see :func:`modulation_factor`).

    Returns:
        ``[B, D, h, w]``, detached; all zeros when there are no hints.
    """
    if hints.dim() != 4 or hints.shape[1] != 1:
        raise ValueError(f"hints: expected [B, 1, h, w], got {list(hints.shape)}")
    valid = (hints.detach().to(hypotheses.dtype) > 0).to(hypotheses.dtype)
    return _gaussian(hypotheses, hints, width).mul_(valid)


def modulation_factor(
    hypotheses: torch.Tensor,
    hints: torch.Tensor,
    *,
    k: float,
    width: float | torch.Tensor,
    form: Form,
) -> torch.Tensor:
    """The multiplicative factor of Eq. 4 (``form="variance"``) or Eq. 6 (``"similarity"``).

    Args:
        hypotheses: ``[B, D, h, w]`` hypothesis depths (or broadcastable, e.g. ``[B, D, 1, 1]``).
        hints: ``[B, 1, h, w]`` hint depths, 0 = no hint.
        k: peak height.
        width: Gaussian width ``c`` in depth units, a float or a tensor broadcastable to
            ``[B, 1, h, w]``.
        form: ``"variance"`` or ``"similarity"``.

    Returns:
        ``[B, D, h, w]`` factor; exactly 1 where there is no hint. Not differentiable in the
        hypotheses or hints (they are detached).
    """
    if form not in _FORMS:
        raise ValueError(f"form: expected one of {_FORMS}, got {form!r}")
    hypotheses = hypotheses.detach()
    valid = (hints.detach().to(hypotheses.dtype) > 0).to(hypotheses.dtype)  # [B, 1, h, w]: small
    gauss = _gaussian(hypotheses, hints, width)
    if form == "variance":  # 1 - v + v k (1 - g) = (1 - v + v k) - (v k) g
        return gauss.mul_(-k * valid).add_(1.0 - valid + k * valid)
    return gauss.mul_(k * valid).add_(1.0 - valid)  # 1 - v + v k g


def modulate_volume(
    volume: torch.Tensor,
    hypotheses: torch.Tensor,
    hints: torch.Tensor,
    *,
    k: float,
    width: float | torch.Tensor,
    form: Form,
    inplace: bool = False,
) -> torch.Tensor:
    """Multiply a cost volume by :func:`modulation_factor`.

    Args:
        volume: ``[B, C, D, h, w]`` (feature/group channels) or ``[B, D, h, w]``.
        hypotheses: ``[B, D, h, w]`` or broadcastable.
        hints: ``[B, 1, h, w]`` at the volume's resolution.
        inplace: multiply ``volume`` itself (for a caller that owns it; saves allocating a second
            volume, which dominates the cost at full size). Autograd still works, and raises if
            ``volume`` was saved for backward by an earlier operation.

    Returns:
        The modulated volume, same shape and dtype as ``volume``.
    """
    if volume.dim() not in (4, 5):
        raise ValueError(f"volume: expected [B, C, D, h, w] or [B, D, h, w], got {list(volume.shape)}")
    if hints.dim() != 4 or hints.shape[1] != 1 or hints.shape[-2:] != volume.shape[-2:]:
        raise ValueError(f"hints: expected [B, 1, {volume.shape[-2]}, {volume.shape[-1]}], got {list(hints.shape)}")
    compute_dtype = torch.promote_types(volume.dtype, torch.float32)
    factor = modulation_factor(hypotheses.to(compute_dtype), hints, k=k, width=width, form=form)
    if volume.dim() == 5:
        factor = factor.unsqueeze(1)
    if inplace:
        return volume.mul_(factor)
    return (volume * factor).to(volume.dtype)


def gaussian_width(
    config: GuidanceConfig,
    *,
    interval: float | torch.Tensor | None = None,
    depth_range: float | torch.Tensor | None = None,
) -> float | torch.Tensor:
    """The width ``c`` in depth units for a stage.

    Args:
        config: the guidance configuration.
        interval: the stage's hypothesis spacing, a float or ``[B]`` / ``[B, 1, h, w]`` tensor
            (needed for ``c_units="interval"``).
        depth_range: ``depth_max - depth_min``, a float or ``[B]`` tensor (for ``"range"``).

    Returns:
        A float or a tensor broadcastable to ``[B, 1, h, w]``.
    """
    if config.c_units == "depth":
        return config.c
    scale = interval if config.c_units == "interval" else depth_range
    if scale is None:
        raise ValueError(f"c_units={config.c_units!r} needs {'interval' if config.c_units == 'interval' else 'depth_range'}")
    if isinstance(scale, torch.Tensor) and scale.dim() == 1:
        scale = scale[:, None, None, None]
    return config.c * scale


def _stage_hints(
    hints: torch.Tensor | None,
    size: tuple[int, int],
    config: GuidanceConfig | None,
    stage: int,
    interval: float | torch.Tensor | None,
    depth_range: float | torch.Tensor | None,
) -> tuple[torch.Tensor, float | torch.Tensor] | None:
    """The hints at a stage of ``size`` ``(h, w)`` and the stage's Gaussian width, or None when
    the stage is not guided."""
    if hints is None or config is None or not config.guides(stage):
        return None
    width = gaussian_width(config, interval=interval, depth_range=depth_range)
    return downsample_hints(hints, size, config.downsample), width


def stage_hint_volume(
    hypotheses: torch.Tensor,
    hints: torch.Tensor | None,
    size: tuple[int, int],
    *,
    config: GuidanceConfig | None,
    stage: int,
    interval: float | torch.Tensor | None = None,
    depth_range: float | torch.Tensor | None = None,
) -> torch.Tensor | None:
    """:func:`hint_volume` at a stage of ``size`` ``(h, w)``, with the hints and width that
    :func:`guide_volume` uses there; None when the stage is not guided."""
    found = _stage_hints(hints, size, config, stage, interval, depth_range)
    if found is None:
        return None
    stage_hints, width = found
    return hint_volume(hypotheses, stage_hints, width=width)


def guide_volume(
    volume: torch.Tensor,
    hypotheses: torch.Tensor,
    hints: torch.Tensor | None,
    *,
    config: GuidanceConfig | None,
    stage: int,
    form: Form,
    interval: float | torch.Tensor | None = None,
    depth_range: float | torch.Tensor | None = None,
    inplace: bool = False,
) -> torch.Tensor:
    """What a network calls at a stage: modulate ``volume`` if the stage is guided.

    Args:
        volume: ``[B, C, D, h, w]`` or ``[B, D, h, w]``.
        hypotheses: ``[B, D, h, w]`` or broadcastable.
        hints: ``[B, 1, H, W]`` full-resolution hints (0 = none), or None (unguided).
        config: the guidance configuration, or None (unguided).
        stage: 1-based stage index, coarse to fine.
        form: ``"variance"`` or ``"similarity"``.
        interval, depth_range: see :func:`gaussian_width`.
        inplace: see :func:`modulate_volume`.

    Returns:
        The (possibly) modulated volume.
    """
    found = _stage_hints(hints, (volume.shape[-2], volume.shape[-1]), config, stage, interval, depth_range)
    if found is None or config is None:  # config is set whenever hints were found
        return volume
    stage_hints, width = found
    return modulate_volume(volume, hypotheses, stage_hints, k=config.k, width=width, form=form, inplace=inplace)


__all__ = [
    "GuidanceConfig",
    "downsample_hints",
    "gaussian_width",
    "guide_volume",
    "hint_volume",
    "modulate_volume",
    "modulation_factor",
    "stage_hint_volume",
]
