"""The wrist ToF camera: 16-bit radial depth (mm) and IR images with the sensor's intrinsics."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class DepthFrame:
    """One ToF capture.

    Attributes:
        depth_mm: (H, W) uint16 radial distance, mm; 0 and 65535 are invalid pixels. Read-only.
        ir: (H, W) uint16 IR amplitude. Read-only.
        intrinsics: (fx, fy, cx, cy) in pixels.
        t_acq_ns: acquisition time (start of exposure), wall-clock epoch ns.
        seq: the sensor's frame counter.
    """

    depth_mm: np.ndarray
    ir: np.ndarray
    intrinsics: tuple[float, float, float, float]
    t_acq_ns: int
    seq: int


@runtime_checkable
class DepthCamera(Protocol):
    """A depth camera that delivers a capture on request.

    Errors: `cellctl.faults.TofFailed` (no capture in time, unreachable, sensor error), `FrameInvalid`
    (malformed capture).
    """

    async def capture(self, timeout_s: float) -> DepthFrame:
        """Take one capture and return it within timeout_s."""
        ...

    async def close(self) -> None:
        """Release the connection. Idempotent."""
        ...
