"""Periodic telemetry to the MCAP recorder: robot joints, PLC I/O and transforms, rate-limited per topic.

The daemon calls `Telemetry.tick(daemon)` once per loop tick (or `Telemetry.update(...)` with explicit values).
Every recorder method used here only enqueues (a full queue is a counted drop), and the work per tick is a few
comparisons plus, at the tf rate, one nominal forward kinematics (six 4x4 products): nothing here blocks the
loop. A recording problem never raises into the loop either: it is counted in `stats()` and logged once.

Topics (docs/recording.md):
- `/robot/joints` at `joints_hz` (default 50 Hz), only for a fresh arm sample (a new controller timestamp): a
  dead link records nothing rather than repeating the last sample.
- `/plc/io` when a register other than the two heartbeats changes, and at least at `plc_min_hz` (default 2 Hz).
  The heartbeats are excluded from "change" because the PLC's moves at least every 100 ms: counting it would
  turn "on change" into a steady 10 Hz stream.
- `/tf` at `tf_hz` (default 10 Hz): `world -> base_link` (identity: the world frame is the robot base frame),
  `base_link -> flange` (nominal forward kinematics of the joint angles) and `flange -> tool0` (the tool
  juncture, the blade tip centre). The ceiling cameras are uncalibrated by design (camera-space manipulation
  never knows their poses), so no camera frames are published.

A state change (the `state` argument differs from the last tick's) records all three at once, so every
transition has a fresh snapshot beside it; the periodic schedule is not shifted by it.

`scene_from(corner, gap, recorder)` builds (and, given a recorder, publishes) `/vision/scene` from
`cellctl.vision.stack` results; `attach_log_handler(recorder)` mirrors warning-and-above log records to `/log`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from cellctl import logs
from cellctl.csm.kinematics import DhParams, dh_for, forward
from cellctl.recording.recorder import RecorderLogHandler
from cellctl.ur_modes import ROBOT_MODES, SAFETY_MODES
from cellctl.vision.stack import Corner, Gap, gap_frame

if TYPE_CHECKING:
    from drivers.plc.interface import PlcInputs, PlcOutputs
    from drivers.robot.interface import ArmState

__all__ = ["BASE_FRAME", "FLANGE_FRAME", "TOOL_FRAME", "Telemetry", "attach_log_handler", "scene_from"]

FloatArray = NDArray[np.float64]

WORLD_FRAME = "world"
BASE_FRAME = "base_link"
FLANGE_FRAME = "flange"  # the recorder's `tool` scene entity is frame-locked to this name
TOOL_FRAME = "tool0"

TOOL_DI_SHIFT = 16  # tool digital inputs are bits 16-17 of the UR digital input word

_log = logs.get_logger("cellctl.telemetry")


def _period_ns(hz: float, name: str) -> int:
    """Period in ns of a rate; 0 Hz disables the topic (period 0 means "never")."""
    if isinstance(hz, bool) or not isinstance(hz, int | float) or not math.isfinite(hz) or hz < 0:
        raise ValueError(f"{name} must be a finite rate >= 0 Hz (0 disables), not {hz!r}")
    return 0 if hz == 0 else max(1, round(1e9 / hz))


class _Schedule:
    """A fixed-rate schedule on a monotonic clock: due every period, without bursts after a stall."""

    def __init__(self, period_ns: int) -> None:
        self.period_ns = period_ns
        self.due_ns: int | None = None  # None: due now (first sample)

    def due(self, now_ns: int) -> bool:
        return self.period_ns > 0 and (self.due_ns is None or now_ns >= self.due_ns)

    def advance(self, now_ns: int) -> None:
        """After a periodic sample: next due one period later; after a stall, one period from now."""
        nxt = (now_ns if self.due_ns is None else self.due_ns) + self.period_ns
        self.due_ns = nxt if nxt > now_ns else now_ns + self.period_ns

    def restart(self, now_ns: int) -> None:
        """After an out-of-schedule sample that counts as one (a PLC change): next due one period from now."""
        self.due_ns = now_ns + self.period_ns


def mode_text(arm: ArmState) -> str:
    """The arm's robot and safety modes as text, plus its stop and program flags (`RUNNING NORMAL program`)."""
    parts = [
        ROBOT_MODES.get(int(arm.robot_mode), f"robot_mode_{arm.robot_mode}"),
        SAFETY_MODES.get(int(arm.safety_mode), f"safety_mode_{arm.safety_mode}"),
    ]
    if arm.program_running:
        parts.append("program")
    if arm.protective_stopped:
        parts.append("protective_stop")
    if arm.emergency_stopped:
        parts.append("emergency_stop")
    return " ".join(parts)


