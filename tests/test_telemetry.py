"""Telemetry into a real Recorder, read back from the MCAP files: joints, PLC I/O, tf, /log and /vision/scene.

The loop is simulated: a hand-stepped monotonic clock advances 10 ms per tick (the daemon's default period), so
the rates are checked exactly without any wall time.
"""

from __future__ import annotations

import io
import itertools
import logging
import math
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from cellctl import logs
from cellctl.csm.kinematics import dh_for, forward
from cellctl.fsm import State
from cellctl.recording import topics as tp
from cellctl.recording.reader import iter_messages
from cellctl.recording.recorder import Recorder, RecorderLogHandler
from cellctl.telemetry import Telemetry, attach_log_handler, scene_from
from cellctl.vision.stack import Recipe, fit_corner, rough_gap
from drivers.plc.interface import PlcInputs, PlcOutputs
from drivers.robot.interface import ArmState

TICK_NS = 10_000_000  # 100 Hz loop
HOME_Q = np.array([0.0, -1.2, 1.6, -1.97, -1.57, 0.0])


class SteppedClock:
    """A monotonic ns clock the test advances by hand."""

    def __init__(self) -> None:
        self.t_ns = 1_000_000_000

    def __call__(self) -> int:
        return self.t_ns


def arm_at(tick: int, *, t_s: float | None = None, di: int = 0, do: int = 0) -> ArmState:
    """A synthetic sample whose joint 0 encodes the tick (so a recorded message names its tick)."""
    q = HOME_Q + np.array([1e-3 * tick, 0.01 * math.sin(tick / 20), 0.0, 0.0, 0.0, 0.002 * tick])
    return ArmState(
        t_s=0.002 * tick if t_s is None else t_s,
        q=q,
        qd=np.full(6, 0.1),
        tcp_pose=np.array([0.4, -0.2, 0.3, 0.0, 3.1, 0.0]),
        tcp_force=np.zeros(6),
        robot_mode=7,
        safety_mode=1,
        protective_stopped=False,
        emergency_stopped=False,
        program_running=True,
        digital_out_bits=do,
        digital_in_bits=di,
    )


def read(rec: Recorder, topic: str) -> list[Any]:
    files = rec.current_files
    assert files is not None
    return [m for m in iter_messages(files[0], topics=[topic])]


@pytest.fixture
def rec(tmp_path: Path) -> Iterator[Recorder]:
    r = Recorder(tmp_path, backend="thread", flush_period_s=0.1)
    yield r
    r.close()


def run_loop(rec: Recorder, ticks: int, *, plc_at: Any = None, state_at: Any = None, arm: Any = arm_at) -> Telemetry:
    clock = SteppedClock()
    tel = Telemetry(rec, dh=dh_for("ur10e"), clock_ns=clock)
    for k in range(ticks):
        inputs = plc_at(k) if plc_at else PlcInputs(safety_ok=True, pallet_present=True, heartbeat=k & 0xFFFF)
        outputs = PlcOutputs(state_code=2, ready=True, groups_delivered=3, last_cycle_ms=4200)
        tel.update(
            arm=arm(k),
            plc_inputs=inputs,
            plc_outputs=outputs,
            state=state_at(k) if state_at else State.IDLE,
            cell_heartbeat=k,
        )
        clock.t_ns += TICK_NS
    rec.close()
    return tel


def tick_of(q0: float) -> int:
    return round(q0 / 1e-3)


def test_joints_at_50_hz_with_values(rec: Recorder) -> None:
    tel = run_loop(rec, 200, arm=lambda k: arm_at(k, di=(1 << 16) | 0b101, do=0b110))
    msgs = read(rec, tp.ROBOT_JOINTS)
    assert tel.stats()["recorded"]["joints"] == len(msgs) == 100  # 2 s at 50 Hz
    ticks = [tick_of(m.decoded().q_rad[0]) for m in msgs]
    assert ticks == list(range(0, 200, 2))
    m = msgs[7].decoded()
    want = arm_at(14)
    np.testing.assert_allclose(m.q_rad, want.q, atol=1e-12)
    np.testing.assert_allclose(m.qd_rps, want.qd)
    np.testing.assert_allclose(m.tcp_pose, want.tcp_pose)
    assert (m.digital_out, m.digital_in, m.tool_digital_in) == (0b110, (1 << 16) | 0b101, 1)
    assert m.mode == "RUNNING NORMAL program"
    assert msgs[0].schema == "cell.RobotJoints"


