"""The assembled twin: endpoints, world wiring and scenario faults, through the devices' own protocols."""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pymodbus.client import ModbusTcpClient

from cellctl.faults import CameraTimeout, PtuTimeout, TofFailed
from cellctl.twin.process import Twin, twin_command
from cellctl.twin.scenario import parse_scenario
from cellctl.twin.tof import tof_intrinsics
from cellctl.twin.ur_emulator import UrControllerEmulator, UrCycleSnapshot
from cellctl.twin.world import World
from drivers.camera.frame_client import FrameServerCamera
from drivers.ptu.serial import FlirPanTilt
from drivers.tof.frame_client import FrameServerTof

# Threads, TCP sockets and ptys opened by a test must be gone at its end (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("no_leaks_module")


# Small images keep the renders cheap; the geometry is the default cell's.
SMALL = {"cameras": {"resolution": [320, 256]}, "tof": {"resolution": [160, 120]}}
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def twin(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Twin]:
    link = str(tmp_path_factory.mktemp("twin") / "dev" / "ptu")
    tw = Twin(parse_scenario(SMALL), speed=10.0, host="127.0.3.2", plc_port=0, frames_port=0, ptu_link=link)
    tw.start()
    tw.warm_up()
    yield tw
    tw.stop()


def test_endpoints(twin: Twin) -> None:
    ep = json.loads(json.dumps(twin.endpoints()))
    assert ep["robot"] == {
        "host": "127.0.3.2",
        "rtde_port": 30004,
        "dashboard_port": 29999,
        "script_port": 30003,
        "model": "ur10e",
    }
    assert ep["plc"]["host"] == "127.0.3.2" and ep["plc"]["port"] > 0
    assert os.path.realpath(ep["ptu"]["port"]) == ep["ptu"]["device"]
    assert ep["frames"]["devices"] == ["cam0", "cam1", "cam2", "tof"]


async def test_ptu_moves_the_worlds_laser_head(twin: Twin) -> None:
    async with FlirPanTilt(twin.endpoints()["ptu"]["port"]) as ptu:
        await ptu.move_to(0.7, -0.8, timeout_s=10.0)
        pan, tilt = await ptu.position()
    deadline = time.monotonic() + 5.0
    # The world is refreshed each controller cycle: wait with the tolerance asserted below (the default relative
    # 1e-6 let a world 5e-7 rad behind the reading through the wait, then fail the assertion: a fresh-clone CI run).
    while twin.world.ptu() != pytest.approx((pan, tilt), abs=1e-9) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert twin.world.ptu() == pytest.approx((pan, tilt), abs=1e-9)
    assert (pan, tilt) == pytest.approx((0.7, -0.8), abs=1e-3)


async def test_cameras_and_tof_serve_rendered_frames(twin: Twin) -> None:
    host, port = twin.frames.address  # type: ignore[union-attr]
    cams = [FrameServerCamera(host, port, f"cam{i}", resolution=(320, 256)) for i in range(3)]
    tof = FrameServerTof(host, port, resolution=(160, 120))
    try:
        frames = [await c.capture(timeout_s=20.0) for c in cams]
        depth = await tof.capture(timeout_s=20.0)
    finally:
        for c in cams:
            await c.close()
        await tof.close()
    for f in frames:
        assert f.image.shape == (256, 320) and 5 < float(f.image.mean()) < 250  # a scene, not a blank frame
    assert not np.array_equal(frames[0].image, frames[1].image)
    assert depth.intrinsics == pytest.approx(tof_intrinsics(twin.world))
    assert depth.depth_mm.shape == (120, 160)


def test_truth_names_the_stack_and_the_faults(twin: Twin) -> None:
    truth = json.loads(json.dumps(twin.truth()))
    assert truth["groups"] == 8 and len(truth["group_truth"]) == 8
    assert truth["faults"] == [] and truth["contacts"] == []


