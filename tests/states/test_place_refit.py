"""After the delivery `place` leaves the CSM model for the next target: the one fitted while the arm moved, else
one fitted now when `laser_scan` follows; when the cell goes home (the last group, a cycle stop) none, since the
next start fits its own after the survey and the sampling (`calibrate_csm`)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import states.place as place
from states.place import Place


def _ctx(**kw: Any) -> SimpleNamespace:
    base: dict[str, Any] = {
        "resample_needed": False,
        "cycle_stop_requested": False,
        "pallet_empty": False,
        "survey": SimpleNamespace(corner_m=(0.85, -0.3, 0.2), yaw_rad=0.0),
        "csm": "before",
        "scratch": {"target_estimate": np.zeros(3)},
    }
    base.update(kw)
    return SimpleNamespace(**base)


@pytest.fixture
def fits(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    calls: list[Any] = []

    def build(ctx: Any, target: Any) -> str:
        calls.append(target)
        return "refitted"

    monkeypatch.setattr(place, "build_solver", build)
    return calls


async def test_a_scan_follows_the_model_is_refitted_for_its_target(fits: list[Any]) -> None:
    ctx = _ctx()
    await Place._model_for_next_target(ctx, {})  # type: ignore[arg-type]
    assert ctx.csm == "refitted" and len(fits) == 1


async def test_the_model_fitted_while_the_arm_moved_is_taken_as_it_is(fits: list[Any]) -> None:
    ctx = _ctx()
    await Place._model_for_next_target(ctx, {"model": "fitted on the way"})  # type: ignore[arg-type]
    assert ctx.csm == "fitted on the way" and fits == []


@pytest.mark.parametrize(
    "kw", [{"pallet_empty": True}, {"cycle_stop_requested": True}, {"resample_needed": True}, {"survey": None}]
)
async def test_no_fit_when_the_cell_goes_home_or_re_samples(fits: list[Any], kw: dict[str, Any]) -> None:
    ctx = _ctx(**kw)
    await Place._model_for_next_target(ctx, {})  # type: ignore[arg-type]
    assert ctx.csm == "before" and fits == []
