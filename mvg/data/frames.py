"""Frame selections: which frames of a scene or sequence a command uses (``--frames``).

A selection names frames by their names: an RGB-D sequence's image stems (``00087``), an MVSNet
scene's view ids (``00000003``). Its items, joined by commas:

- ``NAME``: one frame; digits also match the frame with the same number (``87`` is ``00087``);
- ``FIRST:LAST``: the frames from FIRST through LAST in the sequence's order, both included;
  either end may be left out (``00087:`` runs to the last frame, ``:00086`` from the first);
- ``@FILE``: the items listed in a text file (separated by white space or commas; ``#`` starts a
  comment).

The selected frames keep the sequence's order. A dataset given a selection treats the other frames
as absent: they are neither references nor sources (see :class:`mvg.data.RGBDSequenceDataset` and
:class:`mvg.data.MVSDataset`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from mvg.errors import DataError


def _items(spec: str | Sequence[str], *, from_file: bool = False) -> list[str]:
    """The items of ``spec`` (``@FILE`` items replaced by the file's)."""
    texts = [spec] if isinstance(spec, str) else list(spec)
    items: list[str] = []
    for text in texts:
        if not isinstance(text, str):
            raise TypeError(f"frames: expected a string or a list of strings, got an item {text!r}")
        for item in (part.strip() for part in text.replace("\n", ",").split(",")):
            if not item:
                continue
            if item.startswith("@"):
                if from_file:
                    raise ValueError(f"frames: a frame list may not name another one ({item!r})")
                path = Path(item[1:])
                if not path.is_file():
                    raise DataError(path, "frame list not found (frames: @FILE)")
                lines = [line.split("#", 1)[0] for line in path.read_text(encoding="utf-8").splitlines()]
                items += _items(",".join(" ".join(lines).split()), from_file=True)
            else:
                items.append(item)
    return items


def _position(names: Sequence[str], name: str) -> int:
    """The position of the frame ``name`` in ``names`` (digits match by number)."""
    exact = [k for k, n in enumerate(names) if n == name]
    if exact:
        return exact[0]
    numbered = [k for k, n in enumerate(names) if name.isdigit() and n.isdigit() and int(n) == int(name)]
    if len(numbered) == 1:
        return numbered[0]
    if numbered:
        raise ValueError(f"frames: {name!r} matches {len(numbered)} frames ({', '.join(names[k] for k in numbered)}); give the full name")
    shown = f"{names[0]} ... {names[-1]}" if len(names) > 1 else names[0]
    raise ValueError(f"frames: no frame named {name!r} (the {len(names)} frames are {shown})")


def select_frames(names: Sequence[str], spec: str | Sequence[str]) -> list[int]:
    """Positions in ``names`` (the frames in their order) of the frames ``spec`` selects, ascending.

    Args:
        names: the frames' names, in the sequence's order.
        spec: a selection (module docstring), or a list of its items.

    Returns:
        The selected positions, each once, in ascending order.
    """
    if not names:
        raise ValueError("frames: the sequence has no frames to select from")
    items = _items(spec)
    if not items:
        raise ValueError(f"frames: expected frame names or FIRST:LAST ranges, got {spec!r}")
    chosen: set[int] = set()
    for item in items:
        if ":" in item:
            first, _, last = (part.strip() for part in item.partition(":"))
            if ":" in last:
                raise ValueError(f"frames: expected FIRST:LAST, got {item!r}")
            lo = _position(names, first) if first else 0
            hi = _position(names, last) if last else len(names) - 1
            if lo > hi:
                raise ValueError(f"frames: {item!r}: {names[lo]} comes after {names[hi]}")
            chosen.update(range(lo, hi + 1))
        else:
            chosen.add(_position(names, item))
    return sorted(chosen)


__all__ = ["select_frames"]
