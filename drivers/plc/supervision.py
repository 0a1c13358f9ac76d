"""Pure pieces of the PLC link supervision: rising-edge latches and the heartbeat monitor.

They hold no I/O and take time as an argument, so their behaviour is tested on synthetic sample sequences
(`tests/drivers/plc/test_plc_supervision.py`) instead of on a clock.
"""

from __future__ import annotations


class RisingEdgeLatch:
    """Latches a rising edge of a sampled bit until it is consumed.

    The first sample after `rebase()` (a new connection) only sets the baseline: a level that is already high
    then is not an edge, because the PLC may have raised it long before.
    """

    def __init__(self) -> None:
        self._prev: bool | None = None
        self._latched = False

    def update(self, level: bool) -> bool:
        """Feed one sample; returns whether an edge is latched now."""
        if level and self._prev is False:
            self._latched = True
        self._prev = level
        return self._latched

    def consume(self) -> bool:
        """True once per latched edge; clears the latch."""
        edge, self._latched = self._latched, False
        return edge

    @property
    def latched(self) -> bool:
        """Whether an edge is waiting to be consumed."""
        return self._latched

    def rebase(self) -> None:
        """Forget the previous level (after a reconnect); a latched edge stays latched."""
        self._prev = None


class HeartbeatMonitor:
    """Tracks how long a heartbeat register has stayed unchanged.

    Args:
        timeout_s: an unchanged value for longer than this is stale.
    """

    def __init__(self, timeout_s: float) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        self.timeout_s = timeout_s
        self._value: int | None = None
        self._changed_t = 0.0

    def update(self, value: int, t_s: float) -> float:
        """Feed one sample taken at `t_s`; returns the age of the current value (0 when it just changed)."""
        if self._value is None or value != self._value:
            self._value = value
            self._changed_t = t_s
        return t_s - self._changed_t

    def stale(self, t_s: float) -> bool:
        """True when the value has been unchanged for longer than `timeout_s` at `t_s` (no sample: False)."""
        return self._value is not None and t_s - self._changed_t > self.timeout_s

    def rebase(self) -> None:
        """Start over (after a reconnect): the next sample starts a fresh timeout."""
        self._value = None
