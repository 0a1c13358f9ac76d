"""FrameServerCamera and FrameServerTof against misbehaving frame-server peers on loopback."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
from collections.abc import AsyncIterator, Awaitable, Callable

import pytest

from cellctl.faults import CameraTimeout, FrameInvalid, TofFailed
from drivers.camera.frame_client import FrameServerCamera
from drivers.camera.interface import Camera
from drivers.tof.frame_client import FrameServerTof
from drivers.tof.interface import DepthCamera

# Threads, TCP sockets and ptys opened by a test must be gone at its end (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("no_leaks")


Handler = Callable[[dict, asyncio.StreamWriter], Awaitable[None]]


def message(header: dict, payload: bytes = b"", *, payload_bytes: int | None = None) -> bytes:
    h = {**header, "payload_bytes": len(payload) if payload_bytes is None else payload_bytes}
    body = json.dumps(h).encode()
    return struct.pack(">I", len(body)) + body + payload


def good_header(req: dict, **over: object) -> dict:
    h = {"ok": True, "op": "capture", "id": req.get("id"), "device": req.get("device"), "kind": "camera"}
    h.update({"width": 4, "height": 2, "encoding": "mono8", "seq": 3, "t_acq_ns": 99})
    h.update(over)
    return h


class Peer:
    """A scripted frame server: each request is answered by `handler`."""

    def __init__(self, handler: Handler) -> None:
        self.handler = handler
        self.requests: list[dict] = []
        self.connections = 0
        self.server: asyncio.Server | None = None
        self.writers: list[asyncio.StreamWriter] = []

    async def _conn(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        self.writers.append(writer)
        try:
            while True:
                (n,) = struct.unpack(">I", await reader.readexactly(4))
                req = json.loads(await reader.readexactly(n))
                self.requests.append(req)
                await self.handler(req, writer)
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            writer.close()

    @property
    def port(self) -> int:
        assert self.server is not None
        return self.server.sockets[0].getsockname()[1]


@pytest.fixture
async def peer_factory() -> AsyncIterator[Callable[[Handler], Awaitable[Peer]]]:
    peers: list[Peer] = []

    async def make(handler: Handler) -> Peer:
        peer = Peer(handler)
        peer.server = await asyncio.start_server(peer._conn, "127.0.0.1", 0)
        peers.append(peer)
        return peer

    yield make
    for p in peers:
        assert p.server is not None
        p.server.close()
        for w in p.writers:
            w.close()
        await p.server.wait_closed()
    await asyncio.sleep(0)  # let the connection handlers finish


async def capture_with(make: Callable[[Handler], Awaitable[Peer]], handler: Handler, **kw: object) -> object:
    peer = await make(handler)
    cam = FrameServerCamera("127.0.0.1", peer.port, "cam0", **kw)  # type: ignore[arg-type]
    try:
        return await cam.capture(timeout_s=1.0)
    finally:
        await cam.close()


def test_protocols() -> None:
    assert isinstance(FrameServerCamera("127.0.0.1", 1, "cam0"), Camera)
    assert isinstance(FrameServerTof("127.0.0.1", 1), DepthCamera)


async def test_good_peer(peer_factory: Callable[[Handler], Awaitable[Peer]]) -> None:
    async def h(req: dict, w: asyncio.StreamWriter) -> None:
        w.write(message(good_header(req), bytes(range(8))))

    frame = await capture_with(peer_factory, h, resolution=(4, 2))
    assert frame.image.tolist() == [[0, 1, 2, 3], [4, 5, 6, 7]]  # type: ignore[attr-defined]
    assert (frame.seq, frame.t_acq_ns) == (3, 99)  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("name", "reply", "words"),
    [
        ("not json", lambda req: struct.pack(">I", 6) + b"{oops}", "not JSON"),
        ("json list", lambda req: struct.pack(">I", 2) + b"[]", "not a JSON object"),
        ("huge header", lambda req: struct.pack(">I", 1 << 30), "exceeds"),
        ("truncated payload", lambda req: message(good_header(req), b"\x00" * 5, payload_bytes=8), "truncated payload"),
        ("truncated header", lambda req: struct.pack(">I", 100) + b'{"ok": tr', "truncated header"),
        ("wrong size", lambda req: message(good_header(req, width=5), bytes(8)), "payload 8 bytes for a 5x2"),
        ("wrong encoding", lambda req: message(good_header(req, encoding="mono16"), bytes(16)), "mono8"),
        ("wrong device", lambda req: message(good_header(req, device="cam1"), bytes(8)), "device 'cam1'"),
        ("wrong id", lambda req: message(good_header(req, id=12345), bytes(8)), "does not match"),
        ("no seq", lambda req: message(good_header(req, seq=None), bytes(8)), "'seq'"),
        ("negative size", lambda req: message(good_header(req, height=-2), b""), "'height'"),
        ("bad payload_bytes", lambda req: message(good_header(req), payload_bytes=-1), "payload_bytes"),
        ("error reply", lambda req: message({"ok": False, "id": req["id"], "error": "lens cap on"}), "lens cap on"),
    ],
)
async def test_bad_replies_are_frame_invalid(
    peer_factory: Callable[[Handler], Awaitable[Peer]], name: str, reply: Callable[[dict], bytes], words: str
) -> None:
    async def h(req: dict, w: asyncio.StreamWriter) -> None:
        w.write(reply(req))
        if "truncated" in name:
            await w.drain()
            w.close()

    with pytest.raises(FrameInvalid, match=words) as err:
        await capture_with(peer_factory, h)
    assert err.value.context["camera"] == "cam0"


async def test_resolution_mismatch_is_invalid(peer_factory: Callable[[Handler], Awaitable[Peer]]) -> None:
    async def h(req: dict, w: asyncio.StreamWriter) -> None:
        w.write(message(good_header(req), bytes(8)))

    with pytest.raises(FrameInvalid, match="expected 8x8"):
        await capture_with(peer_factory, h, resolution=(8, 8))


async def test_silent_peer_is_timeout(peer_factory: Callable[[Handler], Awaitable[Peer]]) -> None:
    async def h(req: dict, w: asyncio.StreamWriter) -> None:
        return None

    with pytest.raises(CameraTimeout, match="no answer"):
        await capture_with(peer_factory, h)


async def test_peer_that_hangs_up_is_timeout(peer_factory: Callable[[Handler], Awaitable[Peer]]) -> None:
    async def h(req: dict, w: asyncio.StreamWriter) -> None:
        w.close()

    with pytest.raises(CameraTimeout, match="closed"):
        await capture_with(peer_factory, h)


async def test_nobody_listening_is_timeout() -> None:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # a port that was free a moment ago: connection refused
    cam = FrameServerCamera("127.0.0.1", port, "cam0")
    with pytest.raises(CameraTimeout):
        await cam.capture(timeout_s=1.0)
    await cam.close()
    with pytest.raises(ValueError):
        await cam.capture(timeout_s=0)


async def test_after_a_bad_reply_the_client_reconnects(peer_factory: Callable[[Handler], Awaitable[Peer]]) -> None:
    calls = 0

    async def h(req: dict, w: asyncio.StreamWriter) -> None:
        nonlocal calls
        calls += 1
        if calls == 1:
            w.write(message(good_header(req, id=-1), bytes(8)))  # out of step: a reply to some other request
        else:
            w.write(message(good_header(req), bytes(8)))

    peer = await peer_factory(h)
    cam = FrameServerCamera("127.0.0.1", peer.port, "cam0")
    try:
        with pytest.raises(FrameInvalid):
            await cam.capture(timeout_s=1.0)
        frame = await cam.capture(timeout_s=1.0)
        assert frame.image.shape == (2, 4)
        frame = await cam.capture(timeout_s=1.0)
    finally:
        await cam.close()
    assert peer.connections == 2  # dropped after the out-of-step reply, then kept


# --- ToF --------------------------------------------------------------------------------------------------------


def tof_header(req: dict, **over: object) -> dict:
    h = {"ok": True, "op": "capture", "id": req["id"], "device": "tof", "kind": "tof", "width": 2, "height": 1}
    h.update({"encoding": "mono16", "byte_order": "little", "channels": ["depth_mm", "ir"], "seq": 0, "t_acq_ns": 5})
    h.update({"intrinsics": {"fx": 525.0, "fy": 525.0, "cx": 0.5, "cy": 0.0}})
    h.update(over)
    return h


TOF_PAYLOAD = struct.pack("<4H", 1000, 65535, 7, 8)


async def tof_capture_with(make: Callable[[Handler], Awaitable[Peer]], handler: Handler) -> object:
    peer = await make(handler)
    tof = FrameServerTof("127.0.0.1", peer.port)
    try:
        return await tof.capture(timeout_s=1.0)
    finally:
        await tof.close()


async def test_tof_good_peer(peer_factory: Callable[[Handler], Awaitable[Peer]]) -> None:
    async def h(req: dict, w: asyncio.StreamWriter) -> None:
        w.write(message(tof_header(req), TOF_PAYLOAD))

    frame = await tof_capture_with(peer_factory, h)
    assert frame.depth_mm.tolist() == [[1000, 65535]] and frame.ir.tolist() == [[7, 8]]  # type: ignore[attr-defined]
    assert frame.intrinsics == (525.0, 525.0, 0.5, 0.0)  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("over", "payload", "words"),
    [
        ({"channels": ["depth_mm"]}, TOF_PAYLOAD, "channels"),
        ({"encoding": "mono8"}, TOF_PAYLOAD, "mono16"),
        ({"byte_order": "big"}, TOF_PAYLOAD, "mono16 little"),
        ({}, TOF_PAYLOAD[:6], "payload 6 bytes"),
        ({"intrinsics": {"fx": 1.0}}, TOF_PAYLOAD, "bad intrinsics"),
        ({"intrinsics": {"fx": -1.0, "fy": 1.0, "cx": 0, "cy": 0}}, TOF_PAYLOAD, "implausible"),
        ({"intrinsics": None}, TOF_PAYLOAD, "no intrinsics"),
    ],
)
async def test_tof_bad_replies_are_frame_invalid(
    peer_factory: Callable[[Handler], Awaitable[Peer]], over: dict, payload: bytes, words: str
) -> None:
    async def h(req: dict, w: asyncio.StreamWriter) -> None:
        w.write(message(tof_header(req, **over), payload))

    with pytest.raises(FrameInvalid, match=words):
        await tof_capture_with(peer_factory, h)


async def test_tof_error_and_silence_are_tof_failed(peer_factory: Callable[[Handler], Awaitable[Peer]]) -> None:
    async def err(req: dict, w: asyncio.StreamWriter) -> None:
        w.write(message({"ok": False, "id": req["id"], "error": "laser diode overheated"}))

    async def silent(req: dict, w: asyncio.StreamWriter) -> None:
        return None

    with pytest.raises(TofFailed, match="overheated"):
        await tof_capture_with(peer_factory, err)
    with pytest.raises(TofFailed, match="no answer"):
        await tof_capture_with(peer_factory, silent)
