"""Scenario files for the twin: the TOML schema of DESIGN.md section 5, as frozen pydantic models.

Every table forbids unknown keys and every key has a default, so an empty file is the default scenario.
Keys beyond the DESIGN table (all optional, defaults from the BRIEF cell layout):
- `[cell]`: `floor_z_m`, `pallet_size_m`, `pallet_center_m`, `corner_m`, `ptu_mount_m`, `ptu_tilt_axis_height_m`;
- `cameras.position_m`, `cameras.look_at_m`, `cameras.focal_px` (one per camera), `cameras.bump_camera`;
- `laser.beam_radius_m`;
- `tool.finger_root_z_m`, `tool.cue_positions_m` (DO3.. in order), `tool.cue_diameter_m`,
  `tool.press_retracted_y_m`, `tool.press_extended_y_m` (press board, flange frame);
- `tof.focal_px`, `tof.translation_m` (T_flange_tof), `tof.min_range_m`, `tof.max_range_m`, `tof.dropout`;
- `layer` on a fault.

`load_scenario(path)` raises `ScenarioError` (a `ValueError`) whose message lists every problem, one per line,
as `FILE: key.path: reason`.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from cellctl.fsm import State
from cellctl.twin import layout

FAULT_KINDS = (
    "plc_drop",
    "rtde_drop",
    "protective_stop",
    "camera_timeout",
    "laser_fail",
    "ptu_timeout",
    "tof_fail",
    "power_loss",
)
FSM_STATES = tuple(s.label for s in State)  # in state-code order, as the daemon writes register 100

FaultKind = Literal[
    "plc_drop",
    "rtde_drop",
    "protective_stop",
    "camera_timeout",
    "laser_fail",
    "ptu_timeout",
    "tof_fail",
    "power_loss",
]

NonNeg = Annotated[float, Field(ge=0.0)]
Pos = Annotated[float, Field(gt=0.0)]
Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ScenarioMeta(_Model):
    """`[scenario]`: name, RNG seed, pickable groups."""

    name: str = "default"
    seed: Annotated[int, Field(ge=0)] = 0
    groups: Annotated[int, Field(ge=1, le=20)] = 8


class StackSpec(_Model):
    """`[stack]`: group slabs, gap slots and the stack's imperfections."""

    group_size_m: tuple[
        Annotated[float, Field(ge=0.3, le=2.0)],
        Annotated[float, Field(ge=0.3, le=2.0)],
        Annotated[float, Field(ge=0.05, le=0.5)],
    ] = (0.90, 0.60, 0.12)
    gap_height_m: Annotated[float, Field(ge=0.005, le=0.2)] = 0.040
    gap_depth_m: Annotated[float, Field(ge=0.01, le=0.5)] = 0.10
    gap_width_m: Annotated[float, Field(ge=0.02, le=1.5)] = 0.30
    gap_offset_m: Annotated[float, Field(ge=0.0, le=1.5)] = 0.10
    crunch: Annotated[float, Field(ge=0.0, le=0.8)] = 0.3
    yaw_deg: Annotated[float, Field(ge=-15.0, le=15.0)] = 0.0
    offset_m: tuple[
        Annotated[float, Field(ge=-0.2, le=0.2)],
        Annotated[float, Field(ge=-0.2, le=0.2)],
    ] = (0.0, 0.0)
    lean_m: Annotated[float, Field(ge=0.0, le=0.03)] = 0.003
    roughness_m: Annotated[float, Field(ge=0.0, le=0.01)] = 0.002
    edge_round_m: Annotated[float, Field(ge=0.0, le=0.03)] = 0.01

    @model_validator(mode="after")
    def _gap_fits(self) -> StackSpec:
        width, depth, height = self.group_size_m
        problems = []
        if self.gap_offset_m + self.gap_width_m > width:
            problems.append(
                f"gap_offset_m + gap_width_m = {self.gap_offset_m + self.gap_width_m:.3f} m exceeds the front face "
                f"width group_size_m[0] = {width:.3f} m"
            )
        if self.gap_depth_m >= depth:
            problems.append(f"gap_depth_m {self.gap_depth_m} must be less than the group depth {depth}")
        if self.gap_height_m >= height:
            problems.append(f"gap_height_m {self.gap_height_m} must be less than the group height {height}")
        if problems:
            raise ValueError("; ".join(problems))
        return self


