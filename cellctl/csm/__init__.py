"""Camera-space manipulation (paper 000, section II): uncalibrated cameras, nominal kinematics, local models."""

from cellctl.csm.baseline import BaselineSolver, PinholeCamera, fit_pinhole, triangulate
from cellctl.csm.positioning import flange_pose_for_juncture, joints_for_juncture, tool_rotation
from cellctl.csm.sampling import SampleStore, SamplingPlan, plan_samples
from cellctl.csm.solver import CsmSolver, LocateResult, distance_weights
from cellctl.csm.view_params import ViewParams, estimate_view_params

__all__ = [
    "BaselineSolver",
    "CsmSolver",
    "LocateResult",
    "PinholeCamera",
    "SampleStore",
    "SamplingPlan",
    "ViewParams",
    "distance_weights",
    "estimate_view_params",
    "fit_pinhole",
    "flange_pose_for_juncture",
    "joints_for_juncture",
    "plan_samples",
    "tool_rotation",
    "triangulate",
]
