"""The activity meter: still time goes to the highest-ranked thing in progress, or to `other`."""

from __future__ import annotations

import threading

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cellctl.activity import KINDS, OTHER, ActivityMeter


def test_still_time_goes_to_what_is_in_progress_and_to_other_without_it() -> None:
    m = ActivityMeter()
    m.charge(0.5)
    with m.doing("camera"):
        m.charge(0.25)
    m.charge(0.125)
    assert m.still_s["camera"] == 0.25
    assert m.still_s[OTHER] == 0.625
    assert m.counts()["camera"] == 1


def test_a_pan_tilt_move_with_the_spot_search_beside_it_is_the_pan_tilt_units_time() -> None:
    m = ActivityMeter()
    with m.doing("compute"), m.doing("ptu"):
        m.charge(1.0)
    with m.doing("compute"):
        m.charge(0.5)
    assert m.still_s["ptu"] == 1.0
    assert m.still_s["compute"] == 0.5


def test_nested_marks_of_one_kind_end_with_the_outer_one() -> None:
    m = ActivityMeter()
    with m.doing("io"):
        with m.doing("io"):
            pass
        assert m.current() == "io"
    assert m.current() == OTHER
    assert m.counts()["io"] == 2


def test_a_mark_ends_when_its_block_raises() -> None:
    m = ActivityMeter()
    with pytest.raises(RuntimeError), m.doing("camera"):
        raise RuntimeError("timeout")
    assert m.current() == OTHER


def test_marks_from_worker_threads_count() -> None:
    m = ActivityMeter()
    inside, release = threading.Event(), threading.Event()

    def work() -> None:
        with m.doing("compute"):
            inside.set()
            release.wait(5.0)

    t = threading.Thread(target=work)
    t.start()
    assert inside.wait(5.0)
    assert m.current() == "compute"
    release.set()
    t.join()
    assert m.current() == OTHER


def test_unknown_kinds_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown activity"), ActivityMeter().doing("coffee"):
        pass


@given(st.lists(st.tuples(st.sets(st.sampled_from(KINDS)), st.floats(0.0, 10.0)), max_size=20))
def test_every_still_second_is_charged_once_to_the_first_ranked_kind(steps: list[tuple[set[str], float]]) -> None:
    m = ActivityMeter()
    want = dict.fromkeys((*KINDS, OTHER), 0.0)
    for active, dt in steps:
        marks = [m.doing(k) for k in active]
        for c in marks:
            c.__enter__()
        m.charge(dt)
        for c in reversed(marks):
            c.__exit__(None, None, None)
        want[next((k for k in KINDS if k in active), OTHER)] += dt
    assert m.still_s == pytest.approx(want)
    assert sum(m.still_s.values()) == pytest.approx(sum(dt for _, dt in steps))
