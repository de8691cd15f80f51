"""The networks, each with an optional guided variant, built by name.

>>> from mvg.models import build_model  # doctest: +SKIP
>>> model = build_model("cas_mvsnet", guided=True)  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

from mvg.models.base import MVSModel, check_batch
from mvg.modulation import GuidanceConfig


def _mvsnet() -> type[MVSModel]:
    from mvg.models.mvsnet import MVSNet

    return MVSNet


def _cas_mvsnet() -> type[MVSModel]:
    from mvg.models.cas_mvsnet import CasMVSNet

    return CasMVSNet


def _ucsnet() -> type[MVSModel]:
    from mvg.models.ucsnet import UCSNet

    return UCSNet


def _patchmatchnet() -> type[MVSModel]:
    from mvg.models.patchmatchnet import PatchmatchNet

    return PatchmatchNet


def _d2hc_rmvsnet() -> type[MVSModel]:
    from mvg.models.d2hc_rmvsnet import D2HCRMVSNet

    return D2HCRMVSNet


def _guidenet() -> type[MVSModel]:
    from mvg.models.guidenet import GuideNet

    return GuideNet


def _hint_blend() -> type[MVSModel]:
    from mvg.models.blend import HintBlend

    return HintBlend


def _fallback() -> type[MVSModel]:
    from mvg.models.fallback import HintFallback

    return HintFallback


#: name -> function returning the model class (the modules import on first use).
MODELS: dict[str, Callable[[], type[MVSModel]]] = {
    "mvsnet": _mvsnet,
    "cas_mvsnet": _cas_mvsnet,
    "ucsnet": _ucsnet,
    "patchmatchnet": _patchmatchnet,
    "d2hc_rmvsnet": _d2hc_rmvsnet,
    "guidenet": _guidenet,  # depth completion from the reference image + hints (paper Table 2)
    "fallback": _fallback,  # a guided network, an unguided one for the samples without hints
    "hint_blend": _hint_blend,  # a network blended per pixel with its hints' dense prior
}


def model_class(name: str) -> type[MVSModel]:
    """The class registered as ``name``."""
    if name not in MODELS:
        raise ValueError(f"model: unknown name {name!r}; expected one of {sorted(MODELS)}")
    return MODELS[name]()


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
    cls = model_class(name)
    known = {f.name for f in dataclasses.fields(cls.Config)}  # type: ignore[attr-defined]
    unknown = set(config) - known
    if unknown:
        raise ValueError(f"{name}: unknown config keys {sorted(unknown)}; expected a subset of {sorted(known)}")
    if isinstance(guidance, Mapping):
        guidance = GuidanceConfig.from_dict(guidance)
    return cls(cls.Config(**config), guided=guided, guidance=guidance)  # type: ignore[attr-defined]


def model_from_config(config: Mapping[str, Any]) -> MVSModel:
    """Rebuild a model from :meth:`MVSModel.config_dict`."""
    return build_model(
        config["name"], guided=config.get("guided", False), guidance=config.get("guidance"), **config.get("config", {})
    )


__all__ = ["MODELS", "GuidanceConfig", "MVSModel", "build_model", "check_batch", "model_class", "model_from_config"]
