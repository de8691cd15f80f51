"""Progress of long loops: a tqdm bar on a terminal, ``INFO`` log lines everywhere else.

A bar alone says nothing in a log file, a batch job or a pipe (tqdm turns itself off there),
so :func:`track` writes a line every ``every_s`` seconds instead, with the count, the time so
far and an estimate of the time left, and one line at the end of a loop that took 10 s or more.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sized
from typing import TypeVar

from tqdm import tqdm

_Item = TypeVar("_Item")

log = logging.getLogger("mvg.progress")

#: A loop that ends sooner says nothing at its end (the output of a quick run stays short).
_QUIET_BELOW_S = 10.0


def format_duration(seconds: float) -> str:
    """``"42 s"``, ``"3 min 5 s"`` or ``"2 h 10 min"``."""
    seconds = max(0.0, seconds)
    if seconds < 60:
        return f"{seconds:.0f} s"
    minutes, secs = divmod(int(round(seconds)), 60)
    if minutes < 60:
        return f"{minutes} min {secs} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes} min"


def track(
    items: Iterable[_Item],
    *,
    desc: str,
    total: int | None = None,
    unit: str = "it",
    enabled: bool = True,
    every_s: float = 30.0,
    clock: Callable[[], float] = time.monotonic,
    terminal: bool | None = None,
) -> Iterator[_Item]:
    """Yields ``items``, reporting progress as it goes.

    Args:
        items: what to iterate; ``total`` defaults to its ``len()`` when it has one.
        desc: what the loop does (the bar's label, the log lines' start).
        unit: what one item is (``"view"``, ``"batch"``...).
        enabled: False yields the items silently.
        every_s: seconds between two log lines (off a terminal).
        clock, terminal: for tests: the time source, and whether stderr is a terminal (None:
            ask it).
    """
    if total is None and isinstance(items, Sized):
        total = len(items)
    if not enabled:
        yield from items
        return
    if terminal if terminal is not None else sys.stderr.isatty():
        yield from tqdm(items, desc=desc, total=total, unit=unit, leave=False)
        return
    start = last = clock()
    done = 0
    for item in items:
        yield item
        done += 1
        now = clock()
        if now - last >= every_s and (total is None or done < total):
            last = now
            log.info("%s: %s", desc, _status(done, total, unit, now - start))
    elapsed = clock() - start
    if elapsed >= _QUIET_BELOW_S:
        log.info("%s: %d %s in %s", desc, done, _counted(unit, done), format_duration(elapsed))


def _counted(unit: str, count: int) -> str:
    """``unit`` for one, its plural otherwise (``view`` -> ``views``, ``batch`` -> ``batches``)."""
    if count == 1:
        return unit
    return unit + ("es" if unit.endswith(("s", "x", "ch", "sh")) else "s")


def _status(done: int, total: int | None, unit: str, elapsed: float) -> str:
    """``"3/13 views (23 %), 1 min 12 s, about 4 min 0 s left"`` (``"3 views, 1 min 12 s"``
    without a total)."""
    if not total:
        return f"{done} {_counted(unit, done)}, {format_duration(elapsed)}"
    left = elapsed / done * (total - done)
    return (
        f"{done}/{total} {_counted(unit, total)} ({100 * done / total:.0f} %), "
        f"{format_duration(elapsed)}, about {format_duration(left)} left"
    )


__all__ = ["format_duration", "track"]
