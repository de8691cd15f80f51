"""mvg.progress.track: log lines off a terminal, with counts, times and the estimate left."""

from __future__ import annotations

import logging

import pytest

from mvg.progress import format_duration, track


class FakeClock:
    """Each call returns the next of ``times``."""

    def __init__(self, times: list[float]) -> None:
        self.times = iter(times)

    def __call__(self) -> float:
        return next(self.times)


def test_durations_read_as_a_person_would_say_them() -> None:
    assert [format_duration(s) for s in (0.4, 42, 60, 185, 3600, 7830)] == [
        "0 s", "42 s", "1 min 0 s", "3 min 5 s", "1 h 0 min", "2 h 10 min",
    ]  # fmt: skip


def test_off_a_terminal_it_logs_every_interval_and_at_the_end(caplog: pytest.LogCaptureFixture) -> None:
    # Start at 0; items end at 10, 40, 45, 100 s; the final line reads the clock once more.
    clock = FakeClock([0.0, 10.0, 40.0, 45.0, 100.0, 100.0])
    with caplog.at_level(logging.INFO, logger="mvg.progress"):
        got = list(track(range(4), desc="predict", unit="view", every_s=30.0, clock=clock, terminal=False))
    assert got == [0, 1, 2, 3]
    assert [r.getMessage() for r in caplog.records] == [
        "predict: 2/4 views (50 %), 40 s, about 40 s left",  # 30 s after the start
        "predict: 4 views in 1 min 40 s",  # the last item gives no progress line, only the end
    ]


def test_without_a_length_or_when_disabled(caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock([0.0, 31.0, 32.0, 32.0])
    with caplog.at_level(logging.INFO, logger="mvg.progress"):
        assert list(track(iter("ab"), desc="fuse", unit="view", clock=clock, terminal=False)) == ["a", "b"]
        assert list(track([1, 2], desc="quiet", enabled=False, terminal=False)) == [1, 2]
        batches = FakeClock([0.0, 1.0, 2.0, 3.0, 3.0, 0.0, 4.0, 8.0, 12.0, 12.0])
        assert list(track([1, 2, 3], desc="quick", unit="batch", clock=batches, terminal=False)) == [1, 2, 3]
        assert list(track([1, 2, 3], desc="eval", unit="batch", clock=batches, terminal=False)) == [1, 2, 3]
    # The 3 s loop says nothing; the 12 s one says when it ends.
    assert [r.getMessage() for r in caplog.records] == [
        "fuse: 1 view, 31 s", "fuse: 2 views in 32 s", "eval: 3 batches in 12 s",
    ]  # fmt: skip
