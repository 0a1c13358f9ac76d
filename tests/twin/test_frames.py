"""The twin's frame server: wire protocol, per-device sequences, faults; with the daemon-side clients."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
from collections.abc import Iterator

import numpy as np
import pytest

from cellctl.faults import CameraTimeout, FrameInvalid, TofFailed
from cellctl.twin.frames import DepthData, FrameData, FrameServer
from drivers.camera.frame_client import FrameServerCamera
from drivers.tof.frame_client import FrameServerTof

# Threads, TCP sockets and ptys opened by a test must be gone at its end (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("no_leaks")


W, H = 64, 48
INTRINSICS = (52.5, 52.5, 31.5, 23.5)


def cam_image(device: str, seq: int) -> np.ndarray:
    """A synthetic, seeded image: what a deterministic renderer would give for (device, seq)."""
    rng = np.random.default_rng([int(device[-1]), seq])
    return rng.integers(0, 256, (H, W), dtype=np.uint8)


def tof_data(seq: int) -> DepthData:
    rng = np.random.default_rng([99, seq])
    depth = rng.integers(0, 65536, (H, W), dtype=np.uint16)
    depth[0, 0], depth[0, 1] = 0, 65535  # invalid pixels survive the trip
    ir = rng.integers(0, 4096, (H, W), dtype=np.uint16)
    return DepthData(depth_mm=depth, ir=ir, intrinsics=INTRINSICS, meta={"tcp_hint": "none"})


def renderers() -> dict:
    return {
        "cam0": lambda seq: FrameData(cam_image("cam0", seq), meta={"exposure_us": 500}),
        "cam1": lambda seq: FrameData(cam_image("cam1", seq)),
        "tof": tof_data,
    }


@pytest.fixture
def server() -> Iterator[FrameServer]:
    truth = {"corner_m": np.array([0.6, -0.3, 0.324]), "groups": 8}
    with FrameServer(renderers(), speed=10.0, exposure_s=0.01, truth=lambda: truth, clock_ns=lambda: 1234) as srv:
        yield srv


class RawClient:
    """A minimal blocking client that speaks the documented wire protocol directly."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.sock = socket.create_connection(address, timeout=5.0)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendall(data)

    def send(self, header: dict) -> None:
        body = json.dumps(header).encode()
        self.send_raw(struct.pack(">I", len(body)) + body)

    def recv(self) -> tuple[dict, bytes]:
        (n,) = struct.unpack(">I", self._exact(4))
        header = json.loads(self._exact(n))
        return header, self._exact(header["payload_bytes"])

    def ask(self, header: dict) -> tuple[dict, bytes]:
        self.send(header)
        return self.recv()

    def _exact(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise EOFError(f"closed after {len(buf)} of {n} bytes")
            buf += chunk
        return buf

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def raw(server: FrameServer) -> Iterator[RawClient]:
    client = RawClient(server.address)
    yield client
    client.close()


# --- wire protocol --------------------------------------------------------------------------------------------


def test_list_and_truth(raw: RawClient) -> None:
    header, payload = raw.ask({"op": "list"})
    assert header == {"ok": True, "op": "list", "devices": ["cam0", "cam1", "tof"], "payload_bytes": 0}
    assert payload == b""
    header, _ = raw.ask({"op": "truth", "id": "t1"})
    assert header["ok"] and header["id"] == "t1"
    assert header["truth"] == {"corner_m": [0.6, -0.3, 0.324], "groups": 8}


def test_truth_without_source_is_an_error() -> None:
    with FrameServer(renderers()) as srv:
        client = RawClient(srv.address)
        try:
            header, _ = client.ask({"op": "truth"})
        finally:
            client.close()
    assert header["ok"] is False and "no ground truth" in header["error"]


def test_camera_capture_header_and_payload(raw: RawClient) -> None:
    header, payload = raw.ask({"op": "capture", "device": "cam0", "id": 7})
    assert header["ok"] and header["id"] == 7
    assert (header["device"], header["kind"], header["encoding"]) == ("cam0", "camera", "mono8")
    assert (header["width"], header["height"], header["seq"]) == (W, H, 0)
    assert header["t_acq_ns"] == 1234 and header["exposure_s"] == 0.01
    assert header["exposure_us"] == 500  # renderer meta passes through
    assert payload == cam_image("cam0", 0).tobytes()


def test_sequences_are_per_device(raw: RawClient, server: FrameServer) -> None:
    seqs = [raw.ask({"op": "capture", "device": d})[0]["seq"] for d in ("cam0", "cam0", "cam1", "cam0", "tof")]
    assert seqs == [0, 1, 0, 2, 0]
    assert server.next_seq("cam0") == 3


def test_tof_capture_layout(raw: RawClient) -> None:
    header, payload = raw.ask({"op": "capture", "device": "tof"})
    assert header["kind"] == "tof" and header["encoding"] == "mono16" and header["byte_order"] == "little"
    assert header["channels"] == ["depth_mm", "ir"]
    assert header["intrinsics"] == dict(zip(("fx", "fy", "cx", "cy"), INTRINSICS, strict=True))
    expected = tof_data(0)
    n = W * H * 2
    assert len(payload) == 2 * n
    assert np.array_equal(np.frombuffer(payload[:n], "<u2").reshape(H, W), expected.depth_mm)
    assert np.array_equal(np.frombuffer(payload[n:], "<u2").reshape(H, W), expected.ir)


def test_bad_requests_get_errors_and_the_connection_survives(raw: RawClient) -> None:
    header, _ = raw.ask({"op": "capture", "device": "cam9", "id": 1})
    assert header["ok"] is False and "unknown device 'cam9'" in header["error"] and header["id"] == 1
    header, _ = raw.ask({"op": "shoot"})
    assert header["ok"] is False and "unknown op" in header["error"]
    header, _ = raw.ask({"op": "capture"})
    assert header["ok"] is False
    header, _ = raw.ask({"op": "list"})
    assert header["ok"] is True


def test_header_that_is_not_json_gets_an_error_then_close(raw: RawClient) -> None:
    raw.send_raw(struct.pack(">I", 5) + b"{nope")
    header, _ = raw.recv()
    assert header["ok"] is False and "bad request header" in header["error"]
    with pytest.raises(EOFError):
        raw.recv()


def test_oversized_header_is_refused(raw: RawClient) -> None:
    raw.send_raw(struct.pack(">I", 1 << 30))
    header, _ = raw.recv()
    assert header["ok"] is False and "too long" in header["error"]


def test_renderer_failures_become_error_replies() -> None:
    def broken(seq: int) -> FrameData:
        raise RuntimeError("scene exploded")

    rends = {"cam0": broken, "cam1": lambda seq: FrameData(np.zeros((4, 4, 3), np.uint8)), "cam2": lambda s: 42}
    with FrameServer(rends) as srv:  # type: ignore[arg-type]
        client = RawClient(srv.address)
        try:
            for dev, words in (("cam0", "scene exploded"), ("cam1", "(H, W)"), ("cam2", "expected FrameData")):
                header, _ = client.ask({"op": "capture", "device": dev})
                assert header["ok"] is False and words in header["error"]
        finally:
            client.close()


def test_mono16_camera_image() -> None:
    img = (np.arange(W * H, dtype=np.uint16) * 13).reshape(H, W)
    with FrameServer({"cam0": lambda seq: FrameData(img)}) as srv:
        client = RawClient(srv.address)
        try:
            header, payload = client.ask({"op": "capture", "device": "cam0"})
        finally:
            client.close()
    assert header["encoding"] == "mono16" and header["byte_order"] == "little"
    assert np.array_equal(np.frombuffer(payload, "<u2").reshape(H, W), img)


def test_constructor_validates() -> None:
    with pytest.raises(ValueError):
        FrameServer({})
    with pytest.raises(ValueError):
        FrameServer(renderers(), speed=0)
    with pytest.raises(KeyError):
        FrameServer(renderers()).timeout("cam7", 1.0)


# --- through the daemon-side clients ----------------------------------------------------------------------------


async def test_camera_client_round_trip(server: FrameServer) -> None:
    cam = FrameServerCamera(*server.address, "cam1", resolution=(W, H))
    try:
        f0 = await cam.capture(timeout_s=5.0)
        f1 = await cam.capture(timeout_s=5.0)
    finally:
        await cam.close()
    assert (f0.camera_id, f0.seq, f1.seq, f0.t_acq_ns) == ("cam1", 0, 1, 1234)
    assert f0.image.dtype == np.uint8 and f0.image.shape == (H, W)
    assert np.array_equal(f0.image, cam_image("cam1", 0)) and np.array_equal(f1.image, cam_image("cam1", 1))
    assert not f0.image.flags.writeable


async def test_cameras_capture_concurrently(server: FrameServer) -> None:
    cams = [FrameServerCamera(*server.address, c) for c in ("cam0", "cam1", "cam0")]
    try:
        frames = await asyncio.gather(*(c.capture(timeout_s=5.0) for c in cams))
    finally:
        for c in cams:
            await c.close()
    assert sorted(f.seq for f in frames if f.camera_id == "cam0") == [0, 1]


async def test_tof_client_round_trip(server: FrameServer) -> None:
    tof = FrameServerTof(*server.address, resolution=(W, H))
    try:
        frame = await tof.capture(timeout_s=5.0)
    finally:
        await tof.close()
    expected = tof_data(0)
    assert frame.depth_mm.dtype == np.uint16 and np.array_equal(frame.depth_mm, expected.depth_mm)
    assert np.array_equal(frame.ir, expected.ir)
    assert frame.depth_mm[0, 0] == 0 and frame.depth_mm[0, 1] == 65535
    assert frame.intrinsics == INTRINSICS and frame.seq == 0


async def test_camera_timeout_fault_then_recovery(server: FrameServer) -> None:
    cam = FrameServerCamera(*server.address, "cam0")
    try:
        server.timeout("cam0", 0.3)
        with pytest.raises(CameraTimeout) as err:
            await cam.capture(timeout_s=0.1)
        assert err.value.context["camera"] == "cam0"
        await asyncio.sleep(0.3)  # let the fault window pass (not a timing assertion)
        frame = await cam.capture(timeout_s=5.0)
        assert frame.seq == 0  # an unanswered request renders nothing
    finally:
        await cam.close()


async def test_delay_fault_is_late_then_on_time(server: FrameServer) -> None:
    cam = FrameServerCamera(*server.address, "cam1")
    try:
        server.delay("cam1", 0.5)
        with pytest.raises(CameraTimeout):
            await cam.capture(timeout_s=0.1)
        frame = await cam.capture(timeout_s=5.0)  # the late reply of the first is never read as this one
        assert frame.seq == 1
    finally:
        await cam.close()


async def test_fail_fault(server: FrameServer) -> None:
    cam, tof = FrameServerCamera(*server.address, "cam0"), FrameServerTof(*server.address)
    try:
        server.fail("cam0", 5.0)
        server.fail("tof", 5.0)
        with pytest.raises(FrameInvalid, match="sensor failure"):
            await cam.capture(timeout_s=5.0)
        with pytest.raises(TofFailed, match="sensor failure"):
            await tof.capture(timeout_s=5.0)
    finally:
        await cam.close()
        await tof.close()


async def test_tof_timeout_fault(server: FrameServer) -> None:
    tof = FrameServerTof(*server.address)
    try:
        server.timeout("tof", 5.0)
        with pytest.raises(TofFailed):
            await tof.capture(timeout_s=0.1)
    finally:
        await tof.close()


async def test_wrong_resolution_and_wrong_kind_are_invalid(server: FrameServer) -> None:
    cam = FrameServerCamera(*server.address, "cam0", resolution=(1280, 1024))
    as_tof = FrameServerTof(*server.address, device="cam1")
    as_cam = FrameServerCamera(*server.address, "tof")
    try:
        with pytest.raises(FrameInvalid, match="expected 1280x1024"):
            await cam.capture(timeout_s=5.0)
        with pytest.raises(FrameInvalid, match="mono16"):
            await as_tof.capture(timeout_s=5.0)
        with pytest.raises(FrameInvalid, match="mono8"):
            await as_cam.capture(timeout_s=5.0)
    finally:
        for c in (cam, as_tof, as_cam):
            await c.close()


async def test_full_size_frame(tmp_path: object) -> None:
    img = np.random.default_rng(0).integers(0, 256, (1024, 1280), dtype=np.uint8)
    with FrameServer({"cam0": lambda seq: FrameData(img)}) as srv:
        cam = FrameServerCamera(*srv.address, "cam0", resolution=(1280, 1024))
        try:
            frame = await cam.capture(timeout_s=10.0)
        finally:
            await cam.close()
    assert np.array_equal(frame.image, img)


async def test_server_close_with_clients_connected() -> None:
    srv = FrameServer(renderers()).start()
    cam = FrameServerCamera(*srv.address, "cam0")
    await cam.capture(timeout_s=5.0)
    srv.close()
    with pytest.raises(CameraTimeout):
        await cam.capture(timeout_s=1.0)
    await cam.close()


async def test_cancelled_capture_does_not_poison_the_next(server: FrameServer) -> None:
    cam = FrameServerCamera(*server.address, "cam1")
    try:
        server.delay("cam1", 0.3)
        task = asyncio.ensure_future(cam.capture(timeout_s=5.0))
        await asyncio.sleep(0.05)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        frame = await cam.capture(timeout_s=5.0)
        assert frame.seq == 1 and np.array_equal(frame.image, cam_image("cam1", 1))
    finally:
        await cam.close()