async def test_injected_device_faults(twin: Twin) -> None:
    host, port = twin.frames.address  # type: ignore[union-attr]
    cam, tof = FrameServerCamera(host, port, "cam1"), FrameServerTof(host, port)
    try:
        twin.inject(parse_scenario({"faults": [{"kind": "camera_timeout", "at_s": 0, "duration_s": 1.0}]}).faults[0])
        with pytest.raises(CameraTimeout):
            await cam.capture(timeout_s=0.2)
        twin.inject(parse_scenario({"faults": [{"kind": "tof_fail", "at_s": 0, "duration_s": 1.0}]}).faults[0])
        with pytest.raises(TofFailed):
            await tof.capture(timeout_s=5.0)
    finally:
        await cam.close()
        await tof.close()
    twin.inject(parse_scenario({"faults": [{"kind": "ptu_timeout", "at_s": 0, "duration_s": 1.0}]}).faults[0])
    ptu = FlirPanTilt(twin.endpoints()["ptu"]["port"], timeout_s=0.2)
    try:
        with pytest.raises(PtuTimeout):
            await ptu.open()
    finally:
        await ptu.close()


# --- wiring of one controller cycle (unstarted twin: the test plays the controller's cycle) -----------------


def snapshot(t_s: float, do_bits: int, q: tuple[float, ...] = (0.1, -1.5, 1.4, -1.5, -1.6, 0.2)) -> UrCycleSnapshot:
    return UrCycleSnapshot(
        t_s=t_s,
        q=np.array(q),
        qd=np.zeros(6),
        tcp_pose=np.zeros(6),
        digital_output_bits=do_bits,
        digital_input_bits=0,
        protective_stopped=False,
        program_running=True,
        robot_mode=7,
        safety_mode=1,
    )


def test_cycle_copies_joints_outputs_and_animates_the_press() -> None:
    tw = Twin(parse_scenario(SMALL), speed=1.0, ptu_link=None, press_travel_s=0.4)
    tw.ur = UrControllerEmulator(host="127.0.3.9")  # never started: only its I/O image is used
    tw.judge = None
    tw._on_cycle(snapshot(0.0, 0b1))
    s = tw.world.snapshot()
    assert s.q == pytest.approx((0.1, -1.5, 1.4, -1.5, -1.6, 0.2)) and s.do(0) and not s.do(1)
    tw._on_cycle(snapshot(0.1, 0b101))  # DO2: press extends
    assert tw.world.press_position() == 0.25
    assert not tw.ur.digital_input_bits & (1 << 16)
    for k in range(2, 6):
        tw._on_cycle(snapshot(0.1 * k, 0b101))
    assert tw.world.press_position() == 1.0
    assert tw.ur.digital_input_bits & (1 << 16)  # tool DI0: press at its end position
    tw._on_cycle(snapshot(0.6, 0b001))
    assert tw.world.press_position() == pytest.approx(0.75)
    assert not tw.ur.digital_input_bits & (1 << 16)


def test_laser_fail_keeps_the_lasers_dark() -> None:
    tw = Twin(parse_scenario(SMALL), speed=1.0, ptu_link=None)
    tw.ur = UrControllerEmulator(host="127.0.3.9")
    tw.judge = None
    tw.inject(parse_scenario({"faults": [{"kind": "laser_fail", "at_s": 0, "duration_s": 30.0}]}).faults[0])
    tw._on_cycle(snapshot(0.0, 0b1011))
    s = tw.world.snapshot()
    assert not s.do(0) and not s.do(1) and s.do(3)


# --- the scenario's fault schedule --------------------------------------------------------------------------


