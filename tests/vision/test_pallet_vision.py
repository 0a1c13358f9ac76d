"""bench/pallet_vision.py: the pallet bench's scenarios through the vision alone, CSM against the true cameras (the
README's and the closing notes' split of the misses rests on its bookkeeping and on vision_accuracy's rows)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import tomli_w

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import pallet_vision


def test_bands_cover_every_height_once() -> None:
    assert pallet_vision.band(0.0) == "<24"
    assert pallet_vision.band(23.99) == "<24"
    assert pallet_vision.band(24.0) == "24-30"
    assert pallet_vision.band(37.99) == "30-38"
    assert pallet_vision.band(38.0) == ">=38"
    with pytest.raises(ValueError, match="no band"):
        pallet_vision.band(-1.0)


def _layer(scenario: int, group: int, height: float, csm: float | None, true: float | None) -> dict:
    """A layer whose modes found the gap with claimed minus true clearance `csm` / `true` (None: refused)."""

    def mode(over: float | None) -> dict:
        if over is None:
            return {"found": False, "fault": "GapTooSmall: ...", "claimed_clearance_mm": None}
        return {"found": True, "fault": None, "claimed_clearance_mm": 4.0 + over, "true_clearance_mm": 4.0}

    return {"scenario": scenario, "group": group, "true_gap_height_mm": height, "csm": mode(csm), "true": mode(true)}


def test_summary_splits_the_misses_between_the_models_and_the_rest() -> None:
    layers = [
        _layer(0, 2, 45.0, -2.0, -1.0),
        _layer(0, 1, 22.0, None, -0.5),  # only the true cameras find it: the CSM's share
        _layer(1, 2, 40.0, -3.0, -2.5),
        _layer(1, 1, 19.8, None, None),  # neither: the bags and the cell's sight of the slot
    ]
    out = pallet_vision.summarise(layers)
    assert out["layers"] == 4
    assert out["csm"]["found"] == 2 and out["true"]["found"] == 3
    assert out["csm"]["not_found"] == ["0/g1", "1/g1"] and out["true"]["not_found"] == ["1/g1"]
    assert out["found_true_only"] == ["0/g1"] and out["found_csm_only"] == []
    assert out["true"]["by_true_slot_mm"]["<24"] == {"layers": 2, "found": 1}
    assert out["csm"]["by_true_slot_mm"][">=38"] == {"layers": 2, "found": 2}
    # the worst claim over the truth among the found layers (a claim above the truth shows as > 0)
    assert out["csm"]["worst_claimed_minus_true_mm"] == -2.0
    assert out["true"]["worst_claimed_minus_true_mm"] == -0.5


def test_vision_accuracy_rows_carry_each_groups_true_slot(tmp_path: Path) -> None:
    # One uncrunched group with the twin's true cameras: its row names the group and its true slot height.
    sc = {"scenario": {"name": "one", "seed": 5, "groups": 1}, "stack": {"gap_height_m": 0.042, "crunch": 0.3}}
    path = tmp_path / "one.toml"
    path.write_bytes(tomli_w.dumps(sc).encode())
    (row,) = pallet_vision.run_vision(path, "true", rescans=0, finger_move="daemon")
    assert row["group"] == 1
    assert row["true_gap_height_mm"] == pytest.approx(42.0)
    assert row["found"] is True and row["true_clearance_mm"] > row["claimed_clearance_mm"]
