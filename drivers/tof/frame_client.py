"""ToF client for the frame server: depth (mono16 mm) and IR (mono16) in one reply, with the intrinsics.

The wire protocol is in `cellctl/twin/frames.py`; the connection and framing are `FrameServerLink`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from cellctl.faults import FrameInvalid, TofFailed
from drivers.camera.frame_client import FrameServerLink, LinkMalformed, LinkNoAnswer
from drivers.tof.interface import DepthFrame

__all__ = ["FrameServerTof"]


class FrameServerTof:
    """The wrist ToF camera served by a frame server.

    Args:
        host: frame server address.
        port: frame server TCP port.
        device: the device id on the server.
        resolution: expected (width, height), or None to accept any size.
    """

    def __init__(self, host: str, port: int, device: str = "tof", resolution: tuple[int, int] | None = None) -> None:
        self.device = device
        self.resolution = resolution
        self._link = FrameServerLink(host, port)

    async def capture(self, timeout_s: float) -> DepthFrame:
        """Request one depth + IR capture.

        Args:
            timeout_s: time allowed for the whole exchange, s.

        Raises:
            TofFailed: no capture within timeout_s, server unreachable, or the sensor reported an error.
            FrameInvalid: the reply is malformed, truncated, or of the wrong size, encoding or layout.
        """
        try:
            header, payload = await self._link.request({"op": "capture", "device": self.device}, timeout_s)
        except LinkNoAnswer as exc:
            raise TofFailed(str(exc), device=self.device) from None
        except LinkMalformed as exc:
            raise FrameInvalid(f"{self.device}: {exc}", device=self.device) from None
        if not header.get("ok", False):
            raise TofFailed(f"{self.device}: {header.get('error', 'unknown error')}", device=self.device)
        try:
            return self._frame(header, payload)
        except ValueError as exc:
            raise FrameInvalid(f"{self.device}: {exc}", device=self.device) from None

    def _frame(self, header: Mapping[str, Any], payload: bytes) -> DepthFrame:
        if header.get("device") != self.device:
            raise ValueError(f"capture from device {header.get('device')!r}")
        if header.get("encoding") != "mono16" or header.get("byte_order", "little") != "little":
            raise ValueError(
                f"encoding {header.get('encoding')!r}/{header.get('byte_order')!r}, expected mono16 little"
            )
        if header.get("channels") != ["depth_mm", "ir"]:
            raise ValueError(f"channels {header.get('channels')!r}, expected ['depth_mm', 'ir']")
        w, h = header.get("width"), header.get("height")
        if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
            raise ValueError(f"bad size {w!r}x{h!r}")
        if self.resolution is not None and (w, h) != tuple(self.resolution):
            raise ValueError(f"size {w}x{h}, expected {self.resolution[0]}x{self.resolution[1]}")
        n = w * h * 2
        if len(payload) != 2 * n:
            raise ValueError(f"payload {len(payload)} bytes for two {w}x{h} mono16 images")
        intr = header.get("intrinsics")
        if not isinstance(intr, dict):
            raise ValueError("no intrinsics")
        try:
            fx, fy, cx, cy = (float(intr[k]) for k in ("fx", "fy", "cx", "cy"))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"bad intrinsics {intr!r}") from exc
        if not (all(math.isfinite(v) for v in (fx, fy, cx, cy)) and fx > 0 and fy > 0):
            raise ValueError(f"implausible intrinsics {intr!r}")
        seq, t_acq = header.get("seq"), header.get("t_acq_ns")
        if not (isinstance(seq, int) and isinstance(t_acq, int) and seq >= 0 and t_acq >= 0):
            raise ValueError(f"bad seq/t_acq_ns {seq!r}/{t_acq!r}")
        depth = np.frombuffer(payload, dtype="<u2", count=w * h).reshape(h, w).astype(np.uint16, copy=False)
        ir = np.frombuffer(payload, dtype="<u2", count=w * h, offset=n).reshape(h, w).astype(np.uint16, copy=False)
        return DepthFrame(depth_mm=depth, ir=ir, intrinsics=(fx, fy, cx, cy), t_acq_ns=t_acq, seq=seq)

    async def close(self) -> None:
        """Close the connection. Idempotent."""
        await self._link.close()