def test_faults_fire_at_time_and_on_state() -> None:
    sc = parse_scenario(
        {
            **SMALL,
            "faults": [
                {"kind": "ptu_timeout", "at_s": 0.0, "duration_s": 0.5},
                {"kind": "tof_fail", "at_state": "laser_scan", "duration_s": 0.5},
                {"kind": "camera_timeout", "at_state": "insert", "layer": 3, "duration_s": 0.5},
            ],
        }
    )
    with Twin(sc, speed=10.0, host="127.0.3.4", plc_port=0, frames_port=0, ptu_link=None) as tw:
        deadline = time.monotonic() + 10.0
        while tw.faults[0].fired_cell_s is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert tw.faults[0].fired_cell_s is not None
        assert tw.faults[1].fired_cell_s is None
        # The cell reports its state in PLC register 100 over Modbus: 7 = laser_scan.
        client = ModbusTcpClient("127.0.3.4", port=tw.plc.port)
        try:
            assert client.connect()
            assert not client.write_register(100, 10, device_id=1).isError()  # insert, but layer 0
            assert not client.write_register(100, 7, device_id=1).isError()
            deadline = time.monotonic() + 10.0
            while tw.faults[1].fired_cell_s is None and time.monotonic() < deadline:
                time.sleep(0.02)
        finally:
            client.close()
        assert tw.faults[1].fired_cell_s is not None and tw.faults[1].error is None
        assert tw.faults[2].fired_cell_s is None  # its layer has not come
        assert [f["kind"] for f in tw.truth()["faults"]] == ["ptu_timeout", "tof_fail", "camera_timeout"]


# --- the command ----------------------------------------------------------------------------------------------


def frames_truth(ep: dict) -> dict:
    """The twin's truth over the frame server's `truth` op (what the sim report uses)."""
    with socket.create_connection((ep["frames"]["host"], ep["frames"]["port"]), timeout=10.0) as s:
        body = json.dumps({"op": "truth"}).encode()
        s.sendall(struct.pack(">I", len(body)) + body)
        f = s.makefile("rb")
        (n,) = struct.unpack(">I", f.read(4))
        header = json.loads(f.read(n))
        f.close()
    assert header["ok"], header
    return header["truth"]


