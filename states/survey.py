"""survey: one wrist-ToF capture of the pallet (paper 001): stack top, groups left, yaw and a rough corner."""

from __future__ import annotations

import math
import time

import numpy as np

from cellctl.activity import doing
from cellctl.context import CellContext, StateHandler
from cellctl.csm.kinematics import forward, inverse, invert, transform
from cellctl.faults import WorkspaceNotFound
from cellctl.fsm import State
from cellctl.poses import StackEstimate, camera_pose_vector, face_axes, look_at, stack_from_top_vertices
from states.common import current_q, move_joints, nominal_dh, off_loop


def nominal_stack(ctx: CellContext) -> StackEstimate:
    """The stack as configured (no ToF): nominal corner at the highest possible top."""
    p = ctx.settings.pallet
    h = ctx.recipe.group_size_m[2]
    delivered = ctx.memory.groups_delivered
    left = max(p.max_groups - delivered, 0)
    top = p.top_z_m + (p.base_groups + left) * h
    return StackEstimate((*p.nominal_corner_xy_m, top), math.radians(p.nominal_yaw_deg), left, source="nominal")


class Survey(StateHandler):
    """Look at the pallet from the survey eye point and box the stack top."""

    state = State.SURVEY
    timeout_s = 30.0

    async def run(self, ctx: CellContext) -> str:
        from cellctl.vision.workspace import detect_workspace

        s = ctx.settings
        if ctx.devices.tof is None or not s.tof.enabled:
            ctx.survey = nominal_stack(ctx)
            ctx.groups_left = None
            ctx.decision("survey", {"tof": False}, {"stack": ctx.survey.__dict__}, "no ToF: nominal stack")
            return "surveyed"
        guess = nominal_stack(ctx)
        along, into = face_axes(guess.yaw_rad)
        w, d, h = ctx.recipe.group_size_m
        center = np.asarray(guess.corner_m) + along * w / 2 + into * d / 2
        center[2] = s.pallet.top_z_m + (s.pallet.base_groups + s.pallet.max_groups / 2) * h
        T_base_tof = look_at(np.asarray(s.pallet.survey_eye_m), center)
        T_flange_tof = transform(np.asarray(s.tof.flange_position_m), np.asarray(s.tof.flange_rpy_rad))
        q = inverse(nominal_dh(ctx), T_base_tof @ invert(T_flange_tof), np.asarray(s.robot.home_q_rad))
        await move_joints(ctx, q)
        with doing("tof"):
            frame = await ctx.devices.tof.capture(s.tof.timeout_s)
        if ctx.recorder is not None and s.recording.images:
            ctx.recorder.tof(frame.depth_mm, frame.ir, frame.t_acq_ns)
        T_cam = forward(nominal_dh(ctx), current_q(ctx)) @ T_flange_tof
        t0 = time.monotonic()
        vertices = await off_loop(
            detect_workspace, frame.ir, frame.depth_mm, intrinsics=frame.intrinsics, tcp_pose=camera_pose_vector(T_cam)
        )
        ctx.vision_s += time.monotonic() - t0

        try:
            est = stack_from_top_vertices(
                vertices,
                s.pallet.nominal_corner_xy_m,
                math.radians(s.pallet.nominal_yaw_deg),
                s.pallet.top_z_m,
                h,
                s.pallet.base_groups,
                footprint_m=(w, d),
                footprint_tolerance_m=s.pallet.footprint_tolerance_m,
                corner_tolerance_m=s.pallet.corner_tolerance_m,
            )
        except WorkspaceNotFound as exc:  # the box that was refused stays in the record
            ctx.decision("survey", {"vertices_m": np.round(vertices, 4).tolist()}, {"refused": True}, exc.message)
            raise
        ctx.survey = est
        ctx.groups_left = est.groups_left
        ctx.scratch["target_estimate"] = est.rough_gap_center(ctx.recipe)
        ctx.decision(
            "survey",
            {"vertices_m": np.round(vertices, 4).tolist()},
            {"corner_m": est.corner_m, "yaw_deg": math.degrees(est.yaw_rad), "groups_left": est.groups_left},
        )
        if est.groups_left <= 0:
            ctx.pallet_empty = True
            return "emptied"
        return "surveyed"
