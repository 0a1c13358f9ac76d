"""What several states do: timed motions, synchronous captures from every camera, laser and cue differencing.

Vision compute time is accumulated on the context here; motion time (the arm moving) is metered by the daemon
from the robot's joint speeds every tick, so waiting on a command, a camera or the PLC never counts as motion.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cellctl import logs
from cellctl.activity import doing
from cellctl.context import CellContext
from cellctl.csm.kinematics import dh_for, forward
from cellctl.faults import CuesNotVisible

FloatArray = NDArray[np.float64]
log = logs.get_logger("cellctl.states")


async def off_loop(fn: Any, *args: Any, **kwargs: Any) -> Any:
    """Run pure compute (vision, fits) in a worker thread, so the loop keeps polling the PLC meanwhile."""
    with doing("compute"):
        return await asyncio.to_thread(fn, *args, **kwargs)


class Stopwatch:
    """Wall seconds of a state's steps, logged as one `timing` event (bench/cycle_breakdown.py sums them)."""

    def __init__(self, what: str) -> None:
        self.what = what
        self.t0 = self._t = time.monotonic()
        self.steps: dict[str, float] = {}

    def lap(self, step: str) -> None:
        """Charge the time since the previous lap (or the start) to `step` (repeated steps add up)."""
        now = time.monotonic()
        self.steps[step] = self.steps.get(step, 0.0) + now - self._t
        self._t = now

    def log(self, **extra: Any) -> None:
        """One `timing` event with every step's seconds and the total."""
        steps = {k: round(v, 4) for k, v in self.steps.items()}
        logs.get_logger("cellctl.timing").info(
            "timing", what=self.what, steps=steps, total_s=round(time.monotonic() - self.t0, 4), **extra
        )


def nominal_dh(ctx: CellContext) -> Any:
    """The robot's nominal DH table (the controller's model, CSM's nominal world)."""
    return dh_for(ctx.settings.robot.model)


def current_q(ctx: CellContext) -> FloatArray:
    """The latest joint angles from the robot."""
    return np.asarray(ctx.devices.robot.state().q, dtype=float)


def _log_move(kind: str, q0: FloatArray, target: FloatArray, speed: float, accel: float, t0: float) -> None:
    """One `move` event per arm move: where from (joints), where to (joints, or the flange pose of a linear
    move), the commanded speed and acceleration and the call's wall seconds (bench/cycle_breakdown.py's motion
    budget prices each move's profile from them)."""
    logs.get_logger("cellctl.motion").info(
        "move",
        kind=kind,
        q0=[round(float(v), 5) for v in q0],
        to=[round(float(v), 5) for v in target],
        speed=speed,
        accel=accel,
        wall_s=round(time.monotonic() - t0, 4),
    )


async def move_joints(ctx: CellContext, q: Sequence[float] | FloatArray, *, speed_rps: float | None = None) -> None:
    """A joint move at the configured speed."""
    r = ctx.settings.robot
    target = np.asarray(q, dtype=float)
    v, a = speed_rps or r.joint_speed_rps, r.joint_accel_rps2
    q0, t0 = current_q(ctx), time.monotonic()
    with doing("robot"):  # the command's round trip and the arm's start and stop below the motion meter's speed
        await ctx.devices.robot.move_joints(target, speed_rps=v, accel_rps2=a)
    _log_move("joint", q0, target, v, a, t0)


async def move_linear(ctx: CellContext, T_base_flange: FloatArray, *, speed_mps: float | None = None) -> None:
    """A straight flange move (nominal model) to a 4x4 pose."""
    from cellctl.csm.kinematics import matrix_to_pose

    r = ctx.settings.robot
    pose = matrix_to_pose(T_base_flange)
    v, a = speed_mps or r.linear_speed_mps, r.linear_accel_mps2
    q0, t0 = current_q(ctx), time.monotonic()
    with doing("robot"):
        await ctx.devices.robot.move_linear(pose, speed_mps=v, accel_mps2=a)
    _log_move("linear", q0, pose, v, a, t0)


