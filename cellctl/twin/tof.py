"""Wrist ToF camera of the twin: 16-bit radial depth (mm) and IR image, as paper 001's camera delivers them.

Pose: T_base_tof = (true FK(q)) @ T_flange_tof, with T_flange_tof a pure translation (optical z = flange z,
image x = flange x, image y = flange y). Pixel (u, v) looks along ((u - cx) / fx, (v - cy) / fy, 1); the depth
value is the radial distance along that ray, in mm (paper 001, eq. 1 turns it into z).

Honest defects: relative range noise `noise_rel`; flying pixels (a fraction `flying_pixels` of the pixels on
depth edges get a depth between foreground and background); invalid pixels 0 (no return: nothing hit, beyond
`max_range_m`, grazing incidence, too weak a return, random dropout) and 65535 (saturated: closer than
`min_range_m` or too strong a return). The IR image is the active-illumination amplitude (albedo x cos / r^2),
uint16, 65535 where saturated.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cellctl.twin.render import rig_for
from cellctl.twin.world import SURF_NONE, World, WorldState, mul3

FloatArray = NDArray[np.float64]

INVALID_NO_RETURN = 0
INVALID_SATURATED = 65535
_IR_GAIN = 3000.0  # IR DN of a 0.6-albedo surface facing the camera at 1 m
_IR_MIN = 60.0  # weaker returns are rejected by the camera (0)
_IR_MAX = 60000.0  # stronger returns saturate (65535)
_EDGE_JUMP_M = 0.04


def tof_intrinsics(world: World) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of the ToF camera, px."""
    W, H = world.scenario.tof.resolution
    f = world.scenario.tof.focal_px
    return (f, f, (W - 1) / 2, (H - 1) / 2)


def tof_pose_true(world: World, q: FloatArray | None = None) -> FloatArray:
    """True T_base_tof (4x4) for joint angles q (default: current)."""
    return world.T_base_flange_true(q) @ world.T_flange_tof


def tof_rays(world: World) -> FloatArray:
    """Unit ray directions per pixel in the ToF frame, (H, W, 3)."""
    W, H = world.scenario.tof.resolution
    fx, fy, cx, cy = tof_intrinsics(world)
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def render_tof(
    world: World, seq: int, t_s: float | None = None, state: WorldState | None = None
) -> tuple[NDArray[np.uint16], NDArray[np.uint16], tuple[float, float, float, float], int]:
    """One ToF capture: (depth mm uint16 (H, W), IR uint16 (H, W), (fx, fy, cx, cy), acquisition time ns).

    Deterministic for (scenario seed, seq) and the world's device state.

    Args:
        world: the world. seq: capture sequence number. t_s: acquisition time (default: the world's clock).
        state: device snapshot (default: now).
    """
    spec = world.scenario.tof
    s = world.snapshot() if state is None else state
    t_acq_ns = round((world.clock() if t_s is None else t_s) * 1e9)
    W, H = spec.resolution
    T = tof_pose_true(world, np.array(s.q))
    d_cam = tof_rays(world).reshape(-1, 3)
    d = mul3(d_cam, T[:3, :3].T)
    o = np.broadcast_to(T[:3, 3], d.shape)
    hits = world.raycast_detailed(o, d, include_tool=True, state=s)
    rng = np.random.default_rng(np.random.SeedSequence([world.seed, 8000, int(seq)]))

    r = hits.distance_m.copy()
    hit = np.isfinite(r) & (hits.surface != SURF_NONE)
    r[~hit] = np.inf
    cos_inc = np.abs(np.sum(hits.normals * d, axis=1))
    albedo_vis = rig_for(world).albedo(hits.surface, hits.group, hits.face_st, np.nan_to_num(hits.points))
    albedo_ir = 0.45 + 0.4 * albedo_vis  # printing shows much less in the near infrared
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ir = _IR_GAIN * (albedo_ir / 0.6) * cos_inc / np.maximum(r, 1e-3) ** 2
    ir[~hit] = 0.0
    ir *= 1.0 + 0.02 * rng.standard_normal(ir.shape)

    # Flying pixels: on depth edges the pixel mixes foreground and background returns.
    r2 = r.reshape(H, W)
    rf = np.where(np.isfinite(r2), r2, 50.0)
    pad = np.pad(rf, 1, mode="edge")
    neigh = np.stack([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
    lo, hi = np.minimum(neigh.min(axis=0), rf), np.maximum(neigh.max(axis=0), rf)
    # Only between two real returns: next to "no return" a pixel sees just its foreground.
    hit_pad = np.pad(hit.reshape(H, W), 1, mode="edge")
    all_hit = hit_pad[:-2, 1:-1] & hit_pad[2:, 1:-1] & hit_pad[1:-1, :-2] & hit_pad[1:-1, 2:] & hit.reshape(H, W)
    edge = (((hi - lo) > _EDGE_JUMP_M) & all_hit).reshape(-1)
    fly = edge & (rng.random(r.shape) < spec.flying_pixels)
    mix = rng.uniform(0.15, 0.85, size=r.shape)
    lo_f, hi_f = lo.reshape(-1), np.minimum(hi.reshape(-1), spec.max_range_m)
    r_fly = lo_f + mix * (hi_f - lo_f)
    r = np.where(fly, r_fly, r)
    ir = np.where(fly, ir * 0.5, ir)
    hit = hit | (fly & np.isfinite(r))

    r_noisy = r * (1.0 + spec.noise_rel * rng.standard_normal(r.shape))
    depth_mm = np.rint(np.where(np.isfinite(r_noisy), r_noisy, 0.0) * 1000.0)
    no_return = (
        ~hit
        | ~np.isfinite(r)
        | (r > spec.max_range_m)
        | ((cos_inc < 0.08) & ~fly)
        | (ir < _IR_MIN)
        | (rng.random(r.shape) < spec.dropout)
    )
    saturated = hit & ((r < spec.min_range_m) | (ir > _IR_MAX))
    depth_mm = np.clip(depth_mm, 1, 65534)
    depth_mm[no_return] = INVALID_NO_RETURN
    depth_mm[saturated] = INVALID_SATURATED
    ir_out = np.clip(np.rint(ir), 0, 65534)
    ir_out[saturated] = INVALID_SATURATED
    ir_out[~hit] = 0
    return (
        depth_mm.astype(np.uint16).reshape(H, W),
        ir_out.astype(np.uint16).reshape(H, W),
        tof_intrinsics(world),
        t_acq_ns,
    )
