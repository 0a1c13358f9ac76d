"""Edge latches and heartbeat supervision on synthetic sample sequences (no clock, no I/O)."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.plc.supervision import HeartbeatMonitor, RisingEdgeLatch

levels = st.lists(st.booleans(), min_size=1, max_size=60)


def rising_edges(seq: list[bool]) -> int:
    return sum(1 for a, b in itertools.pairwise(seq) if b and not a)


@given(levels)
def test_consuming_after_every_sample_counts_every_rising_edge(seq: list[bool]) -> None:
    latch = RisingEdgeLatch()
    consumed = 0
    for level in seq:
        latch.update(level)
        consumed += latch.consume()
    assert consumed == rising_edges(seq)  # the first sample is only the baseline


@given(levels, st.integers(1, 10))
def test_a_slow_reader_never_loses_an_edge(seq: list[bool], every: int) -> None:
    # The daemon reads every `every` samples: it sees "an edge happened" iff at least one did since its last read.
    latch = RisingEdgeLatch()
    seen_since: list[bool] = []
    for i, level in enumerate(seq):
        latch.update(level)
        seen_since.append(level)
        if (i + 1) % every == 0:
            window = ([seq[i - len(seen_since)]] if i - len(seen_since) >= 0 else []) + seen_since
            assert latch.consume() == (rising_edges(window) > 0)
            seen_since = []


def test_high_level_after_rebase_is_not_an_edge() -> None:
    latch = RisingEdgeLatch()
    latch.update(False)
    latch.rebase()
    assert not latch.update(True)  # RESET held across a reconnect
    assert not latch.update(False)
    assert latch.update(True)
    latch.rebase()
    assert latch.latched  # a latched edge survives a reconnect
    assert latch.consume() and not latch.consume()


@given(
    gaps=st.lists(st.floats(0.001, 0.3), min_size=1, max_size=50),
    changes=st.lists(st.booleans(), min_size=50, max_size=50),
    timeout=st.floats(0.05, 1.0),
)
def test_heartbeat_stale_iff_unchanged_longer_than_the_timeout(
    gaps: list[float], changes: list[bool], timeout: float
) -> None:
    mon = HeartbeatMonitor(timeout)
    t, value = 0.0, 0
    last_change = t
    assert mon.update(value, t) == 0.0
    for gap, change in zip(gaps, changes, strict=False):
        t += gap
        if change:
            value = (value + 1) & 0xFFFF
            last_change = t
        age = mon.update(value, t)
        assert age == pytest.approx(t - last_change)
        assert mon.stale(t) == (t - last_change > timeout)


def test_heartbeat_wraparound_is_a_change_and_rebase_restarts() -> None:
    mon = HeartbeatMonitor(0.5)
    mon.update(65535, 0.0)
    assert mon.update(0, 0.4) == 0.0
    assert mon.stale(1.0)
    mon.rebase()
    assert not mon.stale(1.0)
    assert mon.update(0, 1.0) == 0.0  # same value, but a fresh connection gets a full timeout
    with pytest.raises(ValueError):
        HeartbeatMonitor(0)
