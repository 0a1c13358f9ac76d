"""A pan/tilt unit on a pseudo-terminal, speaking a subset of the FLIR (Directed Perception) PTU ASCII protocol.

The daemon opens `PtuSimulator.device_path` (or the optional symlink) with pyserial, exactly as it opens the
real unit's serial port. The world reads the true head angles through `pan_rad`, `tilt_rad` or `angles()`
(thread-safe) to cast the laser beams.

Framing. Commands are ASCII, case-insensitive, terminated by a delimiter (space, CR or LF). Every command gets
exactly one reply line terminated by CR LF: `*` (optionally followed by a value) on success, `! <reason>` on
error. With echo enabled (`EE`), the command and its delimiter are echoed before the reply. Baud rate and
parity are irrelevant on a pty.

Commands (P = pan axis, T = tilt axis; `<n>` a signed decimal integer; positions in encoder steps):

| command | meaning | terse reply | verbose reply |
|---|---|---|---|
| `PP<n>` `TP<n>` | absolute position target | `*` | `*` |
| `PP` `TP` | current position query | `* <n>` | `* Current Pan position is <n>` |
| `PO<n>` `TO<n>` | relative target, offset from the current destination | `*` | `*` |
| `PO` `TO` | destination minus current position | `* <n>` | `* Current Pan offset is <n>` |
| `PD` `TD` | destination (commanded) position query | `* <n>` | `* Destination Pan position is <n>` |
| `PS<n>` `TS<n>` | target speed, steps/s (> 0) | `*` | `*` |
| `PS` `TS` | target speed query | `* <n>` | `* Target Pan speed is <n> positions/sec` |
| `PA<n>` `TA<n>` | acceleration, steps/s^2 (> 0) | `*` | `*` |
| `PA` `TA` | acceleration query | `* <n>` | `* Pan acceleration is <n> positions/sec^2` |
| `PB<n>` `TB<n>` | base (start-up) speed, steps/s | `*` | `*` |
| `PB` `TB` | base speed query | `* <n>` | `* Current Pan base speed is <n> positions/sec` |
| `PR` `TR` | resolution query, arc-seconds per step | `* 185.1428` | `* 185.1428 seconds arc per Pan position` |
| `PN` `PX` `TN` `TX` | min / max position query | `* <n>` | `* Minimum Pan position is <n>` |
| `PL` `PU` `TL` `TU` | min / max speed query | `* <n>` | `* Maximum Pan speed is <n> positions/sec` |
| `A` | await: answers when both axes have arrived | `*` | `*` |
| `H` `HP` `HT` | halt both / pan / tilt (decelerate to rest) | `*` | `*` |
| `I` `S` | immediate (default) / slaved execution: in slaved mode position commands start on `A` | `*` | `*` |
| `CI` | position control mode (the only mode this unit has) | `*` | `*` |
| `FT` `FV` | terse / verbose feedback | `*` | `*` |
| `EE` `ED` | enable / disable echo | `*` | `*` |
| `R` | reset: both axes drive home (0) at the current speed | `!T!T!P!P*` | `!T!T!P!P*` |
| `V` | version | `* Pan-Tilt Controller v3.5.2 (cellctl twin)` | same |

Errors (same wording in both feedback modes, so terse mode only shortens successful answers):
`! Illegal command`, `! Illegal argument`, `! Maximum allowable Pan position is <n>`,
`! Minimum allowable Tilt position is <n>`, `! Maximum allowable Pan speed is <n>`,
`! Minimum allowable Pan speed is <n>`, `! Minimum allowable Pan acceleration is 1`.
A rejected command changes nothing. A position command that is refused leaves the axis where it is going.

Motion. Each axis starts and stops at once at speeds up to its base (start-up) speed and ramps at its
acceleration above it, up to its target speed (the PTU-D46 manual, section 4.4 and figure 4: "instantaneous
speed changes" below the base speed, trapezoidal acceleration above it), re-planned from its current position and
velocity when a new target arrives mid-move (`plan_move`, pure). Time is the twin's cell time: with `speed` X
the head moves X times faster in wall time.

Defaults (a PTU-E46-17 class unit): 185.1428 arc-s/step (0.0514 deg), pan -3090..3090 (+-159 deg),
tilt -1555..604 (-80..+31 deg), speed 1000 steps/s, base speed 1000 steps/s (the D46 manual's default: at the
default target speed a move runs at it from start to stop), acceleration 2000 steps/s^2, speed limits 10..2900
steps/s.
Feedback terse and echo disabled at power-up (the real unit powers up verbose with echo; clients send `FT ED`
anyway).

Angles: `pan_rad` positive is counter-clockwise seen from above (about +z of the unit's base); `tilt_rad`
positive raises the beam; (0, 0) points along the base's +x, horizontally.

Fault injection: `stall(duration_s)` (wall seconds): the controller drops every byte it receives and every
reply it would send for that long (motion already commanded continues), so the client sees no answer.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import select
import threading
import time
import tty
from dataclasses import dataclass

__all__ = [
    "ARCSEC_PER_RAD",
    "Phase",
    "PtuConfig",
    "PtuSimulator",
    "evaluate_move",
    "plan_move",
]

ARCSEC_PER_RAD = 180.0 * 3600.0 / math.pi
VERSION = "Pan-Tilt Controller v3.5.2 (cellctl twin)"
_EPS = 1e-9
#: Moves shorter than this (steps) are planned as none: far below the unit's resolution of one step.
MOVE_DEADBAND_STEPS = _EPS


# --- motion profile (pure) ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Phase:
    """One constant-acceleration piece of a motion profile; `v_start`, if given, is the velocity the axis jumps
    to as the piece begins (speeds up to the base speed are reached at once, `plan_move`)."""

    duration_s: float
    accel: float
    v_start: float | None = None


def plan_move(p0: float, v0: float, p1: float, vmax: float, amax: float, vbase: float = 0.0) -> tuple[Phase, ...]:
    """Time-optimal profile from position p0 with velocity v0 to rest at p1.

    Units are arbitrary but consistent (steps, steps/s, steps/s^2). Speeds up to the base (start-up) speed
    `vbase` change at once (the unit starts and stops there instantly); above it the axis accelerates and
    decelerates at `amax` (trapezoidal), as the PTU-D46 manual's figure 4 shows. If the axis moves away from the
    target, or too fast to come down to the base speed before it, it first brakes to the base speed and then
    starts a fresh profile from there. With `vbase` 0 this is the plain trapezoid from and to rest.

    Args:
        p0: start position.
        v0: start velocity.
        p1: target position.
        vmax: speed limit (> 0); a start speed above it is braked down to it.
        amax: acceleration limit (> 0).
        vbase: base speed (>= 0); above vmax it counts as vmax.

    Raises:
        ValueError: vmax or amax not positive, vbase negative.
    """
    if not (vmax > 0 and amax > 0 and vbase >= 0):
        raise ValueError(f"vmax and amax must be positive and vbase non-negative, got {vmax}, {amax}, {vbase}")
    vb = min(vbase, vmax)
    d = p1 - p0
    if abs(d) < _EPS and (abs(v0) < _EPS or abs(v0) <= vb):
        return ()
    s = 1.0 if d > 0 else -1.0
    if abs(d) < _EPS:
        s = 1.0 if v0 < 0 else -1.0  # at the target but moving: brake, then come back (handled below)
    jump: float | None = None
    u = v0 * s  # speed toward the target
    if vb > 0 and abs(v0) <= vb:
        u, jump = vb, s * vb  # any speed up to the base speed at once: start at it, toward the target
    dist = abs(d)
    stop_dist = (u * u - vb * vb) / (2 * amax) if u > vb else 0.0
    if u < -_EPS or stop_dist > dist + _EPS:
        # Moving away or overshooting: brake to the base speed (rest) first, then plan from that point.
        t_brake = (abs(v0) - vb) / amax
        brake = Phase(t_brake, -math.copysign(amax, v0))
        p_stop = p0 + (v0 + math.copysign(vb, v0)) * t_brake / 2
        return (brake, *plan_move(p_stop, math.copysign(vb, v0), p1, vmax, amax, vbase))
    u = max(u, 0.0)
    phases: list[Phase] = []
    if u > vmax:
        # Too fast: slow to vmax, then cruise and brake (stop_dist <= dist guarantees room).
        t = (u - vmax) / amax
        phases.append(Phase(t, -s * amax))
        dist -= (u * u - vmax * vmax) / (2 * amax)
        u = vmax
    d_full = (vmax * vmax - u * u) / (2 * amax) + (vmax * vmax - vb * vb) / (2 * amax)
    if d_full <= dist:
        t_acc = (vmax - u) / amax
        t_cruise = (dist - d_full) / vmax
        t_dec = (vmax - vb) / amax
        phases += [Phase(t_acc, s * amax), Phase(t_cruise, 0.0), Phase(t_dec, -s * amax)]
    else:
        # Triangle: peak speed vp from vp^2 - u^2 = 2 a x1 and vp^2 - vb^2 = 2 a (dist - x1).
        vp = math.sqrt(amax * dist + (u * u + vb * vb) / 2)
        phases += [Phase((vp - u) / amax, s * amax), Phase((vp - vb) / amax, -s * amax)]
    kept = [p for p in phases if p.duration_s > 0]
    if jump is not None and kept:
        kept[0] = Phase(kept[0].duration_s, kept[0].accel, jump)
    return tuple(kept)


def evaluate_move(p0: float, v0: float, phases: tuple[Phase, ...], t: float) -> tuple[float, float]:
    """Position and velocity at time t (from the profile start) of a profile from `plan_move`.

    Past the last phase the axis rests where the profile ends (from the base speed it stops at once).
    """
    p, v = p0, v0
    remaining = max(t, 0.0)
    for ph in phases:
        if ph.v_start is not None:
            v = ph.v_start
        dt = min(remaining, ph.duration_s)
        p += v * dt + 0.5 * ph.accel * dt * dt
        v += ph.accel * dt
        remaining -= dt
        if remaining <= 0:
            return p, v
    return p, 0.0  # the profile ends at rest; drop the rounding residue


def move_duration(phases: tuple[Phase, ...]) -> float:
    """Total duration of a profile."""
    return sum(p.duration_s for p in phases)


# --- configuration --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PtuConfig:
    """Static properties of the simulated unit (encoder steps; steps/s; steps/s^2)."""

    pan_resolution_arcsec: float = 185.1428
    tilt_resolution_arcsec: float = 185.1428
    pan_min_steps: int = -3090
    pan_max_steps: int = 3090
    tilt_min_steps: int = -1555
    tilt_max_steps: int = 604
    speed_min_sps: int = 10
    speed_max_sps: int = 2900
    speed_sps: int = 1000
    accel_sps2: int = 2000
    base_sps: int = 1000  # start-up speed: reached at once, no ramp below it (PTU-D46 manual: default 1000)


class _Axis:
    """One axis: a profile from (p0, v0) starting at cell time t0. Not thread-safe: the simulator locks."""

    def __init__(self, name: str, lo: int, hi: int, res_arcsec: float, speed: int, accel: int, base: int = 0) -> None:
        self.name = name
        self.lo, self.hi = lo, hi
        self.res_arcsec = res_arcsec
        self.speed = speed
        self.accel = accel
        self.base = base
        self.p0 = 0.0
        self.v0 = 0.0
        self.t0 = 0.0
        self.phases: tuple[Phase, ...] = ()
        self.dest = 0  # commanded destination, steps
        self.pending: int | None = None  # slaved mode: destination waiting for `A`

    def state(self, t: float) -> tuple[float, float]:
        return evaluate_move(self.p0, self.v0, self.phases, t - self.t0)

    def arrival(self) -> float:
        return self.t0 + move_duration(self.phases)

    def go(self, t: float, dest: float) -> None:
        p, v = self.state(t)
        self.p0, self.v0, self.t0 = p, v, t
        self.phases = plan_move(p, v, dest, float(self.speed), float(self.accel), float(self.base))

    def halt(self, t: float) -> None:
        p, v = self.state(t)
        self.p0, self.v0, self.t0 = p, v, t
        # Down to the base speed at the acceleration, from there to rest at once.
        above = abs(v) - min(float(self.base), float(self.speed))
        self.phases = (Phase(above / self.accel, -math.copysign(self.accel, v)),) if above > _EPS else ()
        stop, _ = evaluate_move(p, v, self.phases, math.inf)
        self.dest = round(stop)
        self.pending = None


_CMD = re.compile(r"^([PT])([PODSABRNXLU])(.*)$")
_AXIS_NAME = {"P": "Pan", "T": "Tilt"}


class PtuSimulator:
    """The pan/tilt unit served on a pseudo-terminal.

    Args:
        speed: time scale (twin --speed): motions run this many times faster than in cell time.
        config: the unit's static properties.
        link_path: if given, a symlink to the pty slave is created there (and removed on close).
        terse: initial feedback mode (the client sends `FT` anyway).
        echo: initial echo mode (the client sends `ED` anyway).

    Use as a context manager, or call `start()` and `close()`.
    """

    def __init__(
        self,
        *,
        speed: float = 1.0,
        config: PtuConfig | None = None,
        link_path: str | None = None,
        terse: bool = True,
        echo: bool = False,
    ) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed}")
        self.speed = float(speed)
        self.config = config or PtuConfig()
        self.link_path = link_path
        self._terse = terse
        self._echo = echo
        self._slaved = False
        c = self.config
        motion = (c.speed_sps, c.accel_sps2, c.base_sps)
        self._axes = {
            "P": _Axis("Pan", c.pan_min_steps, c.pan_max_steps, c.pan_resolution_arcsec, *motion),
            "T": _Axis("Tilt", c.tilt_min_steps, c.tilt_max_steps, c.tilt_resolution_arcsec, *motion),
        }
        self._lock = threading.Lock()
        self._stall_until = 0.0
        self._t_start = time.monotonic()
        self._master: int | None = None
        self._slave: int | None = None
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._device_path = ""
        self.commands_seen = 0

    # --- lifecycle ---

    def start(self) -> PtuSimulator:
        """Open the pty and start answering. Returns self."""
        if self._thread is not None:
            raise RuntimeError("PtuSimulator already started")
        master, slave = os.openpty()
        # Raw slave: no line discipline, so the unit's replies are never echoed back into its own input.
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._device_path = os.ttyname(slave)
        self._wake_r, self._wake_w = os.pipe()
        if self.link_path:
            if os.path.islink(self.link_path):
                os.unlink(self.link_path)
            os.symlink(self._device_path, self.link_path)
        self._thread = threading.Thread(target=self._serve, name="ptu-sim", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop answering, close the pty and remove the symlink. Idempotent."""
        self._stop.set()
        if self._wake_w is not None:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"x")
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for name in ("_master", "_slave", "_wake_r", "_wake_w"):
            fd = getattr(self, name)
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
                setattr(self, name, None)
        if self.link_path and os.path.islink(self.link_path):
            with contextlib.suppress(OSError):
                os.unlink(self.link_path)

    def __enter__(self) -> PtuSimulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- what the world and tests read ---

    @property
    def device_path(self) -> str:
        """The pty slave path (e.g. /dev/pts/7) that a serial client opens."""
        if not self._device_path:
            raise RuntimeError("PtuSimulator not started")
        return self._device_path

    @property
    def port(self) -> str:
        """The path clients should open: the symlink if one was asked for, else the pty slave."""
        return self.link_path or self.device_path

    def cell_time_s(self) -> float:
        """The unit's clock in cell seconds (wall time since start x speed)."""
        return (time.monotonic() - self._t_start) * self.speed

    def steps(self) -> tuple[float, float]:
        """Current (pan, tilt) in encoder steps (continuous, not rounded)."""
        with self._lock:
            t = self.cell_time_s()
            return self._axes["P"].state(t)[0], self._axes["T"].state(t)[0]

    def angles(self) -> tuple[float, float]:
        """Current true (pan_rad, tilt_rad), sampled together."""
        p, t = self.steps()
        return (
            p * self.config.pan_resolution_arcsec / ARCSEC_PER_RAD,
            t * self.config.tilt_resolution_arcsec / ARCSEC_PER_RAD,
        )

    @property
    def pan_rad(self) -> float:
        """Current true pan angle, rad."""
        return self.angles()[0]

    @property
    def tilt_rad(self) -> float:
        """Current true tilt angle, rad."""
        return self.angles()[1]

    def axis_settings(self) -> dict[str, dict[str, int]]:
        """Per axis ("pan", "tilt") the configured speed_sps, accel_sps2, base_sps and destination steps."""
        with self._lock:
            return {
                a.name.lower(): {"speed_sps": a.speed, "accel_sps2": a.accel, "base_sps": a.base, "dest_steps": a.dest}
                for a in self._axes.values()
            }

    @property
    def moving(self) -> bool:
        """Whether either axis is still moving."""
        with self._lock:
            t = self.cell_time_s()
            return any(a.arrival() > t for a in self._axes.values())

    # --- fault injection ---

    def stall(self, duration_s: float) -> None:
        """Stop answering for duration_s wall seconds: input and replies are dropped (ptu_timeout)."""
        self._stall_until = max(self._stall_until, time.monotonic() + duration_s)

    def _stalled(self) -> bool:
        return time.monotonic() < self._stall_until

    # --- serving ---

    def _serve(self) -> None:
        assert self._master is not None and self._wake_r is not None
        buf = b""
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master, self._wake_r], [], [])
            except (OSError, ValueError):
                return
            if self._wake_r in ready or self._stop.is_set():
                return
            try:
                data = os.read(self._master, 4096)
            except BlockingIOError:
                continue
            except OSError:
                # EIO when no slave is open; the simulator keeps its own slave fd, so this is unexpected: back off.
                if self._stop.wait(0.05):
                    return
                continue
            if self._stalled():
                buf = b""
                continue
            buf += data
            while True:
                m = re.search(rb"[ \r\n]", buf)
                if m is None:
                    if len(buf) > 256:  # garbage without delimiters: the real unit's buffer overflows too
                        buf = b""
                        self._write(b"! Illegal command\r\n")
                    break
                token, delim, buf = buf[: m.start()], buf[m.start() : m.end()], buf[m.end() :]
                if not token:
                    continue
                echo = token + delim if self._echo else b""
                reply = self._execute(token.decode("ascii", errors="replace").upper())
                if reply is None:  # stopped while waiting
                    return
                self._write(echo + reply.encode("ascii") + b"\r\n")

    def _write(self, data: bytes) -> None:
        if self._stalled() or self._master is None:
            return
        # A full output buffer (nobody reading) drops the reply, like a UART overrun.
        with contextlib.suppress(OSError):
            os.write(self._master, data)

    def _ok(self, terse: str, verbose: str) -> str:
        return f"* {terse}" if self._terse else f"* {verbose}"

    def _execute(self, cmd: str) -> str | None:
        self.commands_seen += 1
        if cmd == "A":
            return self._await()
        if cmd == "R":
            with self._lock:
                t = self.cell_time_s()
                for a in self._axes.values():
                    a.dest = 0
                    a.pending = None
                    a.go(t, 0.0)
            return None if not self._wait_arrival() else "!T!T!P!P*"
        if cmd in ("H", "HP", "HT"):
            with self._lock:
                t = self.cell_time_s()
                for key in ("P", "T") if cmd == "H" else (cmd[1],):
                    self._axes[key].halt(t)
            return "*"
        simple = {"FT": ("_terse", True), "FV": ("_terse", False), "EE": ("_echo", True), "ED": ("_echo", False)}
        if cmd in simple:
            attr, flag = simple[cmd]
            setattr(self, attr, flag)
            return "*"
        if cmd in ("I", "S"):
            self._slaved = cmd == "S"
            return "*"
        if cmd == "CI":
            return "*"
        if cmd == "V":
            return f"* {VERSION}"
        m = _CMD.match(cmd)
        if m is None:
            return "! Illegal command"
        key, op, arg = m.groups()
        if arg == "":
            return self._query(key, op)
        if op not in "POSAB":
            return "! Illegal argument"
        try:
            number = int(arg)
        except ValueError:
            return "! Illegal argument"
        return self._set(key, op, number)

    def _query(self, key: str, op: str) -> str:
        ax = self._axes[key]
        name = _AXIS_NAME[key]
        with self._lock:
            pos = round(ax.state(self.cell_time_s())[0])
            dest = ax.pending if ax.pending is not None else ax.dest
        c = self.config
        answers = {
            "P": (pos, f"Current {name} position is {pos}"),
            "O": (dest - pos, f"Current {name} offset is {dest - pos}"),
            "D": (dest, f"Destination {name} position is {dest}"),
            "S": (ax.speed, f"Target {name} speed is {ax.speed} positions/sec"),
            "A": (ax.accel, f"{name} acceleration is {ax.accel} positions/sec^2"),
            "B": (ax.base, f"Current {name} base speed is {ax.base} positions/sec"),
            "R": (f"{ax.res_arcsec:.4f}", f"{ax.res_arcsec:.4f} seconds arc per {name} position"),
            "N": (ax.lo, f"Minimum {name} position is {ax.lo}"),
            "X": (ax.hi, f"Maximum {name} position is {ax.hi}"),
            "L": (c.speed_min_sps, f"Minimum {name} speed is {c.speed_min_sps} positions/sec"),
            "U": (c.speed_max_sps, f"Maximum {name} speed is {c.speed_max_sps} positions/sec"),
        }
        terse, verbose = answers[op]
        return self._ok(str(terse), verbose)

    def _set(self, key: str, op: str, value: int) -> str:
        ax = self._axes[key]
        name = _AXIS_NAME[key]
        c = self.config
        with self._lock:
            if op in "PO":
                base = ax.pending if ax.pending is not None else ax.dest
                dest = value if op == "P" else base + value
                if dest > ax.hi:
                    return f"! Maximum allowable {name} position is {ax.hi}"
                if dest < ax.lo:
                    return f"! Minimum allowable {name} position is {ax.lo}"
                if self._slaved:
                    ax.pending = dest
                else:
                    ax.dest = dest
                    ax.go(self.cell_time_s(), float(dest))
                return "*"
            if op in "SB":
                if value > c.speed_max_sps:
                    return f"! Maximum allowable {name} speed is {c.speed_max_sps}"
                if value < c.speed_min_sps:
                    return f"! Minimum allowable {name} speed is {c.speed_min_sps}"
                if op == "S":
                    ax.speed = value
                else:
                    ax.base = value
            else:
                if value < 1:
                    return f"! Minimum allowable {name} acceleration is 1"
                ax.accel = value
            # The new limits apply from now on: re-plan a move in progress.
            if ax.arrival() > self.cell_time_s():
                ax.go(self.cell_time_s(), float(ax.dest))
            return "*"

    def _await(self) -> str | None:
        with self._lock:
            t = self.cell_time_s()
            for ax in self._axes.values():
                if ax.pending is not None:
                    ax.dest = ax.pending
                    ax.pending = None
                    ax.go(t, float(ax.dest))
        return "*" if self._wait_arrival() else None

    def _wait_arrival(self) -> bool:
        """Block the command stream until both axes rest (as the real `A` does). False if stopped meanwhile."""
        while True:
            with self._lock:
                t = self.cell_time_s()
                remaining_cell = max(a.arrival() for a in self._axes.values()) - t
            if remaining_cell <= 0:
                return True
            if self._stop.wait(remaining_cell / self.speed + 1e-4):
                return False
