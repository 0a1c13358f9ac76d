"""The twin's pan/tilt unit, driven by pyserial over a real pseudo-terminal."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator

import pytest
import serial
from hypothesis import example, given, settings
from hypothesis import strategies as st

from cellctl.twin.ptu_sim import (
    ARCSEC_PER_RAD,
    MOVE_DEADBAND_STEPS,
    PtuConfig,
    PtuSimulator,
    evaluate_move,
    move_duration,
    plan_move,
)

# Threads, TCP sockets and ptys opened by a test must be gone at its end (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("no_leaks")


@pytest.fixture
def sim() -> Iterator[PtuSimulator]:
    with PtuSimulator(speed=20.0) as unit:
        yield unit


@pytest.fixture
def port(sim: PtuSimulator) -> Iterator[serial.Serial]:
    ser = serial.Serial(sim.device_path, 9600, timeout=2.0)
    yield ser
    ser.close()


def ask(ser: serial.Serial, cmd: str) -> str:
    ser.write(cmd.encode() + b" ")
    line = ser.read_until(b"\n")
    assert line.endswith(b"\r\n"), f"no complete answer to {cmd!r}: {line!r}"
    return line.decode().strip()


# --- protocol -------------------------------------------------------------------------------------------------


def test_absolute_position_set_await_query(sim: PtuSimulator, port: serial.Serial) -> None:
    assert ask(port, "PP") == "* 0"
    assert ask(port, "PP1000") == "*"
    assert ask(port, "TP-500") == "*"
    assert ask(port, "A") == "*"
    assert ask(port, "PP") == "* 1000"
    assert ask(port, "TP") == "* -500"
    assert not sim.moving
    pan, tilt = sim.angles()
    assert pan == pytest.approx(1000 * 185.1428 / ARCSEC_PER_RAD, abs=1e-9)
    assert tilt == pytest.approx(-500 * 185.1428 / ARCSEC_PER_RAD, abs=1e-9)


def test_commands_are_case_insensitive_and_any_delimiter(port: serial.Serial) -> None:
    port.write(b"pp200\rA\n")
    assert port.read_until(b"\n") == b"*\r\n"
    assert port.read_until(b"\n") == b"*\r\n"
    assert ask(port, "pp") == "* 200"


def test_position_mid_move_lies_between_start_and_target(sim: PtuSimulator, port: serial.Serial) -> None:
    assert ask(port, "PS100") == "*"  # 3000 steps at 100 steps/s: 30 s cell time, 1.5 s wall
    assert ask(port, "PP3000") == "*"
    p = int(ask(port, "PP").split()[1])
    assert 0 <= p < 3000
    assert ask(port, "PD") == "* 3000"
    deadline = time.monotonic() + 10.0
    while sim.steps()[0] < 100 and time.monotonic() < deadline:  # let it get going, bounded
        time.sleep(0.01)
    assert ask(port, "H") == "*"
    assert ask(port, "A") == "*"
    stopped = int(ask(port, "PP").split()[1])
    assert 0 < stopped < 3000
    assert ask(port, "PD") == f"* {stopped}"


def test_relative_offset_adds_to_destination(port: serial.Serial) -> None:
    assert ask(port, "PP100") == "*"
    assert ask(port, "PO50") == "*"
    assert ask(port, "PO-20") == "*"
    assert ask(port, "TO-30") == "*"
    assert ask(port, "A") == "*"
    assert ask(port, "PP") == "* 130"
    assert ask(port, "TP") == "* -30"
    assert ask(port, "PO") == "* 0"


def test_speed_and_acceleration_set_and_query(sim: PtuSimulator, port: serial.Serial) -> None:
    assert ask(port, "PS") == "* 1000"
    assert ask(port, "PS1500") == "*"
    assert ask(port, "TS250") == "*"
    assert ask(port, "PA5000") == "*"
    assert ask(port, "PS") == "* 1500"
    assert ask(port, "TS") == "* 250"
    assert ask(port, "PA") == "* 5000"
    assert ask(port, "TA") == "* 2000"
    s = sim.axis_settings()
    assert s["pan"]["speed_sps"] == 1500 and s["tilt"]["speed_sps"] == 250
    assert ask(port, "PB") == "* 1000"  # base (start-up) speed, the PTU-D46's default
    assert ask(port, "TB57") == "*"
    assert ask(port, "TB") == "* 57"
    assert sim.axis_settings()["tilt"]["base_sps"] == 57


def test_resolution_and_limit_queries(port: serial.Serial) -> None:
    assert ask(port, "PR") == "* 185.1428"
    assert ask(port, "TR") == "* 185.1428"
    assert ask(port, "PN") == "* -3090"
    assert ask(port, "PX") == "* 3090"
    assert ask(port, "TN") == "* -1555"
    assert ask(port, "TX") == "* 604"
    assert ask(port, "PU") == "* 2900"
    assert ask(port, "TL") == "* 10"


def test_error_replies_change_nothing(port: serial.Serial) -> None:
    assert ask(port, "PP3091") == "! Maximum allowable Pan position is 3090"
    assert ask(port, "TP-1556") == "! Minimum allowable Tilt position is -1555"
    assert ask(port, "PO4000") == "! Maximum allowable Pan position is 3090"
    assert ask(port, "PS9999") == "! Maximum allowable Pan speed is 2900"
    assert ask(port, "TS1") == "! Minimum allowable Tilt speed is 10"
    assert ask(port, "PA0") == "! Minimum allowable Pan acceleration is 1"
    assert ask(port, "PPabc") == "! Illegal argument"
    assert ask(port, "PR5") == "! Illegal argument"
    assert ask(port, "XYZ") == "! Illegal command"
    assert ask(port, "PD") == "* 0"
    assert ask(port, "PS") == "* 1000"
    assert ask(port, "PP3090") == "*"  # the limit itself is allowed


def test_verbose_feedback_and_echo(port: serial.Serial) -> None:
    assert ask(port, "FV") == "*"
    assert ask(port, "PP") == "* Current Pan position is 0"
    assert ask(port, "PR") == "* 185.1428 seconds arc per Pan position"
    assert ask(port, "TS") == "* Target Tilt speed is 1000 positions/sec"
    assert ask(port, "TP9999") == "! Maximum allowable Tilt position is 604"
    assert ask(port, "EE") == "*"  # echo applies from the next command on
    assert ask(port, "PN") == "PN * Minimum Pan position is -3090"
    assert ask(port, "ED") == "ED *"
    assert ask(port, "FT") == "*"
    assert ask(port, "PN") == "* -3090"


def test_slaved_mode_moves_on_await(sim: PtuSimulator, port: serial.Serial) -> None:
    assert ask(port, "S") == "*"
    assert ask(port, "PP500") == "*"
    assert ask(port, "PD") == "* 500"
    assert not sim.moving and sim.steps() == (0.0, 0.0)
    assert ask(port, "A") == "*"
    assert ask(port, "PP") == "* 500"
    assert ask(port, "I") == "*"


def test_reset_drives_home(port: serial.Serial) -> None:
    assert ask(port, "PP300") == "*"
    assert ask(port, "A") == "*"
    assert ask(port, "R") == "!T!T!P!P*"
    assert ask(port, "PP") == "* 0"
    assert ask(port, "V").startswith("* Pan-Tilt Controller")


def test_stall_drops_commands_then_recovers(sim: PtuSimulator, port: serial.Serial) -> None:
    sim.stall(0.3)
    port.timeout = 0.1
    port.write(b"PP ")
    assert port.read_until(b"\n") == b""
    deadline = time.monotonic() + 5.0
    while sim._stalled() and time.monotonic() < deadline:  # bounded wait for the fault window to end
        time.sleep(0.02)
    port.timeout = 2.0
    port.reset_input_buffer()
    assert ask(port, "PP") == "* 0"


def test_symlink_is_created_and_removed(tmp_path: object) -> None:
    link = os.path.join(str(tmp_path), "ptu0")
    with PtuSimulator(link_path=link) as unit:
        assert os.path.realpath(link) == unit.device_path
        assert unit.port == link
        with serial.Serial(link, timeout=2.0) as ser:
            assert ask(ser, "PR") == "* 185.1428"
    assert not os.path.lexists(link)


def test_custom_config_is_served() -> None:
    cfg = PtuConfig(pan_resolution_arcsec=46.2857, pan_min_steps=-100, pan_max_steps=100)
    with PtuSimulator(config=cfg) as unit, serial.Serial(unit.device_path, timeout=2.0) as ser:
        assert ask(ser, "PR") == "* 46.2857"
        assert ask(ser, "PP101") == "! Maximum allowable Pan position is 100"


def test_bad_speed_is_refused() -> None:
    with pytest.raises(ValueError, match="speed"):
        PtuSimulator(speed=0)


# --- the motion profile (pure) --------------------------------------------------------------------------------

finite = st.floats(-5000, 5000, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(p0=finite, v0=st.floats(-3000, 3000), p1=finite, vmax=st.floats(1, 3000), amax=st.floats(1, 10000))
def test_plan_move_reaches_target_at_rest_within_limits(
    p0: float, v0: float, p1: float, vmax: float, amax: float
) -> None:
    phases = plan_move(p0, v0, p1, vmax, amax)
    assert all(ph.duration_s >= 0 and abs(ph.accel) <= amax * (1 + 1e-12) for ph in phases)
    end_p, end_v = evaluate_move(p0, v0, phases, math.inf)
    scale = max(1.0, abs(p0), abs(p1), v0 * v0 / amax)
    assert end_p == pytest.approx(p1, abs=1e-6 * scale)
    assert end_v == 0.0
    # Speed never exceeds the larger of the limit and the start speed, sampled along the profile.
    total = move_duration(phases)
    for k in range(21):
        _, v = evaluate_move(p0, v0, phases, total * k / 20)
        assert abs(v) <= max(vmax, abs(v0)) * (1 + 1e-9) + 1e-9


@given(p0=finite, p1=finite, vmax=st.floats(1, 3000), amax=st.floats(1, 10000))
@example(p0=0.0, p1=7.808283904686979e-11, vmax=1.0, amax=1.0)  # inside the deadband: found by CI's hypothesis
def test_plan_move_from_rest_is_symmetric_and_optimal(p0: float, p1: float, vmax: float, amax: float) -> None:
    phases = plan_move(p0, 0.0, p1, vmax, amax)
    d = abs(p1 - p0)
    # Time-optimal bang-coast-bang duration, derived independently; a move inside the deadband (far below one
    # step) is none. (A move of a few ulps, e.g. 1.0 -> 1.0000000000000002, may round to none: 30 ns here.)
    expected = 2 * math.sqrt(d / amax) if d < vmax * vmax / amax else d / vmax + vmax / amax
    if d < MOVE_DEADBAND_STEPS:
        expected = 0.0
    assert move_duration(phases) == pytest.approx(expected, rel=1e-9, abs=1e-6)


def test_plan_move_rejects_bad_limits() -> None:
    with pytest.raises(ValueError):
        plan_move(0, 0, 1, 0, 1)
    with pytest.raises(ValueError, match="vbase"):
        plan_move(0, 0, 1, 1, 1, -1)


@settings(max_examples=300, deadline=None)
@given(
    p0=finite,
    v0=st.floats(-3000, 3000),
    p1=finite,
    vmax=st.floats(1, 3000),
    amax=st.floats(1, 10000),
    vbase=st.floats(0, 3000),
)
def test_plan_move_with_a_base_speed_reaches_target_at_rest_within_limits(
    p0: float, v0: float, p1: float, vmax: float, amax: float, vbase: float
) -> None:
    phases = plan_move(p0, v0, p1, vmax, amax, vbase)
    assert all(ph.duration_s >= 0 and abs(ph.accel) <= amax * (1 + 1e-12) for ph in phases)
    end_p, end_v = evaluate_move(p0, v0, phases, math.inf)
    scale = max(1.0, abs(p0), abs(p1), v0 * v0 / amax)
    assert end_p == pytest.approx(p1, abs=1e-6 * scale)
    assert end_v == 0.0
    # Jumps only to speeds the unit reaches at once; never faster than the limit (or the start speed).
    vb = min(vbase, vmax)
    assert all(ph.v_start is None or abs(ph.v_start) <= vb * (1 + 1e-12) for ph in phases)
    total = move_duration(phases)
    for k in range(21):
        _, v = evaluate_move(p0, v0, phases, total * k / 20)
        assert abs(v) <= max(vmax, abs(v0)) * (1 + 1e-9) + 1e-9


@given(d=st.floats(1, 5000), vmax=st.floats(10, 2900), amax=st.floats(1, 10000), vbase=st.floats(10, 2900))
def test_from_rest_a_base_speed_move_is_the_optimal_one(d: float, vmax: float, amax: float, vbase: float) -> None:
    # Derived independently: at once to vb = min(vbase, vmax), ramp to vmax and back to vb (or a triangle), stop.
    vb = min(vbase, vmax)
    ramp = (vmax * vmax - vb * vb) / amax  # the distance of both ramps
    if d >= ramp:
        expected = 2 * (vmax - vb) / amax + (d - ramp) / vmax
    else:
        vp = math.sqrt(vb * vb + amax * d)
        expected = 2 * (vp - vb) / amax
    assert move_duration(plan_move(0.0, 0.0, d, vmax, amax, vbase)) == pytest.approx(expected, rel=1e-9, abs=1e-9)


def test_at_the_d46_defaults_a_short_move_runs_at_the_base_speed() -> None:
    # The scan's moves are 6-13 steps: at the default 1000 steps/s base and target speed they take d / 1000 s,
    # where a ramp from rest at 2000 steps/s^2 took 2 sqrt(d / 2000) (10 steps: 0.010 s against 0.141 s).
    c = PtuConfig()
    phases = plan_move(0.0, 0.0, 10.0, c.speed_sps, c.accel_sps2, c.base_sps)
    assert move_duration(phases) == pytest.approx(0.010)
    assert evaluate_move(0.0, 0.0, phases, 0.005) == pytest.approx((5.0, 1000.0))
