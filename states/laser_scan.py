"""laser_scan: aim the grid laser at the planned pan/tilt positions, difference laser-on/off frames, detect the
spots in every camera, match them across cameras with the CSM models, and locate them in the nominal world."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cellctl.context import CellContext, StateHandler
from cellctl.faults import LaserFailed
from cellctl.fsm import State
from states.common import capture_all, current_q, move_joints, off_loop, set_output


@dataclass
class ScanResult:
    """One scan: per shot the PTU angles, aim point and the spots of each camera (px); the located spots."""

    shots: list[dict[str, np.ndarray]] = field(default_factory=list)
    ptu_rad: list[tuple[float, float]] = field(default_factory=list)
    aims_m: list[tuple[float, float, float]] = field(default_factory=list)
    points_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    origins_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    located_per_shot: list[int] = field(default_factory=list)


def ptu_mount(ctx: CellContext) -> Any:
    """The pan/tilt unit's nominal geometry from the config."""
    from cellctl.vision.scan import PtuMount

    p = ctx.settings.ptu
    return PtuMount(
        position_m=p.mount_position_m,
        yaw_rad=p.mount_rpy_rad[2],
        tilt_axis_height_m=p.tilt_axis_height_m,
        grid_offset_m=p.grid_offset_m,
        pan_limits_rad=p.pan_limits_rad,
        tilt_limits_rad=p.tilt_limits_rad,
    )


ROI_RADIUS_M = 0.14  # half-size of the cube about a shot's aim point whose image is searched for spots
LINEARISE_RADIUS_M = 0.15
# Laser-off frames per scan (`laser.dark_frames`): the first is the dark frame every shot is differenced against;
# all of them give the cameras' mean pose (the CSM models'), against which each frame's shake is undone
# (`cellctl.vision.shake`).
SHAKE_ROI_RADIUS_M = 0.2  # region (about the corner and the slot) over which the dark frames are registered


def mean_pose_shifts(ctx: CellContext, darks: list[dict[str, Any]], centre_m: np.ndarray) -> dict[str, Any]:
    """Per camera, the first dark frame's shake about the mean of the dark frames (px), over the scan region."""
    from cellctl.vision.matching import linearise, region_roi
    from cellctl.vision.shake import mean_pose_shift

    views = linearise(ctx.csm, list(ctx.devices.cameras), centre_m, SHAKE_ROI_RADIUS_M)
    out: dict[str, Any] = {}
    for c in ctx.devices.cameras:
        imgs = [d[c].image for d in darks]
        roi = region_roi(views, c, SHAKE_ROI_RADIUS_M, imgs[0].shape[::-1])
        try:
            out[c] = mean_pose_shift(imgs, roi=roi) if roi is not None else (0.0, 0.0)
        except ValueError:  # too little texture to register: no correction (the spots keep the frame's shake)
            out[c] = (0.0, 0.0)
    return out


def views_for(ctx: CellContext, aim: tuple[float, float, float], cache: dict[Any, Any]) -> Any:
    """The CSM models linearised about a shot's aim point (one per aim point, shared by its shots)."""
    from cellctl.vision.matching import linearise

    if aim not in cache:
        cache[aim] = linearise(ctx.csm, list(ctx.devices.cameras), np.asarray(aim), LINEARISE_RADIUS_M)
    return cache[aim]


def locate_scan(ctx: CellContext, scan: ScanResult) -> ScanResult:
    """Match each shot's spots across cameras (CSM models + the shot's beam geometry) and locate them."""
    from cellctl.vision.matching import match_spots
    from cellctl.vision.scan import beam_origin, grid_beams

    mount = ptu_mount(ctx)
    las = ctx.settings.laser
    t0 = time.monotonic()
    pts: list[np.ndarray] = []
    origins: list[np.ndarray] = []
    scan.located_per_shot = []
    cache: dict[Any, Any] = {}
    for shot, (pan, tilt), aim in zip(scan.shots, scan.ptu_rad, scan.aims_m, strict=True):
        beams = grid_beams(pan, tilt, mount, grid=las.grid, pitch_deg=las.pitch_deg)
        m = match_spots(
            shot, ctx.csm, region_centre_m=np.asarray(aim), beams=beams, gate_px=3.0, views=views_for(ctx, aim, cache)
        )
        scan.located_per_shot.append(len(m))
        if len(m):
            pts.append(m.xyz)
            origins.append(np.repeat(beam_origin(pan, tilt, mount)[None], len(m), axis=0))
    scan.points_m = np.vstack(pts) if pts else np.zeros((0, 3))
    scan.origins_m = np.vstack(origins) if origins else np.zeros((0, 3))
    ctx.vision_s += time.monotonic() - t0
    return scan


