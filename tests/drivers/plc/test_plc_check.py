"""The commissioning check (`plc_check_command`) against the twin's PLC and against no PLC."""

from __future__ import annotations

import io
import json

from conftest import free_port

from cellctl.twin.plc_sim import PlcSimulator
from drivers.plc.check import plc_check_command


def test_check_passes_against_a_live_plc() -> None:
    out = io.StringIO()
    with PlcSimulator(pallet_present=True, recipe=3) as sim:
        rc = plc_check_command("127.0.0.1", sim.port, seconds=0.4, out=out)
        assert sim.cell_writes() > 0  # the check wrote the cell block (state 0, counting heartbeat)
    report = json.loads(out.getvalue())
    assert rc == 0 and report["ok"]
    assert report["samples"] > 0 and report["heartbeat_changes"] >= 1
    assert report["last"]["recipe"] == 3 and report["last"]["pallet_present"] is True


def test_check_fails_without_a_plc() -> None:
    out = io.StringIO()
    rc = plc_check_command("127.0.0.1", free_port(), seconds=0.2, out=out)
    report = json.loads(out.getvalue())
    assert rc == 1 and not report["ok"] and report["samples"] == 0
    assert report["link_events"][0]["code"] == 1  # PlcLinkLost


def test_check_fails_on_a_frozen_heartbeat() -> None:
    out = io.StringIO()
    with PlcSimulator() as sim:
        sim.freeze_heartbeat(5.0)
        rc = plc_check_command("127.0.0.1", sim.port, seconds=0.8, heartbeat_timeout_s=0.3, out=out)
    report = json.loads(out.getvalue())
    assert rc == 1 and any(e.get("code") == 2 for e in report["link_events"])  # PlcHeartbeatStale
