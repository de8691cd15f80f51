"""D2HC-RMVSNet (Yan et al., ECCV 2020): dense-reception features, gated cost aggregation and a
hybrid U-Net of convolutional LSTM cells that regularises the cost volume one depth slice at a time.

Pipeline:

1. The images are downsampled by 4 (a box filter centred on pixel ``4 i``, the lattice that
   ``scale_intrinsics(K, 1/4)`` assumes) and a stride-1 feature network with dilated branches
   (DRENet, group norm) gives 32-channel features at 1/4 resolution.
2. For each depth hypothesis ``z_d`` (fronto-parallel plane) in turn: every source view is warped
   to the reference, its squared difference to the reference features is re-weighted by a
   learned gate, ``(1 + gate) * (f_src - f_ref)^2``, and averaged over the source views. A guided
   model modulates that slice with the variance form of the paper's Eq. 4 before it enters the
   recurrent unit. The recurrent U-Net (5 ConvLSTM cells at 1, 1/2, 1/4, 1/2 and 1 of the feature
   resolution) turns the negated slice into one cost map, carrying its hidden states to the next
   slice.
3. A softmax over the ``D`` cost maps gives the probability volume (one channel), soft-argmin the
   depth, upsampled to the input resolution; the photometric confidence is MVSNet's.

**The authors' model** (``mvg import-weights --format d2hc_rmvsnet``, yhw-yhw/D2HC-RMVSNet) differs
in two places, each a ``Config`` option: its data loader standardises every image per channel
(``image_normalization="per_image"``, here applied to the downsampled image the feature network
sees, as upstream's training loader does), and its test-time network keeps the most probable
hypothesis instead of the expected one, with that hypothesis' probability as the confidence
(``depth_head="winner_take_all"``; in training mode the depth stays the differentiable
soft-argmin, as upstream trains on the probability volume). Upstream's network runs at the
resolution it is fed (its loader resizes the images); mvg's downsamples by 4 itself, so the
authors' network on the downsampled image, with cameras at 1/4, is mvg's stage ``"4"``.

**Memory.** Only one slice ``[B, 32, h, w]`` of the feature volume exists at a time; what
grows with ``D`` is the single-channel cost ``[B, D, h, w]`` and, when training, what autograd
keeps. With ``checkpoint_slices`` (default) each slice step is recomputed in the backward pass, so a
training step stores only the recurrent states between slices (``~5 MB`` per slice at 512x640)
instead of every slice's activations.

Dynamic consistency checking (the paper's fusion step) lives in fusion, not here.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from mvg.geometry import scale_intrinsics, warp_to_reference
from mvg.models.base import MVSModel, check_batch
from mvg.models.common import masked_smooth_l1, photometric_confidence, soft_argmin, uniform_hypotheses, upsample_map
from mvg.models.layers import ConvBnReLU
from mvg.modulation import GuidanceConfig, downsample_hints, guide_volume

#: Feature resolution relative to the input.
FEATURE_FACTOR = 4
FEATURE_CHANNELS = 32
#: ``Config.image_normalization`` values.
IMAGE_NORMALIZATIONS = ("none", "per_image")
#: ``Config.depth_head`` values.
DEPTH_HEADS = ("soft_argmin", "winner_take_all")
#: ``Config.image_downsample`` values: mvg's decimation, or the guided-MVS authors' ``cv2.resize``.
IMAGE_DOWNSAMPLES = ("box", "bilinear")
#: Added to the standard deviation by ``standardize_images`` (the authors' loader's constant).
STD_EPS = 1e-8
#: The recurrent U-Net's cells: input channels, hidden channels, scale relative to the features.
LSTM_INPUT = (32, 16, 16, 32, 32)
LSTM_HIDDEN = (16, 16, 16, 16, 8)
LSTM_SCALE = (1, 2, 4, 2, 1)

State = list[tuple[torch.Tensor, torch.Tensor]]


def _gn(in_channels: int, out_channels: int, kernel_size: int = 3, *, dilation: int = 1, relu: bool = True) -> ConvBnReLU:
    """Conv + group norm (8 channels per group) + ReLU, with a conv bias as in the authors' nets."""
    return ConvBnReLU(
        in_channels,
        out_channels,
        kernel_size,
        dilation=dilation,
        norm="group",
        groups=max(1, out_channels // 8),
        relu=relu,
        bias=True,
    )


def downsample_images(images: torch.Tensor, factor: int) -> torch.Tensor:
    """Anti-aliased decimation keeping the lattice of ``scale_intrinsics(K, 1/factor)``.

    Output pixel ``i`` is the mean of the ``(2 (factor // 2) + 1)``-wide window centred on input
    pixel ``factor * i`` (windows are cut at the border).

    Args:
        images: ``[N, C, H, W]`` with ``H`` and ``W`` divisible by ``factor``.

    Returns:
        ``[N, C, H / factor, W / factor]``.
    """
    if factor == 1:
        return images
    half = factor // 2
    out = F.avg_pool2d(images, 2 * half + 1, stride=factor, padding=half, count_include_pad=False)
    return out[..., : images.shape[-2] // factor, : images.shape[-1] // factor]


def standardize_images(images: torch.Tensor) -> torch.Tensor:
    """Each image and channel to zero mean and unit (population) variance.

    ``(x - mean) / (std + STD_EPS)`` over the pixels of each image and channel, as the D2HC-RMVSNet
    authors' data loaders prepare the network's input.

    Args:
        images: ``[N, C, H, W]``.

    Returns:
        ``[N, C, H, W]``.
    """
    mean = images.mean(dim=(-2, -1), keepdim=True)
    std = images.var(dim=(-2, -1), unbiased=False, keepdim=True).sqrt()
    return (images - mean) / (std + STD_EPS)


def winner_take_all(cost: torch.Tensor, hypotheses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The most probable hypothesis per pixel and its probability.

    Args:
        cost: ``[B, D, h, w]`` regularised cost (logits of the probability volume).
        hypotheses: ``[B, D]`` plane depths.

    Returns:
        ``(depth [B, h, w], confidence [B, h, w])``: the depth of the first hypothesis with the
        highest cost, and its softmax probability.
    """
    index = cost.argmax(dim=1, keepdim=True)  # [B, 1, h, w], the first maximum
    planes = hypotheses.to(cost.dtype)[:, :, None, None].expand_as(cost)
    depth = torch.gather(planes, 1, index).squeeze(1)
    confidence = torch.gather(torch.softmax(cost, dim=1), 1, index).squeeze(1)
    return depth, confidence


class DRENet(nn.Module):
    """Stride-1 features with dilated branches: ``[N, 3, h, w] -> [N, 32, h, w]``."""

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(_gn(3, 16), _gn(16, 32), _gn(32, 32, dilation=2))
        self.branch1 = _gn(32, 32)
        self.branch3 = nn.Sequential(_gn(32, 32, dilation=3), _gn(32, 32))
        self.branch4 = nn.Sequential(_gn(32, 32, dilation=4), _gn(32, 32))
        self.out = nn.Conv2d(3 * 32, FEATURE_CHANNELS, 3, padding=1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        stem = self.stem(images)
        return self.out(torch.cat([self.branch1(stem), self.branch3(stem), self.branch4(stem)], dim=1))


class GateNet(nn.Module):
    """Per-pixel weight in ``(0, 1)`` of a source view's squared difference: ``[N, 32, h, w] -> [N, 1, h, w]``."""

    def __init__(self, channels: int = FEATURE_CHANNELS, hidden: int = 4) -> None:
        super().__init__()
        self.inner = _gn(channels, hidden)
        self.residual = nn.Sequential(_gn(hidden, hidden, 1), _gn(hidden, hidden, 1, relu=False))
        self.out = nn.Conv2d(hidden, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        inner = self.inner(x)
        return torch.sigmoid(self.out(F.relu(inner + self.residual(inner))))


class ConvLSTMCell(nn.Module):
    """Convolutional LSTM cell: one 3x3 convolution gives the input, forget, output and cell gates.

    ``x [N, C_in, h, w]``, state ``(h, c)`` each ``[N, C_hidden, h, w]`` -> new ``(h, c)``.
    """

    def __init__(self, input_dim: int, hidden_dim: int, kernel_size: int = 3) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.conv = nn.Conv2d(input_dim + hidden_dim, 4 * hidden_dim, kernel_size, padding=kernel_size // 2)

    def forward(self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        hidden, cell = state
        gates = self.conv(torch.cat([x, hidden], dim=1))
        in_gate, forget_gate, out_gate, candidate = gates.split(self.hidden_dim, dim=1)
        cell = torch.sigmoid(forget_gate) * cell + torch.sigmoid(in_gate) * torch.tanh(candidate)
        return torch.sigmoid(out_gate) * torch.tanh(cell), cell


class RecurrentUNet(nn.Module):
    """The hybrid recurrent regulariser: 5 ConvLSTM cells in a U-Net, one depth slice per call.

    ``slice [N, 32, h, w]`` (``h``, ``w`` divisible by 4) and the state of the previous slice ->
    ``(cost [N, 1, h, w], new state)``.
    """

    def __init__(self) -> None:
        super().__init__()
        self.cells = nn.ModuleList(ConvLSTMCell(i, h) for i, h in zip(LSTM_INPUT, LSTM_HIDDEN))
        self.up2 = _up(LSTM_HIDDEN[2], 16)
        self.up1 = _up(LSTM_HIDDEN[3], 16)
        self.cost = nn.Conv2d(LSTM_HIDDEN[4], 1, 3, padding=1)

    def initial_state(self, like: torch.Tensor) -> State:
        """Zero states for a slice shaped like ``like [N, C, h, w]``."""
        n, _, h, w = like.shape
        return [
            (like.new_zeros(n, c, h // s, w // s), like.new_zeros(n, c, h // s, w // s))
            for c, s in zip(LSTM_HIDDEN, LSTM_SCALE)
        ]

    def forward(self, x: torch.Tensor, state: State) -> tuple[torch.Tensor, State]:
        h0, c0 = self.cells[0](x, state[0])
        h1, c1 = self.cells[1](F.max_pool2d(h0, 2), state[1])
        h2, c2 = self.cells[2](F.max_pool2d(h1, 2), state[2])
        h3, c3 = self.cells[3](torch.cat([self.up2(h2), h1], dim=1), state[3])
        h4, c4 = self.cells[4](torch.cat([self.up1(h3), h0], dim=1), state[4])
        return self.cost(h4), [(h0, c0), (h1, c1), (h2, c2), (h3, c3), (h4, c4)]


def _up(in_channels: int, out_channels: int) -> ConvBnReLU:
    """Transposed conv x2 + group norm + ReLU."""
    return ConvBnReLU(
        in_channels, out_channels, 3, 2, norm="group", groups=max(1, out_channels // 8), transpose=True, bias=True
    )


class D2HCRMVSNet(MVSModel):
    """D2HC-RMVSNet; see the module docstring. One guidable stage (the 1/4-resolution volume)."""

    name: ClassVar[str] = "d2hc_rmvsnet"
    num_stages: ClassVar[int] = 1

    @dataclass(frozen=True)
    class Config:
        """Attributes:
        num_depths: hypotheses; None = the batch's ``depth_values``, otherwise that many planes
            spread uniformly over ``[depth_min, depth_max)``.
        checkpoint_slices: when training, recompute each slice step in the backward pass instead
            of storing its activations (same gradients, about 1.5x the time of a step, a quarter of
            the memory at 512x640 and 128 planes).
        image_normalization: ``"none"`` feeds the downsampled ``[0, 1]`` images to the feature
            network; ``"per_image"`` first standardises each image per channel
            (:func:`standardize_images`, the authors' input).
        depth_head: ``"soft_argmin"`` (the expected depth and MVSNet's 4-hypothesis confidence) or
            ``"winner_take_all"`` (in eval mode the most probable hypothesis and its probability,
            the authors' test-time output; in training mode the soft-argmin depth).
        image_downsample: ``"box"`` (:func:`downsample_images`, on the lattice of the 1/4
            intrinsics) or ``"bilinear"`` (``F.interpolate(bilinear, align_corners=False)``: the mean
            of pixels ``4i+1``, ``4i+2`` in each direction, what the guided-MVS authors' loaders
            compute with ``cv2.resize(INTER_LINEAR)`` before rounding to 8 bits).
        warp_align_corners: False reproduces a warp normalised for ``grid_sample``'s
            ``align_corners=True`` but run under PyTorch 1.8's ``False`` (the guided-MVS authors'
            checkpoints; :func:`mvg.geometry.warp_to_reference`).
        """

        num_depths: int | None = None
        checkpoint_slices: bool = True
        image_normalization: str = "none"
        depth_head: str = "soft_argmin"
        warp_align_corners: bool = True
        image_downsample: str = "box"

        def __post_init__(self) -> None:
            if self.image_downsample not in IMAGE_DOWNSAMPLES:
                raise ValueError(
                    f"image_downsample: expected one of {list(IMAGE_DOWNSAMPLES)}, got {self.image_downsample!r}"
                )
            if self.image_normalization not in IMAGE_NORMALIZATIONS:
                raise ValueError(
                    f"image_normalization: expected one of {list(IMAGE_NORMALIZATIONS)}, got {self.image_normalization!r}"
                )
            if self.depth_head not in DEPTH_HEADS:
                raise ValueError(f"depth_head: expected one of {list(DEPTH_HEADS)}, got {self.depth_head!r}")
            if self.num_depths is not None and (isinstance(self.num_depths, bool) or int(self.num_depths) < 2):
                raise ValueError(f"num_depths: expected None or an integer >= 2, got {self.num_depths!r}")
            if self.num_depths is not None:
                object.__setattr__(self, "num_depths", int(self.num_depths))

    def __init__(self, config: D2HCRMVSNet.Config | None = None, *, guided: bool = False, guidance: GuidanceConfig | None = None) -> None:
        config = config or D2HCRMVSNet.Config()
        if not isinstance(config, D2HCRMVSNet.Config):
            raise TypeError(f"config: expected D2HCRMVSNet.Config, got {type(config).__name__}")
        super().__init__(config, guided=guided, guidance=guidance)
        self.feature = DRENet()
        self.gate = GateNet()
        self.regularizer = RecurrentUNet()

    def forward(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """``{"depth": [B,H,W], "confidence": [B,H,W], "stage_depths": {"4": [B,H/4,W/4], "1": [B,H,W]}}``."""
        # Features at 1/4, and the recurrent U-Net pools them twice more.
        b, v, height, width = check_batch(batch, multiple_of=4 * FEATURE_FACTOR)
        images = batch["images"]
        dtype, device = images.dtype, images.device
        hypotheses = self._hypotheses(batch, b, dtype, device)  # [B, D]
        intrinsics = scale_intrinsics(batch["intrinsics"].to(device=device, dtype=dtype), 1.0 / FEATURE_FACTOR)
        cam_from_world = batch["cam_from_world"].to(device=device, dtype=dtype)

        flat = images.reshape(b * v, *images.shape[2:])
        if self.config.image_downsample == "bilinear":
            size = (height // FEATURE_FACTOR, width // FEATURE_FACTOR)
            small = F.interpolate(flat, size=size, mode="bilinear", align_corners=False)
        else:
            small = downsample_images(flat, FEATURE_FACTOR)
        if self.config.image_normalization == "per_image":
            small = standardize_images(small)
        features = self.feature(small).reshape(b, v, FEATURE_CHANNELS, *small.shape[-2:])
        size = tuple(features.shape[-2:])
        hints = self.hints(batch)
        if hints is not None and self.guidance is not None:
            hints = downsample_hints(hints, size, self.guidance.downsample)  # once, not per slice
        interval = (hypotheses[:, -1] - hypotheses[:, 0]) / (hypotheses.shape[1] - 1)
        depth_range = batch["depth_max"].to(device=device, dtype=dtype).reshape(b) - batch["depth_min"].to(
            device=device, dtype=dtype
        ).reshape(b)
        slice_args = (features[:, 0], [features[:, i] for i in range(1, v)], intrinsics, cam_from_world)
        guide_args = (hints, interval, depth_range)

        state = self.regularizer.initial_state(features[:, 0])
        use_checkpoint = self.config.checkpoint_slices and self.training and torch.is_grad_enabled()
        costs = []
        for d in range(hypotheses.shape[1]):
            plane = hypotheses[:, d : d + 1]
            if use_checkpoint:
                flat = [t for pair in state for t in pair]
                cost, *flat = checkpoint(
                    self._checkpointed_step, plane, *flat, slice_args=slice_args, guide_args=guide_args, use_reentrant=False
                )
                state = [(flat[2 * i], flat[2 * i + 1]) for i in range(len(LSTM_HIDDEN))]
            else:
                cost, state = self._slice_step(plane, state, slice_args, guide_args)
            costs.append(cost)
        cost = torch.cat(costs, dim=1)  # [B, D, h, w]
        if self.config.depth_head == "winner_take_all" and not self.training:
            depth_small, confidence_small = winner_take_all(cost, hypotheses)
        else:
            probability = torch.softmax(cost, dim=1)
            depth_small = soft_argmin(probability, hypotheses)
            confidence_small = photometric_confidence(probability, 4)
        depth = upsample_map(depth_small, (height, width))
        confidence = upsample_map(confidence_small, (height, width))
        return {
            "depth": depth,
            "confidence": confidence,
            "stage_depths": {str(FEATURE_FACTOR): depth_small, "1": depth},
        }

    def _hypotheses(self, batch: Mapping[str, Any], b: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        if self.config.num_depths is None:
            hypotheses = batch["depth_values"].to(device=device, dtype=dtype)
        else:
            depth_min = batch["depth_min"].to(device=device, dtype=dtype).reshape(b)
            depth_max = batch["depth_max"].to(device=device, dtype=dtype).reshape(b)
            hypotheses = uniform_hypotheses(depth_min, depth_max, self.config.num_depths)
        if hypotheses.shape[1] < 2:
            raise ValueError(f"depth_values: expected at least 2 hypotheses, got {hypotheses.shape[1]}")
        if bool((hypotheses <= 0).any()):
            raise ValueError("depth_values: expected positive depths")
        return hypotheses

    def _slice_step(
        self,
        plane: torch.Tensor,
        state: State,
        slice_args: tuple[torch.Tensor, Sequence[torch.Tensor], torch.Tensor, torch.Tensor],
        guide_args: tuple[torch.Tensor | None, torch.Tensor, torch.Tensor],
    ) -> tuple[torch.Tensor, State]:
        """One hypothesis plane ``[B, 1]``: gated cost slice, guidance, recurrent step -> ``[B, 1, h, w]``."""
        ref, sources, intrinsics, cam_from_world = slice_args
        hints, interval, depth_range = guide_args
        variance = self._gated_variance(plane, ref, sources, intrinsics, cam_from_world)
        variance = guide_volume(
            variance.unsqueeze(2),
            plane.view(-1, 1, 1, 1),
            hints,
            config=self.guidance,
            stage=1,
            form="variance",
            interval=interval,
            depth_range=depth_range,
            inplace=True,  # the slice is a fresh tensor owned here
        ).squeeze(2)
        return self.regularizer(-variance, state)

    def _checkpointed_step(self, plane: torch.Tensor, *flat: torch.Tensor, slice_args: Any, guide_args: Any) -> tuple[torch.Tensor, ...]:
        state = [(flat[2 * i], flat[2 * i + 1]) for i in range(len(LSTM_HIDDEN))]
        cost, state = self._slice_step(plane, state, slice_args, guide_args)
        return (cost, *[t for pair in state for t in pair])

    def _gated_variance(
        self,
        plane: torch.Tensor,
        ref: torch.Tensor,
        sources: Sequence[torch.Tensor],
        intrinsics: torch.Tensor,
        cam_from_world: torch.Tensor,
    ) -> torch.Tensor:
        """``sum_i (1 + gate_i) (f_i - f_0)^2 / (V - 1)`` at one plane: ``[B, 32, h, w]``."""
        total: torch.Tensor | None = None
        for i, src in enumerate(sources, start=1):
            warped = warp_to_reference(
                src, intrinsics[:, i], cam_from_world[:, i], intrinsics[:, 0], cam_from_world[:, 0], plane,
                ref_size=(ref.shape[-2], ref.shape[-1]), align_corners=self.config.warp_align_corners,
            )[:, :, 0]
            squared = (warped - ref) ** 2
            weighted = (1.0 + self.gate(squared)) * squared
            total = weighted if total is None else total + weighted
        assert total is not None
        return total / len(sources)

    def loss(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Smooth L1 of the full-resolution depth on valid ground truth (the authors' loss)."""
        stages = batch.get("stages")
        if stages is None or "1" not in stages:
            raise KeyError("batch: missing key 'stages'/'1' (full-resolution ground truth, see docs/architecture.md)")
        pred = outputs["stage_depths"]["1"]
        target = stages["1"]["depth"].to(device=pred.device, dtype=pred.dtype)
        loss = masked_smooth_l1(pred, target, stages["1"]["mask"].to(pred.device))
        value = float(loss.detach())
        return loss, {"loss_stage1": value, "loss": value}


__all__ = [
    "ConvLSTMCell",
    "D2HCRMVSNet",
    "DRENet",
    "GateNet",
    "RecurrentUNet",
    "downsample_images",
    "standardize_images",
    "winner_take_all",
]
