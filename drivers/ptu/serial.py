"""FLIR (Directed Perception) PTU over a serial port, with pyserial; the protocol subset is in docs/ptu.md.

Blocking serial I/O runs in one worker thread per unit, so commands are serialised and the event loop never
blocks. At open the driver switches the unit to terse feedback without echo in immediate position mode, and
reads the axis resolutions (arc-seconds per step) and position limits, which it uses for unit conversion and
to refuse out-of-range targets before either axis moves.

After a timeout the link is marked out of step: a late answer may still arrive. The next command first
re-synchronises by querying the pan resolution and discarding lines until its known answer comes back.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import serial

from cellctl.faults import PtuError, PtuTimeout

__all__ = ["ARCSEC_PER_RAD", "FlirPanTilt"]

ARCSEC_PER_RAD = 180.0 * 3600.0 / math.pi
T = TypeVar("T")


class FlirPanTilt:
    """A FLIR PTU on a serial port (a real unit, or the twin's pty).

    Args:
        port: serial device path (e.g. /dev/ttyUSB0, or the twin's pty or its symlink).
        baudrate: line speed; the FLIR default is 9600.
        timeout_s: how long one command may wait for its answer (moves have their own timeout).

    Raises:
        ValueError: non-positive timeout.
    """

    def __init__(self, port: str, baudrate: int = 9600, timeout_s: float = 1.0) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        self.port = port
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self._serial: serial.Serial | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._out_of_step = False
        self._res_arcsec = (0.0, 0.0)
        self._limits_steps = ((0, 0), (0, 0))

    # --- public API ---

    async def open(self) -> None:
        """Open the port, set terse/no-echo/immediate mode, read resolutions and limits.

        Raises:
            PtuError: the port cannot be opened or the unit answers nonsense.
            PtuTimeout: the unit does not answer.
        """
        if self._executor is not None:
            return
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ptu-serial")
        try:
            await self._run(self._open_blocking)
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """Close the port and stop the worker thread. Idempotent."""
        ser, ex = self._serial, self._executor
        self._serial, self._executor = None, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.cancel_read()
        if ex is not None:
            if ser is not None:
                await asyncio.get_running_loop().run_in_executor(ex, ser.close)
            ex.shutdown(wait=True)
        elif ser is not None:
            ser.close()

    async def move_to(self, pan_rad: float, tilt_rad: float, *, timeout_s: float) -> None:
        """Move to absolute angles and wait for arrival (the unit's `A` await).

        Args:
            pan_rad: pan angle, rad.
            tilt_rad: tilt angle, rad.
            timeout_s: time allowed for the whole move, s.

        Raises:
            ValueError: non-finite angle or non-positive timeout.
            PtuError: a target beyond the unit's limits (nothing moves), or the unit refused a command.
            PtuTimeout: no answer, or not arrived within timeout_s.
        """
        if not (math.isfinite(pan_rad) and math.isfinite(tilt_rad)):
            raise ValueError(f"angles must be finite, got pan={pan_rad} tilt={tilt_rad}")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        pan = self._to_steps(pan_rad, 0)
        tilt = self._to_steps(tilt_rad, 1)
        for axis, value, (lo, hi), angle in (
            ("pan", pan, self._limits_steps[0], pan_rad),
            ("tilt", tilt, self._limits_steps[1], tilt_rad),
        ):
            if not lo <= value <= hi:
                raise PtuError(
                    f"{axis} {math.degrees(angle):.2f} deg ({value} steps) outside the unit's range [{lo}, {hi}]",
                    axis=axis,
                    steps=value,
                    min_steps=lo,
                    max_steps=hi,
                )

        def blocking() -> None:
            deadline = time.monotonic() + timeout_s
            self._command(f"PP{pan}", self._left(deadline))
            self._command(f"TP{tilt}", self._left(deadline))
            self._command("A", self._left(deadline))

        await self._run(blocking)

    async def position(self) -> tuple[float, float]:
        """The current (pan_rad, tilt_rad) as the unit reports it (whole encoder steps).

        Raises:
            PtuError, PtuTimeout: as for any command.
        """

        def blocking() -> tuple[float, float]:
            pan = self._int(self._command("PP", self.timeout_s), "PP")
            tilt = self._int(self._command("TP", self.timeout_s), "TP")
            return self._to_rad(pan, 0), self._to_rad(tilt, 1)

        return await self._run(blocking)

    async def set_speed(self, pan_rps: float, tilt_rps: float) -> None:
        """Set the axis speeds for the following moves.

        Args:
            pan_rps: pan speed, rad/s (> 0).
            tilt_rps: tilt speed, rad/s (> 0).

        Raises:
            ValueError: non-positive or non-finite speed.
            PtuError: the unit refused the speed (outside its speed limits).
            PtuTimeout: no answer.
        """
        for name, v in (("pan_rps", pan_rps), ("tilt_rps", tilt_rps)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v}")
        pan = max(1, round(pan_rps * ARCSEC_PER_RAD / self._res(0)))
        tilt = max(1, round(tilt_rps * ARCSEC_PER_RAD / self._res(1)))

        def blocking() -> None:
            self._command(f"PS{pan}", self.timeout_s)
            self._command(f"TS{tilt}", self.timeout_s)

        await self._run(blocking)

    async def stop(self) -> None:
        """Halt both axes (`H`).

        Raises:
            PtuError, PtuTimeout: as for any command.
        """
        await self._run(lambda: self._command("H", self.timeout_s))

    @property
    def resolution_rad(self) -> tuple[float, float]:
        """(pan, tilt) resolution in rad per encoder step, as read at open."""
        return self._res(0) / ARCSEC_PER_RAD, self._res(1) / ARCSEC_PER_RAD

    @property
    def limits_rad(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """((pan_min, pan_max), (tilt_min, tilt_max)) in rad, as read at open."""
        (plo, phi), (tlo, thi) = self._limits_steps
        return (self._to_rad(plo, 0), self._to_rad(phi, 0)), (self._to_rad(tlo, 1), self._to_rad(thi, 1))

    async def __aenter__(self) -> FlirPanTilt:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # --- conversions ---

    def _res(self, axis: int) -> float:
        r = self._res_arcsec[axis]
        if r <= 0:
            raise PtuError("pan/tilt unit not open", port=self.port)
        return r

    def _to_steps(self, angle_rad: float, axis: int) -> int:
        return round(angle_rad * ARCSEC_PER_RAD / self._res(axis))

    def _to_rad(self, steps: int, axis: int) -> float:
        return steps * self._res(axis) / ARCSEC_PER_RAD

    # --- blocking part (worker thread only) ---

    async def _run(self, fn: Callable[[], T]) -> T:
        if self._executor is None:
            raise PtuError("pan/tilt unit not open", port=self.port)
        return await asyncio.get_running_loop().run_in_executor(self._executor, fn)

    @staticmethod
    def _left(deadline: float) -> float:
        return max(deadline - time.monotonic(), 1e-3)

    def _open_blocking(self) -> None:
        try:
            self._serial = serial.Serial(self.port, self.baudrate, timeout=self.timeout_s, write_timeout=self.timeout_s)
        except (serial.SerialException, OSError) as exc:
            raise PtuError(f"cannot open {self.port}: {exc}", port=self.port) from exc
        # Echo first: with echo on, the reply line starts with the echoed command.
        for cmd in ("ED", "FT", "I", "CI"):
            self._command(cmd, self.timeout_s)
        pr = self._float(self._command("PR", self.timeout_s), "PR")
        tr = self._float(self._command("TR", self.timeout_s), "TR")
        if not (pr > 0 and tr > 0):
            raise PtuError(f"implausible resolution pan={pr} tilt={tr} arc-s/step", port=self.port)
        self._res_arcsec = (pr, tr)
        lim = [self._int(self._command(c, self.timeout_s), c) for c in ("PN", "PX", "TN", "TX")]
        if not (lim[0] < lim[1] and lim[2] < lim[3]):
            raise PtuError(f"implausible limits {lim}", port=self.port)
        self._limits_steps = ((lim[0], lim[1]), (lim[2], lim[3]))

    def _readline(self, ser: serial.Serial, timeout_s: float) -> bytes | None:
        ser.timeout = timeout_s
        line = ser.read_until(b"\n")
        return line if line.endswith(b"\n") else None

    def _resync(self, ser: serial.Serial) -> None:
        """Discard late answers: query PR and read until its known answer (bounded by timeout_s)."""
        ser.reset_input_buffer()
        ser.write(b"PR ")
        expected = self._res_arcsec[0]
        deadline = time.monotonic() + self.timeout_s
        while True:
            line = self._readline(ser, self._left(deadline))
            if line is None:
                raise PtuTimeout(f"no answer from {self.port} while re-synchronising", port=self.port)
            text = line.decode("ascii", errors="replace").strip()
            if text.startswith("*"):
                try:
                    if abs(float(text[1:].split()[0]) - expected) < 1e-3:
                        self._out_of_step = False
                        return
                except (ValueError, IndexError):
                    pass
            if time.monotonic() >= deadline:
                raise PtuTimeout(f"{self.port} did not re-synchronise", port=self.port)

    def _command(self, cmd: str, timeout_s: float) -> str:
        """Send one command, return the text after `*`.

        Raises:
            PtuError: the unit answered `!` or something unexpected.
            PtuTimeout: no complete answer within timeout_s.
        """
        ser = self._serial
        if ser is None:
            raise PtuError("pan/tilt unit not open", port=self.port)
        try:
            if self._out_of_step and self._res_arcsec[0] > 0:
                self._resync(ser)
            ser.reset_input_buffer()
            ser.write(cmd.encode("ascii") + b" ")
            line = self._readline(ser, timeout_s)
        except serial.SerialException as exc:
            self._out_of_step = True
            raise PtuError(f"serial I/O error on {self.port}: {exc}", port=self.port, command=cmd) from exc
        if line is None:
            self._out_of_step = True
            raise PtuTimeout(f"no answer to {cmd!r} from {self.port} within {timeout_s:.2f} s", command=cmd)
        text = line.decode("ascii", errors="replace").strip()
        echo = cmd.upper()
        if text.upper().startswith(echo) and not text.startswith(("*", "!")):
            text = text[len(echo) :].strip()  # the unit still had echo on
        if text.startswith("*"):
            return text[1:].strip()
        if text.startswith("!"):
            raise PtuError(f"{cmd!r} refused: {text[1:].strip()}", command=cmd, reply=text)
        self._out_of_step = True
        raise PtuError(f"unexpected answer to {cmd!r}: {text!r}", command=cmd, reply=text)

    def _int(self, text: str, cmd: str) -> int:
        try:
            return int(text.split()[-1])
        except (ValueError, IndexError) as exc:
            raise PtuError(f"answer to {cmd!r} is not an integer: {text!r}", command=cmd, reply=text) from exc

    def _float(self, text: str, cmd: str) -> float:
        try:
            return float(text.split()[0])
        except (ValueError, IndexError) as exc:
            raise PtuError(f"answer to {cmd!r} is not a number: {text!r}", command=cmd, reply=text) from exc
