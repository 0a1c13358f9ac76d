"""The UR controller emulator against the real `ur_rtde` 1.6.5 client.

The emulator runs in a child process (ur_rtde's constructors keep the GIL, so an in-process server would
deadlock) on its own loopback address (ur_rtde's ports are fixed). Timing is checked in emulator time.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import socket
import struct
import time
from collections.abc import Iterator

import numpy as np
import pytest

from cellctl.csm import kinematics
from cellctl.twin import ur_emulator_motion as motion
from cellctl.twin.ur_emulator import HOME_Q, UrControllerEmulator
from cellctl.twin.ur_emulator_process import UrEmulatorProcess, free_loopback_host

rtde_control = pytest.importorskip("rtde_control")
rtde_receive = pytest.importorskip("rtde_receive")
rtde_io = pytest.importorskip("rtde_io")
dashboard_client = pytest.importorskip("dashboard_client")

SPEED = 4.0
DH = kinematics.dh_for("ur10e")


def wait_until(cond, timeout_s: float = 5.0, what: str = "condition") -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


@pytest.fixture(scope="module")
def emu() -> Iterator[UrEmulatorProcess]:
    proc = UrEmulatorProcess(host=free_loopback_host(), speed=SPEED, log_level=int(os.environ.get("UR_EMU_LOG", "30")))
    proc.start()
    yield proc
    proc.stop()


@pytest.fixture(scope="module")
def rtde_r(emu: UrEmulatorProcess) -> Iterator[object]:
    r = rtde_receive.RTDEReceiveInterface(emu.host)
    yield r
    r.disconnect()


@pytest.fixture(scope="module")
def rtde_c(emu: UrEmulatorProcess) -> Iterator[object]:
    c = rtde_control.RTDEControlInterface(emu.host)
    yield c
    c.disconnect()


@pytest.fixture(scope="module")
def dash(emu: UrEmulatorProcess) -> Iterator[object]:
    d = dashboard_client.DashboardClient(emu.host)
    d.connect()
    yield d
    d.disconnect()


@pytest.fixture
def ready(emu: UrEmulatorProcess, rtde_c: object, rtde_r: object, dash: object) -> object:
    """A running control script at the home pose, normal safety.

    Decided on the emulator's own state: the client's cache lags the controller by a cycle or two.
    """
    if emu.get("protective_stopped"):
        dash.unlockProtectiveStop()  # type: ignore[attr-defined]
    if not emu.get("program_running"):
        wait_until(lambda: not rtde_c.isProgramRunning(), what="client sees the stop")  # type: ignore[attr-defined]
        assert rtde_c.reuploadScript()  # type: ignore[attr-defined]
        wait_until(rtde_c.isProgramRunning, what="program running")  # type: ignore[attr-defined]
    assert rtde_c.moveJ(list(HOME_Q), 3.0, 10.0)  # type: ignore[attr-defined]
    return rtde_c


# --- receive ---------------------------------------------------------------------------------------------------


def test_receive_default_recipe_getters(emu: UrEmulatorProcess, rtde_r: object, ready: object) -> None:
    r = rtde_r
    wait_until(lambda: np.allclose(r.getActualQ(), HOME_Q, atol=1e-9), what="home")  # type: ignore[attr-defined]
    q = np.asarray(r.getActualQ())  # type: ignore[attr-defined]
    np.testing.assert_allclose(q, emu.q, atol=1e-12)
    expected = kinematics.matrix_to_pose(kinematics.forward(DH, q))
    np.testing.assert_allclose(r.getActualTCPPose(), expected, atol=1e-9)  # type: ignore[attr-defined]
    assert r.getRobotMode() == 7  # type: ignore[attr-defined]
    assert r.getSafetyMode() == 1  # type: ignore[attr-defined]
    assert r.getRuntimeState() == 2  # type: ignore[attr-defined]
    assert not r.isProtectiveStopped()  # type: ignore[attr-defined]
    assert r.getJointMode() == [253] * 6  # type: ignore[attr-defined]
    assert r.getSpeedScaling() == 1.0  # type: ignore[attr-defined]
    assert r.getRobotStatus() & 0b11 == 0b11  # type: ignore[attr-defined]
    assert r.getPayloadCog() == [0.0, 0.0, 0.0]  # type: ignore[attr-defined]
    t0 = r.getTimestamp()  # type: ignore[attr-defined]
    wait_until(lambda: r.getTimestamp() > t0, what="timestamp advancing")  # type: ignore[attr-defined]


def test_receive_unknown_variable_is_not_found(emu: UrEmulatorProcess) -> None:
    with pytest.raises(RuntimeError, match="not found"):
        rtde_receive.RTDEReceiveInterface(emu.host, -1.0, ["actual_q", "foo_bar"])


def test_receive_explicit_recipe_at_lower_rate(emu: UrEmulatorProcess) -> None:
    r = rtde_receive.RTDEReceiveInterface(emu.host, 125.0, ["timestamp", "actual_q", "output_int_register_2"])
    try:
        np.testing.assert_allclose(r.getActualQ(), emu.q, atol=1e-6)
    finally:
        r.disconnect()


# --- motion ----------------------------------------------------------------------------------------------------


def test_movej_reaches_target_in_trapezoid_time(emu: UrEmulatorProcess, rtde_r: object, ready: object) -> None:
    c, r = ready, rtde_r
    q0 = np.asarray(emu.q)
    q1 = q0 + np.array([0.8, -0.3, 0.4, 0.2, -0.5, 1.0])
    t_before = r.getTimestamp()  # type: ignore[attr-defined]
    assert c.moveJ(list(q1), 1.05, 1.4)  # type: ignore[attr-defined]
    time.sleep(0.05)  # the receive stream's latest sample can be a few packets old (seen: 22 ms)
    t_after = r.getTimestamp()  # type: ignore[attr-defined]
    np.testing.assert_allclose(emu.q, q1, atol=1e-12)  # joint angles are exact
    expected = motion.joint_move_duration_s(q0, q1, 1.05, 1.4, DH)
    assert emu.get("last_motion_duration_s") == pytest.approx(expected, rel=1e-12)
    start, end = emu.get("last_motion_span_s")
    assert end - start == pytest.approx(expected, abs=motion_step())
    assert t_after - t_before >= expected - motion_step()  # the sync call blocked for the whole motion
    # leading axis is joint 5 (1.0 rad) at 1.05 rad/s, 1.4 rad/s^2: trapezoid 1/1.05 + 1.05/1.4
    assert expected == pytest.approx(1.0 / 1.05 + 1.05 / 1.4)


def motion_step() -> float:
    return 0.002 * SPEED + 1e-9


def test_movej_respects_joint_speed_limits(emu: UrEmulatorProcess, ready: object) -> None:
    q0 = np.asarray(emu.q)
    q1 = q0.copy()
    q1[0] += 2.0  # UR10e base: 120 deg/s limit, below the commanded 3 rad/s
    assert ready.moveJ(list(q1), 3.0, 10.0)  # type: ignore[attr-defined]
    expected = motion.trapezoid(2.0, math.radians(120), 10.0).duration_s
    assert emu.get("last_motion_duration_s") == pytest.approx(expected)


def test_movel_straight_line(emu: UrEmulatorProcess, rtde_r: object, ready: object) -> None:
    c, r = ready, rtde_r
    p0 = np.asarray(r.getActualTCPPose())  # type: ignore[attr-defined]
    p1 = p0.copy()
    p1[:3] += [0.10, -0.05, -0.15]
    assert c.moveL(list(p1), 0.25, 1.2, True)  # type: ignore[attr-defined]
    samples = []
    while True:
        p = np.asarray(r.getActualTCPPose())  # type: ignore[attr-defined]
        samples.append(p)
        if np.linalg.norm(p[:3] - p1[:3]) < 1e-9 and not emu.get("moving"):
            break
        time.sleep(0.002)
        assert len(samples) < 20000
    d = (p1[:3] - p0[:3]) / np.linalg.norm(p1[:3] - p0[:3])
    for p in samples:
        off = p[:3] - p0[:3]
        assert np.linalg.norm(off - d * (off @ d)) < 1e-6  # on the line
    np.testing.assert_allclose(kinematics.pose_to_matrix(samples[-1]), kinematics.pose_to_matrix(p1), atol=1e-8)
    expected = motion.linear_move_duration_s(p0, p1, 0.25, 1.2)
    start, end = emu.get("last_motion_span_s")
    assert end - start == pytest.approx(expected, abs=motion_step())


def _run_line_path(c: object, r: object, emu: UrEmulatorProcess, path: list[list[float]]) -> list[np.ndarray]:
    """Send a moveL path asynchronously and sample the TCP (pose, speed) from the receive stream until it ends."""
    assert c.moveL(path, True)  # type: ignore[attr-defined]
    samples = []
    end = np.asarray(path[-1][:3])
    while True:
        p = np.asarray(r.getActualTCPPose())  # type: ignore[attr-defined]
        v = np.asarray(r.getActualTCPSpeed())  # type: ignore[attr-defined]
        samples.append(np.concatenate([p[:3], [np.linalg.norm(v[:3])]]))
        if np.linalg.norm(p[:3] - end) < 1e-7 and c.getAsyncOperationProgress() < 0:  # type: ignore[attr-defined]
            break
        time.sleep(0.002)
        assert len(samples) < 20000
    return samples


def test_blended_line_path_turns_through_the_waypoint(emu: UrEmulatorProcess, rtde_r: object, ready: object) -> None:
    """moveL(path) with a blend radius at the middle waypoint: the arm does not stop there (its speed stays above
    zero), never leaves the polyline by more than the radius, stops exactly at the last waypoint, and takes less
    controller time than the same path without the blend."""
    c, r = ready, rtde_r
    p0 = np.asarray(r.getActualTCPPose())  # type: ignore[attr-defined]
    pa, pb = p0.copy(), p0.copy()
    pa[:3] += [0.12, 0.0, 0.0]
    pb[:3] = pa[:3] + np.array([0.0, 0.0, -0.12])
    radius = 0.04
    spans = {}
    for blend in (0.0, radius):
        assert c.moveJ(list(HOME_Q), 3.0, 10.0)  # type: ignore[attr-defined]
        samples = np.array(_run_line_path(c, r, emu, [[*pa, 0.25, 1.2, blend], [*pb, 0.25, 1.2, 0.0]]))
        start, end = emu.get("last_motion_span_s")
        spans[blend] = end - start
        xs, speed = samples[:, :3], samples[:, 3]
        off = np.minimum(_dist_to_segment(xs, p0[:3], pa[:3]), _dist_to_segment(xs, pa[:3], pb[:3]))
        assert off.max() <= blend + 1e-5  # on the lines (the client prints 6 digits), within r of them in the blend
        np.testing.assert_allclose(xs[-1], pb[:3], atol=1e-7)
        near_wp = np.linalg.norm(xs - pa[:3], axis=1) < radius
        if blend > 0:
            assert speed[near_wp].min() > 0.05  # never at rest about the waypoint (0.25 m/s cruise)
        else:
            # Unblended it stops there; the polled stream samples the slow part, at load 20 (a fresh clone's
            # scripts/test beside a pallet bench) no slower than 0.062 m/s: under half the cruise is the test, the
            # stop itself is the controller time below.
            assert speed[near_wp].min() < 0.125
    assert spans[radius] < spans[0.0] - 0.1


def _dist_to_segment(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    s = np.clip(((x - a) @ ab) / float(ab @ ab), 0.0, 1.0)
    return np.asarray(np.linalg.norm(x - (a + s[:, None] * ab), axis=1))


def test_async_move_then_stopl(emu: UrEmulatorProcess, rtde_r: object, ready: object) -> None:
    c, r = ready, rtde_r
    q0 = np.asarray(emu.q)
    q1 = q0.copy()
    q1[0] += 1.5
    assert c.moveJ(list(q1), 1.0, 1.4, True)  # type: ignore[attr-defined]
    assert c.getAsyncOperationProgress() >= 0  # type: ignore[attr-defined]
    wait_until(lambda: abs(r.getActualQ()[0] - q0[0]) > 0.2, what="moving")  # type: ignore[attr-defined]
    c.stopL(2.0)  # type: ignore[attr-defined]
    assert not emu.get("moving")
    q_stop = emu.q
    assert 0.2 < q_stop[0] - q0[0] < 1.5 - 1e-3  # stopped short of the target
    assert c.getAsyncOperationProgress() < 0  # type: ignore[attr-defined]
    time.sleep(0.05)
    np.testing.assert_allclose(emu.q, q_stop)
    assert c.isSteady()  # type: ignore[attr-defined]


def test_speedj_then_speedstop(emu: UrEmulatorProcess, ready: object) -> None:
    q0 = np.asarray(emu.q)
    ready.speedJ([0.2, 0, 0, 0, 0, 0], 2.0, 0.0)  # type: ignore[attr-defined]
    wait_until(lambda: emu.q[0] - q0[0] > 0.05, what="speedJ moving")
    ready.speedStop(5.0)  # type: ignore[attr-defined]
    wait_until(lambda: not emu.get("moving"), what="speedJ stopped")
    assert emu.q[0] > q0[0]


def test_servoj_tracks_target(emu: UrEmulatorProcess, ready: object) -> None:
    q = np.asarray(emu.q)
    target = q + 0.01
    for _ in range(20):
        ready.servoJ(list(target), 0.5, 0.5, 0.008, 0.1, 300)  # type: ignore[attr-defined]
        time.sleep(0.004)
    wait_until(lambda: np.allclose(emu.q, target, atol=1e-6), what="servo target")
    ready.servoStop(2.0)  # type: ignore[attr-defined]


# --- kinematics --------------------------------------------------------------------------------------------------


def test_fk_ik_round_trip_with_tcp(emu: UrEmulatorProcess, rtde_r: object, ready: object) -> None:
    c = ready
    q = np.array([0.3, -1.2, 1.4, -1.6, -1.5, 0.4])
    tcp = [0.0, 0.0, 0.25, 0.0, 0.0, 0.0]
    fk = c.getForwardKinematics(list(q), tcp)  # type: ignore[attr-defined]
    expected = kinematics.forward(DH, q, kinematics.pose_to_matrix(tcp))
    np.testing.assert_allclose(kinematics.pose_to_matrix(fk), expected, atol=1e-9)
    assert c.setTcp(tcp)  # type: ignore[attr-defined]
    try:
        fk_active = c.getForwardKinematics()  # type: ignore[attr-defined]
        np.testing.assert_allclose(fk_active, rtde_r.getActualTCPPose(), atol=1e-6)  # type: ignore[attr-defined]
        ik = c.getInverseKinematics(fk, list(q + 0.05))  # type: ignore[attr-defined]
        np.testing.assert_allclose(ik, q, atol=1e-7)
        assert c.getTCPOffset() == pytest.approx(tcp)  # type: ignore[attr-defined]
    finally:
        assert c.setTcp([0.0] * 6)  # type: ignore[attr-defined]


def test_ik_failure_stops_the_script(emu: UrEmulatorProcess, ready: object) -> None:
    c = ready
    assert c.getInverseKinematics([5.0, 5.0, 5.0, 0.0, 0.0, 0.0]) == []  # type: ignore[attr-defined]
    assert not c.isProgramRunning()  # type: ignore[attr-defined]


# --- joint limits: the elbow inside +-pi -------------------------------------------------------------------------

ELBOW_LIMIT = DH.q_limits_rad[kinematics.ELBOW]


def test_movej_past_the_elbow_limit_is_refused(emu: UrEmulatorProcess, rtde_r: object, ready: object) -> None:
    """A moveJ target with the elbow past pi (the old IK's 4.16 rad) is refused before any motion, with a
    protective stop (the program stops; recovery is unlock + reupload, as for any protective stop)."""
    q0 = np.asarray(emu.q)
    target = q0.copy()
    target[kinematics.ELBOW] = 4.16
    assert not ready.moveJ(list(target), 1.05, 1.4)  # type: ignore[attr-defined]
    wait_until(rtde_r.isProtectiveStopped, what="protective stop seen")  # type: ignore[attr-defined]
    assert emu.get("protective_stopped")
    reason = emu.get("protective_stop_reason")
    assert "joint position limit" in reason and "elbow 4.1600" in reason, reason
    np.testing.assert_allclose(emu.q, q0, atol=1e-12)  # the arm did not move
    assert not emu.get("program_running")


def test_movej_to_the_elbow_limit_and_back_is_a_normal_move(emu: UrEmulatorProcess, ready: object) -> None:
    q1 = np.asarray(HOME_Q, dtype=float).copy()
    q1[kinematics.ELBOW] = ELBOW_LIMIT  # on the limit: allowed
    q1[0] = 2 * math.pi - 1e-3  # the base near its +-2 pi
    assert ready.moveJ(list(q1), 3.0, 10.0)  # type: ignore[attr-defined]
    np.testing.assert_allclose(emu.q, q1, atol=1e-12)
    assert not emu.get("protective_stopped")


def test_joints_within_safety_limits_per_joint(ready: object) -> None:
    c = ready
    assert c.isJointsWithinSafetyLimits([6.2, -6.2, 3.1, 6.2, -6.2, 6.2])  # type: ignore[attr-defined]
    assert not c.isJointsWithinSafetyLimits([0.0, 0.0, 3.2, 0.0, 0.0, 0.0])  # type: ignore[attr-defined]
    assert not c.isJointsWithinSafetyLimits([0.0, 0.0, -math.pi, 0.0, 0.0, 0.0])  # type: ignore[attr-defined]
    assert not c.isJointsWithinSafetyLimits([6.4, 0.0, 1.0, 0.0, 0.0, 0.0])  # type: ignore[attr-defined]


def test_speedj_into_the_elbow_limit_protective_stops() -> None:
    """speedJ turning the elbow toward pi stops at the limit with a protective stop. On an emulator of its own:
    the stopped program leaves speedJ in the command register, and a reupload would run it again."""
    proc = UrEmulatorProcess(host=free_loopback_host(), speed=SPEED)
    proc.start()
    try:
        c = rtde_control.RTDEControlInterface(proc.host)
        try:
            q1 = np.asarray(HOME_Q, dtype=float).copy()
            q1[kinematics.ELBOW] = ELBOW_LIMIT - 0.05
            assert c.moveJ(list(q1), 3.0, 10.0)
            c.speedJ([0.0, 0.0, 0.5, 0.0, 0.0, 0.0], 2.0, 0.0)
            wait_until(lambda: proc.get("protective_stopped"), what="protective stop at the elbow limit")
            assert "elbow" in proc.get("protective_stop_reason")
            assert ELBOW_LIMIT - 0.05 < proc.q[kinematics.ELBOW] <= ELBOW_LIMIT  # it moved, and stopped at the limit
            assert not proc.get("moving")
        finally:
            c.disconnect()
    finally:
        proc.stop()


def test_ik_answers_within_the_limits_for_a_seed_wound_past_pi(emu: UrEmulatorProcess, ready: object) -> None:
    """The default pallet's first sampling pose (elbow-up branch), seeded with what the old IK returned there
    (the elbow at 3.88, past pi): the controller's IK answers within the limits, on the pose, with the branch
    nearest that seed (here the elbow-down one: the elbow-up arm is 2 pi away on the elbow alone)."""
    q_up = np.array([0.3, -1.64, -2.40, -2.24, -1.28, 0.0])
    T = kinematics.forward(DH, q_up)
    wound = q_up.copy()
    wound[kinematics.ELBOW] += 2 * math.pi
    ik = np.asarray(ready.getInverseKinematics(list(kinematics.matrix_to_pose(T)), list(wound)))  # type: ignore[attr-defined]
    assert kinematics.within_limits(DH, ik)
    np.testing.assert_allclose(kinematics.forward(DH, ik), T, atol=1e-9)
    np.testing.assert_allclose(ik, kinematics.inverse(DH, T, wound), atol=1e-7)
    assert ik[kinematics.ELBOW] > 0.0
    up = np.asarray(ready.getInverseKinematics(list(kinematics.matrix_to_pose(T)), list(q_up + 0.05)))  # type: ignore[attr-defined]
    np.testing.assert_allclose(up, q_up, atol=1e-7)  # seeded in the elbow-up branch: that one


# --- I/O ---------------------------------------------------------------------------------------------------------


def test_io_bits_and_second_io_in_use(emu: UrEmulatorProcess, rtde_r: object) -> None:
    io = rtde_io.RTDEIOInterface(emu.host)
    try:
        io.setStandardDigitalOut(3, True)
        io.setConfigurableDigitalOut(2, True)
        io.setToolDigitalOut(1, True)
        expected = (1 << 3) | (1 << 10) | (1 << 17)
        wait_until(lambda: rtde_r.getActualDigitalOutputBits() == expected, what="DO bits")  # type: ignore[attr-defined]
        assert rtde_r.getDigitalOutState(10)  # type: ignore[attr-defined]
        assert emu.digital_output_bits == expected
        with pytest.raises(RuntimeError, match="already in use"):
            rtde_io.RTDEIOInterface(emu.host)
        for i in (3,):
            io.setStandardDigitalOut(i, False)
        io.setConfigurableDigitalOut(2, False)
        io.setToolDigitalOut(1, False)
        wait_until(lambda: rtde_r.getActualDigitalOutputBits() == 0, what="DO cleared")  # type: ignore[attr-defined]
    finally:
        io.disconnect()
    # Ownership goes with the first connection: the controller notices the closed socket a moment later (on a
    # loaded machine more than a moment), so the second client may be refused until then, not after.
    deadline = time.monotonic() + 20.0
    while True:
        try:
            io2 = rtde_io.RTDEIOInterface(emu.host)
            break
        except RuntimeError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    io2.disconnect()


def test_digital_inputs_from_the_world(emu: UrEmulatorProcess, rtde_r: object) -> None:
    emu.set_tool_digital_input(0, True)
    emu.set_standard_digital_input(5, True)
    try:
        bits = (1 << 16) | (1 << 5)
        wait_until(lambda: rtde_r.getActualDigitalInputBits() == bits, what="DI bits")  # type: ignore[attr-defined]
    finally:
        emu.set_tool_digital_input(0, False)
        emu.set_standard_digital_input(5, False)
    with pytest.raises(ValueError):
        emu.set_tool_digital_input(2, True)


# --- safety, program, dashboard -------------------------------------------------------------------------------


def test_protective_stop_unlock_reupload(emu: UrEmulatorProcess, rtde_r: object, dash: object, ready: object) -> None:
    c, r, d = ready, rtde_r, dash
    q1 = np.asarray(emu.q)
    q1[0] += 1.0
    assert c.moveJ(list(q1), 1.0, 1.4, True)  # type: ignore[attr-defined]
    wait_until(lambda: emu.get("moving"), what="moving")
    emu.trigger_protective_stop("contact with the stack")
    wait_until(r.isProtectiveStopped, what="protective stop seen")  # type: ignore[attr-defined]
    assert r.getSafetyMode() == 3  # type: ignore[attr-defined]
    assert not emu.get("moving")
    assert d.safetystatus() == "Safetystatus: PROTECTIVE_STOP"  # type: ignore[attr-defined]
    assert not c.isProgramRunning()  # type: ignore[attr-defined]
    assert not c.moveJ(list(HOME_Q))  # type: ignore[attr-defined]
    assert not c.reuploadScript() or not c.isProgramRunning()  # type: ignore[attr-defined]
    time.sleep(0.05)
    assert not emu.get("program_running")  # the controller refuses to start a program in a protective stop
    emu.set("unlock_delay_s", 60.0)
    with pytest.raises(RuntimeError, match="Unlock protective stop failure"):
        d.unlockProtectiveStop()  # type: ignore[attr-defined]
    emu.set("unlock_delay_s", 0.0)
    d.unlockProtectiveStop()  # type: ignore[attr-defined]
    wait_until(lambda: r.getSafetyMode() == 1, what="safety normal")  # type: ignore[attr-defined]
    assert c.reuploadScript()  # type: ignore[attr-defined]
    wait_until(c.isProgramRunning, what="program running again")  # type: ignore[attr-defined]
    assert c.moveJ(list(HOME_Q), 2.0, 4.0)  # type: ignore[attr-defined]


def test_trigger_protective_stop_from_client(emu: UrEmulatorProcess, rtde_r: object, ready: object) -> None:
    assert ready.triggerProtectiveStop() is False  # type: ignore[attr-defined]  # script dies, as on PolyScope 5
    wait_until(rtde_r.isProtectiveStopped, what="protective stop")  # type: ignore[attr-defined]


def test_dashboard_replies(emu: UrEmulatorProcess, dash: object, ready: object) -> None:
    d = dash
    assert d.polyscopeVersion() == "5.15.0.0"  # type: ignore[attr-defined]
    assert d.getSerialNumber().isdigit()  # type: ignore[attr-defined]
    assert d.isInRemoteControl()  # type: ignore[attr-defined]
    assert d.robotmode() == "Robotmode: RUNNING"  # type: ignore[attr-defined]
    assert d.safetymode() == "Safetymode: NORMAL"  # type: ignore[attr-defined]
    assert d.running()  # type: ignore[attr-defined]
    assert d.programState().startswith("PLAYING")  # type: ignore[attr-defined]
    assert d.getRobotModel() == "UR10"  # type: ignore[attr-defined]
    d.closeSafetyPopup()  # type: ignore[attr-defined]
    d.pause()  # type: ignore[attr-defined]
    assert d.programState().startswith("PAUSED")  # type: ignore[attr-defined]
    d.play()  # type: ignore[attr-defined]
    assert d.running()  # type: ignore[attr-defined]
    d.stop()  # type: ignore[attr-defined]
    assert not d.running()  # type: ignore[attr-defined]
    d.powerOff()  # type: ignore[attr-defined]
    assert d.robotmode() == "Robotmode: POWER_OFF"  # type: ignore[attr-defined]
    d.brakeRelease()  # type: ignore[attr-defined]  # no brakes to release while powered off
    assert d.robotmode() == "Robotmode: POWER_OFF"  # type: ignore[attr-defined]
    # As on a real arm the replies come at once and the modes follow: POWER_ON while the joints boot, then
    # IDLE; the brakes take their own time to release.
    emu.set("power_on_s", 2.0)
    emu.set("brake_release_s", 1.0)
    d.powerOn()  # type: ignore[attr-defined]
    assert d.robotmode() == "Robotmode: POWER_ON"  # type: ignore[attr-defined]
    wait_until(lambda: d.robotmode() == "Robotmode: IDLE", what="powered on")  # type: ignore[attr-defined]
    d.brakeRelease()  # type: ignore[attr-defined]
    assert d.robotmode() == "Robotmode: IDLE"  # type: ignore[attr-defined]
    wait_until(lambda: d.robotmode() == "Robotmode: RUNNING", what="brakes released")  # type: ignore[attr-defined]
    events = [what for _, what in emu.get("events")]
    assert events.index("powering on") < events.index("robot mode IDLE") < events.index("releasing brakes")
    assert events.index("releasing brakes") < events.index("robot mode RUNNING")
    d.loadURP("/programs/cell.urp")  # type: ignore[attr-defined]
    assert d.getLoadedProgram() == "Loaded program: /programs/cell.urp"  # type: ignore[attr-defined]


def test_power_on_waits_for_the_safety_system(emu: UrEmulatorProcess, rtde_r: object, dash: object) -> None:
    """An emergency stop powers the arm off; `power on` does nothing while it is held, and after its release
    the arm stays off until powered on again (a UR never powers itself on)."""
    d = dash
    emu.set("power_on_s", 0.2)
    emu.set("brake_release_s", 0.1)
    emu.call("set_emergency_stop", True)
    wait_until(lambda: rtde_r.getSafetyMode() == 7, what="emergency stop on RTDE")  # type: ignore[attr-defined]
    assert rtde_r.getRobotMode() == 3  # type: ignore[attr-defined]
    d.powerOn()  # type: ignore[attr-defined]
    time.sleep(0.4)
    assert emu.get("robot_mode") == 3
    emu.call("set_emergency_stop", False)
    time.sleep(0.4)
    assert emu.get("robot_mode") == 3 and rtde_r.getSafetyMode() == 1  # type: ignore[attr-defined]
    d.powerOn()  # type: ignore[attr-defined]
    wait_until(lambda: emu.get("robot_mode") == 5, what="idle")
    emu.call("set_emergency_stop", True)  # pressed again before the brakes are released
    d.brakeRelease()  # type: ignore[attr-defined]
    time.sleep(0.3)
    assert emu.get("robot_mode") == 3
    emu.call("set_emergency_stop", False)
    d.powerOn()  # type: ignore[attr-defined]
    wait_until(lambda: emu.get("robot_mode") == 5, what="idle")
    d.brakeRelease()  # type: ignore[attr-defined]
    wait_until(lambda: rtde_r.getRobotMode() == 7, what="running on RTDE")  # type: ignore[attr-defined]


def test_watchdog_stops_the_program(emu: UrEmulatorProcess, ready: object) -> None:
    c = ready
    # 1 Hz: kicks 5 ms apart keep it alive even when a loaded machine stalls this process for a while
    assert c.setWatchdog(1.0)  # type: ignore[attr-defined]
    for _ in range(5):
        c.kickWatchdog()  # type: ignore[attr-defined]
        time.sleep(0.005)
    assert c.isProgramRunning()  # type: ignore[attr-defined]
    wait_until(lambda: not c.isProgramRunning(), what="watchdog expiry")  # type: ignore[attr-defined]


def test_reconnect_with_program_still_running(emu: UrEmulatorProcess, rtde_r: object, ready: object) -> None:
    c = ready
    with pytest.raises(RuntimeError, match="already in use"):  # one control client at a time
        rtde_control.RTDEControlInterface(emu.host)
    c.disconnect()  # type: ignore[attr-defined]
    time.sleep(0.1)
    assert emu.get("program_running")  # disconnecting does not stop the program
    n = len(emu.get("commands_seen"))
    c.reconnect()  # type: ignore[attr-defined]
    assert 255 in emu.get("commands_seen")[n:]  # the client stopped the old script before re-uploading
    wait_until(c.isProgramRunning, what="program after reconnect")  # type: ignore[attr-defined]
    q1 = np.asarray(emu.q)
    q1[1] += 0.1
    assert c.moveJ(list(q1), 2.0, 4.0)  # type: ignore[attr-defined]
    # Fault injection: the emulator drops every socket and refuses connections for 0.5 s; the program keeps
    # running. (With no outage, ur_rtde 1.6.5's control thread reconnects in an endless loop and crashes.)
    emu.drop_connections(0.5)
    wait_until(lambda: not rtde_r.isConnected(), what="receive sees the drop")  # type: ignore[attr-defined]
    assert emu.get("program_running")
    time.sleep(0.7)
    rtde_r.reconnect()  # type: ignore[attr-defined]
    assert rtde_r.isConnected()  # type: ignore[attr-defined]
    if not c.isConnected():  # type: ignore[attr-defined]
        c.reconnect()  # type: ignore[attr-defined]
    if not c.isProgramRunning():  # type: ignore[attr-defined]
        assert c.reuploadScript()  # type: ignore[attr-defined]
    wait_until(c.isProgramRunning, what="program after the drop")  # type: ignore[attr-defined]
    assert c.moveJ(list(HOME_Q), 2.0, 4.0)  # type: ignore[attr-defined]


# --- stream under load ----------------------------------------------------------------------------------------


def _burn(seconds: float) -> None:
    end = time.monotonic() + seconds
    x = 0
    while time.monotonic() < end:
        x += 1


def _raw_rtde_gaps(host: str, seconds: float) -> list[float]:
    """A minimal RTDE client: subscribe to timestamp at 500 Hz, return the gaps between U packages."""
    s = socket.create_connection((host, 30004), timeout=5.0)
    try:

        def req(ptype: str, payload: bytes) -> bytes:
            s.sendall(struct.pack(">HB", 3 + len(payload), ord(ptype)) + payload)
            size, t = struct.unpack(">HB", _recv(s, 3))
            body = _recv(s, size - 3)
            assert chr(t) == ptype
            return body

        assert req("V", struct.pack(">H", 2)) == b"\x01"
        assert req("O", struct.pack(">d", 500.0) + b"timestamp,actual_q,actual_TCP_pose,")[0] == 1
        assert req("S", b"") == b"\x01"
        arrivals = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            size, t = struct.unpack(">HB", _recv(s, 3))
            _recv(s, size - 3)
            if chr(t) == "U":
                arrivals.append(time.monotonic())
        return list(np.diff(arrivals))
    finally:
        s.close()


def _recv(s: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            raise EOFError
        buf += chunk
    return buf


def test_stream_never_gaps_under_load(emu: UrEmulatorProcess, rtde_r: object, ready: object) -> None:
    ctx = mp.get_context("spawn")
    burners = [ctx.Process(target=_burn, args=(2.0,)) for _ in range(3)]
    for b in burners:
        b.start()
    try:
        q1 = np.asarray(HOME_Q) + 0.6
        assert ready.moveJ(list(q1), 1.0, 2.0, True)  # type: ignore[attr-defined]  # load the cycle with motion
        gaps = _raw_rtde_gaps(emu.host, 2.0)
    finally:
        for b in burners:
            b.join(timeout=10)
    assert len(gaps) > 100
    assert max(gaps) < 2.5  # the client's read deadline
    assert rtde_r.isConnected()  # type: ignore[attr-defined]


# --- in-process API -------------------------------------------------------------------------------------------


def test_in_process_on_cycle_and_protective_stop_from_judge() -> None:
    seen: list[float] = []
    emu_ref: list[UrControllerEmulator] = []

    def judge(snap) -> None:  # type: ignore[no-untyped-def]
        seen.append(snap.t_s)
        if len(seen) == 20:
            emu_ref[0].trigger_protective_stop("clearance < 0")

    emu = UrControllerEmulator(
        host=free_loopback_host(), rtde_port=0, dashboard_port=0, script_port=0, speed=2.0, on_cycle=judge
    )
    emu_ref.append(emu)
    with emu:
        wait_until(lambda: len(seen) > 30, what="cycles")
        assert emu.protective_stopped
        assert emu.protective_stop_reason == "clearance < 0"
    assert np.all(np.diff(seen[:30]) == pytest.approx(0.004))
    with pytest.raises(ValueError):
        UrControllerEmulator(speed=0.0)
    with pytest.raises(ValueError):
        UrControllerEmulator(model="ur99")


def test_remote_control_check_for_non_localhost_addresses() -> None:
    """ur_rtde asks `is in remote control` for hosts other than 127.0.0.1; a local-mode robot refuses."""
    proc = UrEmulatorProcess(host=free_loopback_host(), speed=SPEED, remote_control=False)
    proc.start()
    try:
        with pytest.raises(RuntimeError, match="remote control"):
            rtde_control.RTDEControlInterface(proc.host)
        flags = rtde_control.RTDEControlInterface.Flags
        c = rtde_control.RTDEControlInterface(
            proc.host, -1.0, flags.FLAG_UPLOAD_SCRIPT | flags.FLAG_DISABLE_REMOTE_CONTROL_CHECK
        )
        assert c.isProgramRunning()
        c.disconnect()
    finally:
        proc.stop()


def test_true_kinematics_are_for_the_world_only() -> None:
    rng = np.random.default_rng(3)
    true_dh = kinematics.perturbed(DH, rng, 0.001, math.radians(0.05))
    emu = UrControllerEmulator(host="127.0.0.1", true_dh=true_dh)  # not started: pure state
    nominal = kinematics.forward(DH, emu.q)
    np.testing.assert_allclose(kinematics.pose_to_matrix(emu.tcp_pose), nominal, atol=1e-12)  # reported: nominal
    err = np.linalg.norm(emu.T_base_flange_true()[:3, 3] - nominal[:3, 3])
    assert 1e-5 < err < 0.02  # the world's flange differs by the kinematic error


def test_path_move_runs_the_injected_path(emu: UrEmulatorProcess, ready: object) -> None:
    p1 = list(HOME_Q)
    p1[0] += 0.3
    p2 = list(HOME_Q)
    p2[0] += 0.6
    p2[1] += 0.1
    assert ready.moveJ([[*p1, 1.0, 1.4, 0.0], [*p2, 1.0, 1.4, 0.0]])  # type: ignore[attr-defined]
    np.testing.assert_allclose(emu.q, p2, atol=1e-4)  # the client prints the path with 6 digits
    assert emu.get("commands_seen")[-1] == 45
