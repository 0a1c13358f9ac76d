"""Ceiling cameras: mono8 frames with their acquisition time. The cell never knows intrinsics or extrinsics."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One camera image.

    Attributes:
        camera_id: the camera that took it.
        image: (H, W) uint8 mono8, read-only.
        t_acq_ns: acquisition time (start of exposure), wall-clock epoch ns.
        seq: the camera's frame counter.
    """

    camera_id: str
    image: np.ndarray
    t_acq_ns: int
    seq: int


@runtime_checkable
class Camera(Protocol):
    """A camera that delivers a frame on request.

    Errors: `cellctl.faults.CameraTimeout` (no frame in time, camera unreachable), `FrameInvalid` (wrong size,
    encoding, truncated, or the camera reported an error).
    """

    @property
    def camera_id(self) -> str:
        """The camera's id (`cam0`, ...)."""
        ...

    async def capture(self, timeout_s: float) -> Frame:
        """Take one frame and return it within timeout_s."""
        ...

    async def close(self) -> None:
        """Release the connection. Idempotent."""
        ...
