"""The pan/tilt unit that aims both laser pointers."""

from __future__ import annotations

from typing import Protocol, runtime_checkable


@runtime_checkable
class PanTilt(Protocol):
    """A two-axis pan/tilt head.

    Angles: `pan_rad` positive is counter-clockwise seen from above (about the unit's vertical axis),
    `tilt_rad` positive raises the beam; (0, 0) points along the unit's +x horizontally.
    Errors are `cellctl.faults.PtuError` (refused: limit, illegal command) and `PtuTimeout` (no answer, or not
    arrived within the timeout).
    """

    async def open(self) -> None:
        """Connect and read the unit's resolution and limits."""
        ...

    async def close(self) -> None:
        """Disconnect. Idempotent."""
        ...

    async def move_to(self, pan_rad: float, tilt_rad: float, *, timeout_s: float) -> None:
        """Move both axes to absolute angles and return once the head has arrived."""
        ...

    async def position(self) -> tuple[float, float]:
        """The current (pan_rad, tilt_rad)."""
        ...

    async def set_speed(self, pan_rps: float, tilt_rps: float) -> None:
        """Set the axis speeds (rad/s) for the following moves."""
        ...

    async def stop(self) -> None:
        """Halt both axes (decelerate to rest)."""
        ...
