"""`cellctl sim`'s operator loop: when a run is over (the pallet, the wanted layers, a caller's CYCLE STOP)."""

from __future__ import annotations

from typing import Any

from cellctl.fsm import State
from cellctl.sim import _operate


class ScriptedPanel:
    """The twin's control channel replaced by a script of cell states (the loop's only input besides the
    daemon process); `cycle_stop` on the panel moves the script to the cell finishing the group and parking."""

    def __init__(self, script: list[tuple[State, int]], after_stop: list[tuple[State, int]]) -> None:
        self.script, self.after_stop = list(script), list(after_stop)
        self.pressed: list[str] = []

    def status(self) -> dict[str, Any]:
        state, delivered = self.script.pop(0) if len(self.script) > 1 else self.script[0]
        return {"state_code": int(state), "groups_delivered": delivered, "faults_active": 0}

    def panel(self, action: str) -> dict[str, Any]:
        self.pressed.append(action)
        if action == "cycle_stop":
            self.script = list(self.after_stop)
        return {}


class Running:
    returncode = None

    def poll(self) -> None:
        return None


def test_a_callers_cycle_stop_ends_the_run_once_the_cell_has_parked() -> None:
    cycle = [(State.IDLE, 0), (State.LASER_SCAN, 0), (State.INSERT, 1)] + [(State.INSERT, 1)] * 3
    panel = ScriptedPanel(cycle, after_stop=[(State.PRESS, 1), (State.PLACE, 1), (State.HOME, 2), (State.IDLE, 2)])

    def operator(status: dict[str, Any], control: Any) -> None:
        if status["state_code"] == State.INSERT and "cycle_stop" not in panel.pressed:
            control.panel("cycle_stop")

    # `groups` 8 of a limited run: without the caller's stop seen, the loop would wait out its time limit in IDLE.
    events = _operate(panel, [Running()], None, 8, True, 3, 30.0, operator)  # type: ignore[arg-type, list-item]
    assert [e["event"] for e in events] == ["start", "cycle_stop", "done"]
    assert events[1]["by"] == "operator" and events[2] == {**events[2], "delivered": 2, "after": "cycle_stop"}
    assert panel.pressed == ["start", "cycle_stop"]  # no START after the stop: the cell stays parked