class CameraSpec(_Model):
    """`[cameras]`: the ceiling cameras (their poses are truth, never given to the controller).

    `jitter_deg` is the sigma per axis of each frame's random rotation of a camera about its centre.
    `bump_deg` rotates camera `bump_camera` once `bump_after_group` groups have been lifted (0: from the start,
    -1: never). `position_m`, `look_at_m` and `focal_px` place the cameras (defaults: the BRIEF layout, three
    ceiling cameras in front of and left of the corner, 1.8-1.9 m from it, 30-57 degrees apart).
    """

    count: Annotated[int, Field(ge=1, le=3)] = 3
    resolution: tuple[Annotated[int, Field(ge=64, le=4096)], Annotated[int, Field(ge=64, le=4096)]] = (1280, 1024)
    jitter_deg: Annotated[float, Field(ge=0.0, le=1.0)] = 0.02
    bump_deg: Annotated[float, Field(ge=0.0, le=10.0)] = 0.0
    bump_after_group: Annotated[int, Field(ge=-1, le=20)] = -1
    bump_camera: Annotated[int, Field(ge=0, le=2)] = 0
    noise_sigma: Annotated[float, Field(ge=0.0, le=20.0)] = 2.0
    distortion_k1: Annotated[float, Field(ge=-0.5, le=0.5)] = -0.05
    position_m: tuple[Vec3, ...] = layout.CAMERA_POSITIONS_M
    look_at_m: tuple[Vec3, ...] = layout.CAMERA_LOOK_AT_M
    focal_px: tuple[Annotated[float, Field(ge=50.0, le=10000.0)], ...] = layout.CAMERA_FOCAL_PX

    @model_validator(mode="after")
    def _enough_poses(self) -> CameraSpec:
        for key in ("position_m", "look_at_m", "focal_px"):
            if len(getattr(self, key)) < self.count:
                raise ValueError(f"{key} has {len(getattr(self, key))} entries, cameras.count is {self.count}")
        if self.bump_camera >= self.count:
            raise ValueError(f"bump_camera {self.bump_camera} is not a camera (count {self.count})")
        return self


class LightingSpec(_Model):
    """`[lighting]`: ambient level, frame-to-frame flicker, bag texture."""

    ambient: Annotated[float, Field(ge=0.0, le=1.0)] = 0.6
    flicker: Annotated[float, Field(ge=0.0, le=0.5)] = 0.1
    texture: Literal["plain", "kraft", "printed"] = "printed"


class LaserSpec(_Model):
    """`[laser]`: the multiple pointer's grid and the spots' brightness."""

    grid: tuple[Annotated[int, Field(ge=1, le=15)], Annotated[int, Field(ge=1, le=15)]] = (7, 7)
    pitch_deg: Annotated[float, Field(gt=0.0, le=10.0)] = 1.0
    power: Annotated[float, Field(ge=0.0, le=1.0)] = 0.8
    beam_radius_m: Annotated[float, Field(gt=0.0, le=0.02)] = 0.0025


class RobotSpec(_Model):
    """`[robot]`: arm model and the sigmas of its true kinematic errors."""

    model: Literal["ur5e", "ur10e", "ur16e", "ur20"] = "ur10e"
    length_error_m: Annotated[float, Field(ge=0.0, le=0.01)] = 0.001
    angle_error_deg: Annotated[float, Field(ge=0.0, le=1.0)] = 0.05


_DEFAULT_CUES: tuple[Vec3, ...] = layout.CUE_POSITIONS_FLANGE_M


class ToolSpec(_Model):
    """`[tool]`: finger blade, press board and cue LEDs, in the flange frame (z out of the flange)."""

    finger_thickness_m: Annotated[float, Field(ge=0.002, le=0.05)] = 0.012
    finger_width_m: Annotated[float, Field(ge=0.02, le=0.6)] = 0.20
    finger_length_m: Annotated[float, Field(ge=0.02, le=0.5)] = 0.15
    finger_root_z_m: Annotated[float, Field(ge=0.0, le=0.5)] = layout.FINGER_ROOT_Z_M
    cue_positions_m: tuple[Vec3, ...] = _DEFAULT_CUES
    cue_diameter_m: Annotated[float, Field(gt=0.0, le=0.05)] = 0.008
    press_retracted_y_m: Annotated[float, Field(ge=0.0, le=0.5)] = 0.20
    press_extended_y_m: Annotated[float, Field(ge=0.0, le=0.5)] = 0.095  # on the group above the blade

    @field_validator("cue_positions_m")
    @classmethod
    def _six_cues(cls, v: tuple[Vec3, ...]) -> tuple[Vec3, ...]:
        if not 1 <= len(v) <= 6:
            raise ValueError(f"need 1..6 cue positions (LEDs on DO3..DO8), got {len(v)}")
        return v


