"""What several states do: timed motions, synchronous captures from every camera, laser and cue differencing.

Motion time and vision compute time are accumulated on the context, so the report can tell robot motion from
everything else in a cycle.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cellctl.context import CellContext
from cellctl.csm.kinematics import dh_for, forward
from cellctl.faults import CuesNotVisible

FloatArray = NDArray[np.float64]


async def off_loop(fn: Any, *args: Any, **kwargs: Any) -> Any:
    """Run pure compute (vision, fits) in a worker thread, so the loop keeps polling the PLC meanwhile."""
    return await asyncio.to_thread(fn, *args, **kwargs)


def nominal_dh(ctx: CellContext) -> Any:
    """The robot's nominal DH table (the controller's model, CSM's nominal world)."""
    return dh_for(ctx.settings.robot.model)


def current_q(ctx: CellContext) -> FloatArray:
    """The latest joint angles from the robot."""
    return np.asarray(ctx.devices.robot.state().q, dtype=float)


async def move_joints(ctx: CellContext, q: Sequence[float] | FloatArray, *, speed_rps: float | None = None) -> None:
    """A joint move at the configured speed; its duration counts as motion time."""
    r = ctx.settings.robot
    t0 = time.monotonic()
    await ctx.devices.robot.move_joints(
        np.asarray(q, dtype=float), speed_rps=speed_rps or r.joint_speed_rps, accel_rps2=r.joint_accel_rps2
    )
    ctx.motion_s += time.monotonic() - t0


async def move_linear(ctx: CellContext, T_base_flange: FloatArray, *, speed_mps: float | None = None) -> None:
    """A straight flange move (nominal model) to a 4x4 pose; its duration counts as motion time."""
    from cellctl.csm.kinematics import matrix_to_pose

    r = ctx.settings.robot
    t0 = time.monotonic()
    await ctx.devices.robot.move_linear(
        matrix_to_pose(T_base_flange), speed_mps=speed_mps or r.linear_speed_mps, accel_mps2=r.linear_accel_mps2
    )
    ctx.motion_s += time.monotonic() - t0


def juncture_q(
    ctx: CellContext, point_m: FloatArray, direction: FloatArray, q_seed: FloatArray, roll_rad: float = 0.0
) -> FloatArray:
    """Joint angles putting the tool juncture at `point_m` (nominal world) with the blade along `direction`.

    The direction is made horizontal first: the blade goes in flat whatever tilt a fit reports.
    """
    from cellctl.csm.positioning import joints_for_juncture

    d = np.asarray(direction, dtype=float).copy()
    d[2] = 0.0
    return joints_for_juncture(
        nominal_dh(ctx),
        np.asarray(point_m, dtype=float),
        d / np.linalg.norm(d),
        q_seed,
        roll_rad=roll_rad,
        juncture_flange_m=np.asarray(ctx.settings.tool.juncture_m),
    )


def flange_pose(ctx: CellContext, q: FloatArray) -> FloatArray:
    """Nominal T_base_flange at q."""
    return forward(nominal_dh(ctx), q)


async def capture_all(ctx: CellContext) -> dict[str, Any]:
    """One frame from every camera, requested together.

    Raises:
        CameraTimeout, FrameInvalid: from the camera drivers.
    """
    cams = ctx.devices.cameras
    timeout = ctx.settings.vision.capture_timeout_s
    frames = await asyncio.gather(*(cam.capture(timeout) for cam in cams.values()))
    out = dict(zip(cams, frames, strict=True))
    if ctx.recorder is not None and ctx.settings.recording.images:
        for cam_id, f in out.items():
            ctx.recorder.image(cam_id, f.image, f.t_acq_ns)
    return out


async def set_output(ctx: CellContext, do_index: int, value: bool) -> None:
    """Switch a robot digital output (the driver returns once the controller reports it), then let it settle."""
    await ctx.devices.robot.set_digital_out(do_index, value)
    await asyncio.sleep(ctx.settings.laser.settle_s)


def mean_image(images: Sequence[NDArray[np.uint8]]) -> NDArray[np.uint8]:
    """The mean of frames of one camera at one pose: a cue's blob lands at its mean position over the frames'
    camera shake, and the sensor noise drops by the square root of their number."""
    if len(images) == 1:
        return images[0]
    acc = np.zeros(images[0].shape, dtype=np.float32)
    for im in images:
        acc += im
    return np.rint(acc / len(images)).astype(np.uint8)


async def sample_cues(ctx: CellContext) -> int:
    """Cue samples at the current pose into `ctx.samples`: nominal cue positions against their pixels.

    The cue LEDs are lit in binary-coded patterns (`cellctl.vision.cues`): one dark frame and three coded
    frames identify six cues, instead of one frame per cue. Each of them is the mean of `csm.cue_frames`
    captures: the cameras shake from frame to frame (0.4-1 px on the twin), and the model is only as good as
    the samples it is fitted to.

    Returns:
        Samples added (one per cue per camera that saw it).

    Raises:
        CuesNotVisible: fewer than two cameras saw any cue.
    """
    from cellctl.vision.cues import decode_cues, frames_needed, lit_in_frame
    from cellctl.vision.laser import detect_spots

    io = ctx.settings.robot.io
    q = current_q(ctx)
    n_cues = len(ctx.settings.tool.cue_positions_m)
    leds = io.cue_led_do[:n_cues]
    repeats = ctx.settings.csm.cue_frames
    off = [await capture_all(ctx) for _ in range(repeats)]
    coded: list[list[dict[str, Any]]] = []
    lit: set[int] = set()
    try:
        for b in range(frames_needed(n_cues)):
            want = {leds[k] for k in lit_in_frame(n_cues, b)}
            for do in sorted(lit - want):
                await ctx.devices.robot.set_digital_out(do, False)
            for do in sorted(want - lit):
                await ctx.devices.robot.set_digital_out(do, True)
            lit = want
            await asyncio.sleep(ctx.settings.laser.settle_s)
            coded.append([await capture_all(ctx) for _ in range(repeats)])
    finally:
        for do in sorted(lit):
            await ctx.devices.robot.set_digital_out(do, False)
    t0 = time.monotonic()

    def decode() -> dict[str, FloatArray]:
        out = {}
        for c in ctx.devices.cameras:
            dark = mean_image([fr[c].image for fr in off])
            out[c] = decode_cues([detect_spots(mean_image([fr[c].image for fr in b]), dark) for b in coded], n_cues)
        return out

    pixels = await off_loop(decode)
    ctx.vision_s += time.monotonic() - t0
    seen = [c for c, px in pixels.items() if np.isfinite(px).all(axis=1).any()]
    if len(seen) < 2:
        raise CuesNotVisible(f"cues seen by {len(seen)} camera(s) at q={np.round(q, 3).tolist()}", cameras=seen)
    cues = np.asarray(ctx.settings.tool.cue_positions_m, dtype=float)
    return int(ctx.samples.add_pose(nominal_dh(ctx), q, cues, {c: pixels[c] for c in seen}, time.monotonic()))


def distance_to_samples(ctx: CellContext, xyz: FloatArray) -> float:
    """Distance from a point to the nearest cue sample of any camera (inf without samples)."""
    if ctx.samples is None:
        return float("inf")
    pts = [p for p, _ in ctx.samples.samples().values() if len(p)]
    if not pts:
        return float("inf")
    return float(np.min(np.linalg.norm(np.vstack(pts) - np.asarray(xyz, dtype=float), axis=1)))
