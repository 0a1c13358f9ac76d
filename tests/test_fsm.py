"""The state table: every state x trigger pair is the table's transition or refused."""

from __future__ import annotations

import pytest

from cellctl.fsm import TRANSITIONS, TRIGGERS, CellModel, MachineError, State, build_machine, mermaid


class Guards:
    def __init__(self, start: bool = True, reset: bool = True, home: bool = False, resample: bool = False) -> None:
        self.start, self.reset, self.home, self.resample = start, reset, home, resample

    def may_start(self) -> bool:
        return self.start

    def may_reset(self) -> bool:
        return self.reset

    def must_go_home(self) -> bool:
        return self.home

    def must_resample(self) -> bool:
        return self.resample


def expected_dest(state: State, trigger: str, guards: Guards) -> str | None:
    """The destination the table gives, or None when the trigger is refused in this state."""
    for t in TRANSITIONS:
        if t.trigger != trigger or t.source not in ("*", state.label):
            continue
        if all(
            getattr(
                guards,
                {
                    "start_permitted": "start",
                    "reset_permitted": "reset",
                    "home_required": "home",
                    "resample_required": "resample",
                }[c],
            )
            for c in t.conditions
        ):
            return t.dest
        if t.conditions:
            continue
    return None


def allowed(state: State, trigger: str) -> bool:
    return any(t.trigger == trigger and t.source in ("*", state.label) for t in TRANSITIONS)


@pytest.mark.parametrize("state", list(State), ids=lambda s: s.label)
@pytest.mark.parametrize("trigger", TRIGGERS)
async def test_every_state_trigger_pair(state: State, trigger: str) -> None:
    guards = Guards()
    model = CellModel(guards)
    build_machine(model, initial=state)
    if not allowed(state, trigger):
        with pytest.raises(MachineError):
            await model.fire(trigger)
        assert model.state == state.label
        return
    assert await model.fire(trigger) is True
    assert model.state == expected_dest(state, trigger, guards)


async def test_guards_refuse_without_changing_state() -> None:
    model = CellModel(Guards(start=False, reset=False))
    build_machine(model, initial=State.IDLE)
    assert await model.fire("start") is False
    assert model.current is State.IDLE
    model = CellModel(Guards(start=False, reset=False))
    build_machine(model, initial=State.FAULT)
    assert await model.fire("reset") is False
    assert model.current is State.FAULT


@pytest.mark.parametrize(
    ("home", "resample", "dest"),
    [(True, False, "home"), (True, True, "home"), (False, True, "sample"), (False, False, "laser_scan")],
)
async def test_placed_goes_home_resamples_or_scans(home: bool, resample: bool, dest: str) -> None:
    model = CellModel(Guards(home=home, resample=resample))
    build_machine(model, initial=State.PLACE)
    assert await model.fire("placed")
    assert model.state == dest


async def test_a_whole_cycle_through_the_table() -> None:
    model = CellModel(Guards())
    build_machine(model)
    path = [
        "ready",
        "start",
        "homed",
        "surveyed",
        "sampled",
        "calibrated",
        "scanned",
        "rescan",
        "scanned",
        "corner_found",
        "gap_found",
        "inserted",
        "pressed",
        "lifted",
        "placed",
    ]
    for trig in path:
        assert await model.fire(trig), trig
    assert model.current is State.LASER_SCAN


def test_no_auto_transitions_and_state_codes_unique() -> None:
    model = CellModel()
    build_machine(model)
    assert not hasattr(model, "to_idle")
    assert len({s.value for s in State}) == len(State)
    assert all(s.value > 0 for s in State)  # 0 on the PLC means "no cell running"


def test_mermaid_has_every_row() -> None:
    text = mermaid()
    assert text.startswith("stateDiagram-v2")
    for t in TRANSITIONS:
        if t.source != "*":
            assert f"{t.source} --> {t.dest}: {t.trigger}" in text
    for s in State:
        if s is not State.FAULT:
            assert f"{s.label} --> fault: halt" in text
