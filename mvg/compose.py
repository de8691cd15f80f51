"""Models assembled from trained checkpoints: a fallback of two networks, a blend or a pipeline
around one.

The composite models themselves (:class:`mvg.models.fallback.HintFallback`,
:class:`mvg.models.blend.HintBlend`) are built from their configs like any network; this module
builds them from checkpoint files (``mvg fallback``, ``mvg blend``), with the trained weights
loaded, and gives the training config that fine-tunes them with the inner networks frozen.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mvg.checkpoint import load_checkpoint, restore_model
from mvg.models.base import MVSModel
from mvg.models.blend import HintBlend
from mvg.models.fallback import HintFallback
from mvg.models.pipeline import HintPipeline


def wrapper_run_config(
    inner_run: Mapping[str, Any] | None, model: MVSModel, out: Any, *, freeze: list[str]
) -> dict[str, Any] | None:
    """The training config (:func:`mvg.config.to_dict` form) of a model that wraps trained networks
    (a fallback, a blend): the inner network's run (``inner_run``; its data describe the hints) with
    the model replaced by ``model``, the submodules ``freeze`` frozen, and ``out`` as the run folder
    (not the inner run's, so training from it never overwrites that run's checkpoints)."""
    if inner_run is None:
        return None
    run = {k: dict(v) if isinstance(v, Mapping) else v for k, v in inner_run.items()}
    spec = model.config_dict()
    run["model"] = {**run.get("model", {}), "name": spec["name"], "options": spec["config"]}
    run["train"] = {**run.get("train", {}), "freeze": list(freeze), "out": str(out)}
    return run


def fallback_from_checkpoints(guided: str | Path, unguided: str | Path) -> tuple[HintFallback, dict[str, Any]]:
    """A :class:`mvg.models.fallback.HintFallback` of the networks of two checkpoints (``guided``
    trained with hints, ``unguided`` without), and the guided checkpoint (its training config
    describes the data)."""
    ckpts = []
    for path, want in ((guided, True), (unguided, False)):
        ckpt = load_checkpoint(path)
        spec = ckpt["model"]
        if bool(spec.get("guided")) != want:
            kind, got = ("a guided", "an unguided") if want else ("an unguided", "a guided")
            raise ValueError(f"{path}: expected {kind} network, got {got} {spec.get('name')}")
        ckpts.append(ckpt)
    model = HintFallback(HintFallback.Config(guided_model=ckpts[0]["model"], unguided_model=ckpts[1]["model"]))
    restore_model(model.guided_net, ckpts[0], path=guided)
    restore_model(model.unguided_net, ckpts[1], path=unguided)
    return model.eval(), ckpts[0]


def fallback_run_config(
    guided_run: Mapping[str, Any] | None, model: HintFallback, out: str | Path
) -> dict[str, Any] | None:
    """The training config of ``model`` (:func:`wrapper_run_config`): the guided network's run with
    the fallback as the model and every weight but the guided network's frozen."""
    return wrapper_run_config(guided_run, model, out, freeze=["unguided_net"])


def _around_checkpoint(cls: type[MVSModel], path: str | Path, options: Mapping[str, Any]) -> tuple[Any, dict[str, Any]]:
    """A ``cls`` (a model with a ``network`` spec and submodule) around the network of checkpoint
    ``path``, its weights loaded, the rest fresh; and that checkpoint."""
    ckpt = load_checkpoint(path)
    model: Any = cls(cls.Config(network=ckpt["model"], **options))  # type: ignore[attr-defined]
    restore_model(model.network, ckpt, path=path)
    return model, ckpt


def blend_from_checkpoint(path: str | Path, **options: Any) -> tuple[HintBlend, dict[str, Any]]:
    """A :class:`mvg.models.blend.HintBlend` around the network of checkpoint ``path`` (its weights
    loaded, the head fresh), and that checkpoint. ``options``: other ``HintBlend.Config`` fields."""
    return _around_checkpoint(HintBlend, path, options)


def blend_run_config(network_run: Mapping[str, Any] | None, model: HintBlend, out: str | Path) -> dict[str, Any] | None:
    """The training config of ``model`` (:func:`wrapper_run_config`): the network's run with the
    blend as the model and the network frozen."""
    return wrapper_run_config(network_run, model, out, freeze=["network"])


def pipeline_from_checkpoint(path: str | Path, **options: Any) -> tuple[HintPipeline, dict[str, Any]]:
    """A :class:`mvg.models.pipeline.HintPipeline` around the network of checkpoint ``path`` (its
    weights loaded, the chooser fresh), and that checkpoint. ``options``: other
    ``HintPipeline.Config`` fields."""
    return _around_checkpoint(HintPipeline, path, options)


__all__ = [
    "blend_from_checkpoint",
    "blend_run_config",
    "fallback_from_checkpoints",
    "fallback_run_config",
    "pipeline_from_checkpoint",
    "wrapper_run_config",
]
