"""What the cell waits on while the arm stands still: a meter of the time outside motion, by kind.

Issue #9's figure is the cell's time outside motion, and in simulation part of that is the twin's rendering
(a capture takes as long as the render) and this machine's compute, which a real cell does not spend the same
way. The states mark what they wait on (`doing("camera")` around a capture, `doing("ptu")` around a pan/tilt
move, ...); the daemon's tick charges each interval the arm stood still to the highest-ranked kind in
progress then (`KINDS`: a pan/tilt move with the spot search running beside it is the pan/tilt unit's time),
or to `other` (the loop, the PLC, state changes) when nothing is marked. `bench/cycle_breakdown.py` reads the
cumulative totals from each transition in the daemon log.

One meter per process (`METER`), like the loggers: the marks sit in drivers' callers and worker threads
(`states.common.off_loop`) that have no context at hand, and a process runs one cell.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator

# Ranked: when several are in progress at once, the first of them is charged. `robot`: a motion command pending
# while no joint turns yet or any more (its round trip, the start and the stop below the motion meter's speed).
# Device waits before compute (the spot search runs in threads while the head moves and the cameras expose),
# `settle` (fixed sleeps after an output or a move) last of the waits.
KINDS = ("robot", "ptu", "camera", "tof", "io", "press", "plc", "settle", "compute")
OTHER = "other"


class ActivityMeter:
    """Counts what is in progress and accumulates the still time charged to each kind (s)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._active = dict.fromkeys(KINDS, 0)
        self.still_s: dict[str, float] = dict.fromkeys((*KINDS, OTHER), 0.0)
        self.started: dict[str, int] = dict.fromkeys(KINDS, 0)  # how many times each kind began (captures, moves)
        # Summed durations of the marked blocks, moving or not (a capture round's mean is busy_s / started).
        self.busy_s: dict[str, float] = dict.fromkeys(KINDS, 0.0)

    @contextlib.contextmanager
    def doing(self, kind: str) -> Iterator[None]:
        """Mark `kind` in progress for the block (nests, and works across awaits and threads)."""
        if kind not in self._active:
            raise ValueError(f"unknown activity {kind!r}; expected one of {KINDS}")
        with self._lock:
            self._active[kind] += 1
            self.started[kind] += 1
        t0 = time.monotonic()
        try:
            yield
        finally:
            with self._lock:
                self._active[kind] -= 1
                self.busy_s[kind] += time.monotonic() - t0

    def current(self) -> str:
        """The kind a still interval ending now is charged to."""
        with self._lock:
            return next((k for k in KINDS if self._active[k] > 0), OTHER)

    def charge(self, still_s: float) -> None:
        """Charge an interval in which the arm stood still to what is in progress now."""
        if still_s > 0.0:
            kind = self.current()
            self.still_s[kind] += still_s

    def totals(self) -> dict[str, float]:
        """Cumulative still seconds per kind, rounded for the log (ms)."""
        return {k: round(v, 3) for k, v in self.still_s.items()}

    def counts(self) -> dict[str, int]:
        """Cumulative starts per kind."""
        with self._lock:
            return dict(self.started)

    def busy(self) -> dict[str, float]:
        """Cumulative durations of the marked blocks per kind, rounded for the log (ms)."""
        with self._lock:
            return {k: round(v, 3) for k, v in self.busy_s.items()}


METER = ActivityMeter()


def doing(kind: str) -> contextlib.AbstractContextManager[None]:
    """`METER.doing(kind)`."""
    return METER.doing(kind)
