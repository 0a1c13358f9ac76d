"""Run a `UrControllerEmulator` in a child process, with a small proxy for tests and benchmarks.

Why a process: the `ur_rtde` 1.6.5 Python bindings keep the GIL in their constructors (RTDEReceiveInterface
blocks until the first data package arrives), so an emulator in the same interpreter as the client deadlocks.
The twin runs the emulator in its own process anyway; tests and benches use this wrapper to do the same.
"""

from __future__ import annotations

import multiprocessing as mp
from multiprocessing.connection import Connection
from typing import Any

from cellctl.twin.ur_emulator import UrControllerEmulator


def _serve(conn: Connection, kwargs: dict[str, Any]) -> None:
    import logging

    logging.basicConfig(level=kwargs.pop("log_level", logging.WARNING))
    try:
        emu = UrControllerEmulator(**kwargs)
        emu.start()
    except Exception as exc:
        conn.send(("error", exc))
        return
    conn.send(("ready", (emu.rtde_port, emu.dashboard_port, emu.script_port)))
    try:
        while True:
            if not conn.poll(1.0):
                continue
            msg = conn.recv()
            try:
                if msg[0] == "stop":
                    emu.stop()
                    conn.send(("ok", None))
                    return
                if msg[0] == "stacks":
                    from cellctl.twin.ur_emulator import _thread_stacks

                    conn.send(("ok", _thread_stacks()))
                elif msg[0] == "get":
                    conn.send(("ok", getattr(emu, msg[1])))
                elif msg[0] == "set":
                    setattr(emu, msg[1], msg[2])
                    conn.send(("ok", None))
                else:
                    conn.send(("ok", getattr(emu, msg[1])(*msg[2])))
            except Exception as exc:
                conn.send(("error", exc))
    except (EOFError, OSError):  # parent went away: shut down
        emu.stop()


class UrEmulatorProcess:
    """A `UrControllerEmulator` in a child process; same constructor arguments (`on_cycle` excluded).

    Attribute reads and method calls are forwarded with `get(name)` and `call(name, *args)`; the common
    ones have properties.
    """

    def __init__(self, **kwargs: Any) -> None:
        if "on_cycle" in kwargs:
            raise ValueError("on_cycle cannot cross a process boundary; run UrControllerEmulator in-process")
        self.kwargs = kwargs
        self.host: str = kwargs.get("host", "127.0.0.1")
        self._proc: Any = None
        self._conn: Connection | None = None

    def start(self, timeout_s: float = 30.0) -> None:
        """Start the child and wait until its ports are bound.

        Raises:
            OSError: binding failed in the child (the child's exception is re-raised).
            TimeoutError: the child did not report within `timeout_s`.
        """
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, dict(self.kwargs)), daemon=True, name="ur-emulator")
        self._proc.start()
        child.close()
        self._conn = parent
        if not parent.poll(timeout_s):
            self._kill()
            raise TimeoutError("UR emulator process did not start")
        kind, value = parent.recv()
        if kind == "error":
            self._kill()
            raise value
        self.rtde_port, self.dashboard_port, self.script_port = value

    def _request(self, msg: tuple[Any, ...], timeout_s: float = 10.0) -> Any:
        if self._conn is None:
            raise RuntimeError("emulator process not started")
        self._conn.send(msg)
        if not self._conn.poll(timeout_s):
            raise TimeoutError(f"UR emulator process did not answer {msg[:2]}")
        kind, value = self._conn.recv()
        if kind == "error":
            raise value
        return value

    def thread_stacks(self) -> str:
        """Stacks of every thread in the emulator process (diagnostics)."""
        return str(self._request(("stacks",)))

    def get(self, name: str) -> Any:
        """An attribute of the emulator."""
        return self._request(("get", name))

    def set(self, name: str, value: Any) -> None:
        """Set an attribute of the emulator (e.g. `unlock_delay_s`)."""
        self._request(("set", name, value))

    def call(self, name: str, *args: Any) -> Any:
        """Call a method of the emulator."""
        return self._request(("call", name, args))

    @property
    def q(self) -> Any:
        """Exact joint angles."""
        return self.get("q")

    @property
    def digital_output_bits(self) -> int:
        """actual_digital_output_bits."""
        return int(self.get("digital_output_bits"))

    def set_tool_digital_input(self, index: int, value: bool) -> None:
        """Forwarded."""
        self.call("set_tool_digital_input", index, value)

    def set_standard_digital_input(self, index: int, value: bool) -> None:
        """Forwarded."""
        self.call("set_standard_digital_input", index, value)

    def trigger_protective_stop(self, reason: str = "") -> None:
        """Forwarded."""
        self.call("trigger_protective_stop", reason)

    def drop_connections(self, outage_s: float = 0.0) -> None:
        """Forwarded."""
        self.call("drop_connections", outage_s)

    def stop(self) -> None:
        """Stop the emulator and join the child process."""
        if self._proc is None:
            return
        try:
            if self._proc.is_alive():
                self._request(("stop",), timeout_s=15.0)
        finally:
            self._proc.join(timeout=5.0)
            if self._proc.is_alive():
                self._kill()
            if self._conn is not None:
                self._conn.close()
            self._proc = None
            self._conn = None

    def _kill(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            self._proc.terminate()  # our own child, by handle
            self._proc.join(timeout=5.0)

    def __enter__(self) -> UrEmulatorProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


_UR_PORTS = (30004, 29999, 30003)


def free_loopback_host(base: int = 77) -> str:
    """A loopback address (127.<base>.x.y) on which ur_rtde's fixed ports are free right now.

    ur_rtde cannot be pointed at other ports, so concurrent emulators (parallel tests, several engineers on
    one machine) each need their own address; the second octet is fixed, the rest is drawn from the pid.

    Raises:
        OSError: no free address found.
    """
    import os
    import random
    import socket

    rng = random.Random(os.getpid() * 7919 + int.from_bytes(os.urandom(2), "little"))
    for _ in range(200):
        host = f"127.{base}.{rng.randrange(1, 255)}.{rng.randrange(1, 255)}"
        socks = []
        try:
            for port in _UR_PORTS:
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(s)
                s.bind((host, port))
            return host
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError("no loopback address with free UR ports")