async def test_twin_command_serves_the_real_clients_and_stops_on_sigterm(tmp_path: Path) -> None:
    # ur_rtde holds the GIL while it connects, so its peer must live in another process: the real `cellctl twin`.
    import rtde_io
    import rtde_receive

    scenario = tmp_path / "small.toml"
    scenario.write_text("[cameras]\nresolution = [640, 512]\n[tof]\nresolution = [160, 120]\n")
    code = (
        "import sys; from cellctl.twin.process import twin_command; "
        f"sys.exit(twin_command({str(scenario)!r}, 10.0, host='127.0.3.3', plc_port=0, frames_port=0, "
        f"ptu_link={str(tmp_path / 'ptu')!r}))"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        ep = json.loads(proc.stdout.readline())
        assert ep["robot"]["host"] == "127.0.3.3" and ep["ptu"]["port"] == str(tmp_path / "ptu")
        assert os.path.islink(tmp_path / "ptu")

        # PTU over the pty symlink -> the world's laser head, aimed (as the daemon would) near the corner.
        world = World(parse_scenario({"cameras": {"resolution": [640, 512]}}))
        target = np.array(world.group_truth(world.n_groups).corner_m) + np.array([0.05, 0.10, -0.05])
        aim = world.aim_ptu(target, "grid")
        async with FlirPanTilt(ep["ptu"]["port"]) as ptu:
            await ptu.move_to(*aim, timeout_s=10.0)
            pan, tilt = await ptu.position()
        dev = frames_truth(ep)["devices"]
        assert (dev["pan_rad"], dev["tilt_rad"]) == pytest.approx((pan, tilt), abs=1e-9)

        cam = FrameServerCamera(ep["frames"]["host"], ep["frames"]["port"], "cam0", resolution=(640, 512))
        rcv = rtde_receive.RTDEReceiveInterface("127.0.3.3")
        io = rtde_io.RTDEIOInterface("127.0.3.3")
        try:
            dark = await cam.capture(timeout_s=10.0)
            assert dark.seq == 0
            # Robot digital outputs -> world (grid laser, press), press end position -> tool DI0, over RTDE.
            assert io.setStandardDigitalOut(1, True) and io.setStandardDigitalOut(2, True)
            deadline = time.monotonic() + 10.0
            while frames_truth(ep)["devices"]["press_position"] < 1.0 and time.monotonic() < deadline:
                time.sleep(0.05)
            dev = frames_truth(ep)["devices"]
            assert dev["digital_outputs"] & 0b111 == 0b110 and dev["press_position"] == 1.0
            while not rcv.getActualDigitalInputBits() & (1 << 16) and time.monotonic() < deadline:
                time.sleep(0.01)
            assert rcv.getActualDigitalInputBits() & (1 << 16)  # tool DI0
            lit = await cam.capture(timeout_s=10.0)
        finally:
            io.disconnect()
            rcv.disconnect()
            del io, rcv
            await cam.close()
        # The grid's spots appear where the head points, and only with DO1 on.
        diff = lit.image.astype(int) - dark.image.astype(int)
        assert diff.max() > 60 and (diff > 40).sum() >= 10

        proc.terminate()
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert out == ""  # exactly one line on stdout
    assert not os.path.lexists(tmp_path / "ptu")


def test_twin_command_rejects_a_bad_scenario(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[stack]\nyaw_degrees = 5\n")
    assert twin_command(bad, 1.0) == 2
    assert "stack.yaw_degrees: unknown key" in capsys.readouterr().err
    good = tmp_path / "good.toml"
    good.write_text("")
    assert twin_command(good, -1.0) == 2
    assert "speed must be a positive number" in capsys.readouterr().err


def test_served_frames_are_deterministic_for_seed_and_sequence() -> None:
    def frames(seed: int) -> list[bytes]:
        tiny = {"cameras": {"resolution": [128, 96]}, "scenario": {"seed": seed}}
        tw = Twin(parse_scenario(tiny), speed=1.0, ptu_link=None)
        render = tw._renderers()["cam0"]
        return [render(seq).image.tobytes() for seq in (0, 1)]  # type: ignore[union-attr]

    a, b, c = frames(3), frames(3), frames(4)
    assert a == b
    assert a[0] != a[1]  # noise, jitter and flicker change per frame
    assert a[0] != c[0]


def insertion_q(tw: Twin, tip_world: tuple[float, float, float]) -> tuple[float, ...]:
    """Joint angles (true kinematics) that put the blade tip at a world point in the insertion posture."""
    from cellctl.csm.kinematics import inverse_numeric

    R = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # flange z -> +x, flange y -> up
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.array(tip_world) - R @ tw.world.tool_juncture_flange
    q = inverse_numeric(tw.world.true_dh, T, np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0]))
    return tuple(float(v) for v in q)


def test_contact_raises_a_protective_stop_once_per_push() -> None:
    tw = Twin(parse_scenario(SMALL), speed=1.0, ptu_link=None)
    from cellctl.twin.judge import Judge

    tw.ur = UrControllerEmulator(host="127.0.3.9")
    tw.judge = Judge(tw.world)
    # The top group spans z 0.204..0.324 and x from its face; its gap slot is at y -0.2..0.1: stay clear of it.
    x0 = tw.world.group_truth(tw.world.n_groups).corner_m[0]
    free = insertion_q(tw, (x0 - 0.08, 0.40, 0.28))  # 8 cm in front of the top group's face
    inside = insertion_q(tw, (x0 + 0.02, 0.40, 0.30))  # 2 cm into the bags (clearance about -18 mm)
    deeper = insertion_q(tw, (x0 + 0.06, 0.40, 0.29))  # further in (about -40 mm)
    tw._on_cycle(snapshot(0.0, 0, free))
    assert not tw.ur.protective_stopped and tw.contacts == []
    tw._on_cycle(snapshot(0.002, 0, inside))
    assert tw.ur.protective_stopped and len(tw.contacts) == 1
    assert tw.contacts[0]["detail"]["clearance_m"] < 0
    assert tw.ur.unlock_protective_stop()
    tw._on_cycle(snapshot(0.004, 0, inside))  # still in contact, not pushing: the daemon may back out
    assert not tw.ur.protective_stopped
    tw._on_cycle(snapshot(0.006, 0, deeper))  # pushing further in: stopped again
    assert tw.ur.protective_stopped and len(tw.contacts) == 2
    assert tw.ur.unlock_protective_stop()
    tw._on_cycle(snapshot(0.008, 0, free))
    tw._on_cycle(snapshot(0.010, 0, inside))  # a new contact after backing out
    assert tw.ur.protective_stopped and len(tw.contacts) == 3
    report = tw.truth()["judge"]
    assert any(g["contact"] for g in report["groups"])


