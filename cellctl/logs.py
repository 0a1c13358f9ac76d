"""Structured logs: one JSON object per line on stdout, with the syslog priority prefix journald reads.

`SyslogLevelPrefix=` is on by default in systemd, so journald strips the leading `<N>` and stores it as the
record's PRIORITY: `journalctl -p warning -u cellctl` works and `journalctl -o cat -u cellctl | jq` gives the
fields back. Stdlib loggers (pymodbus, transitions) are bridged into the same format, and context bound with
`bind_context` (state, group index, cycle id) rides along on every line, theirs included.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable, MutableMapping
from typing import Any, TextIO

import structlog

# syslog priorities (RFC 5424) by level name
_PRIORITY = {"critical": 2, "error": 3, "warning": 4, "info": 6, "debug": 7}

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


class _PrefixedJson:
    """Final processor: render JSON, then prefix `<N>` from the record's level."""

    def __init__(self) -> None:
        self._json = structlog.processors.JSONRenderer(sort_keys=False)

    def __call__(self, logger: Any, name: str, event_dict: MutableMapping[str, Any]) -> str:
        level = str(event_dict.get("level", "info")).lower()
        return f"<{_PRIORITY.get(level, 6)}>" + str(self._json(logger, name, event_dict))


def _shared_processors() -> list[Callable[..., Any]]:
    return [
        structlog.contextvars.merge_contextvars,
        structlog.stdlib.add_log_level,
        structlog.stdlib.add_logger_name,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        structlog.processors.StackInfoRenderer(),
        structlog.processors.format_exc_info,
    ]


def configure(level: str = "info", stream: TextIO | None = None) -> None:
    """Route structlog and every stdlib logger to JSON lines on `stream` (stdout by default).

    Args:
        level: debug, info, warning or error.
        stream: where lines go; flushed per line so nothing waits in a buffer when the process dies.
    """
    if level not in _LEVELS:
        raise ValueError(f"unknown log level {level!r}; use one of {sorted(_LEVELS)}")
    handler = logging.StreamHandler(stream or sys.stdout)
    handler.setFormatter(
        structlog.stdlib.ProcessorFormatter(
            foreign_pre_chain=_shared_processors(),
            processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta, _PrefixedJson()],
        )
    )
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(_LEVELS[level])
    # Chatty libraries: their INFO lines are per-transaction noise on the floor.
    logging.getLogger("pymodbus").setLevel(max(_LEVELS[level], logging.WARNING))
    logging.getLogger("transitions").setLevel(max(_LEVELS[level], logging.WARNING))
    structlog.configure(
        processors=[*_shared_processors(), structlog.stdlib.ProcessorFormatter.wrap_for_formatter],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        cache_logger_on_first_use=False,
    )


def get_logger(name: str = "cellctl") -> Any:
    """A structlog logger; call `configure` once at start-up first."""
    return structlog.get_logger(name)


def bind_context(**fields: Any) -> None:
    """Bind fields (state, group, cycle_id) to every log line from this task and the tasks it starts."""
    structlog.contextvars.bind_contextvars(**fields)


def unbind_context(*names: str) -> None:
    """Remove bound fields."""
    structlog.contextvars.unbind_contextvars(*names)


def clear_context() -> None:
    """Remove every bound field."""
    structlog.contextvars.clear_contextvars()
