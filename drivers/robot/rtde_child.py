"""The child process of `drivers.robot.rtde_process.RtdeArmProcess`: one `RtdeRobotArm`, driven over a socket.

`python -m drivers.robot.rtde_child FD`: FD is this end of the socket pair. The first message is the arm's
keyword arguments and the stop thread's nice value; then calls come in, and answers, state samples (every 4 ms
and before each answer) and `ready` go out. The process ends when the parent says `exit` or its end of the
socket closes, always through
`os._exit`: ur_rtde's destructors can crash after a link loss, and there is nothing left to tidy by then (a
clean disconnect is the `close` call, made before `exit`).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
import threading
from multiprocessing.connection import Connection
from typing import Any

from cellctl.faults import CellFault
from drivers.robot.rtde import RtdeRobotArm
from drivers.robot.rtde_process import CALLS, pack_error

PUSH_PERIOD_S = 0.004


def serve(conn: Connection) -> None:
    """Run the arm for the parent at the other end of `conn` until it leaves (never returns)."""
    setup: dict[str, Any] = conn.recv()
    arm = RtdeRobotArm(**setup["arm"])
    # The stop is taken by the reader thread, which needs the GIL: hand it over often (the daemon does the same).
    sys.setswitchinterval(0.001)
    loop = asyncio.new_event_loop()
    asyncio.set_event_loop(loop)
    send_lock = threading.Lock()
    tasks: dict[int, asyncio.Task[None]] = {}

    def send(msg: tuple[Any, ...]) -> None:
        with send_lock:
            try:
                conn.send(msg)
            except OSError:
                os._exit(0)  # the parent is gone

    def push_state() -> None:
        try:
            send(("state", arm.state(), None))
        except CellFault as exc:
            send(("state", None, pack_error(exc)))

    async def pusher() -> None:
        while True:
            push_state()
            await asyncio.sleep(PUSH_PERIOD_S)

    async def run(call_id: int, method: str, args: tuple[Any, ...], kw: dict[str, Any]) -> None:
        try:
            if method not in CALLS:
                raise ValueError(f"robot link process: unknown call {method!r}")
            value = await getattr(arm, method)(*args, **kw)
        except asyncio.CancelledError:
            push_state()
            send(("err", call_id, pack_error(RuntimeError(f"{method} cancelled"))))
        except BaseException as exc:  # every failure goes back to the caller
            push_state()
            send(("err", call_id, pack_error(exc)))
        else:
            push_state()
            send(("ok", call_id, value))
        finally:
            tasks.pop(call_id, None)

    def start(call_id: int, method: str, args: tuple[Any, ...], kw: dict[str, Any]) -> None:
        tasks[call_id] = loop.create_task(run(call_id, method, args, kw))

    def cancel(call_id: int) -> None:
        task = tasks.get(call_id)
        if task is not None:
            task.cancel()

    def read() -> None:
        if setup.get("stop_nice") is not None:
            with contextlib.suppress(OSError):  # without RLIMIT_NICE it keeps the default priority
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), int(setup["stop_nice"]))
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                os._exit(0)
            kind = msg[0]
            if kind == "call":
                loop.call_soon_threadsafe(start, *msg[1:])
            elif kind == "cancel":
                loop.call_soon_threadsafe(cancel, msg[1])
            elif kind == "stop_now":  # right here, not behind the loop: the HALT watch waits for it
                _, call_id, decel = msg
                try:
                    arm.stop_now(decel)
                except BaseException as exc:
                    send(("err", call_id, pack_error(exc)))
                else:
                    send(("ok", call_id, None))
            elif kind == "exit":
                os._exit(0)

    threading.Thread(target=read, name="rtde-child-read", daemon=True).start()
    pushing = loop.create_task(pusher())  # a reference: an unreferenced task may be collected
    send(("ready",))
    loop.run_forever()
    del pushing
    os._exit(0)


def main(argv: list[str]) -> None:
    if len(argv) != 2 or not argv[1].isdigit():
        sys.stderr.write("usage: python -m drivers.robot.rtde_child FD\n")
        os._exit(2)
    serve(Connection(int(argv[1])))


if __name__ == "__main__":
    main(sys.argv)
