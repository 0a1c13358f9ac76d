"""Lasers switched by robot digital outputs (default: single pointer on DO0, grid pointer on DO1)."""

from __future__ import annotations

from collections.abc import Awaitable, Callable

from drivers.laser.interface import POINTERS, Pointer

SetDigitalOut = Callable[[int, bool], Awaitable[object]]


class RobotDoLaser:
    """Both laser pointers on two of the robot controller's digital outputs.

    Args:
        set_digital_out: async callable (index, value) that sets one robot standard digital output, e.g. the
            robot driver's method; its faults propagate unchanged.
        single_do: output index of the single pointer.
        grid_do: output index of the grid pointer.

    Raises:
        ValueError: negative or equal output indices.
    """

    def __init__(self, set_digital_out: SetDigitalOut, single_do: int = 0, grid_do: int = 1) -> None:
        if single_do < 0 or grid_do < 0 or single_do == grid_do:
            raise ValueError(f"laser outputs must be distinct and >= 0, got single={single_do} grid={grid_do}")
        self._set_do = set_digital_out
        self._outputs: dict[Pointer, int] = {"single": single_do, "grid": grid_do}

    def output(self, pointer: Pointer) -> int:
        """The digital output index that switches this pointer.

        Raises:
            ValueError: unknown pointer.
        """
        if pointer not in self._outputs:
            raise ValueError(f"unknown laser pointer {pointer!r}; expected one of {POINTERS}")
        return self._outputs[pointer]

    async def set(self, pointer: Pointer, on: bool) -> None:
        """Switch one pointer on or off.

        Raises:
            ValueError: unknown pointer.
        """
        await self._set_do(self.output(pointer), bool(on))

    async def off(self) -> None:
        """Switch both pointers off (both outputs are written even if the first write fails)."""
        errors: list[BaseException] = []
        for pointer in POINTERS:
            try:
                await self._set_do(self._outputs[pointer], False)
            except Exception as exc:
                errors.append(exc)
        if errors:
            raise errors[0]
