"""laser_scan's location of a scan's spots: the pass's linearised views are used again only for the model they
were made from, and every shot is matched with the daemon's gates (`match_shot`)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import states.laser_scan as laser_scan
from cellctl.settings import Settings
from cellctl.vision.matching import LocatedSpots

AIMS = [(0.1, 0.2, -0.3), (0.15, 0.2, -0.3)]


def _scan() -> laser_scan.ScanResult:
    sc = laser_scan.ScanResult()
    for k, aim in enumerate(AIMS * 2):
        sc.shots.append({"cam0": np.zeros((0, 2)), "cam1": np.zeros((0, 2))})
        sc.ptu_rad.append((0.01 * k, -0.3))
        sc.aims_m.append(aim)
    return sc


def _located() -> LocatedSpots:
    return LocatedSpots(np.zeros((0, 3)), {}, {}, np.zeros(0, np.int64), np.zeros(0))


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> dict[str, list[Any]]:
    seen: dict[str, list[Any]] = {"linearised": [], "matched": []}

    def linearise(solver: Any, cams: Any, centre: Any, radius: float) -> Any:
        seen["linearised"].append((solver, tuple(np.round(centre, 6))))
        return ("fresh", tuple(np.round(centre, 6)))

    def match_shot(spots: Any, csm: Any, aim: Any, beams: Any, views: Any) -> LocatedSpots:
        seen["matched"].append((csm, aim, views))
        return _located()

    monkeypatch.setattr("cellctl.vision.matching.linearise", linearise)
    monkeypatch.setattr(laser_scan, "match_shot", match_shot)
    return seen


def _ctx(csm: Any) -> SimpleNamespace:
    cams = {"cam0": None, "cam1": None}
    return SimpleNamespace(settings=Settings(), csm=csm, devices=SimpleNamespace(cameras=cams), vision_s=0.0)


def test_the_passes_views_are_used_for_its_aims_and_the_rest_linearised_once(calls: dict[str, list[Any]]) -> None:
    ctx = _ctx("model")
    pass_views = {AIMS[0]: ("pass", AIMS[0])}
    laser_scan.locate_scan(ctx, _scan(), pass_views)  # type: ignore[arg-type]
    # The aim the pass linearised is not linearised again; the other once, for both of its shots.
    assert calls["linearised"] == [("model", AIMS[1])]
    assert [v for _, _, v in calls["matched"]] == [("pass", AIMS[0]), ("fresh", AIMS[1])] * 2
    assert all(csm == "model" for csm, _, _ in calls["matched"])
    assert pass_views == {AIMS[0]: ("pass", AIMS[0])}  # the pass's own cache is not written


def test_without_views_every_aim_is_linearised_with_the_current_model(calls: dict[str, list[Any]]) -> None:
    laser_scan.locate_scan(_ctx("refitted"), _scan())  # type: ignore[arg-type]
    assert calls["linearised"] == [("refitted", AIMS[0]), ("refitted", AIMS[1])]


def test_match_shot_uses_the_daemons_gate_and_region(monkeypatch: pytest.MonkeyPatch) -> None:
    got: dict[str, Any] = {}

    def match_spots(spots: Any, solver: Any, **kw: Any) -> LocatedSpots:
        got.update(kw)
        return _located()

    monkeypatch.setattr("cellctl.vision.matching.match_spots", match_spots)
    laser_scan.match_shot({}, None, AIMS[0], "beams", "views")
    assert got["gate_px"] == laser_scan.MATCH_GATE_PX
    assert got["region_radius_m"] == laser_scan.MATCH_RADIUS_M
    assert got["beams"] == "beams" and got["views"] == "views"
    np.testing.assert_array_equal(got["region_centre_m"], AIMS[0])