def test_stale_arm_sample_is_not_repeated(rec: Recorder) -> None:
    # From tick 40 on the controller timestamp freezes (link stalled): nothing more is recorded.
    run_loop(rec, 100, arm=lambda k: arm_at(k, t_s=0.002 * min(k, 40)))
    ticks = [tick_of(m.decoded().q_rad[0]) for m in read(rec, tp.ROBOT_JOINTS)]
    assert ticks == list(range(0, 41, 2))


def test_tf_at_10_hz_nominal_fk(rec: Recorder) -> None:
    run_loop(rec, 200)
    msgs = read(rec, tp.TF)
    assert len(msgs) == 20
    dh = dh_for("ur10e")
    for i, m in enumerate(msgs):
        tfs = m.decoded().transforms
        assert [(t.parent_frame_id, t.child_frame_id) for t in tfs] == [
            ("world", "base_link"),
            ("base_link", "flange"),
            ("flange", "tool0"),
        ]
        w, f, tool = tfs
        assert (w.translation.x, w.translation.y, w.translation.z) == (0.0, 0.0, 0.0)
        assert (w.rotation.x, w.rotation.y, w.rotation.z, w.rotation.w) == (0.0, 0.0, 0.0, 1.0)
        T = forward(dh, arm_at(10 * i).q)
        np.testing.assert_allclose([f.translation.x, f.translation.y, f.translation.z], T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(quat_to_matrix(f.rotation), T[:3, :3], atol=1e-9)
        assert (tool.translation.x, tool.translation.y, tool.translation.z) == (0.0, 0.0, 0.25)
        assert tool.rotation.w == 1.0


def quat_to_matrix(q: Any) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_plc_io_on_change_and_at_least_2_hz(rec: Recorder) -> None:
    changes = {50, 53, 120}  # START on at 50, recipe 2 at 53, START off at 120

    def plc(k: int) -> PlcInputs:
        return PlcInputs(
            start=50 <= k < 120,
            safety_ok=True,
            pallet_present=True,
            recipe=2 if k >= 53 else 1,
            heartbeat=k,  # changes every tick, and must not count as a change
        )

    run_loop(rec, 300, plc_at=plc)
    msgs = [m.decoded() for m in read(rec, tp.PLC_IO)]
    ticks = [m.plc_heartbeat for m in msgs]
    assert ticks[0] == 0 and changes <= set(ticks)
    for a, b in itertools.pairwise(ticks):
        # Each record is a change, or the 2 Hz minimum (0.5 s = 50 ticks after the previous record).
        assert b in changes or b - a == 50, (a, b)
    assert len(ticks) == len(set(ticks))
    assert ticks == [0, 50, 53, 103, 120, 170, 220, 270]
    m = msgs[1]
    assert (m.start, m.safety_ok, m.pallet_present, m.halt, m.recipe) == (True, True, True, False, 1)
    assert list(m.plc_to_cell) == [1, 3, 50, 1]
    # cell -> PLC: state 2, no fault, READY, heartbeat, 3 groups, 4200 ms
    assert list(m.cell_to_plc) == [2, 0, 1, 50, 3, 4200]
    assert (m.state_code, m.fault_code) == (2, 0)


def test_plc_link_down_records_nothing(rec: Recorder) -> None:
    clock = SteppedClock()
    tel = Telemetry(rec, clock_ns=clock)
    for _ in range(100):
        tel.update(arm=None, plc_inputs=None, plc_outputs=PlcOutputs(), state=State.FAULT)
        clock.t_ns += TICK_NS
    rec.close()
    assert read(rec, tp.PLC_IO) == [] and read(rec, tp.ROBOT_JOINTS) == [] and read(rec, tp.TF) == []


def test_state_change_records_a_snapshot(rec: Recorder) -> None:
    # The state changes at tick 75 (between the 10 Hz tf samples at 70 and 80, joints at 74 and 76).
    run_loop(rec, 100, state_at=lambda k: State.HOME if k >= 75 else State.IDLE)
    tf_ticks = [round(m.decoded().transforms[1].translation.x, 12) for m in read(rec, tp.TF)]
    assert len(tf_ticks) == 11  # 0, 10, ..., 90 plus the snapshot at 75
    joint_ticks = [tick_of(m.decoded().q_rad[0]) for m in read(rec, tp.ROBOT_JOINTS)]
    assert 75 in joint_ticks and joint_ticks.count(76) == 1 and len(joint_ticks) == 51
    plc_ticks = [m.decoded().plc_heartbeat for m in read(rec, tp.PLC_IO)]
    assert plc_ticks == [0, 50, 75]


def test_tick_reads_the_daemon(rec: Recorder) -> None:
    class Robot:
        def __init__(self) -> None:
            self.k = 0
            self.connected = False

        def state(self) -> ArmState:
            if not self.connected:
                raise ConnectionError("not connected")  # what RtdeRobotArm does before connect()
            return arm_at(self.k)

    class Plc:
        output_heartbeat = 77

        def outputs(self) -> PlcOutputs:
            return PlcOutputs(state_code=3, busy=True)

    robot = Robot()
    daemon = SimpleNamespace(
        devices=SimpleNamespace(robot=robot, plc=Plc()),
        plc_inputs=PlcInputs(safety_ok=True, heartbeat=9),
        state=State.HOME,
    )
    clock = SteppedClock()
    tel = Telemetry(rec, clock_ns=clock)
    tel.tick(daemon)  # robot not connected yet: PLC only
    robot.connected, robot.k = True, 5
    clock.t_ns += TICK_NS
    tel.tick(daemon)
    rec.close()
    joints = read(rec, tp.ROBOT_JOINTS)
    assert [tick_of(m.decoded().q_rad[0]) for m in joints] == [5]
    plc = [m.decoded() for m in read(rec, tp.PLC_IO)]
    assert len(plc) == 1 and list(plc[0].cell_to_plc) == [3, 0, 2, 77, 0, 0]
    assert tel.stats()["errors"] == {}


def test_recording_errors_are_counted_not_raised(tmp_path: Path) -> None:
    class Broken:
        def joints(self, *a: Any, **k: Any) -> None:
            raise RuntimeError("disk on fire")

        transforms = plc_io = joints

    tel = Telemetry(Broken(), clock_ns=SteppedClock())
    tel.update(arm=arm_at(0), plc_inputs=PlcInputs(), plc_outputs=None, state=State.IDLE)
    assert tel.stats()["errors"] == {"joints": 1, "tf": 1, "plc_io": 1}


@pytest.mark.parametrize("kw", [{"joints_hz": -1.0}, {"tf_hz": math.nan}, {"plc_min_hz": math.inf}])
def test_bad_rates_are_refused(kw: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="rate"):
        Telemetry(None, **kw)  # type: ignore[arg-type]


def test_zero_rate_disables_a_topic(rec: Recorder) -> None:
    clock = SteppedClock()
    tel = Telemetry(rec, joints_hz=0, tf_hz=0, plc_min_hz=0, clock_ns=clock)
    for k in range(100):
        tel.update(arm=arm_at(k), plc_inputs=PlcInputs(heartbeat=k), state=State.IDLE)
        clock.t_ns += TICK_NS
    rec.close()
    # Joints and tf only at the first state (the snapshot); the PLC once (the first sample is a change).
    assert len(read(rec, tp.ROBOT_JOINTS)) == 1 and len(read(rec, tp.TF)) == 1 and len(read(rec, tp.PLC_IO)) == 1


def test_from_settings_uses_model_and_juncture() -> None:
    from cellctl.settings import Settings

    s = Settings.model_validate({"robot": {"model": "ur5e"}, "tool": {"juncture_m": [0.0, 0.01, 0.3]}})
    tel = Telemetry.from_settings(None, s)
    tfs = tel.transforms_for(HOME_Q)
    np.testing.assert_allclose(tfs[1][2], forward(dh_for("ur5e"), HOME_Q))
    np.testing.assert_allclose(tfs[2][2][:3, 3], [0.0, 0.01, 0.3])
    with pytest.raises(ValueError, match="6 finite"):
        tel.transforms_for([0.0, 1.0])


# --- /log -----------------------------------------------------------------------------------------------------


@pytest.fixture
def configured_logs() -> Iterator[io.StringIO]:
    root = logging.getLogger()
    saved = (list(root.handlers), root.level)
    buf = io.StringIO()
    logs.clear_context()
    logs.configure("info", stream=buf)
    yield buf
    logs.clear_context()
    for h in list(root.handlers):
        root.removeHandler(h)
    for h in saved[0]:
        root.addHandler(h)
    root.setLevel(saved[1])


def test_warnings_reach_log(rec: Recorder, configured_logs: io.StringIO) -> None:
    handler = attach_log_handler(rec)
    assert attach_log_handler(rec) is handler  # idempotent
    assert sum(isinstance(h, RecorderLogHandler) for h in logging.getLogger().handlers) == 1
    log = logs.get_logger("cellctl.daemon")
    log.info("transition", source="idle", dest="home")  # below warning: stdout only
    log.warning("reset refused", safety_ok=False, halt=True)
    logging.getLogger("pymodbus.logging").error("connection lost")
    logging.getLogger().removeHandler(handler)
    rec.close()
    msgs = [m.decoded() for m in read(rec, tp.LOG)]
    assert [(m.level, m.name) for m in msgs] == [(3, "cellctl.daemon"), (4, "pymodbus.logging")]
    assert msgs[0].message == "reset refused safety_ok=False halt=True"
    assert msgs[1].message == "connection lost"
    assert "transition" in configured_logs.getvalue()  # stdout still has everything


def test_log_handler_does_not_recurse(configured_logs: io.StringIO) -> None:
    class Noisy:
        """A recorder whose hand-over itself logs a warning (as Recorder does when a put fails)."""

        def __init__(self) -> None:
            self.calls = 0

        def log(self, *a: Any, **k: Any) -> None:
            self.calls += 1
            logging.getLogger("cellctl.recording").warning("could not hand over")

    noisy = Noisy()
    handler = attach_log_handler(noisy)
    try:
        logs.get_logger("x").warning("first")
    finally:
        logging.getLogger().removeHandler(handler)
    assert noisy.calls == 1


# --- /vision/scene --------------------------------------------------------------------------------------------


def corner_points(rng: np.random.Generator, x0: float = 0.85, y0: float = -0.30, z0: float = 0.324) -> np.ndarray:
    """Spots on the front (x = x0), side (y = y0) and top (z = z0) faces near the corner, 0.5 mm noise."""
    n = 20
    front = np.c_[np.full(n, x0), rng.uniform(y0 + 0.03, y0 + 0.3, n), rng.uniform(z0 - 0.11, z0 - 0.03, n)]
    side = np.c_[rng.uniform(x0 + 0.03, x0 + 0.3, n), np.full(n, y0), rng.uniform(z0 - 0.11, z0 - 0.03, n)]
    top = np.c_[rng.uniform(x0 + 0.03, x0 + 0.3, n), rng.uniform(y0 + 0.03, y0 + 0.3, n), np.full(n, z0)]
    return np.vstack([front, side, top]) + rng.normal(0, 0.0005, (3 * n, 3))


def test_scene_from_corner_and_gap(rec: Recorder) -> None:
    corner = fit_corner(corner_points(np.random.default_rng(3)))
    gap = rough_gap(corner, Recipe())
    spec = scene_from(corner, gap, rec)
    assert spec["deletions"] == []
    scene_from(corner, None, rec, tool=False)  # the next group's corner: the old gap goes
    rec.close()
    msgs = [m.decoded() for m in read(rec, tp.VISION_SCENE)]
    assert len(msgs) == 2
    ents = {e.id: e for e in msgs[0].entities}
    assert set(ents) == {"plane/front", "plane/side", "plane/top", "corner", "gap", "tool"}
    # Each face patch lies on its face, half a patch from the corner along the face; its slab normal is the face's.
    for i, name, axis, value, normal in ((0, "front", 0, 0.85, [-1, 0, 0]), (1, "side", 1, -0.30, [0, -1, 0])):
        cube = ents[f"plane/{name}"].cubes[0]
        pos = np.array([cube.pose.position.x, cube.pose.position.y, cube.pose.position.z])
        assert abs(pos[axis] - value) < 0.003, (name, pos)
        assert abs(pos[2] - (0.324 - 0.15)) < 0.005
        slab_z = quat_to_matrix(cube.pose.orientation)[:, 2]
        np.testing.assert_allclose(slab_z, corner.normals[i], atol=1e-6)  # the fitted normal, exactly
        np.testing.assert_allclose(slab_z, normal, atol=0.03)  # and near the true one (fit noise)
        assert (cube.size.x, cube.size.y) == (0.3, 0.3)
    top = ents["plane/top"].cubes[0].pose.position
    np.testing.assert_allclose([top.x, top.y, top.z], [0.85 + 0.15, -0.30 + 0.15, 0.324], atol=0.005)
    sphere = ents["corner"].spheres[0].pose.position
    np.testing.assert_allclose([sphere.x, sphere.y, sphere.z], [0.85, -0.30, 0.324], atol=0.003)
    assert len(ents["corner"].arrows) == 3
    # Gap mouth: 0.30 wide along +y starting 0.10 from the corner, 0.04 high at the group's bottom, on x = 0.85.
    pts = np.array([[p.x, p.y, p.z] for p in ents["gap"].lines[0].points])
    assert pts.shape == (5, 3)
    np.testing.assert_allclose(pts[:, 0], 0.85, atol=0.003)
    np.testing.assert_allclose([pts[:, 1].min(), pts[:, 1].max()], [-0.20, 0.10], atol=0.004)
    np.testing.assert_allclose([pts[:, 2].min(), pts[:, 2].max()], [0.324 - 0.12, 0.324 - 0.08], atol=0.004)
    assert ents["tool"].frame_id == "flange" and ents["tool"].frame_locked
    second = msgs[1]
    assert [d.id for d in second.deletions] == ["gap"]
    assert {e.id for e in second.entities} == {"plane/front", "plane/side", "plane/top", "corner"}


def test_scene_from_refuses_bad_values() -> None:
    corner = fit_corner(corner_points(np.random.default_rng(4)))
    gap = rough_gap(corner, Recipe())
    with pytest.raises(ValueError, match=r"gap\.centre"):
        scene_from(corner, replace(gap, centre=np.array([np.nan, 0.0, 0.0])))
    with pytest.raises(ValueError, match="width and height"):
        scene_from(None, replace(gap, height_m=float("nan")))
    with pytest.raises(ValueError, match="plane_size_m"):
        scene_from(corner, gap, plane_size_m=0.0)
    spec = scene_from(None, gap)  # gap alone: no planes, no corner, the recorder's default along-axis
    assert spec["planes"] is None and spec["corner"] is None and "along" not in spec["gap"]


# --- the daemon's hook, with the real Modbus driver against the twin's PLC simulator --------------------------


async def test_daemon_tick_records_through_the_hook(tmp_path: Path) -> None:
    import asyncio

    from cellctl.context import Devices
    from cellctl.daemon import Daemon
    from cellctl.settings import Settings
    from cellctl.twin.plc_sim import PlcSimulator
    from drivers.plc.modbus import ModbusCellPlc

    class ParkedArm:
        """The arm side only needs `state()` here: a parked arm sampled at 500 Hz."""

        def state(self) -> ArmState:
            return arm_at(0, t_s=asyncio.get_running_loop().time())

    class Failing:
        def tick(self, daemon: Any) -> None:
            raise RuntimeError("telemetry bug")

    settings = Settings.model_validate({"cell": {"state_dir": str(tmp_path / "state")}})
    rec = Recorder(tmp_path / "rec", backend="thread", flush_period_s=0.1)
    with PlcSimulator(pallet_present=True) as sim:
        plc = ModbusCellPlc("127.0.0.1", sim.port, heartbeat_timeout_s=0.5, connect_timeout_s=0.5)
        await plc.start()
        try:
            for _ in range(200):  # bounded wait for the first good sample
                if plc.link_ok():
                    break
                await asyncio.sleep(0.01)
            devices = Devices(robot=ParkedArm(), plc=plc, cameras={}, ptu=None, laser=None)
            daemon = Daemon(settings, devices, {}, recorder=rec, telemetry=Failing())
            await daemon._tick()  # a raising telemetry does not break the tick
            assert daemon.state is State.BOOT and daemon.ticks == 1
            daemon.telemetry = tel = Telemetry.from_settings(rec, settings)
            for _ in range(30):
                await daemon._tick()
                await asyncio.sleep(0.01)
        finally:
            await plc.stop()
    rec.close()
    plc_msgs = [m.decoded() for m in read(rec, tp.PLC_IO)]
    assert plc_msgs and all(m.safety_ok and m.pallet_present for m in plc_msgs)
    assert all(m.state_code in (0, int(State.BOOT)) for m in plc_msgs)
    joints = read(rec, tp.ROBOT_JOINTS)
    assert len(joints) == tel.counts["joints"] >= 1 and read(rec, tp.TF)
    np.testing.assert_allclose(joints[0].decoded().q_rad, arm_at(0).q)
