"""The MVS networks by name, and how a model is built from its name or its spec.

:data:`NETWORKS` holds the networks proper (no composites); :mod:`mvg.models.fallback` and
:mod:`mvg.models.blend` build their inner networks from it, and :data:`mvg.models.MODELS` adds
those composites to it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from mvg.models.base import MVSModel
from mvg.models.cas_mvsnet import CasMVSNet
from mvg.models.d2hc_rmvsnet import D2HCRMVSNet
from mvg.models.guidenet import GuideNet
from mvg.models.mvsnet import MVSNet
from mvg.models.patchmatchnet import PatchmatchNet
from mvg.models.ucsnet import UCSNet
from mvg.modulation import GuidanceConfig

#: name -> network class.
NETWORKS: dict[str, type[MVSModel]] = {
    "mvsnet": MVSNet,
    "cas_mvsnet": CasMVSNet,
    "ucsnet": UCSNet,
    "patchmatchnet": PatchmatchNet,
    "d2hc_rmvsnet": D2HCRMVSNet,
    "guidenet": GuideNet,  # depth completion from the reference image + hints (paper Table 2)
}


def lookup(classes: Mapping[str, type[MVSModel]], name: str) -> type[MVSModel]:
    """The class registered as ``name`` in ``classes``."""
    if name not in classes:
        raise ValueError(f"model: unknown name {name!r}; expected one of {sorted(classes)}")
    return classes[name]


def build_from(
    classes: Mapping[str, type[MVSModel]],
    name: str,
    *,
    guided: bool = False,
    guidance: GuidanceConfig | Mapping[str, Any] | None = None,
    **config: Any,
) -> MVSModel:
    """The model ``name`` of ``classes`` (see :func:`mvg.models.build_model`)."""
    cls = lookup(classes, name)
    known = {f.name for f in dataclasses.fields(cls.Config)}  # type: ignore[attr-defined]
    unknown = set(config) - known
    if unknown:
        raise ValueError(f"{name}: unknown config keys {sorted(unknown)}; expected a subset of {sorted(known)}")
    if isinstance(guidance, Mapping):
        guidance = GuidanceConfig.from_dict(guidance)
    return cls(cls.Config(**config), guided=guided, guidance=guidance)  # type: ignore[attr-defined]


def build_from_spec(classes: Mapping[str, type[MVSModel]], spec: Mapping[str, Any]) -> MVSModel:
    """The model of a :meth:`MVSModel.config_dict` spec, its name one of ``classes``."""
    return build_from(
        classes, spec["name"], guided=spec.get("guided", False), guidance=spec.get("guidance"), **spec.get("config", {})
    )


def wrap_network(model: MVSModel, classes: Mapping[str, type[MVSModel]], guided: bool) -> MVSModel:
    """The inner network of a model that wraps one (``model.config.network``, a spec of
    ``classes``), built; ``model.config`` then stores its spec with every field (an older
    checkpoint's spec may lack newer defaulted ones). ``guided``: what the wrapper was asked to be
    (a wrapper reads the hints, so False is an error)."""
    if not guided:
        raise ValueError(f"{model.name}: is a guided model (build it with guided=True)")
    network = build_from_spec(classes, model.config.network)
    model.config = dataclasses.replace(model.config, network=network.config_dict())
    return network


__all__ = ["NETWORKS", "build_from", "build_from_spec", "lookup", "wrap_network"]
