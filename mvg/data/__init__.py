"""Scene formats, datasets and procedural synthetic scenes.

- :mod:`mvg.data.io`: readers/writers of cam files, pair files, PFM, images, 16-bit depth PNG,
  sparse SfM points and RGB-D pose/intrinsics files.
- :mod:`mvg.data.splits`: DTU and BlendedMVS/BlendedMVG scene lists.
- :mod:`mvg.data.synth`: procedural scenes with exact depth (``mvg synth``).
- :class:`MVSDataset`, :class:`RGBDSequenceDataset` (:mod:`mvg.data.datasets`): torch datasets
  returning the sample dict of docs/architecture.md.

The datasets (and torch) are imported on first use, so ``import mvg.data.synth`` stays light.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mvg.data.datasets import MVSDataset, RGBDSequenceDataset

_LAZY = {"MVSDataset": "mvg.data.datasets", "RGBDSequenceDataset": "mvg.data.datasets"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'mvg.data' has no attribute {name!r}")


__all__ = ["MVSDataset", "RGBDSequenceDataset"]
