"""What survives a restart: written atomically, read back exactly, a corrupt file is a clear fault."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cellctl.faults import StateFileCorrupt
from cellctl.persist import STATE_FILE, CellMemory, StateStore


def test_fresh_store_gives_a_new_pallet(tmp_path: Path) -> None:
    mem = StateStore(tmp_path / "state").load()
    assert mem.groups_delivered == 0 and len(mem.pallet_id) == 12


def test_round_trip_and_counting(tmp_path: Path) -> None:
    store = StateStore(tmp_path)
    mem = CellMemory().delivered(8123).delivered(7000)
    store.save(mem)
    back = store.load()
    assert back == mem and back.groups_delivered == 2 and back.last_cycle_ms == 7000 and back.cycles_total == 2
    fresh = back.new_pallet()
    assert fresh.groups_delivered == 0 and fresh.pallet_id != back.pallet_id
    assert not list(tmp_path.glob(".*.tmp")), "a temporary file was left behind"


@pytest.mark.parametrize(
    "content",
    [
        "not json",
        json.dumps({"format": 99}),
        json.dumps({"format": 1, "pallet_id": "x"}),
        json.dumps({"format": 1, "pallet_id": "x", "groups_delivered": -1, "last_cycle_ms": 0, "cycles_total": 0}),
    ],
)
def test_corrupt_state_is_a_fault_naming_the_file(tmp_path: Path, content: str) -> None:
    (tmp_path / STATE_FILE).write_text(content)
    with pytest.raises(StateFileCorrupt, match=str(tmp_path / STATE_FILE)):
        StateStore(tmp_path).load()
    assert (tmp_path / STATE_FILE).read_text() == content  # left in place for inspection


def test_csm_samples_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    samples = {"cam0": (rng.normal(size=(5, 3)), rng.normal(size=(5, 2))), "cam1": (np.zeros((0, 3)), np.zeros((0, 2)))}
    store = StateStore(tmp_path)
    store.save_samples(samples)
    back = store.load_samples()
    assert set(back) == {"cam0", "cam1"}
    np.testing.assert_array_equal(back["cam0"][0], samples["cam0"][0])
    (tmp_path / "csm_samples.npz").write_bytes(b"garbage")
    with pytest.raises(StateFileCorrupt):
        store.load_samples()
