"""mvg: guided multi-view stereo.

Deep multi-view stereo networks steered by sparse depth hints gathered from several
viewpoints (Poggi, Conti, Mattoccia, "Multi-View Guided Multi-View Stereo", IROS 2022).

Importing :mod:`mvg` has no side effects; submodules are imported on use:

- :mod:`mvg.hints`: sampling, multi-view aggregation and occlusion filtering of hints
  (the Rust core, ``mvg._core``).
- :mod:`mvg.data`: scene formats, datasets and the procedural synthetic scenes.
- :mod:`mvg.geometry`, :mod:`mvg.modulation`, :mod:`mvg.models`: the networks.
- :mod:`mvg.infer`: depth maps and fused point clouds from arrays in memory.
- :mod:`mvg.cli`: the ``mvg`` command line.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("mvg")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0"

__all__ = ["__version__"]
