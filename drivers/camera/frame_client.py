"""Camera client for the frame server (the twin's, or a camera gateway speaking the same protocol).

Wire protocol (version 1, documented in full in `cellctl/twin/frames.py`): every message is a uint32
big-endian header length, a UTF-8 JSON object header, then `header["payload_bytes"]` raw bytes. A capture is
`{"op": "capture", "device": <id>, "id": <n>}`; a camera answers a `mono8` image of height x width bytes.

`FrameServerLink` holds the connection and framing and is shared with the ToF client. On a timeout or a
malformed reply the connection is dropped (a late reply can never be read as the answer to the next request)
and the next request reconnects.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import struct
from collections.abc import Mapping
from typing import Any

import numpy as np

from cellctl.faults import CameraTimeout, FrameInvalid
from drivers.camera.interface import Frame

__all__ = ["MAX_HEADER_BYTES", "FrameServerCamera", "FrameServerLink", "LinkMalformed", "LinkNoAnswer"]

MAX_HEADER_BYTES = 1 << 20
_LEN = struct.Struct(">I")


class LinkNoAnswer(Exception):
    """No reply: timeout, connection refused or closed before the reply began."""


class LinkMalformed(Exception):
    """A reply that does not follow the protocol: bad header, truncated payload, wrong request id."""


class FrameServerLink:
    """One TCP connection to a frame server; requests are serialised.

    Args:
        host: server address.
        port: server TCP port.
    """

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._lock = asyncio.Lock()
        self._ids = itertools.count(1)

    async def request(self, header: Mapping[str, Any], timeout_s: float) -> tuple[dict[str, Any], bytes]:
        """Send one request and return the reply header and payload.

        Raises:
            ValueError: non-positive timeout.
            LinkNoAnswer: nothing (complete header) came back within timeout_s, or no connection.
            LinkMalformed: the reply breaks the protocol.
        """
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        async with self._lock:
            rid = next(self._ids)
            msg = {**header, "id": rid}
            try:
                return await asyncio.wait_for(self._exchange(msg, rid), timeout_s)
            except TimeoutError:
                await self._drop()
                raise LinkNoAnswer(f"no answer from {self.host}:{self.port} within {timeout_s:.3f} s") from None
            except (LinkNoAnswer, LinkMalformed):
                await self._drop()
                raise
            except OSError as exc:
                await self._drop()
                raise LinkNoAnswer(f"frame server {self.host}:{self.port}: {exc}") from exc
            except asyncio.CancelledError:
                # Cancelled mid-exchange: the stream position is unknown, so the connection cannot be reused.
                self._drop_now()
                raise

    async def close(self) -> None:
        """Close the connection. Idempotent."""
        async with self._lock:
            await self._drop()

    def _drop_now(self) -> None:
        writer, self._reader, self._writer = self._writer, None, None
        if writer is not None:
            writer.close()

    async def _drop(self) -> None:
        writer, self._reader, self._writer = self._writer, None, None
        if writer is not None:
            writer.close()
            with contextlib.suppress(OSError, asyncio.CancelledError):
                await writer.wait_closed()

    async def _exchange(self, msg: dict[str, Any], rid: int) -> tuple[dict[str, Any], bytes]:
        reused = self._writer is not None
        try:
            return await self._once(msg, rid)
        except LinkNoAnswer:
            if not reused:
                raise
            # The server may have closed an idle connection: one fresh attempt.
            await self._drop()
            return await self._once(msg, rid)

    async def _once(self, msg: dict[str, Any], rid: int) -> tuple[dict[str, Any], bytes]:
        if self._writer is None:
            self._reader, self._writer = await asyncio.open_connection(self.host, self.port)
        reader, writer = self._reader, self._writer
        assert reader is not None
        body = json.dumps(msg, separators=(",", ":")).encode()
        writer.write(_LEN.pack(len(body)) + body)
        await writer.drain()
        try:
            raw = await reader.readexactly(_LEN.size)
        except asyncio.IncompleteReadError as exc:
            if not exc.partial:
                raise LinkNoAnswer(f"frame server {self.host}:{self.port} closed the connection") from None
            raise LinkMalformed(f"truncated length prefix ({len(exc.partial)} of 4 bytes)") from None
        (n,) = _LEN.unpack(raw)
        if n > MAX_HEADER_BYTES:
            raise LinkMalformed(f"header length {n} exceeds {MAX_HEADER_BYTES} bytes")
        try:
            text = await reader.readexactly(n)
        except asyncio.IncompleteReadError as exc:
            raise LinkMalformed(f"truncated header ({len(exc.partial)} of {n} bytes)") from None
        try:
            header = json.loads(text)
        except ValueError as exc:
            raise LinkMalformed(f"header is not JSON: {exc}") from None
        if not isinstance(header, dict):
            raise LinkMalformed(f"header is not a JSON object: {type(header).__name__}")
        size = header.get("payload_bytes", 0)
        if not isinstance(size, int) or isinstance(size, bool) or size < 0:
            raise LinkMalformed(f"bad payload_bytes {size!r}")
        try:
            payload = await reader.readexactly(size) if size else b""
        except asyncio.IncompleteReadError as exc:
            raise LinkMalformed(f"truncated payload ({len(exc.partial)} of {size} bytes)") from None
        # Every answer to a well-formed request carries its id; only an error about the request itself may not.
        reply_id = header.get("id")
        if reply_id != rid and not (reply_id is None and header.get("ok") is False):
            raise LinkMalformed(f"reply id {header.get('id')!r} does not match request {rid}")
        return header, payload


def _int_field(header: Mapping[str, Any], key: str, *, minimum: int = 0) -> int:
    v = header.get(key)
    if not isinstance(v, int) or isinstance(v, bool) or v < minimum:
        raise ValueError(f"header field {key!r} must be an integer >= {minimum}, got {v!r}")
    return v


class FrameServerCamera:
    """A ceiling camera served by a frame server.

    Args:
        host: frame server address.
        port: frame server TCP port.
        camera_id: the device id on the server (`cam0`, ...).
        resolution: expected (width, height), or None to accept any size.
    """

    def __init__(self, host: str, port: int, camera_id: str, resolution: tuple[int, int] | None = None) -> None:
        self._camera_id = camera_id
        self.resolution = resolution
        self._link = FrameServerLink(host, port)

    @property
    def camera_id(self) -> str:
        """The camera's id."""
        return self._camera_id

    async def capture(self, timeout_s: float) -> Frame:
        """Request one frame.

        Args:
            timeout_s: time allowed for the whole exchange, s.

        Raises:
            CameraTimeout: no frame within timeout_s, or the server is unreachable.
            FrameInvalid: the reply is malformed, truncated, of the wrong size or encoding, or an error.
        """
        try:
            header, payload = await self._link.request({"op": "capture", "device": self._camera_id}, timeout_s)
        except LinkNoAnswer as exc:
            raise CameraTimeout(str(exc), camera=self._camera_id) from None
        except LinkMalformed as exc:
            raise FrameInvalid(f"{self._camera_id}: {exc}", camera=self._camera_id) from None
        try:
            return self._frame(header, payload)
        except ValueError as exc:
            raise FrameInvalid(f"{self._camera_id}: {exc}", camera=self._camera_id) from None

    def _frame(self, header: Mapping[str, Any], payload: bytes) -> Frame:
        if not header.get("ok", False):
            raise ValueError(f"camera reported: {header.get('error', 'unknown error')}")
        if header.get("device") != self._camera_id:
            raise ValueError(f"frame from device {header.get('device')!r}")
        if header.get("encoding") != "mono8":
            raise ValueError(f"encoding {header.get('encoding')!r}, expected 'mono8'")
        w = _int_field(header, "width", minimum=1)
        h = _int_field(header, "height", minimum=1)
        if self.resolution is not None and (w, h) != tuple(self.resolution):
            raise ValueError(f"size {w}x{h}, expected {self.resolution[0]}x{self.resolution[1]}")
        if len(payload) != w * h:
            raise ValueError(f"payload {len(payload)} bytes for a {w}x{h} mono8 image")
        image = np.frombuffer(payload, dtype=np.uint8).reshape(h, w)
        return Frame(
            camera_id=self._camera_id,
            image=image,
            t_acq_ns=_int_field(header, "t_acq_ns"),
            seq=_int_field(header, "seq"),
        )

    async def close(self) -> None:
        """Close the connection. Idempotent."""
        await self._link.close()
