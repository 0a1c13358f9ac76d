"""End to end: `cellctl sim` runs the twin and the production daemon as separate processes on loopback.

Every device goes over its real protocol (ur_rtde against the UR emulator, pymodbus against the PLC simulator,
pyserial on the PTU's pty, the frame server for the cameras), so these tests exercise the product as shipped.
The twin runs fast (`speed`), the daemon in wall time.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from cellctl.faults import fault_by_code
from cellctl.fsm import State
from cellctl.sim import run_pallet

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "config" / "scenarios"
SPEED = 4.0

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """config/sim.toml without camera frames in the recording (1.3 MB each: gigabytes per pallet)."""
    text = (ROOT / "config" / "sim.toml").read_text()
    text = text.replace("images = true", "images = false")
    text = text.replace('recipes_dir = "recipes"', f'recipes_dir = "{ROOT / "config" / "recipes"}"')
    assert "images = false" in text
    path = tmp_path_factory.mktemp("config") / "sim.toml"
    path.write_text(text)
    return path


def picked_layers(report: dict[str, Any]) -> int:
    return sum(1 for lay in report["layers"] if lay["outcome"] == "picked")


def test_default_scenario_first_layers_without_contact(tmp_path: Path, config: Path) -> None:
    """The CI-sized run: the first two layers of the default pallet, picked, counted, recorded."""
    report = run_pallet(SCENARIOS / "default.toml", tmp_path, speed=SPEED, config=config, layers=2)
    s = report["summary"]
    assert s["contacts"] == 0
    assert s["picked"] == s["groups"] == 2, json.dumps(report["layers"], indent=1)
    assert s["cell_delivered"] == s["twin_picked"] == 2
    for lay in report["layers"]:
        assert lay["clearance_mm"] is not None and lay["clearance_mm"] > 0
        assert abs(lay["insert_error_vertical_mm"]) < 6.0  # the finger 12 mm thick in a slot of 28 mm or more
    assert any(p.endswith(".events.mcap") for p in report["mcap"])
    # The post-mortem path on a real recording: the corner and gap decisions re-run to identical results.
    from cellctl.recording.replay import replay_command

    assert replay_command(tmp_path / "mcap", check=True) == 0


@pytest.mark.slow
def test_default_pallet_every_group_without_contact(tmp_path: Path, config: Path) -> None:
    report = run_pallet(SCENARIOS / "default.toml", tmp_path, speed=SPEED, config=config)
    s = report["summary"]
    assert s["contacts"] == 0
    assert s["picked"] == s["groups"] == 8, json.dumps(report["layers"], indent=1)
    for lay in report["layers"]:
        # The blade went into the slot and never touched it: the judge's smallest clearance on the true geometry.
        # (`gap_error_mm` is the located centre, in the robot's nominal frame as CSM locates it, against the true
        # centre in the world frame: it carries the arm's kinematic error, which CSM positioning cancels -- 6.1-9.6
        # mm on this scenario while the blade's `insert_error_mm` was 0.7-6.8. The vision's accuracy targets are
        # issue 7's bench/vision_accuracy.py, end to end: where the commanded juncture truly goes.)
        assert lay["clearance_mm"] is not None and lay["clearance_mm"] > 0
        assert lay["gap_error_mm"] is not None and lay["insert_error_mm"] is not None
    assert (tmp_path / "report.json").exists()
    assert report["mcap"], "the daemon recorded nothing"


@pytest.mark.slow
@pytest.mark.timeout(700)  # the run's own wall-time limit is 400 s, plus twin start-up and the report
def test_cycle_stop_finishes_the_group_in_hand(tmp_path: Path, config: Path) -> None:
    pressed: dict[str, int] = {}

    def operator(status: dict[str, Any], control: Any) -> None:
        # Press CYCLE STOP while the cell is inserting into the second group.
        if not pressed and status["groups_delivered"] == 1 and status["state_code"] == State.INSERT:
            control.panel("cycle_stop")
            pressed["at"] = status["groups_delivered"]

    report = run_pallet(
        SCENARIOS / "default.toml", tmp_path, speed=SPEED, on_status=operator, layers=8, timeout_s=400, config=config
    )
    assert pressed, "the test never saw the second insertion"
    assert picked_layers(report) == 2  # the group in hand was finished, no further one started
    assert report["summary"]["contacts"] == 0
    assert any(e["event"] == "done" for e in report["operator"])


@pytest.mark.slow
@pytest.mark.timeout(600)  # the run's own wall-time limit is 300 s, plus twin start-up and the report
def test_halt_mid_insert_stops_the_robot_then_resumes(tmp_path: Path, config: Path) -> None:
    seen: dict[str, Any] = {}

    def operator(status: dict[str, Any], control: Any) -> None:
        if "halted" not in seen and status["state_code"] == State.INSERT:
            control.panel("halt")
            seen["halted"] = status["groups_delivered"]
        elif "halted" in seen and "released" not in seen and status["state_code"] == State.FAULT:
            seen["fault_code"] = status["fault_code"]
            control.panel("release_halt")
            seen["released"] = True

    report = run_pallet(
        SCENARIOS / "default.toml", tmp_path, speed=SPEED, on_status=operator, layers=2, timeout_s=300, config=config
    )
    assert seen.get("fault_code") == 4, seen  # PlcHalt
    assert picked_layers(report) == 2
    assert report["summary"]["contacts"] == 0


# kind -> the fault codes the cell may report first for it (a power loss takes the PLC link and the robot)
FAULT_CODES = {
    "plc_drop": {1, 2},
    "rtde_drop": {10, 12},
    "protective_stop": {11},
    "camera_timeout": {30},
    "laser_fail": {42},
    "ptu_timeout": {40},
    "tof_fail": {32},
    "power_loss": {1, 2, 10, 13, 17},
}


@pytest.mark.slow
@pytest.mark.timeout(700)  # the run's own wall-time limit is 400 s, plus twin start-up and the report
@pytest.mark.parametrize("kind", sorted(FAULT_CODES))
def test_fault_scenario_reports_the_code_and_resumes_after_reset(tmp_path: Path, kind: str, config: Path) -> None:
    # Every shipped fault fires on layer 0 or 1: two layers show the fault, the reset and the resumption.
    report = run_pallet(SCENARIOS / f"{kind}.toml", tmp_path, speed=SPEED, timeout_s=400, config=config, layers=2)
    codes = {int(c) for c in report["summary"]["faults"]}
    assert codes & FAULT_CODES[kind], (kind, codes, [fault_by_code(c).__name__ for c in codes])
    assert any(e["event"] == "reset" for e in report["operator"]), report["operator"]
    # Resumed after the reset: every group delivered exactly once (the twin's count and the cell's agree).
    assert picked_layers(report) == report["summary"]["groups"], json.dumps(report["layers"], indent=1)
    assert report["summary"]["cell_delivered"] == report["summary"]["twin_picked"] == report["summary"]["groups"]
    assert report["summary"]["contacts"] == 0
