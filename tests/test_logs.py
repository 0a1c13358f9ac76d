"""Logs: JSON lines with the journald priority prefix; stdlib loggers bridged; bound context on every line."""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Iterator

import pytest

from cellctl import logs


@pytest.fixture
def stream() -> Iterator[io.StringIO]:
    buf = io.StringIO()
    logs.configure("debug", stream=buf)
    yield buf
    logs.clear_context()
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)


def lines(buf: io.StringIO) -> list[tuple[int, dict[str, object]]]:
    out = []
    for line in buf.getvalue().splitlines():
        assert line.startswith("<") and ">" in line, line
        prio, _, body = line[1:].partition(">")
        out.append((int(prio), json.loads(body)))
    return out


def test_priority_prefix_and_fields(stream: io.StringIO) -> None:
    log = logs.get_logger("cellctl.test")
    log.info("homed", q=[0.0, 1.0])
    log.warning("slow capture", camera="cam1")
    log.error("fault", code=11)
    got = lines(stream)
    assert [p for p, _ in got] == [6, 4, 3]
    assert got[0][1]["event"] == "homed" and got[0][1]["q"] == [0.0, 1.0] and "timestamp" in got[0][1]
    assert got[1][1]["camera"] == "cam1"


def test_stdlib_loggers_and_context(stream: io.StringIO) -> None:
    logs.bind_context(state="insert", group=3, cycle_id="c-17")
    logging.getLogger("pymodbus.logging").warning("connection lost")
    logging.getLogger("transitions.core").error("bad trigger")
    logs.get_logger().info("inserted")
    got = lines(stream)
    assert [p for p, _ in got] == [4, 3, 6]
    for _, rec in got:
        assert rec["state"] == "insert" and rec["group"] == 3 and rec["cycle_id"] == "c-17"
    assert got[0][1]["event"] == "connection lost" and got[0][1]["logger"] == "pymodbus.logging"


def test_chatty_libraries_are_quiet_at_info(stream: io.StringIO) -> None:
    logs.configure("info", stream=stream)
    logging.getLogger("pymodbus.logging").info("per-transaction noise")
    assert stream.getvalue() == ""


def test_unknown_level() -> None:
    with pytest.raises(ValueError, match="unknown log level"):
        logs.configure("verbose")
