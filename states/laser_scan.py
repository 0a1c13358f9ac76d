"""laser_scan: aim the grid laser at the planned pan/tilt positions, difference laser-on/off frames, detect the
spots in every camera, match them across cameras with the CSM models, and locate them in the nominal world."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cellctl.context import CellContext, StateHandler
from cellctl.csm.kinematics import transform
from cellctl.faults import LaserFailed
from cellctl.fsm import State
from states.common import capture_with_output


@dataclass
class ScanResult:
    """What one scan found: per shot the spots of each camera (pixels), and the located, matched spots."""

    shots: list[dict[str, np.ndarray]] = field(default_factory=list)
    ptu_rad: list[tuple[float, float]] = field(default_factory=list)
    points_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    observations: list[dict[str, Any]] = field(default_factory=list)


def ptu_mount(ctx: CellContext) -> np.ndarray:
    """T_base_ptu of the pan/tilt head (nominal, from the config)."""
    return transform(ctx.settings.ptu.mount_position_m, ctx.settings.ptu.mount_rpy_rad)


def locate_scan(ctx: CellContext, scan: ScanResult) -> ScanResult:
    """Match the scan's spots across cameras and locate them with the current CSM model (pure compute)."""
    from cellctl.vision.matching import match_spots

    t0 = time.monotonic()
    pts: list[np.ndarray] = []
    obs: list[dict[str, Any]] = []
    for shot in scan.shots:
        m = match_spots(shot, ctx.csm)
        pts.extend(m.points_m)
        obs.extend(m.observations)
    scan.points_m = np.asarray(pts, dtype=float).reshape(-1, 3)
    scan.observations = obs
    ctx.vision_s += time.monotonic() - t0
    return scan


class LaserScan(StateHandler):
    """Scan positions from the expected corner and gap; a rescan shifts them (`ctx.scan_shift`)."""

    state = State.LASER_SCAN
    timeout_s = 60.0

    async def run(self, ctx: CellContext) -> str:
        from cellctl.vision.scan import plan_scan

        from cellctl.vision.laser import detect_spots

        s = ctx.settings
        est = ctx.survey
        plan = plan_scan(
            corner_m=np.asarray(est.corner_m, dtype=float),
            yaw_rad=est.yaw_rad,
            recipe=ctx.recipe,
            T_base_ptu=ptu_mount(ctx),
            shift=ctx.scan_shift,
        )
        scan = ScanResult()
        ptu = ctx.devices.ptu
        for pan, tilt in plan:
            t0 = time.monotonic()
            await ptu.move_to(pan, tilt, timeout_s=s.ptu.move_timeout_s)
            ctx.motion_s += time.monotonic() - t0
            on, off = await capture_with_output(ctx, s.robot.io.grid_laser_do)
            t1 = time.monotonic()
            shot = {cam: detect_spots(on[cam].image, off[cam].image) for cam in on}
            ctx.vision_s += time.monotonic() - t1
            scan.shots.append(shot)
            scan.ptu_rad.append((pan, tilt))
        if sum(len(v) for shot in scan.shots for v in shot.values()) == 0:
            raise LaserFailed("the grid laser was on but no camera saw a spot", shots=len(plan))
        ctx.scan = locate_scan(ctx, scan)
        ctx.decision(
            "laser_scan",
            {"ptu_deg": [[round(math.degrees(a), 3) for a in p] for p in scan.ptu_rad], "shift": ctx.scan_shift},
            {
                "spots_per_camera": {c: int(sum(len(sh[c]) for sh in scan.shots)) for c in ctx.devices.cameras},
                "located": len(ctx.scan.points_m),
            },
        )
        if ctx.recorder is not None and len(ctx.scan.points_m):
            ctx.recorder.points("/vision/spots", ctx.scan.points_m)
        return "scanned"