class TofSpec(_Model):
    """`[tof]`: the wrist ToF camera."""

    resolution: tuple[Annotated[int, Field(ge=32, le=2048)], Annotated[int, Field(ge=32, le=2048)]] = (640, 480)
    noise_rel: Annotated[float, Field(ge=0.0, le=0.1)] = 0.005
    flying_pixels: Annotated[float, Field(ge=0.0, le=1.0)] = 0.02
    focal_px: Annotated[float, Field(gt=0.0, le=5000.0)] = layout.TOF_FOCAL_PX
    translation_m: Vec3 = layout.TOF_TRANSLATION_FLANGE_M
    min_range_m: Annotated[float, Field(ge=0.0, le=1.0)] = 0.15
    max_range_m: Annotated[float, Field(gt=0.5, le=20.0)] = 4.0
    dropout: Annotated[float, Field(ge=0.0, le=0.5)] = 0.002


class CellSpec(_Model):
    """`[cell]`: fixed layout of the simulated cell (BRIEF numbers)."""

    floor_z_m: float = layout.FLOOR_Z_M
    pallet_size_m: Vec3 = layout.PALLET_SIZE_M
    pallet_center_m: Vec2 = layout.PALLET_CENTER_XY_M
    corner_m: Vec2 = layout.CORNER_XY_M
    ptu_mount_m: Vec3 = layout.PTU_MOUNT_M
    ptu_tilt_axis_height_m: Annotated[float, Field(ge=0.0, le=0.3)] = layout.PTU_TILT_AXIS_HEIGHT_M


class FaultSpec(_Model):
    """One `[[faults]]` entry: a fault to inject at a cell time or on entering a state.

    `at_s` is cell time since the twin started; `at_state` fires when the daemon reports that state (PLC
    register 100), on the cycle `layer` (groups lifted so far, 0 = first pick; None = the first time).
    `duration_s` is how long the device stays failed.
    """

    kind: FaultKind
    at_s: Annotated[float, Field(ge=0.0)] | None = None
    at_state: Literal[FSM_STATES] | None = None  # type: ignore[valid-type]
    layer: Annotated[int, Field(ge=0, le=20)] | None = None
    duration_s: Annotated[float, Field(ge=0.0, le=3600.0)] = 2.0

    @model_validator(mode="after")
    def _one_trigger(self) -> FaultSpec:
        if (self.at_s is None) == (self.at_state is None):
            raise ValueError("a fault needs exactly one of at_s or at_state")
        return self


class Scenario(_Model):
    """A whole scenario file."""

    scenario: ScenarioMeta = ScenarioMeta()
    stack: StackSpec = StackSpec()
    cameras: CameraSpec = CameraSpec()
    lighting: LightingSpec = LightingSpec()
    laser: LaserSpec = LaserSpec()
    robot: RobotSpec = RobotSpec()
    tool: ToolSpec = ToolSpec()
    tof: TofSpec = TofSpec()
    cell: CellSpec = CellSpec()
    faults: tuple[FaultSpec, ...] = ()


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message has one `FILE: key.path: reason` line per problem."""

    def __init__(self, path: str, problems: list[tuple[str, str]]) -> None:
        self.path = path
        self.problems = problems
        super().__init__("\n".join(f"{path}: {key}: {reason}" for key, reason in problems))


def _loc(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + part
    return out or "(top level)"


def _problems(err: ValidationError) -> list[tuple[str, str]]:
    out = []
    for e in err.errors():
        # Drop pydantic's union/literal branch tags (e.g. 'float', 'literal[...]') from the path.
        loc = tuple(p for p in e["loc"] if not (isinstance(p, str) and ("[" in p or p in {"float", "int"})))
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        elif e["type"] == "missing" and loc and isinstance(loc[-1], int):
            loc, msg = loc[:-1], f"too few items (item [{loc[-1]}] missing)"
        elif e["type"] == "missing":
            msg = "required key missing"
        if "input" in e and e["type"] not in {"extra_forbidden", "missing"} and not isinstance(e["input"], dict):
            msg = f"{msg} (got {e['input']!r})"
        out.append((_loc(loc), msg.removeprefix("Value error, ")))
    return out


def parse_scenario(data: dict, source: str = "<scenario>") -> Scenario:
    """Validate an already-parsed TOML document.

    Raises:
        ScenarioError: every problem, named by key path.
    """
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(source, _problems(err)) from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file.

    Args:
        path: the scenario file.

    Raises:
        ScenarioError: unreadable file, TOML syntax error, or any schema problem (all listed).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise ScenarioError(str(p), [("(file)", f"cannot read: {err.strerror or err}")]) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(str(p), [("(toml)", str(err))]) from None
    return parse_scenario(data, str(p))


def default_scenario() -> Scenario:
    """The default scenario (an empty file)."""
    return Scenario()
