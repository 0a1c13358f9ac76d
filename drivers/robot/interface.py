"""The robot arm as the cell sees it: a UR-class arm with asynchronous motions and the latest state sample."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# UR enum values the cell looks at (robot_mode, safety_mode)
ROBOT_MODE_POWER_OFF = 3
ROBOT_MODE_POWER_ON = 4
ROBOT_MODE_IDLE = 5
ROBOT_MODE_RUNNING = 7
SAFETY_MODE_NORMAL = 1
SAFETY_MODE_PROTECTIVE_STOP = 3

TOOL_DI_BIT0 = 16
"""Tool digital inputs/outputs are bits 16-17 of the digital bit words; standard 0-7, configurable 8-15."""


@dataclass(frozen=True)
class ArmState:
    """One state sample of the arm, as the controller reports it.

    Attributes:
        t_s: controller timestamp, s.
        q: joint angles (6,), rad (exact).
        qd: joint speeds (6,), rad/s.
        tcp_pose: TCP pose [x, y, z, rx, ry, rz] (m, axis-angle rad) through the controller's NOMINAL model.
        tcp_force: TCP wrench (6,), N and N m.
        robot_mode: UR robot mode (7 = RUNNING).
        safety_mode: UR safety mode (1 = NORMAL, 3 = PROTECTIVE_STOP).
        protective_stopped: the safety controller holds a protective stop.
        emergency_stopped: an emergency stop is active.
        program_running: the control program (script) is running: motions can be commanded.
        digital_out_bits: standard DO 0-7, configurable DO 8-15, tool DO 16-17.
        digital_in_bits: standard DI 0-7, configurable DI 8-15, tool DI 16-17.
    """

    t_s: float
    q: FloatArray
    qd: FloatArray
    tcp_pose: FloatArray
    tcp_force: FloatArray
    robot_mode: int
    safety_mode: int
    protective_stopped: bool
    emergency_stopped: bool
    program_running: bool
    digital_out_bits: int
    digital_in_bits: int

    def digital_out(self, index: int) -> bool:
        """Digital output `index` (0-7 standard, 8-15 configurable, 16-17 tool)."""
        return bool((self.digital_out_bits >> index) & 1)

    def tool_digital_in(self, index: int) -> bool:
        """Tool digital input 0 or 1.

        Raises:
            ValueError: index outside 0..1.
        """
        if index not in (0, 1):
            raise ValueError(f"tool digital input index must be 0 or 1, got {index}")
        return bool((self.digital_in_bits >> (TOOL_DI_BIT0 + index)) & 1)

    @property
    def ready(self) -> bool:
        """Running, normal safety and the program running: a motion can be commanded."""
        return (
            self.robot_mode == ROBOT_MODE_RUNNING
            and self.safety_mode == SAFETY_MODE_NORMAL
            and not self.emergency_stopped
            and self.program_running
        )


@dataclass(frozen=True)
class PathMove:
    """One move of a blended path (`RobotArm.move_path`).

    Attributes:
        kind: "joint" (a movej to q) or "linear" (a movel to q's forward kinematics through the controller's model).
        q: the move's target joint angles (6,), rad.
        speed: rad/s (joint: leading axis) or m/s (linear: the tool).
        accel: rad/s^2 or m/s^2.
        blend_m: blend radius at q, m: once the tool is within it the arm turns into the next move instead of
            stopping at q; the blend stays within it of q. 0 for a stop at q; the last move's must be 0.
    """

    kind: str
    q: tuple[float, ...]
    speed: float
    accel: float
    blend_m: float = 0.0


@runtime_checkable
class RobotArm(Protocol):
    """UR-class arm. Motions are asynchronous; `state()` returns the latest sample without I/O.

    Every method raises `cellctl.faults` classes: `RobotLinkLost`, `RobotNotReady`, `RobotMotionFailed`,
    `ProtectiveStop`, `EmergencyStop`; bad arguments raise `ValueError`.
    """

    async def connect(self) -> None:
        """Connect (a no-op when connected; after a link loss the bounded reconnect)."""
        ...

    async def close(self) -> None:
        """Disconnect every link (the robot program keeps running on the controller)."""
        ...

    def state(self) -> ArmState:
        """The latest state sample (cheap, no I/O)."""
        ...

    async def move_joints(self, q: FloatArray, *, speed_rps: float, accel_rps2: float) -> None:
        """Joint move (leading axis at speed/accel) to q; returns when the arm is there."""
        ...

    async def move_linear(self, pose: FloatArray, *, speed_mps: float, accel_mps2: float) -> None:
        """Straight TCP move to a UR pose vector; returns when the arm is there."""
        ...

    async def move_path(self, moves: Sequence[PathMove]) -> None:
        """Consecutive moves as one motion, blended at waypoints with a blend radius; returns when the arm is at the
        last move's q. Stops, halts and faults as for a single move."""
        ...

    async def stop(self, decel_rps2: float = 2.0) -> None:
        """Stop any motion now (sent within milliseconds even while a move is awaited)."""
        ...

    async def set_digital_out(self, index: int, value: bool) -> None:
        """Set a digital output (0-7 standard, 8-15 configurable, 16-17 tool); returns once reported."""
        ...

    def tool_digital_in(self, index: int) -> bool:
        """Tool digital input 0 or 1 from the latest sample."""
        ...

    async def set_tcp(self, pose: FloatArray) -> None:
        """Set the active TCP offset (flange frame pose vector)."""
        ...

    async def recover_protective_stop(self) -> None:
        """Unlock a protective stop and restart the control program (only on an explicit request)."""
        ...

    async def power_on(self) -> None:
        """Power the arm on, release its brakes and start the control program (only on an explicit request).

        Refused (EmergencyStop / ProtectiveStop) while the safety system holds a stop: never overrides safety.
        """
        ...

    async def forward_kinematics(self, q: FloatArray) -> FloatArray:
        """The controller's TCP pose for joint angles q (its nominal model, active TCP)."""
        ...