def plc_registers(
    inputs: PlcInputs, outputs: PlcOutputs | None, cell_heartbeat: int = 0
) -> tuple[list[int], list[int]]:
    """The register words (0..3 PLC -> cell, 100..105 cell -> PLC, DESIGN.md map) of a decoded sample.

    The driver keeps the cell heartbeat to itself; `cell_heartbeat` is whatever the caller knows of it.
    """
    plc_to_cell = [int(inputs.commands), int(inputs.status), int(inputs.heartbeat), int(inputs.recipe)]
    if outputs is None:
        return plc_to_cell, []
    cell_to_plc = [
        int(outputs.state_code),
        int(outputs.fault_code),
        int(outputs.status),
        int(cell_heartbeat) & 0xFFFF,
        int(outputs.groups_delivered),
        int(outputs.last_cycle_ms),
    ]
    return plc_to_cell, cell_to_plc


def _plc_key(plc_to_cell: Sequence[int], cell_to_plc: Sequence[int]) -> tuple[int, ...]:
    # Both heartbeats (register 2 and 103) left out: they change all the time by design.
    return (*plc_to_cell[:2], *plc_to_cell[3:], *cell_to_plc[:3], *cell_to_plc[4:])


class Telemetry:
    """Rate-limited robot, PLC and transform telemetry from the daemon's loop tick to the recorder.

    Args:
        recorder: a `cellctl.recording.recorder.Recorder` (anything with its `joints`, `plc_io` and
            `transforms` methods).
        dh: nominal DH table for the flange transform (default: the UR10e's).
        T_flange_tool0: flange -> tool0 4x4 (default: a translation to the tool juncture (0, 0, 0.25) m).
        joints_hz: `/robot/joints` rate, Hz (0 disables).
        tf_hz: `/tf` rate, Hz (0 disables).
        plc_min_hz: `/plc/io` minimum rate besides every change, Hz (0: on change only).
        clock_ns: monotonic clock for the schedules, ns (tests step it by hand).

    Raises:
        ValueError: a negative or non-finite rate, or a T_flange_tool0 that is not a finite 4x4.
    """

    def __init__(
        self,
        recorder: Any,
        *,
        dh: DhParams | None = None,
        T_flange_tool0: FloatArray | Sequence[Sequence[float]] | None = None,
        joints_hz: float = 50.0,
        tf_hz: float = 10.0,
        plc_min_hz: float = 2.0,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.recorder = recorder
        self.dh = dh if dh is not None else dh_for("ur10e")
        if T_flange_tool0 is None:
            T = np.eye(4)
            T[2, 3] = 0.25
        else:
            T = np.asarray(T_flange_tool0, dtype=float)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise ValueError(f"T_flange_tool0 must be a finite 4x4 transform, got shape {T.shape}")
        self.T_flange_tool0 = T
        self._joints = _Schedule(_period_ns(joints_hz, "joints_hz"))
        self._tf = _Schedule(_period_ns(tf_hz, "tf_hz"))
        self._plc = _Schedule(_period_ns(plc_min_hz, "plc_min_hz"))
        self._clock_ns = clock_ns
        self._last_arm_t_s: float | None = None
        self._last_plc_key: tuple[int, ...] | None = None
        self._last_state: Any = None
        self.counts: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()

    @classmethod
    def from_settings(cls, recorder: Any, settings: Any, **kw: Any) -> Telemetry:
        """From the daemon's settings: `robot.model` for the DH table, `tool.juncture_m` for tool0.

        Args:
            recorder: the recorder.
            settings: `cellctl.settings.Settings`.
            **kw: rates and clock, as for the constructor.
        """
        T = np.eye(4)
        T[:3, 3] = np.asarray(settings.tool.juncture_m, dtype=float)
        return cls(recorder, dh=dh_for(settings.robot.model), T_flange_tool0=T, **kw)

    # --- the tick ---------------------------------------------------------------------------------------------

    def tick(self, daemon: Any) -> None:
        """Sample what the daemon knows (robot state, PLC inputs and outputs, state) and record what is due."""
        arm = None
        try:
            arm = daemon.devices.robot.state()
        except Exception:  # no link yet (boot) or lost: nothing to record, the fault path reports it
            arm = None
        plc = daemon.devices.plc
        outputs = None
        try:
            outputs = plc.outputs()
        except Exception:
            outputs = None
        # The Modbus driver keeps its cell heartbeat private; a driver that exposes it gets it recorded.
        hb = getattr(plc, "output_heartbeat", 0)
        self.update(
            arm=arm,
            plc_inputs=daemon.plc_inputs,
            plc_outputs=outputs,
            state=daemon.state,
            cell_heartbeat=hb if isinstance(hb, int) else 0,
        )

    def update(
        self,
        *,
        arm: ArmState | None = None,
        plc_inputs: PlcInputs | None = None,
        plc_outputs: PlcOutputs | None = None,
        state: Any = None,
        cell_heartbeat: int = 0,
    ) -> None:
        """Record whatever is due from explicit values (None: not known this tick, nothing recorded for it).

        Args:
            arm: the latest robot sample.
            plc_inputs: the latest PLC sample (None while the link is down).
            plc_outputs: the outputs the driver writes.
            state: the cell's state; a change records every topic at once.
            cell_heartbeat: the driver's cell heartbeat, if known.
        """
        now = self._clock_ns()
        forced = state is not None and state != self._last_state
        if state is not None:
            self._last_state = state
        if arm is not None:
            self._guard("joints", self._joints_due, arm, now, forced)
            self._guard("tf", self._tf_due, arm, now, forced)
        if plc_inputs is not None:
            self._guard("plc_io", self._plc_due, plc_inputs, plc_outputs, cell_heartbeat, now, forced)

    def _guard(self, topic: str, fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except Exception as exc:
            self.errors[topic] += 1
            if self.errors[topic] == 1:  # once per topic: a broken sample type would otherwise log at 50 Hz
                _log.warning("telemetry cannot record", topic=topic, error=repr(exc))

    def _joints_due(self, arm: ArmState, now: int, forced: bool) -> None:
        periodic = self._joints.due(now)
        if not (periodic or forced):
            return
        t_s = float(arm.t_s)
        if t_s == self._last_arm_t_s and not forced:
            return  # no new sample since the last record: wait for one (the slot stays due)
        di = int(arm.digital_in_bits)
        self.recorder.joints(
            [float(v) for v in arm.q],
            qd_rps=[float(v) for v in arm.qd],
            tcp_pose=[float(v) for v in arm.tcp_pose],
            digital_out=int(arm.digital_out_bits),
            digital_in=di,
            tool_digital_in=(di >> TOOL_DI_SHIFT) & 0b11,
            mode=mode_text(arm),
        )
        self._last_arm_t_s = t_s
        self.counts["joints"] += 1
        if periodic:
            self._joints.advance(now)

    def _tf_due(self, arm: ArmState, now: int, forced: bool) -> None:
        periodic = self._tf.due(now)
        if not (periodic or forced):
            return
        self.recorder.transforms(self.transforms_for(arm.q))
        self.counts["tf"] += 1
        if periodic:
            self._tf.advance(now)

    def _plc_due(
        self, inputs: PlcInputs, outputs: PlcOutputs | None, cell_heartbeat: int, now: int, forced: bool
    ) -> None:
        plc_to_cell, cell_to_plc = plc_registers(inputs, outputs, cell_heartbeat)
        key = _plc_key(plc_to_cell, cell_to_plc)
        changed = key != self._last_plc_key
        periodic = self._plc.due(now)
        if not (changed or periodic or forced):
            return
        self.recorder.plc_io(plc_to_cell, cell_to_plc)
        self._last_plc_key = key
        self.counts["plc_io"] += 1
        if self._plc.period_ns > 0:
            self._plc.restart(now)  # "at least every period": counted from the last record, whatever caused it

    def transforms_for(self, q: FloatArray | Sequence[float]) -> list[tuple[str, str, FloatArray]]:
        """`/tf` items for joint angles q: world -> base_link -> flange (nominal FK) -> tool0.

        Raises:
            ValueError: q is not 6 finite angles.
        """
        qa = np.asarray(q, dtype=float)
        if qa.shape != (6,) or not np.all(np.isfinite(qa)):
            raise ValueError(f"q must be 6 finite joint angles, got {qa!r}")
        return [
            (WORLD_FRAME, BASE_FRAME, np.eye(4)),
            (BASE_FRAME, FLANGE_FRAME, forward(self.dh, qa)),
            (FLANGE_FRAME, TOOL_FRAME, self.T_flange_tool0),
        ]

    def stats(self) -> dict[str, dict[str, int]]:
        """Messages handed to the recorder per topic (`recorded`) and samples that could not be (`errors`)."""
        return {"recorded": dict(self.counts), "errors": dict(self.errors)}


# --- /vision/scene --------------------------------------------------------------------------------------------


def _vec(v: Any, n: int, what: str) -> FloatArray:
    a = np.asarray(v, dtype=float)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be {n} finite numbers, got {np.asarray(v)!r}")
    return a


def _unit(v: Any, what: str) -> FloatArray:
    a = _vec(v, 3, what)
    n = float(np.linalg.norm(a))
    if n < 1e-9:
        raise ValueError(f"{what} must not be zero")
    return a / n


def scene_from(
    corner: Corner | None,
    gap: Gap | None = None,
    recorder: Any = None,
    *,
    plane_size_m: float = 0.3,
    tool: bool = True,
    t_ns: int | None = None,
) -> dict[str, Any]:
    """`/vision/scene` from a fitted corner and a located gap; published when a recorder is given.

    The three faces become square slabs `plane/front|side|top` of side `plane_size_m`, each centred half a side
    from the corner along the face's two edges (so they lie on the stack, not across the corner); the corner is
    a sphere with its three outward normals as arrows; the gap is its mouth outline (width along the front edge,
    height along the top normal) with the insertion arrow. A new corner without a gap deletes the previous gap
    (it belonged to the previous group). `tool` also publishes the finger, frame-locked to `flange`.

    Args:
        corner: `cellctl.vision.stack.fit_corner` result, or None.
        gap: `cellctl.vision.stack.locate_gap` / `rough_gap` result, or None.
        recorder: the recorder to publish to (None: only build).
        plane_size_m: side of the drawn face patches, m.
        tool: publish the tool entity too.
        t_ns: event time (default: when handed over).

    Returns:
        The keyword arguments given to `Recorder.scene` (plain lists).

    Raises:
        ValueError: non-finite or misshapen corner / gap values, or a plane size <= 0.
    """
    if not (math.isfinite(plane_size_m) and plane_size_m > 0):
        raise ValueError(f"plane_size_m must be > 0, not {plane_size_m!r}")
    planes: dict[str, Any] = {}
    corner_spec: tuple[list[float], list[list[float]]] | None = None
    deletions: list[str] = []
    along: FloatArray | None = None
    if corner is not None:
        p = _vec(corner.point, 3, "corner.point")
        normals = np.asarray(corner.normals, dtype=float)
        edges = np.asarray(corner.edges, dtype=float)
        if normals.shape != (3, 3) or edges.shape != (3, 3):
            raise ValueError(f"corner normals and edges must be (3, 3), got {normals.shape} and {edges.shape}")
        n = [_unit(normals[i], f"corner.normals[{i}]") for i in range(3)]
        e = [_unit(edges[i], f"corner.edges[{i}]") for i in range(3)]
        half = plane_size_m / 2
        # Face spans: front by (front-top edge, down edge), side by (side-top edge, down), top by the two top edges.
        spans = {"front": (e[0], e[2]), "side": (e[1], e[2]), "top": (e[0], e[1])}
        for i, name in enumerate(("front", "side", "top")):
            a, b = spans[name]
            centre = p + half * a + half * b
            planes[name] = (centre.tolist(), n[i].tolist(), [plane_size_m, plane_size_m])
        corner_spec = (p.tolist(), [v.tolist() for v in n])
        along = gap_frame(corner)[0]
        if gap is None:
            deletions.append("gap")
    gap_spec: dict[str, Any] | None = None
    if gap is not None:
        width, height = float(gap.width_m), float(gap.height_m)
        if not (math.isfinite(width) and width > 0 and math.isfinite(height) and height > 0):
            raise ValueError(f"gap width and height must be finite and > 0, got {width!r} and {height!r}")
        gap_spec = {
            "center_m": _vec(gap.centre, 3, "gap.centre").tolist(),
            "direction": _unit(gap.insertion_dir, "gap.insertion_dir").tolist(),
            "width_m": width,
            "height_m": height,
        }
        if along is not None:
            gap_spec["along"] = along.tolist()
    spec: dict[str, Any] = {
        "planes": planes or None,
        "corner": corner_spec,
        "gap": gap_spec,
        "tool": bool(tool),
        "deletions": deletions,
    }
    if recorder is not None:
        recorder.scene(**spec, t_ns=t_ns)
    return spec


# --- /log -----------------------------------------------------------------------------------------------------


class _GuardedLogHandler(RecorderLogHandler):
    """`RecorderLogHandler` that drops records raised while it is handing one over (the recorder's own warning
    about a failed hand-over would otherwise come straight back into it)."""

    def __init__(self, recorder: Any, level: int = logging.WARNING) -> None:
        super().__init__(recorder, level)
        self._inside = threading.local()

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(self._inside, "busy", False):
            return
        self._inside.busy = True
        try:
            super().emit(record)
        finally:
            self._inside.busy = False


def attach_log_handler(
    recorder: Any, *, level: int = logging.WARNING, logger: logging.Logger | None = None
) -> RecorderLogHandler:
    """Mirror log records at `level` and above (structlog included) to `/log`; returns the handler.

    Attach after `cellctl.logs.configure`, which replaces the root logger's handlers. The logger's own level
    (`logging.level`, info by default) still filters first; it is left alone so stdout does not change.
    Idempotent per recorder and logger: a second call returns the handler already attached. Remove it with
    `logger.removeHandler(handler)` when the recorder closes.

    Args:
        recorder: the recorder.
        level: lowest stdlib level mirrored.
        logger: where to attach (default: the root logger, which structlog routes through).
    """
    target = logger if logger is not None else logging.getLogger()
    for h in target.handlers:
        if isinstance(h, RecorderLogHandler) and h.recorder is recorder:
            return h
    handler = _GuardedLogHandler(recorder, level)
    target.addHandler(handler)
    return handler
