"""The locate_gap state records every decision, a refusal too, so `cellctl replay --check` re-runs it."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from cellctl.faults import GapNotVerified
from cellctl.recording import checks
from cellctl.recording.checks import corner_from
from cellctl.settings import Settings
from cellctl.vision.stack import Recipe
from states.locate_gap import LocateGap

DATA = Path(__file__).parents[1] / "vision" / "data" / "recessed_face_row_denser.npz"


class _Csm:
    def __init__(self, sigma_m: float) -> None:
        self.sigma_m = sigma_m

    def location_sigma_m(self, _point: Any) -> np.ndarray:
        return np.full(3, self.sigma_m)


def _ctx() -> tuple[SimpleNamespace, list[tuple[str, Any, Any, str]]]:
    # The daemon's recorded spots of the pallet bench's scenario 14 (tests/vision/test_stack.py): refused today.
    z = np.load(DATA)
    params = json.loads(str(z["params_json"]))
    base = Settings()
    settings = base.model_copy(
        update={"vision": base.vision.model_copy(update={"min_clearance_m": params["min_clearance_m"]})}
    )
    recorded: list[tuple[str, Any, Any, str]] = []
    ctx = SimpleNamespace(
        settings=settings,
        scan=SimpleNamespace(
            points_m=z["xyz_50um"].astype(float) * 5e-5 + z["ref_m"], origins_m=z["origins"][z["origin_index"]]
        ),
        corner=corner_from(json.loads(str(z["corner_json"]))),
        recipe=Recipe(gap_height_m=float(z["recipe_gap_height_m"])),
        csm=_Csm(params["location_sigma_m"]),
        vision_s=0.0,
        retries={},
        scratch={},
        recipe_name="bags-25kg",
        memory=SimpleNamespace(pallet_id="p1"),
        group_index=0,
        recorder=None,
        decision=lambda name, inputs, outcome, reason="": recorded.append((name, inputs, outcome, reason)),
    )
    return ctx, recorded


def test_a_refused_gap_is_recorded_with_its_inputs_and_replays_to_the_same_fault() -> None:
    ctx, recorded = _ctx()
    with pytest.raises(GapNotVerified) as exc:
        asyncio.run(LocateGap().run(ctx))  # type: ignore[arg-type]
    assert len(recorded) == 1
    name, inputs, outcome, reason = recorded[0]
    assert (name, reason) == ("locate_gap", "refused")
    assert outcome == checks.error_outcome(exc.value)
    # As the recorder stores it (JSON), re-run by the replay checker: the same fault, nothing differs.
    assert checks.run_check(name, checks.plain(inputs), checks.plain(outcome), {}) == []
    assert ctx.vision_s > 0.0


def test_the_finger_moves_toward_the_better_bound_only_after_the_rounds_rescans() -> None:
    # A fresh pass's slot the middle does not fit is refused and rescanned (more spots measure it better); from the
    # round's FINGER_MOVE_AFTER_RESCANS-th gap rescan on the finger may move toward the better-bounded edge
    # (`finger_offset`). A rescan for the corner alone is not one: the slot was not measured again.
    from states.locate_gap import FINGER_MOVE_AFTER_RESCANS, gap_params

    ctx, _ = _ctx()
    budget = ctx.settings.vision.max_rescans
    assert 1 <= FINGER_MOVE_AFTER_RESCANS <= budget  # a move is possible within a round, never on a fresh pass
    for retries, want in (
        ({}, False),
        ({"fit_corner": 3}, False),
        ({"locate_gap": FINGER_MOVE_AFTER_RESCANS - 1}, False),
        ({"locate_gap": FINGER_MOVE_AFTER_RESCANS}, True),
        ({"locate_gap": budget}, True),
    ):
        ctx.retries = retries
        assert gap_params(ctx)["offset_finger"] is want  # type: ignore[arg-type]
    ctx.retries.clear()  # a new cycle, or the round after a reset: the pass is fresh again
    assert gap_params(ctx)["offset_finger"] is False
    # A smaller rescan budget than that: the move on the round's last attempt (none: on the only one).
    for small in range(FINGER_MOVE_AFTER_RESCANS):
        vision = ctx.settings.vision.model_copy(update={"max_rescans": small})
        ctx.settings = ctx.settings.model_copy(update={"vision": vision})
        ctx.retries = {"locate_gap": small} if small else {}
        assert gap_params(ctx)["offset_finger"] is True
        if small:
            ctx.retries = {"locate_gap": small - 1} if small > 1 else {}
            assert gap_params(ctx)["offset_finger"] is False


def test_each_groups_latest_edge_fit_refused_or_found_goes_to_the_other_groups_within_its_recipe() -> None:
    # The bags of one recipe are alike: the latest edge-radius fit of each of the recipe's other groups is passed to
    # locate_gap, whose median is then the radius of the ceiling's and the slot ends' edges
    # (cellctl.vision.stack.locate_gap). A group's own attempts are not: they collapse together.
    from states.locate_gap import EDGE_GROUPS_KEPT, gap_params, keep_edge_fit

    ctx, recorded = _ctx()
    assert gap_params(ctx)["edge_radius_fits_m"] == []
    with pytest.raises(GapNotVerified) as exc:
        asyncio.run(LocateGap().run(ctx))  # type: ignore[arg-type]
    fit = exc.value.context["gap"]["checks"]["edge_radius_fit_m"]
    assert gap_params(ctx)["edge_radius_fits_m"] == []  # its own group's: not passed to itself
    keep_edge_fit(ctx, {"edge_radius_fit_m": 0.011})  # type: ignore[arg-type]  # its next attempt: replaces it
    keep_edge_fit(ctx, {"edge_spots": 3.0})  # type: ignore[arg-type]  # no fit (too few spots): nothing kept
    ctx.group_index = 1
    assert gap_params(ctx)["edge_radius_fits_m"] == [0.011]
    assert fit != 0.011
    for g in range(2, 2 + EDGE_GROUPS_KEPT):
        ctx.group_index = g
        keep_edge_fit(ctx, {"edge_radius_fit_m": 0.007})  # type: ignore[arg-type]
    ctx.group_index = 99
    assert gap_params(ctx)["edge_radius_fits_m"] == [0.007] * EDGE_GROUPS_KEPT  # the recipe's last groups
    ctx.memory = SimpleNamespace(pallet_id="p2")  # the next pallet of the recipe: the same bags
    ctx.group_index = 2
    assert gap_params(ctx)["edge_radius_fits_m"] == [0.007] * EDGE_GROUPS_KEPT
    ctx.recipe_name = "bags-50kg"
    assert gap_params(ctx)["edge_radius_fits_m"] == []
    # the fits are among the recorded keywords: the replay checker locates with them again
    ctx.recipe_name = "bags-25kg"
    recorded.clear()
    with pytest.raises(GapNotVerified) as exc:
        asyncio.run(LocateGap().run(ctx))  # type: ignore[arg-type]
    assert exc.value.context["gap"]["checks"]["edge_radius_from_prior"] == 1.0
    name, inputs, outcome, _ = recorded[0]
    assert inputs["params"]["edge_radius_fits_m"] == [0.007] * EDGE_GROUPS_KEPT
    assert checks.run_check(name, checks.plain(inputs), checks.plain(outcome), {}) == []
