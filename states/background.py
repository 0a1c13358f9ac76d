"""Work one state starts for a later one, running beside the state handlers (the next layer's laser scan while
`place` delivers the group in hand).

The tasks live in `ctx.scratch` under their name. The consumer awaits the task (its fault surfaces there as
itself; a cancellation of the consumer cancels the task too) and then drops it. The daemon cancels every
background task on a fault, a halt, at shutdown, and when the cell enters any state but the one the work was
started for (`cancel_all`), so nothing keeps the pan/tilt unit, the lasers or the cameras busy once the plan has
changed.
"""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from typing import Any

from cellctl.context import CellContext

KEY = "background"


def _tasks(ctx: CellContext) -> dict[str, asyncio.Task[Any]]:
    tasks: dict[str, asyncio.Task[Any]] = ctx.scratch.setdefault(KEY, {})
    return tasks


def start(ctx: CellContext, name: str, coro: Coroutine[Any, Any, Any]) -> asyncio.Task[Any]:
    """Run `coro` as the background task `name` (an older one of that name is cancelled first)."""
    tasks = _tasks(ctx)
    old = tasks.pop(name, None)
    if old is not None and not old.done():
        old.cancel()
    task = asyncio.get_running_loop().create_task(coro, name=f"background:{name}")
    # A task that fails while nobody awaits it yet must not log "exception never retrieved" when cancelled.
    task.add_done_callback(lambda t: t.cancelled() or t.exception())
    tasks[name] = task
    return task


def get(ctx: CellContext, name: str) -> asyncio.Task[Any] | None:
    """The background task `name`, if one was started and not dropped."""
    return _tasks(ctx).get(name)


def drop(ctx: CellContext, name: str) -> None:
    """Forget the task `name` (its consumer has its result)."""
    _tasks(ctx).pop(name, None)


def running(ctx: CellContext) -> list[str]:
    """Names of the background tasks not finished yet."""
    return [n for n, t in _tasks(ctx).items() if not t.done()]


def cancel_all(ctx: CellContext) -> int:
    """Cancel every background task; returns how many were still running.

    Does not wait: each task runs its own cleanup (the grid laser off) as it unwinds, beside whatever the caller
    does next, so a robot stop after this is never delayed by it.
    """
    tasks = list(_tasks(ctx).values())
    _tasks(ctx).clear()
    n = 0
    for t in tasks:
        if not t.done():
            t.cancel()
            n += 1
    return n