def _logged_not_raised(fn: Any) -> Any:
    """A recording step whose failure is logged, never raised into the scan."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> None:
        try:
            fn(*args, **kwargs)
        except Exception as e:
            from cellctl import logs

            logs.get_logger("cellctl.recording").warning(f"{fn.__name__} failed", error=f"{type(e).__name__}: {e}")

    return wrapper


@_logged_not_raised
def record_spots(
    ctx: CellContext,
    darks: list[dict[str, Any]],
    to_mean: dict[str, Any],
    on_t: list[dict[str, int]],
    scan: ScanResult,
    dark_region: tuple[Any, float] | None,
    cache: dict[Any, Any],
) -> None:
    """Record this pass's spot detection with its frames, regions and parameters (`scan_spots`), so that
    `cellctl replay --check` finds the spots again (`cellctl.recording.checks`; keep `detect` and it alike).
    `dark_region` is the (centre, radius) the dark frames were registered over (None: the spots were not moved
    into the mean pose). A recording problem is logged, never raised into the scan."""
    from cellctl.recording import checks
    from cellctl.vision.laser import SpotParams
    from cellctl.vision.matching import linearise, region_roi

    assert ctx.recorder is not None
    off = darks[0]
    size = {c: off[c].image.shape[::-1] for c in off}
    shake = dark_region is not None  # the spots were moved into the mean pose
    dark_roi: dict[str, Any] = {c: None for c in off}
    if dark_region is not None:
        centre, radius = dark_region
        dark_views = linearise(ctx.csm, list(off), centre, radius)  # the region of `mean_pose_shifts`
        dark_roi = {c: region_roi(dark_views, c, radius, size[c]) for c in off}
    n = len(on_t)
    aims = scan.aims_m[-n:]
    views = [views_for(ctx, a, cache) for a in aims]  # the regions `detect` searched
    rois = [{c: region_roi(v, c, ROI_RADIUS_M, size[c]) for c in t} for t, v in zip(on_t, views, strict=True)]
    inputs = checks.scan_spots_inputs(
        {c: [d[c].t_acq_ns for d in darks] for c in off},
        dark_roi,
        on_t,
        rois,
        params=SpotParams(),
        shake=shake,
        aims_m=aims,
        ptu_rad=scan.ptu_rad[-n:],
    )
    outcome = checks.scan_spots_outcome({c: to_mean.get(c, (0.0, 0.0)) for c in off}, scan.shots[-n:])
    reason = "on/off difference in each shot's region" + (", into the cameras' mean pose" if shake else "")
    ctx.recorder.decision("scan_spots", inputs, outcome, reason, group_index=ctx.group_index, cycle_id=ctx.cycle_id)


class LaserScan(StateHandler):
    """Scan positions from the expected corner and gap; each rescan shifts them (`ctx.scan_shift`)."""

    state = State.LASER_SCAN
    timeout_s = 240.0  # about 30 shots, each a pan/tilt move, a capture and the spot search on 3 cameras

    async def run(self, ctx: CellContext) -> str:
        from cellctl.vision.laser import detect_spots
        from cellctl.vision.matching import region_roi
        from cellctl.vision.scan import plan_scan, rescan_plan

        s = ctx.settings
        est = ctx.survey
        corner = np.asarray(est.corner_m, dtype=float)
        if ctx.corner is not None and ctx.scratch.get("corner_group") == ctx.group_index:
            corner = np.asarray(ctx.corner.point, dtype=float)  # a rescan aims at the corner found so far
        mount = ptu_mount(ctx)
        plan = plan_scan(corner, est.yaw_rad, ctx.recipe, mount, pitch_deg=s.laser.pitch_deg)
        for _ in range(ctx.scan_shift):
            plan = rescan_plan(plan, pitch_deg=s.laser.pitch_deg)
        # The tool must not shade the stack from the lasers or the cameras: scan with the arm parked.
        if np.max(np.abs(current_q(ctx) - np.asarray(s.robot.home_q_rad))) > 0.01:
            await move_joints(ctx, s.robot.home_q_rad)
        # A rescan of the same group adds to the spots found so far (the paper accumulates spots by shifting the
        # pan/tilt unit): the shifted shots fill in between the earlier ones.
        again = ctx.scan is not None and ctx.scan_shift > 0 and ctx.scratch.get("scan_group") == ctx.group_index
        scan = ctx.scan if again else ScanResult()
        ctx.scratch["scan_group"] = ctx.group_index
        ptu = ctx.devices.ptu
        grid_do = s.robot.io.grid_laser_do
        # One dark frame for the whole scan: the scene does not change while only the pan/tilt head moves,
        # and the detector registers gain and shift between the two frames (ambient flicker, camera jitter).
        darks = [await capture_all(ctx) for _ in range(s.laser.dark_frames)]
        off = darks[0]
        # The scan region: between the corner and the rough slot centre.
        G = float(ctx.recipe.group_size_m[2])
        e_s = np.array([-math.sin(est.yaw_rad), math.cos(est.yaw_rad), 0.0])
        centre = corner + 0.5 * (ctx.recipe.gap_offset_m + ctx.recipe.gap_width_m / 2) * e_s
        centre[2] -= 0.5 * G
        to_mean = await off_loop(mean_pose_shifts, ctx, darks, centre)
        cache: dict[Any, Any] = {}

        def detect(on: dict[str, Any], aim: tuple[float, float, float]) -> dict[str, np.ndarray]:
            from cellctl.vision.shake import frame_shift, to_mean_pose

            # Search only where the shot's spots can appear: faster, and no stray blobs from far away.
            views = views_for(ctx, aim, cache)
            out = {}
            for c in on:
                roi = region_roi(views, c, ROI_RADIUS_M, on[c].image.shape[::-1])
                xy = detect_spots(on[c].image, off[c].image, roi=roi) if roi is not None else np.zeros((0, 2))
                if len(xy) and roi is not None:
                    # Into the cameras' mean pose (the CSM models'): this frame's shake against the dark frame,
                    # and the dark frame's own about the mean.
                    # (Not registrable, ValueError: the spots keep this frame's shake.)
                    with contextlib.suppress(ValueError):
                        xy = to_mean_pose(xy, frame_shift(on[c].image, off[c].image, roi=roi), to_mean[c])
                out[c] = xy
            return out

        await set_output(ctx, grid_do, True)
        on_t: list[dict[str, int]] = []  # recording: each shot's laser-on frame stamps (the scan_spots decision)
        try:
            for shot in plan.shots:
                t0 = time.monotonic()
                await ptu.move_to(shot.pan_rad, shot.tilt_rad, timeout_s=s.ptu.move_timeout_s)
                ctx.motion_s += time.monotonic() - t0
                await asyncio.sleep(s.laser.settle_s)
                on = await capture_all(ctx)
                on_t.append({c: f.t_acq_ns for c, f in on.items()})
                t1 = time.monotonic()
                spots = await off_loop(detect, on, shot.aim_m)
                ctx.vision_s += time.monotonic() - t1
                scan.shots.append(spots)
                scan.ptu_rad.append((shot.pan_rad, shot.tilt_rad))
                scan.aims_m.append(shot.aim_m)
        finally:
            await set_output(ctx, grid_do, False)
        if ctx.recorder is not None and on_t:  # off the loop: the decision's JSON is ~100 kB
            await off_loop(record_spots, ctx, darks, to_mean, on_t, scan, (centre, SHAKE_ROI_RADIUS_M), cache)
        seen = {c: int(sum(len(sh[c]) for sh in scan.shots)) for c in ctx.devices.cameras}
        # A working grid puts dozens of spots per shot into the cameras; a dark one leaves at most a stray
        # reflection or two in the whole pass (seen on the twin: 1 spot in 24 shots). Count this pass only.
        this_pass = sum(len(sh[c]) for sh in scan.shots[-len(plan.shots) :] for c in sh) if len(plan.shots) else 0
        if this_pass < len(plan.shots):
            raise LaserFailed(
                f"the grid laser was on but the cameras saw {this_pass} spot(s) in {len(plan.shots)} shots",
                shots=len(plan),
                spots=this_pass,
            )
        ctx.scan = await off_loop(locate_scan, ctx, scan)
        ctx.decision(
            "laser_scan",
            {"ptu_deg": [[round(math.degrees(a), 3) for a in p] for p in scan.ptu_rad], "shift": ctx.scan_shift},
            {"spots_per_camera": seen, "located": len(ctx.scan.points_m)},
        )
        if ctx.recorder is not None and len(ctx.scan.points_m):
            ctx.recorder.points("/vision/spots", ctx.scan.points_m)
        return "scanned"