@pytest.mark.parametrize("path", sorted((ROOT / "config" / "scenarios").glob("*.toml")), ids=lambda p: p.stem)
def test_every_shipped_scenario_assembles(path: Path) -> None:
    tw = Twin(path, speed=1.0, ptu_link=None)
    assert len(tw.faults) == len(tw.scenario.faults)
    assert set(tw._renderers()) == {f"cam{i}" for i in range(tw.scenario.cameras.count)} | {"tof"}


def test_every_fault_kind_injects_on_a_running_twin() -> None:
    from cellctl.twin.scenario import FaultKind

    kinds = list(FaultKind.__args__)  # type: ignore[attr-defined]
    sc = parse_scenario({**SMALL, "faults": [{"kind": k, "at_s": 1e6, "duration_s": 0.3} for k in kinds]})
    with Twin(sc, speed=10.0, host="127.0.3.6", plc_port=0, frames_port=0, ptu_link=None) as tw:
        for ev in tw.faults:
            tw.inject(ev)
            assert ev.error is None, (ev.kind, ev.error)
            assert ev.fired_cell_s is not None
            if ev.kind == "protective_stop":
                assert tw.ur.protective_stopped
            if ev.kind == "ptu_timeout":
                assert tw.ptu._stalled()
        assert not tw.plc.link_up()
        time.sleep(0.05)  # a few controller cycles
        assert tw.truth()["devices"]["safety_mode"] == 7  # power_loss came last: robot emergency stop
        deadline = time.monotonic() + 10.0
        while not (tw.plc.link_up() and tw.truth()["devices"]["safety_mode"] == 1) and time.monotonic() < deadline:
            time.sleep(0.02)  # the windows end: PLC listens again, the e-stop is released
        assert tw.plc.link_up()
        dev = tw.truth()["devices"]
        assert dev["safety_mode"] == 1 and dev["robot_mode"] == 3  # released, arm powered off


def test_a_second_twin_on_the_same_address_fails_cleanly(twin: Twin) -> None:
    other = Twin(parse_scenario(SMALL), speed=1.0, host="127.0.3.2", plc_port=0, frames_port=0, ptu_link=None)
    with pytest.raises(OSError):
        other.start()  # the UR ports of 127.0.3.2 are taken; everything it started is closed again
    assert other.frames is None and other.plc is None and other.ur is None


def test_operator_panel_over_the_frame_server(twin: Twin) -> None:
    with socket.create_connection(twin.frames.address, timeout=10.0) as s:  # type: ignore[union-attr]
        f = s.makefile("rb")

        def ask(header: dict) -> dict:
            body = json.dumps(header).encode()
            s.sendall(struct.pack(">I", len(body)) + body)
            (n,) = struct.unpack(">I", f.read(4))
            return json.loads(f.read(n))

        st = ask({"op": "control", "action": "status"})
        assert st["ok"] and st["status"]["state_code"] == 0 and st["status"]["faults_pending"] == 0
        assert ask({"op": "control", "action": "open_safety"})["ok"]
        assert not twin.plc.status() & 1  # SAFETY_OK dropped on the simulated PLC
        assert ask({"op": "control", "action": "close_safety"})["ok"]
        assert twin.plc.status() & 1
        bad = ask({"op": "control", "action": "explode"})
        assert not bad["ok"] and "unknown action" in bad["error"]
        f.close()
