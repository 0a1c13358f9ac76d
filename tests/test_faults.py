"""The fault taxonomy: unique codes, severities, and the README table in step with the code."""

from __future__ import annotations

from pathlib import Path

from cellctl.faults import CellFault, InternalError, ProtectiveStop, Severity, all_faults, as_fault, fault_by_code

README = Path(__file__).resolve().parents[1] / "README.md"


def test_codes_are_unique_and_positive() -> None:
    codes = [c.code for c in all_faults()]
    assert len(codes) == len(set(codes))
    assert all(0 < c < 100 for c in codes)  # 0 on the PLC means no fault


def test_readme_table_lists_every_fault() -> None:
    text = README.read_text()
    for cls in all_faults():
        assert f"| {cls.code} | `{cls.__name__}` | {cls.severity.name.lower()} |" in text, cls.__name__


def test_unknown_exceptions_become_internal_errors() -> None:
    f = as_fault(KeyError("boom"))
    assert isinstance(f, InternalError) and f.severity is Severity.HALT and f.code == 99
    p = ProtectiveStop("contact", joint=3)
    assert as_fault(p) is p
    assert p.to_dict() == {
        "code": 11,
        "name": "ProtectiveStop",
        "severity": "stop",
        "message": "contact",
        "context": {"joint": 3},
    }


def test_fault_by_code() -> None:
    assert fault_by_code(11) is ProtectiveStop
    assert issubclass(fault_by_code(1), CellFault)
