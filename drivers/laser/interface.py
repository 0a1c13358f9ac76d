"""The two laser pointers on the pan/tilt head: a single beam and a grid of beams."""

from __future__ import annotations

from typing import Literal, Protocol, runtime_checkable

Pointer = Literal["single", "grid"]
POINTERS: tuple[Pointer, ...] = ("single", "grid")


@runtime_checkable
class Laser(Protocol):
    """Switches the laser pointers. Errors are those of the transport (robot I/O faults)."""

    async def set(self, pointer: Pointer, on: bool) -> None:
        """Switch one pointer on or off."""
        ...

    async def off(self) -> None:
        """Switch both pointers off."""
        ...
