"""bench/gap_offline.py's bookkeeping: which dump is which attempt, which attempts may move the finger, and the
minimum clearance a replay refuses at (the figures in the README and the closing notes rest on them)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import gap_offline
from saved_spots import load_saved


def test_attempt_names_split_into_pallet_group_and_attempt(tmp_path: Path) -> None:
    name = tmp_path / "hold-4-s904304827-g12-a3-1080.npz"
    assert gap_offline._attempt_name(name) == (str(tmp_path / "hold-4-s904304827"), 12, 3)
    assert gap_offline._attempt_key(name) == (12, 3)
    # Not a dump's name: a pallet of its own, never merged with another file's.
    odd = tmp_path / "notes.npz"
    assert gap_offline._attempt_name(odd) == (str(tmp_path / "notes"), 0, 0)


def test_finger_move_policies() -> None:
    from states.locate_gap import FINGER_MOVE_AFTER_RESCANS

    k = FINGER_MOVE_AFTER_RESCANS
    assert all(gap_offline.finger_moves("every", a) for a in range(5))
    assert not any(gap_offline.finger_moves("never", a) for a in range(5))
    # the daemon's (states/locate_gap.py): a round's first attempts keep the middle, its later rescans may move
    assert [gap_offline.finger_moves("daemon", a) for a in range(4)] == [a >= k for a in range(4)]
    # a round shorter than that moves on its last attempt (bench/vision_accuracy.py --rescans 1)
    assert [gap_offline.finger_moves("daemon", a, max_rescans=1) for a in range(2)] == [False, True]
    assert gap_offline.finger_moves("daemon", 0, max_rescans=0)
    with pytest.raises(ValueError, match="finger move policy"):
        gap_offline.finger_moves("sometimes", 0)


def test_replay_refuses_below_the_minimum_clearance_it_is_given(tmp_path: Path) -> None:
    # The saved fixture in the dump's layout (bench/vision_accuracy.py --dump), with the pallet's fits not given:
    # alone, its lower edge's fit collapsed and the gap is found with a generous clearance.
    saved = load_saved("edge_fit_collapsed_by_arc_spots")
    z = saved.z
    dump = tmp_path / "hold-1-s1-g7-a0-270.npz"
    keep = ("rough", "yaw", "recipe", "recipe_lateral", "finger", "finger_width", "frame_sigma_m")
    np.savez(
        dump,
        points=saved.points,
        origins=saved.origins,
        gap_centre_nominal=z["gap_centre_nominal"],
        gap_height=z["gap_height"],
        **{k: z[k] for k in keep},
    )
    (row,) = gap_offline.replay_pallets([dump])
    assert "fault" not in row, row.get("fault")
    claimed = row["claimed_clearance_mm"]
    (strict,) = gap_offline.replay_pallets([dump], min_clearance_m=(claimed + 1.0) * 1e-3, finger_move="never")
    assert strict["fault"].startswith("GapTooSmall")
    assert strict["claimed_clearance_mm"] == pytest.approx(claimed)  # the same gap, refused: not measured anew
