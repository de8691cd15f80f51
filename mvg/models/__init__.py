"""The networks, each with an optional guided variant, built by name.

>>> from mvg.models import build_model  # doctest: +SKIP
>>> model = build_model("cas_mvsnet", guided=True)  # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mvg.models.base import MVSModel, check_batch
from mvg.models.blend import HintBlend
from mvg.models.fallback import HintFallback
from mvg.models.networks import NETWORKS, build_from, build_from_spec, lookup
from mvg.models.pipeline import HintPipeline
from mvg.modulation import GuidanceConfig

#: name -> model class: the networks, and the models composed of trained networks.
MODELS: dict[str, type[MVSModel]] = {
    **NETWORKS,
    "fallback": HintFallback,  # a guided network, an unguided one for the samples without hints
    "hint_blend": HintBlend,  # a network blended per pixel with a dense fill of its hints
    "hint_pipeline": HintPipeline,  # clean hints, match, fill, choose per pixel (the recommended model)
}


def model_class(name: str) -> type[MVSModel]:
    """The class registered as ``name``."""
    return lookup(MODELS, name)


def build_model(
    name: str,
    *,
    guided: bool = False,
    guidance: GuidanceConfig | Mapping[str, Any] | None = None,
    **config: Any,
) -> MVSModel:
    """Build a network by name.

    Args:
        name: one of :data:`MODELS`.
        guided: modulate the cost volumes with hints.
        guidance: a :class:`GuidanceConfig` (or its dict); default ``GuidanceConfig()``.
        **config: fields of the model's ``Config`` dataclass (e.g. ``num_depths``).
    """
    return build_from(MODELS, name, guided=guided, guidance=guidance, **config)


def model_from_config(config: Mapping[str, Any]) -> MVSModel:
    """Rebuild a model from :meth:`MVSModel.config_dict`."""
    return build_from_spec(MODELS, config)


__all__ = ["MODELS", "GuidanceConfig", "MVSModel", "build_model", "check_batch", "model_class", "model_from_config"]
