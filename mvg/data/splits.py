"""The standard train/val/test scene lists of DTU and BlendedMVS/BlendedMVG.

- **DTU** (MVSNet's split, used by every DTU-trained network and by the paper): 79 training,
  18 validation and 22 test scans, fully listed here.
- **BlendedMVG** (the paper's BlendedMVG experiments): 8 validation scenes (taken out of the
  training list) and 7 test scenes (the official BlendedMVS validation scenes) are listed here; the
  487 training scenes are *all other scenes of the dataset*. The full list of the 502 scenes is not
  reproduced here: it is read from the dataset root, where BlendedMVG ships it. The first of these
  files found in the root is used:

  1. ``BlendedMVG_list.txt`` (the BlendedMVG release: 502 scene ids);
  2. the union of ``BlendedMVS_list.txt``, ``BlendedMVS+_list.txt`` and ``BlendedMVS++_list.txt``
     (whichever of them exist: the three low-res subsets);
  3. ``all_list.txt`` (the original BlendedMVS low-res release);
  4. the union of ``training_list.txt`` and ``validation_list.txt`` (also in that release).

  With BlendedMVS alone (``benchmark="blendedmvs"``) the full list is ``BlendedMVS_list.txt``, else 3,
  else 4, and the train split has 98 scenes (113 - 8 - 7). A scene list the user writes (one id per
  line) under one of these names works as well.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

from mvg.data.io import read_scene_list
from mvg.errors import DataError

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "test")

_DTU_TRAIN_IDS = (
    2, 6, 7, 8, 14, 16, 18, 19, 20, 22, 30, 31, 36, 39, 41, 42, 44, 45, 46, 47, 50, 51, 52, 53, 55, 57,
    58, 60, 61, 63, 64, 65, 68, 69, 70, 71, 72, 74, 76, 83, 84, 85, 87, 88, 89, 90, 91, 92, 93, 94, 95,
    96, 97, 98, 99, 100, 101, 102, 103, 104, 105, 107, 108, 109, 111, 112, 113, 115, 116, 119, 120,
    121, 122, 123, 124, 125, 126, 127, 128,
)  # fmt: skip
_DTU_VAL_IDS = (3, 5, 17, 21, 28, 35, 37, 38, 40, 43, 56, 59, 66, 67, 82, 86, 106, 117)
_DTU_TEST_IDS = (1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118)

#: DTU scan names (``scan{N}``) of MVSNet's split.
DTU_SCANS: dict[str, tuple[str, ...]] = {
    "train": tuple(f"scan{i}" for i in _DTU_TRAIN_IDS),
    "val": tuple(f"scan{i}" for i in _DTU_VAL_IDS),
    "test": tuple(f"scan{i}" for i in _DTU_TEST_IDS),
}

#: BlendedMVG/BlendedMVS validation scenes (removed from the training list).
BLENDED_VAL: tuple[str, ...] = (
    "5bb7a08aea1cfa39f1a947ab", "5af02e904c8216544b4ab5a2", "5be883a4f98cee15019d5b83",
    "5b21e18c58e2823a67a10dd8", "5a7d3db14989e929563eb153", "5a48ba95c7dab83a7d7b44ed",
    "5be4ab93870d330ff2dce134", "5aa0f9d7a9efce63548c69a1",
)  # fmt: skip
#: BlendedMVG/BlendedMVS test scenes (the official BlendedMVS validation set).
BLENDED_TEST: tuple[str, ...] = (
    "5b7a3890fc8fcf6781e2593a", "5c189f2326173c3a09ed7ef3", "5b950c71608de421b1e7318f",
    "5a6400933d809f1d8200af15", "59d2657f82ca7774b1ec081d", "5ba19a8a360c7c30c1c169df",
    "59817e4a1bd4b175e7038d19",
)  # fmt: skip

#: Expected number of training scenes when the full list is complete.
BLENDED_TRAIN_COUNT = {"blendedmvg": 487, "blendedmvs": 98}

_FULL_LIST_FILES: dict[str, tuple[tuple[str, ...], ...]] = {
    "blendedmvg": (
        ("BlendedMVG_list.txt",),
        ("BlendedMVS_list.txt", "BlendedMVS+_list.txt", "BlendedMVS++_list.txt"),
        ("all_list.txt",),
        ("training_list.txt", "validation_list.txt"),
    ),
    "blendedmvs": (
        ("BlendedMVS_list.txt",),
        ("all_list.txt",),
        ("training_list.txt", "validation_list.txt"),
    ),
}


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")


def dtu_scans(split: str) -> list[str]:
    """DTU scan names of ``split`` ("train" 79, "val" 18, "test" 22)."""
    _check_split(split)
    return list(DTU_SCANS[split])


def blended_full_list(root: str | Path, benchmark: str = "blendedmvg") -> list[str]:
    """All scene ids of a BlendedMVG/BlendedMVS root, from the list files it ships (module docstring)."""
    if benchmark not in _FULL_LIST_FILES:
        raise ValueError(f"benchmark: expected one of {sorted(_FULL_LIST_FILES)}, got {benchmark!r}")
    root = Path(root)
    for group in _FULL_LIST_FILES[benchmark]:
        present = [root / name for name in group if (root / name).is_file()]
        if present:
            names: list[str] = []
            for path in present:
                names += [n for n in read_scene_list(path) if n not in names]
            log.debug("full %s scene list from %s: %d scenes", benchmark, [p.name for p in present], len(names))
            return names
    tried = ", ".join(" + ".join(group) for group in _FULL_LIST_FILES[benchmark])
    raise DataError(root, f"no {benchmark} scene list found (tried {tried}); the train split is every listed scene except val and test")


def blended_scenes(root: str | Path, split: str, benchmark: str = "blendedmvg") -> list[str]:
    """Scene ids of ``split``: val and test are fixed; train is the full list minus val and test."""
    _check_split(split)
    if split == "val":
        return list(BLENDED_VAL)
    if split == "test":
        return list(BLENDED_TEST)
    held_out = set(BLENDED_VAL) | set(BLENDED_TEST)
    train = [n for n in blended_full_list(root, benchmark) if n not in held_out]
    expected = BLENDED_TRAIN_COUNT[benchmark]
    if len(train) != expected:
        log.warning("%s: %d training scenes in the scene list of %s (the standard split has %d)", benchmark, len(train), root, expected)
    return train


def split_scenes(names: Sequence[str], fractions: tuple[float, float] = (0.1, 0.1)) -> dict[str, list[str]]:
    """Split ``names`` in order into train/val/test with ``fractions = (val, test)``.

    Every split gets at least one scene when there are at least 3 names; with 2 names there is a
    train and a test scene, with 1 only a train scene.
    """
    n = len(names)
    val_fraction, test_fraction = fractions
    if not (0 <= val_fraction < 1 and 0 <= test_fraction < 1 and val_fraction + test_fraction < 1):
        raise ValueError(f"fractions: expected (val, test) in [0, 1) with sum < 1, got {fractions}")
    if n >= 3:
        n_val = max(1, round(n * val_fraction))
        n_test = max(1, round(n * test_fraction))
    else:
        n_val, n_test = 0, (1 if n == 2 else 0)
    n_train = n - n_val - n_test
    return {
        "train": list(names[:n_train]),
        "val": list(names[n_train : n_train + n_val]),
        "test": list(names[n_train + n_val :]),
    }


__all__ = [
    "BLENDED_TEST",
    "BLENDED_TRAIN_COUNT",
    "BLENDED_VAL",
    "DTU_SCANS",
    "SPLITS",
    "blended_full_list",
    "blended_scenes",
    "dtu_scans",
    "split_scenes",
]
