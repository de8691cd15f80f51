"""A guided network that falls back to an unguided one for the samples without hints.

A guided network trained at a fixed hint density collapses when the hints are missing (the paper's
stated limitation: its cost volume is never seen unmodulated in training). :class:`HintFallback`
holds two trained networks of the same architecture, a guided one and an unguided one, and sends
each sample of a batch to the guided network when it has at least one hint and to the unguided
network otherwise. So without hints it *is* the unguided network and with hints it *is* the guided
one, to the bit, whatever the rest of the batch holds (each network sees only its own samples).

Build one from two checkpoints with :func:`mvg.compose.fallback_from_checkpoints` (``mvg fallback``
on the command line); it saves, loads and evaluates like any network (``mvg eval --ckpt``). Training
it trains the guided network on the samples with hints; freeze the unguided one
(``train.freeze=[unguided_net]``, as :func:`mvg.compose.fallback_run_config` sets), whose samples
then carry no gradient: ``mvg.train.train(from_dict(ckpt["config"]), init=path)`` fine-tunes the
guided half of a saved fallback. On the command line, fine-tune the guided checkpoint and combine
again.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

import torch

from mvg.models.base import MVSModel, check_batch
from mvg.models.networks import NETWORKS, build_from_spec
from mvg.modulation import GuidanceConfig


def _spec(value: Any, arg: str) -> dict[str, Any]:
    """``value`` as a model spec (:meth:`MVSModel.config_dict`), checked for the keys it needs."""
    if not isinstance(value, Mapping) or not isinstance(value.get("name"), str):
        raise ValueError(
            f"{arg}: expected a model spec (a mapping with 'name', 'guided', 'guidance', 'config'; "
            f"`mvg fallback` builds one from two checkpoints), got {value!r}"
        )
    return dict(value)


def select_samples(batch: Any, index: torch.Tensor, batch_size: int) -> Any:
    """The samples ``index`` (``[k]`` long) of a collated ``batch`` of ``batch_size`` samples: every
    tensor, list or tuple whose first dimension is the batch (in nested mappings too) is indexed,
    anything else is kept as is."""
    if isinstance(batch, torch.Tensor):
        return batch.index_select(0, index.to(batch.device)) if batch.dim() and batch.shape[0] == batch_size else batch
    if isinstance(batch, Mapping):
        return {k: select_samples(v, index, batch_size) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)) and len(batch) == batch_size:
        return type(batch)(batch[i] for i in index.tolist())
    return batch


def merge_samples(parts: list[tuple[torch.Tensor, Any]], batch_size: int) -> Any:
    """The outputs of a batch of ``batch_size`` samples from ``(index, outputs)`` parts computed on
    its sample subsets (``index`` ``[k]`` long, the subsets a partition): tensors are scattered back
    in sample order, mappings merged key by key (keys every part has); the inverse of
    :func:`select_samples` on network outputs."""
    first = parts[0][1]
    if isinstance(first, Mapping):
        keys = [k for k in first if all(k in out for _, out in parts)]
        return {k: merge_samples([(i, out[k]) for i, out in parts], batch_size) for k in keys}
    if not isinstance(first, torch.Tensor):
        raise TypeError(f"outputs: expected tensors or mappings of tensors, got {type(first).__name__}")
    merged = first.new_empty((batch_size, *first.shape[1:]))
    for index, value in parts:
        if value.shape[1:] != first.shape[1:]:
            raise ValueError(f"outputs: parts of shapes {tuple(first.shape)} and {tuple(value.shape)} do not merge")
        merged = merged.index_copy(0, index.to(merged.device), value.to(merged.dtype))
    return merged


class HintFallback(MVSModel):
    """``guided`` for the samples with hints, ``unguided`` for the others (see the module docs)."""

    name: ClassVar[str] = "fallback"
    num_stages: ClassVar[int] = 1

    @dataclasses.dataclass(frozen=True)
    class Config:
        """The two networks, as :meth:`MVSModel.config_dict` specs (same ``name``).

        Attributes:
            guided_model: the network for samples with hints (``guided`` true).
            unguided_model: the network for samples without (``guided`` false).
        """

        guided_model: Mapping[str, Any] | None = None
        unguided_model: Mapping[str, Any] | None = None

        def __post_init__(self) -> None:
            guided, unguided = _spec(self.guided_model, "guided_model"), _spec(self.unguided_model, "unguided_model")
            if not guided.get("guided"):
                raise ValueError("guided_model: expected a guided network (its spec has guided: false)")
            if unguided.get("guided"):
                raise ValueError("unguided_model: expected an unguided network (its spec has guided: true)")
            if guided["name"] != unguided["name"]:
                raise ValueError(
                    f"guided_model, unguided_model: expected the same network (their outputs merge), "
                    f"got {guided['name']!r} and {unguided['name']!r}"
                )
            if guided["name"] == HintFallback.name:
                raise ValueError("guided_model: a fallback cannot hold another fallback")
            object.__setattr__(self, "guided_model", guided)
            object.__setattr__(self, "unguided_model", unguided)

    def __init__(self, config: Config, *, guided: bool = True, guidance: GuidanceConfig | None = None) -> None:
        if not guided:
            raise ValueError("fallback: is a guided model (build it with guided=True)")
        super().__init__(config, guided=True)
        assert config.guided_model is not None and config.unguided_model is not None  # Config checks both
        self.guided_net = build_from_spec(NETWORKS, config.guided_model)
        self.unguided_net = build_from_spec(NETWORKS, config.unguided_model)
        # Specs with every field (an older checkpoint's spec may lack newer defaulted ones).
        self.config = dataclasses.replace(
            config, guided_model=self.guided_net.config_dict(), unguided_model=self.unguided_net.config_dict()
        )
        # The hints' modulation is the guided network's own (its spec, checked against its own
        # stages), not an argument.
        self.guidance = self.guided_net.guidance

    def has_hints(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """``[B]`` bool: whether each sample holds at least one hint (a finite depth > 0)."""
        b = check_batch(batch)[0]
        hints = self.hints(batch)
        if hints is None:
            return torch.zeros(b, dtype=torch.bool, device=batch["images"].device)
        return (hints > 0).flatten(1).any(1)

    def forward(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """See :class:`mvg.models.base.MVSModel`: the guided network's outputs for the samples with
        hints, the unguided network's for the others."""
        with_hints = self.has_hints(batch)
        b = with_hints.shape[0]
        if bool(with_hints.all()):
            return self.guided_net(batch)
        if not bool(with_hints.any()):
            return self.unguided_net(batch)
        parts = []
        for net, chosen in ((self.guided_net, with_hints), (self.unguided_net, ~with_hints)):
            index = chosen.nonzero().flatten()
            parts.append((index, net(select_samples(batch, index, b))))
        return merge_samples(parts, b)

    def loss(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """The guided network's loss on the merged outputs (the unguided samples' terms carry no
        gradient when the unguided network is frozen)."""
        return self.guided_net.loss(outputs, batch)


__all__ = ["HintFallback", "merge_samples", "select_samples"]