async def move_path(ctx: CellContext, moves: Sequence[Any], radii: Sequence[float]) -> None:
    """Consecutive free-air moves (`states.transfer.Move`: "joint" or "linear" to q) as one path, blended at each
    waypoint with its radius (`states.blends.blend_radii`, checked against the stack; the last is 0), at the
    configured speeds. One command: no stop at a blended waypoint, and one round trip and end check for the way
    instead of one per move. A single move with no blend is the plain move.

    Raises:
        ValueError: moves and radii differ in length, or the last radius is not 0.
    """
    from drivers.robot.interface import PathMove

    if len(moves) != len(radii) or not moves or radii[-1] != 0.0:
        raise ValueError(f"a path needs one radius per move and a last radius of 0, got {list(radii)}")
    r = ctx.settings.robot
    if len(moves) == 1:
        m = moves[0]
        if m.kind == "linear":
            await move_linear(ctx, flange_pose(ctx, m.q))
        else:
            await move_joints(ctx, m.q)
        return
    path = [
        PathMove(
            m.kind,
            tuple(float(v) for v in m.q),
            r.joint_speed_rps if m.kind == "joint" else r.linear_speed_mps,
            r.joint_accel_rps2 if m.kind == "joint" else r.linear_accel_mps2,
            float(b),
        )
        for m, b in zip(moves, radii, strict=True)
    ]
    q0, t0 = current_q(ctx), time.monotonic()
    with doing("robot"):
        await ctx.devices.robot.move_path(path)
    logs.get_logger("cellctl.motion").info(
        "move",
        kind="path",
        q0=[round(float(v), 5) for v in q0],
        to=[round(float(v), 5) for v in path[-1].q],
        moves=[
            {"kind": p.kind, "to": [round(v, 5) for v in p.q], "speed": p.speed, "accel": p.accel, "blend_m": p.blend_m}
            for p in path
        ],
        wall_s=round(time.monotonic() - t0, 4),
    )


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
    with doing("camera"):
        frames = await asyncio.gather(*(cam.capture(timeout) for cam in cams.values()))
    out = dict(zip(cams, frames, strict=True))
    if ctx.recorder is not None and ctx.settings.recording.images:
        for cam_id, f in out.items():
            ctx.recorder.image(cam_id, f.image, f.t_acq_ns)
    return out


async def set_output(ctx: CellContext, do_index: int, value: bool) -> None:
    """Switch a robot digital output (the driver returns once the controller reports it), then let it settle."""
    with doing("io"):
        await ctx.devices.robot.set_digital_out(do_index, value)
    with doing("settle"):
        await asyncio.sleep(ctx.settings.laser.settle_s)


async def set_outputs(ctx: CellContext, changes: dict[int, bool]) -> None:
    """Switch several robot digital outputs at once: the commands go out together and their confirmations
    (each a round trip to the controller and one of its state samples) are awaited together.

    On a failure the other switches are cancelled and awaited before the first error is raised as itself,
    so nothing switches after the caller's cleanup.
    """
    if not changes:
        return
    robot = ctx.devices.robot
    with doing("io"):
        await both(*(robot.set_digital_out(do, v) for do, v in sorted(changes.items())))


async def both(*aws: Any) -> None:
    """Await several device actions side by side; on a failure the others are cancelled and awaited, and the
    first error is raised as itself (a fault keeps its code)."""
    tasks = [asyncio.ensure_future(a) for a in aws]
    try:
        await asyncio.gather(*tasks)
    except BaseException:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        raise


@dataclass
class CueCapture:
    """The frames of one cue sampling pose (`capture_cues`), to be decoded into samples (`add_cue_samples`).

    `blobs`: per coded pattern, the work finding its blobs in every camera (`cue_frames.pattern_blobs`), started
    as soon as its captures were in, so that it runs while the next pattern is captured; resolves to
    (per camera the blobs, compute seconds)."""

    q: FloatArray
    off: list[dict[str, Any]]
    coded: list[list[dict[str, Any]]]
    blobs: list[asyncio.Future[tuple[dict[str, FloatArray], float]]] = field(default_factory=list)


def _dark_means(off: list[dict[str, Any]]) -> tuple[dict[str, Any], float]:
    """Per camera, the mean image of the dark pattern's captures (`cue_frames.mean_image`), and the seconds."""
    from cellctl.vision.cue_frames import mean_image

    t0 = time.monotonic()
    return {c: mean_image([fr[c].image for fr in off]) for c in off[0]}, time.monotonic() - t0


async def _pattern_blobs(
    darks: asyncio.Future[tuple[dict[str, Any], float]], captures: list[dict[str, Any]], first: bool
) -> tuple[dict[str, FloatArray], float]:
    """One coded pattern's blobs in every camera (`cue_frames.pattern_blobs`) against the dark means, and the
    compute seconds (the first pattern's include the dark means')."""
    from cellctl.vision.cue_frames import pattern_blobs

    means, t_means = await asyncio.shield(darks)  # a cancelled pattern leaves the dark means to the others

    def find() -> tuple[dict[str, FloatArray], float]:
        t0 = time.monotonic()
        out = {c: pattern_blobs(means[c], [fr[c].image for fr in captures]) for c in means}
        return out, time.monotonic() - t0 + (t_means if first else 0.0)

    return await off_loop(find)


def _retrieved(fut: asyncio.Future[Any]) -> asyncio.Future[Any]:
    """A future whose failure nobody may await (a capture that failed after it): retrieved when done, so that
    it does not log "exception never retrieved"; the consumer still gets it as itself."""
    fut.add_done_callback(lambda f: f.cancelled() or f.exception())
    return fut


