"""The twin's frame server: camera and ToF captures over loopback TCP.

The daemon's camera and ToF drivers (`drivers/camera/frame_client.py`, `drivers/tof/frame_client.py`) talk to
this server; it knows nothing about rendering: it is built with one callable per device,
`renderer(seq) -> FrameData | DepthData`, and calls it when a capture is requested.

Wire protocol (version 1). Every message, both ways, is

    uint32 big-endian N | N bytes of UTF-8 JSON object (the header) | header["payload_bytes"] raw bytes

Requests carry no payload (`payload_bytes` absent or 0). A connection carries any number of request/reply pairs,
strictly in turn; headers longer than 1 MiB are refused. Requests:

- `{"op": "list"}` -> `{"ok": true, "op": "list", "devices": ["cam0", "cam1", "cam2", "tof"]}`
- `{"op": "capture", "device": "cam0", "id": <any JSON, optional>}` -> a camera frame:
  `{"ok": true, "op": "capture", "id": ..., "device": "cam0", "kind": "camera", "seq": 0, "width": 1280,
  "height": 1024, "encoding": "mono8", "t_acq_ns": ..., "exposure_s": ..., "payload_bytes": 1310720, ...}`
  followed by height x width bytes, row-major. `encoding` is `mono8` (1 byte per pixel) or `mono16`
  (2 bytes per pixel, little-endian, `"byte_order": "little"`).
  For a ToF device: `"kind": "tof"`, `"encoding": "mono16"`, `"byte_order": "little"`,
  `"channels": ["depth_mm", "ir"]`, `"intrinsics": {"fx", "fy", "cx", "cy"}` (pixels), and a payload of the
  depth image (radial distance, mm; 0 and 65535 are invalid pixels) followed by the IR image, each
  height x width x 2 bytes.
  Extra fields a renderer supplies (`meta`) are added to the header without overwriting these.
- `{"op": "truth"}` -> `{"ok": true, "op": "truth", "truth": {...}}`: the twin's ground truth, for the sim
  report only (the daemon never asks for it). Answers an error if the server has no truth source.
- `{"op": "control", "action": "start" | "cycle_stop" | "reset" | "halt" | "release_halt" | "open_safety" |
  "close_safety" | "status"}` -> `{"ok": true, ...}`: the simulated operator panel (sim only: `cellctl sim`
  and tests press buttons with it; the daemon never does).
- Anything wrong -> `{"ok": false, "error": "<reason>", "id": ..., "payload_bytes": 0}` and the connection
  stays usable (a header that is not valid JSON, or too long, closes it after the error reply).

Timing. `seq` counts captures per device from 0 (it is the renderer's argument, so a seeded twin renders the
same frames for the same capture sequence). `t_acq_ns` is the wall-clock epoch time (ns) at the start of the
exposure; the world is sampled then. The reply is sent no earlier than `exposure_s / speed` wall seconds after
it (exposure and read-out in cell time, scaled by twin --speed). Captures of one device are serialised; those
of different devices run in parallel (one thread per connection).

Fault injection (wall seconds): `timeout(device, duration_s)`: captures requested in that window get no answer
at all (camera_timeout, tof_fail); `fail(device, duration_s)`: they get an error reply; `delay(device,
duration_s)`: the next capture of the device is answered duration_s late.
"""

from __future__ import annotations

import contextlib
import json
import socket
import struct
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["MAX_HEADER_BYTES", "DepthData", "FrameData", "FrameServer", "Renderer"]

MAX_HEADER_BYTES = 1 << 20
_LEN = struct.Struct(">I")


@dataclass(frozen=True)
class FrameData:
    """One camera image from a renderer: (H, W) uint8 (mono8) or uint16 (mono16)."""

    image: np.ndarray
    meta: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class DepthData:
    """One ToF capture from a renderer: radial depth in mm and IR, both (H, W) uint16, and the intrinsics."""

    depth_mm: np.ndarray
    ir: np.ndarray
    intrinsics: tuple[float, float, float, float]
    meta: Mapping[str, Any] = field(default_factory=dict)


Renderer = Callable[[int], FrameData | DepthData]


class _Window:
    """A fault window per device: until when, plus a one-shot extra delay."""

    def __init__(self) -> None:
        self.timeout_until = 0.0
        self.fail_until = 0.0
        self.extra_delay_s = 0.0


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def encode_message(header: Mapping[str, Any], payload: bytes | memoryview = b"") -> bytes:
    """One wire message: length-prefixed JSON header (with payload_bytes) followed by the payload."""
    h = dict(header)
    h["payload_bytes"] = len(payload)
    body = json.dumps(h, default=_jsonable, separators=(",", ":")).encode()
    return _LEN.pack(len(body)) + body + bytes(payload)


