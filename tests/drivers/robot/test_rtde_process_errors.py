"""Faults cross the robot link process's socket as plain data and come back as the same class."""

from __future__ import annotations

from cellctl.faults import GapTooSmall
from drivers.robot.rtde_process import pack_error, unpack_error


def test_errors_cross_the_process_boundary_with_class_message_and_context() -> None:
    fault = GapTooSmall("gap 20 mm", clearance_mm=2.5, where=object())
    back = unpack_error(pack_error(fault))
    assert type(back) is GapTooSmall and back.message == "gap 20 mm"
    assert back.context == {"clearance_mm": 2.5}  # what cannot cross as plain data is left out
    assert back.code == GapTooSmall.code
    v = unpack_error(pack_error(ValueError("q must have 6 values")))
    assert type(v) is ValueError and str(v) == "q must have 6 values"
    other = unpack_error(pack_error(KeyError("x")))
    assert type(other) is RuntimeError and "KeyError" in str(other)
