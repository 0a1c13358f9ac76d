"""`plc_check_command`: a commissioning check of the PLC link, for the lead to wire as `cellctl plc-check`."""

from __future__ import annotations

import asyncio
import itertools
import json
import statistics
import sys
import time
from typing import Any, TextIO

from cellctl.faults import CellFault

from .interface import PlcInputs
from .modbus import ModbusCellPlc
from .registers import RegisterMap


async def check_link(
    host: str,
    port: int = 502,
    unit_id: int = 1,
    seconds: float = 3.0,
    registers: RegisterMap = RegisterMap(),
    heartbeat_timeout_s: float = 0.5,
) -> dict[str, Any]:
    """Poll the PLC for `seconds` with the production driver and report what was seen.

    The driver writes the cell block as usual: state 0, no fault, no status bits, a counting heartbeat.
    """
    plc = ModbusCellPlc(host, port, unit_id=unit_id, registers=registers, heartbeat_timeout_s=heartbeat_timeout_s)
    samples: list[PlcInputs] = []
    rtts: list[float] = []
    events: list[dict[str, Any]] = []
    t0 = time.monotonic()

    def on_sample(s: PlcInputs) -> None:
        samples.append(s)
        rtts.append(plc.stats().last_read_rtt_s)

    def on_link(fault: CellFault | None) -> None:
        events.append({"t_s": round(time.monotonic() - t0, 3), **(fault.to_dict() if fault else {"ok": True})})

    plc.subscribe(on_sample)
    unsubscribe = plc.subscribe_link(on_link)
    await plc.start()
    try:
        await asyncio.sleep(seconds)
        ok_now = plc.link_ok()
    finally:
        unsubscribe()
        await plc.stop()
    first_ok = next((i for i, e in enumerate(events) if e.get("ok")), None)
    later_faults = [] if first_ok is None else [e for e in events[first_ok + 1 :] if "code" in e]
    changes = sum(1 for a, b in itertools.pairwise(samples) if a.heartbeat != b.heartbeat)
    last = samples[-1] if samples else None
    return {
        "plc": f"{host}:{port}",
        "unit_id": unit_id,
        "ok": bool(ok_now and first_ok is not None and not later_faults),
        "samples": len(samples),
        "heartbeat_changes": changes,
        "read_rtt_ms_median": round(statistics.median(rtts) * 1e3, 3) if rtts else None,
        "link_events": events,
        "last": None
        if last is None
        else {k: v for k, v in last.__dict__.items() if k != "t_s"} | {"commands": str(last.commands)},
    }


def plc_check_command(
    host: str,
    port: int = 502,
    unit_id: int = 1,
    seconds: float = 3.0,
    registers: RegisterMap = RegisterMap(),
    heartbeat_timeout_s: float = 0.5,
    out: TextIO | None = None,
) -> int:
    """Check the PLC link for `seconds` and print one JSON report.

    Returns:
        0 when the link was good at the end and no fault came after the first good sample, else 1.
    """
    report = asyncio.run(check_link(host, port, unit_id, seconds, registers, heartbeat_timeout_s))
    print(json.dumps(report), file=out or sys.stdout)
    return 0 if report["ok"] else 1