class FrameServer:
    """Serves captures from renderer callables over loopback TCP (see the module docstring).

    Args:
        renderers: device id -> renderer(seq) returning `FrameData` (camera) or `DepthData` (ToF).
        host: address to bind (loopback).
        port: TCP port; 0 picks a free one (see `address`).
        speed: twin time scale; exposure waits are divided by it.
        exposure_s: exposure and read-out per capture, cell seconds.
        truth: callable returning the ground truth as JSON-able data, or None.
        control: sim-only operator channel: `control(request) -> reply fields` for `{"op": "control", ...}`.
        clock_ns: wall clock for t_acq_ns (epoch ns).

    Raises:
        ValueError: no renderers, non-positive speed or negative exposure.
    """

    def __init__(
        self,
        renderers: Mapping[str, Renderer],
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        speed: float = 1.0,
        exposure_s: float = 0.01,
        truth: Callable[[], Any] | None = None,
        clock_ns: Callable[[], int] = time.time_ns,
        control: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    ) -> None:
        if not renderers:
            raise ValueError("a frame server needs at least one renderer")
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed}")
        if exposure_s < 0:
            raise ValueError(f"exposure_s must be >= 0, got {exposure_s}")
        self._renderers = dict(renderers)
        self._host, self._port = host, port
        self.speed = float(speed)
        self.exposure_s = float(exposure_s)
        self._truth = truth
        self._control = control
        self._clock_ns = clock_ns
        self._seq = dict.fromkeys(self._renderers, 0)
        self._device_locks = {d: threading.Lock() for d in self._renderers}
        self._faults = {d: _Window() for d in self._renderers}
        self._fault_lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._accept_thread: threading.Thread | None = None
        self._conns: dict[socket.socket, threading.Thread] = {}
        self._conns_lock = threading.Lock()
        self._stop = threading.Event()
        self.captures_served = 0

    # --- lifecycle ---

    def start(self) -> FrameServer:
        """Bind, listen and start accepting. Returns self."""
        if self._sock is not None:
            raise RuntimeError("FrameServer already started")
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self._host, self._port))
            sock.listen(16)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self._accept_thread = threading.Thread(target=self._accept, name="frame-server", daemon=True)
        self._accept_thread.start()
        return self

    def close(self) -> None:
        """Stop accepting, close every connection and join the threads. Idempotent."""
        self._stop.set()
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()
        if self._accept_thread is not None:
            self._accept_thread.join(timeout=5.0)
            self._accept_thread = None
        with self._conns_lock:
            conns = list(self._conns.items())
        for conn, _ in conns:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
        for conn, thread in conns:
            thread.join(timeout=5.0)
            conn.close()

    def __enter__(self) -> FrameServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the server listens on."""
        if self._sock is None:
            raise RuntimeError("FrameServer not started")
        host, port = self._sock.getsockname()[:2]
        return host, port

    @property
    def devices(self) -> list[str]:
        """The device ids served."""
        return list(self._renderers)

    def next_seq(self, device: str) -> int:
        """The seq the next capture of this device will get."""
        return self._seq[device]

    # --- fault injection ---

    def _window(self, device: str) -> _Window:
        if device not in self._faults:
            raise KeyError(f"unknown device {device!r}; served: {self.devices}")
        return self._faults[device]

    def timeout(self, device: str, duration_s: float) -> None:
        """Captures of device requested in the next duration_s wall seconds are never answered."""
        with self._fault_lock:
            w = self._window(device)
            w.timeout_until = max(w.timeout_until, time.monotonic() + duration_s)

    def fail(self, device: str, duration_s: float) -> None:
        """Captures of device requested in the next duration_s wall seconds get an error reply."""
        with self._fault_lock:
            w = self._window(device)
            w.fail_until = max(w.fail_until, time.monotonic() + duration_s)

    def delay(self, device: str, duration_s: float) -> None:
        """The next capture of device is answered duration_s wall seconds late (one shot, additive)."""
        with self._fault_lock:
            self._window(device).extra_delay_s += max(duration_s, 0.0)

    # --- serving ---

    def _accept(self) -> None:
        while not self._stop.is_set():
            sock = self._sock
            if sock is None:
                return
            try:
                conn, _ = sock.accept()
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            thread = threading.Thread(target=self._serve, args=(conn,), name="frame-conn", daemon=True)
            with self._conns_lock:
                if self._stop.is_set():
                    conn.close()
                    return
                self._conns[conn] = thread
            thread.start()

    def _serve(self, conn: socket.socket) -> None:
        try:
            while not self._stop.is_set():
                raw = _recv_exact(conn, _LEN.size)
                if raw is None:
                    return
                (n,) = _LEN.unpack(raw)
                if n > MAX_HEADER_BYTES:
                    conn.sendall(encode_message({"ok": False, "error": f"header too long ({n} bytes)"}))
                    return
                body = _recv_exact(conn, n)
                if body is None:
                    return
                try:
                    request = json.loads(body)
                    if not isinstance(request, dict):
                        raise ValueError("header is not a JSON object")
                except ValueError as exc:
                    conn.sendall(encode_message({"ok": False, "error": f"bad request header: {exc}"}))
                    return
                extra = request.get("payload_bytes", 0)
                if extra and _recv_exact(conn, int(extra)) is None:  # requests carry no payload: skip it
                    return
                reply = self._handle(request)
                if reply is not None:
                    conn.sendall(reply)
        except OSError:
            return
        finally:
            with self._conns_lock:
                self._conns.pop(conn, None)
            conn.close()

    def _handle(self, request: dict[str, Any]) -> bytes | None:
        op = request.get("op")
        rid = request.get("id")
        base: dict[str, Any] = {"op": op} if rid is None else {"op": op, "id": rid}
        if op == "list":
            return encode_message({"ok": True, **base, "devices": self.devices})
        if op == "truth":
            if self._truth is None:
                return encode_message({"ok": False, **base, "error": "no ground truth on this server"})
            try:
                return encode_message({"ok": True, **base, "truth": self._truth()})
            except Exception as exc:
                return encode_message({"ok": False, **base, "error": f"truth failed: {exc!r}"})
        if op == "control":
            # Sim only: the operator's panel and status (cellctl sim, tests); the daemon never asks.
            if self._control is None:
                return encode_message({"ok": False, **base, "error": "no control on this server"})
            try:
                return encode_message({"ok": True, **base, **self._control(request)})
            except (KeyError, ValueError) as exc:
                return encode_message({"ok": False, **base, "error": f"control: {exc}"})
        if op == "capture":
            device = request.get("device")
            if not isinstance(device, str) or device not in self._renderers:
                return encode_message(
                    {"ok": False, **base, "error": f"unknown device {device!r}; served: {self.devices}"}
                )
            return self._capture(device, base)
        return encode_message({"ok": False, **base, "error": f"unknown op {op!r}; expected capture, list, truth"})

    def _capture(self, device: str, base: dict[str, Any]) -> bytes | None:
        now = time.monotonic()
        with self._fault_lock:
            w = self._faults[device]
            if now < w.timeout_until:
                return None
            if now < w.fail_until:
                return encode_message({"ok": False, **base, "device": device, "error": f"{device}: sensor failure"})
            extra_delay, w.extra_delay_s = w.extra_delay_s, 0.0
        with self._device_locks[device]:
            seq = self._seq[device]
            self._seq[device] = seq + 1
            t0 = time.monotonic()
            t_acq_ns = self._clock_ns()
            try:
                data = self._renderers[device](seq)
                header, payload = _pack(data)
            except Exception as exc:
                return encode_message({"ok": False, **base, "device": device, "seq": seq, "error": f"render: {exc!r}"})
            wait = t0 + self.exposure_s / self.speed + extra_delay - time.monotonic()
            if wait > 0 and self._stop.wait(wait):
                return None
        self.captures_served += 1
        meta = {k: v for k, v in (data.meta or {}).items()}
        meta.update(header)
        meta.update(base)
        meta.update({"ok": True, "device": device, "seq": seq, "t_acq_ns": t_acq_ns, "exposure_s": self.exposure_s})
        return encode_message(meta, payload)


def _pack(data: FrameData | DepthData) -> tuple[dict[str, Any], bytes]:
    """Header fields and payload for a renderer result."""
    if isinstance(data, FrameData):
        img = np.asarray(data.image)
        if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"camera image must be (H, W) uint8 or uint16, got {img.shape} {img.dtype}")
        h, w = img.shape
        if img.dtype == np.uint8:
            return {"kind": "camera", "width": w, "height": h, "encoding": "mono8"}, img.tobytes()
        payload = img.astype("<u2", copy=False).tobytes()
        return {"kind": "camera", "width": w, "height": h, "encoding": "mono16", "byte_order": "little"}, payload
    if isinstance(data, DepthData):
        depth, ir = np.asarray(data.depth_mm), np.asarray(data.ir)
        if depth.ndim != 2 or depth.dtype != np.uint16 or ir.shape != depth.shape or ir.dtype != np.uint16:
            raise ValueError(
                f"ToF depth and IR must be equal-shape (H, W) uint16, got {depth.shape} {depth.dtype}, "
                f"{ir.shape} {ir.dtype}"
            )
        fx, fy, cx, cy = (float(v) for v in data.intrinsics)
        h, w = depth.shape
        header = {
            "kind": "tof",
            "width": w,
            "height": h,
            "encoding": "mono16",
            "byte_order": "little",
            "channels": ["depth_mm", "ir"],
            "intrinsics": {"fx": fx, "fy": fy, "cx": cx, "cy": cy},
        }
        return header, depth.astype("<u2", copy=False).tobytes() + ir.astype("<u2", copy=False).tobytes()
    raise TypeError(f"renderer returned {type(data).__name__}, expected FrameData or DepthData")


def _recv_exact(conn: socket.socket, n: int) -> bytes | None:
    """Exactly n bytes, or None if the peer closed first."""
    buf = bytearray()
    while len(buf) < n:
        chunk = conn.recv(min(n - len(buf), 1 << 20))
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)