async def capture_cues(ctx: CellContext) -> CueCapture:
    """The frames for cue samples at the current pose: dark, then each binary-coded LED pattern.

    The cue LEDs are lit in binary-coded patterns (`cellctl.vision.cues`): one dark frame and three coded
    frames identify six cues, instead of one frame per cue. Each of them is the mean of `csm.cue_frames`
    captures: the cameras shake from frame to frame (0.4-1 px on the twin), and the model is only as good as
    the samples it is fitted to.
    """
    from cellctl.vision.cues import frames_needed, lit_in_frame

    io = ctx.settings.robot.io
    q = current_q(ctx)
    n_cues = len(ctx.settings.tool.cue_positions_m)
    leds = io.cue_led_do[:n_cues]
    repeats = ctx.settings.csm.cue_frames
    sw = Stopwatch("capture_cues")
    off = [await capture_all(ctx) for _ in range(repeats)]
    sw.lap("capture")
    coded: list[list[dict[str, Any]]] = []
    # The decode's first steps run beside the captures that follow (off the loop): the dark means now, each
    # coded pattern's blobs once its captures are in; only the registration waits for the last pattern.
    darks = _retrieved(asyncio.ensure_future(off_loop(_dark_means, off)))
    blobs: list[asyncio.Future[tuple[dict[str, FloatArray], float]]] = []
    lit: set[int] = set()  # every LED that may be on (switched on, or being switched)
    try:
        for b in range(frames_needed(n_cues)):
            want = {leds[k] for k in lit_in_frame(n_cues, b)}
            changes = {**dict.fromkeys(lit - want, False), **dict.fromkeys(want - lit, True)}
            lit |= want
            await set_outputs(ctx, changes)
            lit = want
            with doing("settle"):
                await asyncio.sleep(ctx.settings.laser.settle_s)
            sw.lap("leds")
            coded.append([await capture_all(ctx) for _ in range(repeats)])
            blobs.append(_retrieved(asyncio.ensure_future(_pattern_blobs(darks, coded[-1], b == 0))))
            sw.lap("capture")
    except BaseException:
        for t in (darks, *blobs):
            t.cancel()  # on the way out with a fault: the threads finish, nobody waits for them
        raise
    finally:
        await set_outputs(ctx, dict.fromkeys(lit, False))
    sw.lap("leds")
    sw.log()
    return CueCapture(q, off, coded, blobs)


async def add_cue_samples(ctx: CellContext, cap: CueCapture) -> int:
    """Decode a pose's cue frames (off the loop) and add the samples to `ctx.samples`.

    Returns:
        Samples added (one per cue per camera that saw it).

    Raises:
        CuesNotVisible: fewer than two cameras saw any cue.
    """
    from cellctl.vision.cue_frames import decode_pose

    n_cues = len(ctx.settings.tool.cue_positions_m)
    register = ctx.settings.csm.register_cue_frames
    found = await asyncio.gather(*cap.blobs) if len(cap.blobs) == len(cap.coded) else None
    t0 = time.monotonic()

    def decode() -> dict[str, FloatArray]:
        out = {}
        for c in ctx.devices.cameras:
            dark, coded = [fr[c].image for fr in cap.off], [[fr[c].image for fr in b] for b in cap.coded]
            blobs = None if found is None else [per_cam[c] for per_cam, _ in found]
            out[c], info = decode_pose(dark, coded, n_cues, register=register, blobs=blobs)
            if register and not info["registered"]:
                log.warning("cue frames not registered", camera=c, reason=info.get("reason"))
        return out

    pixels = await off_loop(decode)
    ctx.vision_s += time.monotonic() - t0 + (0.0 if found is None else sum(dt for _, dt in found))
    seen = [c for c, px in pixels.items() if np.isfinite(px).all(axis=1).any()]
    if len(seen) < 2:
        raise CuesNotVisible(f"cues seen by {len(seen)} camera(s) at q={np.round(cap.q, 3).tolist()}", cameras=seen)
    cues = np.asarray(ctx.settings.tool.cue_positions_m, dtype=float)
    return int(ctx.samples.add_pose(nominal_dh(ctx), cap.q, cues, {c: pixels[c] for c in seen}, time.monotonic()))


async def sample_cues(ctx: CellContext) -> int:
    """Cue samples at the current pose into `ctx.samples` (`capture_cues`, then `add_cue_samples`).

    Returns:
        Samples added (one per cue per camera that saw it).

    Raises:
        CuesNotVisible: fewer than two cameras saw any cue.
    """
    return await add_cue_samples(ctx, await capture_cues(ctx))


def distance_to_samples(ctx: CellContext, xyz: FloatArray) -> float:
    """Distance from a point to the nearest cue sample of any camera (inf without samples)."""
    if ctx.samples is None:
        return float("inf")
    pts = [p for p, _ in ctx.samples.samples().values() if len(p)]
    if not pts:
        return float("inf")
    return float(np.min(np.linalg.norm(np.vstack(pts) - np.asarray(xyz, dtype=float), axis=1)))
