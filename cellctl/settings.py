"""The daemon's configuration: a TOML file parsed into frozen pydantic models.

Unknown keys are errors (a typo in a cell config must never be silently ignored), every unit is in the key's
name (`timeout_s`, `speed_rps`, `position_m`), and `load_settings` reports every problem at once as
`FILE: key.path: reason`, the way `cellctl check-config` prints them.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from cellctl.faults import ConfigInvalid

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
Vec3 = tuple[float, float, float]
Joints = tuple[float, float, float, float, float, float]
Port = Annotated[int, Field(ge=1, le=65535)]
DigitalIndex = Annotated[int, Field(ge=0, le=17)]
Register = Annotated[int, Field(ge=0, le=65535)]


class Section(BaseModel):
    """Base of every config section: frozen, unknown keys rejected."""

    model_config = ConfigDict(extra="forbid", frozen=True)


# --- cell -----------------------------------------------------------------------------------------------------


class CellSettings(Section):
    """Identity and places on disk."""

    name: str = "cell-1"
    state_dir: Path = Path("/var/lib/cellctl")
    loop_period_s: Annotated[float, Field(gt=0, le=0.1)] = 0.01
    watchdog_progress_s: PositiveFloat = 1.0
    default_recipe: str = "bag-50kg"
    recipes_dir: Path | None = None  # relative to the config file; one TOML file per bag type


# --- robot ----------------------------------------------------------------------------------------------------


class RobotIo(Section):
    """Robot digital I/O map (DESIGN section 2)."""

    single_laser_do: DigitalIndex = 0
    grid_laser_do: DigitalIndex = 1
    press_extend_do: DigitalIndex = 2
    cue_led_do: tuple[DigitalIndex, ...] = (3, 4, 5, 6, 7, 8)
    press_at_end_tool_di: Annotated[int, Field(ge=0, le=1)] = 0

    @model_validator(mode="after")
    def _distinct(self) -> RobotIo:
        used = [self.single_laser_do, self.grid_laser_do, self.press_extend_do, *self.cue_led_do]
        if len(set(used)) != len(used):
            raise ValueError(f"digital outputs must be distinct, got {used}")
        return self


class RobotSettings(Section):
    """The UR arm: where it is, how fast it may move, the poses the cell uses."""

    model: Literal["ur5e", "ur10e", "ur16e", "ur20"] = "ur10e"
    host: str = "192.168.10.20"
    frequency_hz: Annotated[float, Field(gt=0, le=500)] = 500.0
    connect_timeout_s: PositiveFloat = 5.0
    reconnect_attempts: Annotated[int, Field(ge=0, le=20)] = 3
    reconnect_backoff_s: PositiveFloat = 0.5
    power_on_timeout_s: PositiveFloat = 30.0  # power on -> IDLE, and brake release -> RUNNING, each
    # ur_rtde in a child process of its own (drivers/robot/rtde_process.py): its reconnect thread can crash
    # the process on a flapping link; false runs it in the daemon's process (tools, benchmarks)
    client_process: bool = True
    joint_speed_rps: Annotated[float, Field(gt=0, le=3.2)] = 1.0
    joint_accel_rps2: Annotated[float, Field(gt=0, le=40)] = 2.0
    linear_speed_mps: Annotated[float, Field(gt=0, le=1.0)] = 0.25
    linear_accel_mps2: Annotated[float, Field(gt=0, le=5.0)] = 1.0
    insert_speed_mps: Annotated[float, Field(gt=0, le=0.25)] = 0.05
    max_force_n: PositiveFloat = 80.0
    home_q_rad: Joints = (0.0, -1.571, 1.571, -1.571, -1.571, 0.0)
    io: RobotIo = RobotIo()

    @field_validator("home_q_rad")
    @classmethod
    def _q_in_range(cls, q: Joints) -> Joints:
        bad = [v for v in q if abs(v) > 2 * math.pi]
        if bad:
            raise ValueError(f"joint angles must be within +-2*pi rad, got {bad}")
        return q


# --- PLC ------------------------------------------------------------------------------------------------------


class PlcRegisters(Section):
    """Holding-register addresses (DESIGN section 5). The PLC side and the cell side must not overlap."""

    commands: Register = 0
    status: Register = 1
    heartbeat: Register = 2
    recipe: Register = 3
    state: Register = 100
    fault: Register = 101
    cell_status: Register = 102
    cell_heartbeat: Register = 103
    groups_delivered: Register = 104
    last_cycle_ms: Register = 105

    @model_validator(mode="after")
    def _no_overlap(self) -> PlcRegisters:
        addrs = self.model_dump()
        seen: dict[int, str] = {}
        for name, addr in addrs.items():
            if addr in seen:
                raise ValueError(f"register {addr} used by both {seen[addr]} and {name}")
            seen[addr] = name
        return self


class PlcSettings(Section):
    """The line PLC over Modbus TCP; the cell is the client."""

    host: str = "192.168.10.10"
    port: Port = 502
    unit_id: Annotated[int, Field(ge=0, le=247)] = 1
    poll_period_s: Annotated[float, Field(gt=0, le=1.0)] = 0.010
    heartbeat_timeout_s: Annotated[float, Field(gt=0, le=10.0)] = 0.5
    connect_timeout_s: PositiveFloat = 1.0
    request_timeout_s: Annotated[float, Field(gt=0, le=10.0)] = 0.25
    reconnect_backoff_min_s: PositiveFloat = 0.1
    # HALT and SAFETY_OK are also read on a second connection of their own, whose thread sends the robot stop.
    halt_watch_period_s: Annotated[float, Field(gt=0, le=0.1)] = 0.002
    halt_watch_nice: Annotated[int, Field(ge=-20, le=19)] = -10  # needs RLIMIT_NICE (the unit's LimitNICE)
    reconnect_backoff_max_s: PositiveFloat = 2.0
    registers: PlcRegisters = PlcRegisters()

    @model_validator(mode="after")
    def _backoff(self) -> PlcSettings:
        if self.reconnect_backoff_min_s > self.reconnect_backoff_max_s:
            raise ValueError("reconnect_backoff_min_s must not exceed reconnect_backoff_max_s")
        if self.heartbeat_timeout_s <= self.poll_period_s:
            raise ValueError("heartbeat_timeout_s must be longer than poll_period_s")
        return self


# --- cameras, PTU, lasers, ToF --------------------------------------------------------------------------------


class CameraSettings(Section):
    """One ceiling camera. The cell never knows intrinsics or extrinsics: only where to get frames."""

    id: Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]{0,15}$")]
    source: Literal["frame_server"] = "frame_server"
    host: str = "127.0.0.1"
    port: Port = 7100
    timeout_s: PositiveFloat = 1.0
    resolution: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]] = (1280, 1024)


class PtuSettings(Section):
    """The pan/tilt unit carrying both lasers, on a serial line (FLIR PTU ASCII protocol)."""

    port: str = "/dev/ttyUSB0"
    baudrate: Literal[9600, 19200, 38400, 57600, 115200] = 9600
    timeout_s: PositiveFloat = 1.0
    move_timeout_s: PositiveFloat = 5.0
    speed_rps: Annotated[float, Field(gt=0, le=6.0)] = 1.0
    mount_position_m: Vec3 = (0.30, -0.95, 0.95)
    mount_rpy_rad: Vec3 = (0.0, 0.0, 0.0)
    pan_limits_rad: tuple[float, float] = (-2.7, 2.7)
    tilt_limits_rad: tuple[float, float] = (-1.3, 0.5)
    tilt_axis_height_m: Annotated[float, Field(ge=0, le=0.5)] = 0.06
    grid_offset_m: Vec3 = (0.03, 0.0, -0.025)  # grid pointer exit point in the head frame

    @model_validator(mode="after")
    def _limits(self) -> PtuSettings:
        for name in ("pan_limits_rad", "tilt_limits_rad"):
            lo, hi = getattr(self, name)
            if lo >= hi:
                raise ValueError(f"{name}: lower limit {lo} must be below upper limit {hi}")
        return self


class LaserSettings(Section):
    """The two pointers: single spot and grid."""

    grid: tuple[Annotated[int, Field(ge=1, le=31)], Annotated[int, Field(ge=1, le=31)]] = (7, 7)
    pitch_deg: Annotated[float, Field(gt=0, le=10)] = 1.0
    settle_s: NonNegFloat = 0.02
    dark_frames: Annotated[int, Field(ge=1, le=16)] = 6  # laser-off frames per scan: their mean is the shake reference


class TofSettings(Section):
    """The wrist ToF camera used to survey the pallet (paper 001)."""

    enabled: bool = True
    host: str = "127.0.0.1"
    port: Port = 7100
    device: str = "tof"
    timeout_s: PositiveFloat = 1.0
    flange_position_m: Vec3 = (0.0, 0.075, 0.02)
    flange_rpy_rad: Vec3 = (0.0, 0.0, 0.0)
    survey_height_m: Annotated[float, Field(gt=0.2, le=2.0)] = 0.8


class ToolSettings(Section):
    """The finger tool: blade, press board, visual cues, all in the flange frame."""

    finger_thickness_m: Annotated[float, Field(gt=0, le=0.05)] = 0.012
    finger_width_m: Annotated[float, Field(gt=0, le=0.5)] = 0.20
    finger_length_m: Annotated[float, Field(gt=0, le=0.5)] = 0.15
    juncture_m: Vec3 = (0.0, 0.0, 0.25)
    cue_positions_m: tuple[Vec3, ...] = (
        (0.09, 0.06, 0.04),
        (-0.09, 0.06, 0.04),
        (0.09, -0.06, 0.04),
        (-0.09, -0.06, 0.04),
        (0.0, 0.09, 0.16),
        (0.0, -0.09, 0.16),
    )
    press_timeout_s: PositiveFloat = 3.0
    payload_kg: NonNegFloat = 8.0

    @field_validator("cue_positions_m")
    @classmethod
    def _enough_cues(cls, cues: tuple[Vec3, ...]) -> tuple[Vec3, ...]:
        if len(cues) < 3:
            raise ValueError(f"at least 3 cues are needed for camera-space manipulation, got {len(cues)}")
        return cues


class PalletSettings(Section):
    """Where the pallet and its stack are, nominally, in the robot base frame; the survey refines it."""

    top_z_m: float = -0.756
    base_groups: Annotated[int, Field(ge=0, le=5)] = 1
    max_groups: Annotated[int, Field(ge=1, le=30)] = 12
    nominal_corner_xy_m: tuple[float, float] = (0.85, -0.30)
    nominal_yaw_deg: Annotated[float, Field(ge=-45, le=45)] = 0.0
    survey_eye_m: Vec3 = (0.45, -0.40, 0.90)
    # The survey's box is refused (WorkspaceNotFound, retried) when its corner is farther than this from the
    # nominal corner or its edges exceed the recipe's footprint by more than this (a shorter box is the top cut by
    # the ToF's view): the sampling and scan poses are planned from it (bench-8 of the pallet bench drove into
    # the stack on a box 1.04 x 0.48 m whose corner was 30 cm off).
    corner_tolerance_m: Annotated[float, Field(gt=0, le=0.5)] = 0.08
    footprint_tolerance_m: Annotated[float, Field(gt=0, le=0.3)] = 0.05


# --- algorithms -----------------------------------------------------------------------------------------------


class CsmSettings(Section):
    """Camera-space manipulation: how many samples, how good the model must be."""

    samples_per_target: Annotated[int, Field(ge=3, le=100)] = 16
    cue_frames: Annotated[int, Field(ge=1, le=16)] = 4  # captures averaged per cue pattern at a sample pose
    # Each capture's shake measured and the cues moved into the mean pose of all the pose's captures
    # (`cellctl.vision.cue_frames`); false: each pattern's mean image as it is.
    register_cue_frames: bool = True
    resample_poses: Annotated[int, Field(ge=3, le=100)] = 8  # poses when re-sampling for the next layer
    min_samples_per_camera: Annotated[int, Field(ge=3)] = 8
    sample_radius_m: Annotated[float, Field(gt=0, le=0.5)] = 0.15
    sample_standoff_m: Annotated[float, Field(ge=0, le=0.3)] = 0.05
    sample_tilt_deg: Annotated[float, Field(ge=0, le=20)] = 3.0
    weight_radius_m: Annotated[float, Field(gt=0, le=1.0)] = 0.15
    max_residual_px: Annotated[float, Field(gt=0, le=20)] = 1.5
    outlier_px: Annotated[float, Field(gt=0, le=50)] = 4.0  # samples farther from a projective fit are dropped
    # Fit each camera's principal point too, with the image centre as a prior of this sigma (px); None: keep it at
    # the image centre. With the daemon's sampling plan the fixed centre left the model biased at the slot (noise-
    # free, +1.2 mm up at the mouth on the default scenario's top group; +0.6 fitted: `bench/csm_location_bias.py`);
    # end to end on the default scenario's top 4 groups of 6 seeds (`bench/vision_accuracy.py --daemon-sampling`)
    # insertion target 1.98/3.86 -> 1.75/3.08 mm, and on the default pallet the located slot sat 1.2-4.4 mm high
    # on layers 0-4 fixed, -1.2..2.5 fitted.
    principal_sigma_px: Annotated[float, Field(gt=0, le=500)] | None = 50.0
    # Re-sample before the scan when the next target is farther than this from every cue sample. The cues sit
    # about 0.2 m behind the juncture at the approach pose, so 0.30 m lets the next layer (0.12 m lower) use
    # the previous approach's samples: the insert state samples again at the new approach anyway.
    resample_distance_m: Annotated[float, Field(gt=0, le=1.0)] = 0.30
    max_sample_age_s: PositiveFloat = 3600.0


class VisionSettings(Section):
    """Laser-spot vision and stack geometry."""

    max_rescans: Annotated[int, Field(ge=0, le=10)] = 3
    max_perpendicularity_deg: Annotated[float, Field(gt=0, le=20)] = 5.0
    max_plane_rms_m: Annotated[float, Field(gt=0, le=0.05)] = 0.006
    min_clearance_m: Annotated[float, Field(ge=0, le=0.05)] = 0.003
    capture_timeout_s: PositiveFloat = 2.0


class RecipeSettings(Section):
    """One bag type: the geometry the gap search expects."""

    code: Annotated[int, Field(ge=0, le=65535)]
    group_size_m: Vec3 = (0.90, 0.60, 0.12)
    gap_height_m: Annotated[float, Field(gt=0, le=0.2)] = 0.040
    gap_depth_m: Annotated[float, Field(gt=0, le=0.5)] = 0.10
    gap_width_m: Annotated[float, Field(gt=0, le=1.0)] = 0.30
    gap_offset_m: Annotated[float, Field(ge=0, le=1.0)] = 0.10
    insert_depth_m: Annotated[float, Field(gt=0, le=0.5)] = 0.08
    lift_height_m: Annotated[float, Field(gt=0, le=0.5)] = 0.08


class PlaceSettings(Section):
    """Delivering a group to the outfeed."""

    # Level at the outfeed (flange z horizontal toward -y, flange y up), on the side away from the stack, in the
    # working branch (elbow up, elbow < 0; config/sim.toml says why): the old (1.2, -1.3, 1.4, -1.7, -1.571, 0)
    # turned the group on end and swept it through the stack, and the same flange pose elbow down,
    # (-1.2, 1.2, 2.1, -3.31, -1.17, 0), turned the elbow through 0 and took the group below the floor.
    place_q_rad: Joints = (-1.2, -3.104, -2.1, -1.089, -1.17, 0.0)
    outfeed_timeout_s: PositiveFloat = 30.0
    clearance_m: Annotated[
        float,
        Field(
            gt=0,
            le=0.5,
            description="m the held group rises above the remaining stack before it turns away (states.transfer)",
        ),
    ] = 0.10
    margin_m: Annotated[
        float, Field(ge=0, le=0.2, description="m the stack's box is grown by when a place move is checked against it")
    ] = 0.03


class RecordingSettings(Section):
    """MCAP recording of every frame and decision."""

    enabled: bool = True
    images: bool = True  # camera and ToF frames (about 1.3 MB each); off keeps only events, spots and scene
    dir: Path = Path("/var/log/cellctl/mcap")
    max_file_mb: Annotated[float, Field(gt=0)] = 2048.0
    max_file_s: PositiveFloat = 3600.0
    disk_budget_mb: Annotated[float, Field(gt=0)] = 200_000.0
    flush_period_s: Annotated[float, Field(gt=0, le=10)] = 0.5
    queue_size: Annotated[int, Field(ge=8)] = 256
    ring_mb: Annotated[float, Field(ge=16)] = 256.0  # shared-memory ring to the writer process; full = drops
    writer_nice: Annotated[int, Field(ge=0, le=19)] = 0  # +10 starved the writer on a loaded 2-core PC


class LoggingSettings(Section):
    """Structured logs on stdout (journald)."""

    level: Literal["debug", "info", "warning", "error"] = "info"


class Settings(Section):
    """The whole configuration file."""

    cell: CellSettings = CellSettings()
    robot: RobotSettings = RobotSettings()
    plc: PlcSettings = PlcSettings()
    cameras: tuple[CameraSettings, ...] = (
        CameraSettings(id="cam0"),
        CameraSettings(id="cam1"),
        CameraSettings(id="cam2"),
    )
    ptu: PtuSettings = PtuSettings()
    laser: LaserSettings = LaserSettings()
    tof: TofSettings = TofSettings()
    tool: ToolSettings = ToolSettings()
    csm: CsmSettings = CsmSettings()
    vision: VisionSettings = VisionSettings()
    recipes: dict[str, RecipeSettings] = Field(default_factory=lambda: {"bag-50kg": RecipeSettings(code=1)})
    place: PlaceSettings = PlaceSettings()
    pallet: PalletSettings = PalletSettings()
    recording: RecordingSettings = RecordingSettings()
    logging: LoggingSettings = LoggingSettings()

    @field_validator("cameras")
    @classmethod
    def _cameras(cls, cams: tuple[CameraSettings, ...]) -> tuple[CameraSettings, ...]:
        if len(cams) < 2:
            raise ValueError(f"camera-space manipulation needs at least 2 cameras, got {len(cams)}")
        ids = [c.id for c in cams]
        if len(set(ids)) != len(ids):
            raise ValueError(f"camera ids must be unique, got {ids}")
        return cams

    @model_validator(mode="after")
    def _recipes(self) -> Settings:
        if self.cell.default_recipe not in self.recipes:
            raise ValueError(
                f"cell.default_recipe {self.cell.default_recipe!r} is not among the recipes {sorted(self.recipes)}"
            )
        codes = [r.code for r in self.recipes.values()]
        if len(set(codes)) != len(codes):
            raise ValueError(f"recipe codes must be unique, got {codes}")
        return self

    def recipe_by_code(self, code: int) -> tuple[str, RecipeSettings]:
        """The recipe the PLC selected (register 3); 0 means the default recipe.

        Raises:
            KeyError: no recipe has that code.
        """
        if code == 0:
            return self.cell.default_recipe, self.recipes[self.cell.default_recipe]
        for name, recipe in self.recipes.items():
            if recipe.code == code:
                return name, recipe
        raise KeyError(f"no recipe with code {code}; known codes {sorted(r.code for r in self.recipes.values())}")


# --- loading --------------------------------------------------------------------------------------------------


def _location(loc: Sequence[int | str]) -> str:
    return ".".join(str(p) for p in loc) if loc else "(top level)"


def format_errors(path: str | Path, exc: ValidationError) -> list[str]:
    """One `FILE: key.path: reason` line per problem of a validation error."""
    lines = []
    for err in exc.errors():
        loc = _location(err["loc"])
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        elif msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        lines.append(f"{path}: {loc}: {msg}")
    return lines


def parse_settings(data: dict[str, object], source: str | Path = "<config>") -> Settings:
    """Settings from already-parsed TOML data.

    Raises:
        ConfigInvalid: with every problem, one `FILE: key.path: reason` per line, in `.problems`.
    """
    try:
        return Settings.model_validate(data)
    except ValidationError as exc:
        problems = format_errors(source, exc)
        fault = ConfigInvalid("\n".join(problems), file=str(source), count=len(problems))
        fault.problems = problems  # type: ignore[attr-defined]
        raise fault from None


def load_settings(path: str | Path) -> Settings:
    """Read and validate a config file.

    Raises:
        ConfigInvalid: the file is missing, not TOML, or invalid; the message names file, key and reason.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        fault = ConfigInvalid(f"{p}: (file): cannot read: {exc.strerror or exc}", file=str(p))
        fault.problems = [fault.message]  # type: ignore[attr-defined]
        raise fault from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        fault = ConfigInvalid(f"{p}: (syntax): not valid TOML: {exc}", file=str(p))
        fault.problems = [fault.message]  # type: ignore[attr-defined]
        raise fault from None
    problems = _merge_recipe_files(p, data)
    if problems:
        fault = ConfigInvalid("\n".join(problems), file=str(p), count=len(problems))
        fault.problems = problems  # type: ignore[attr-defined]
        raise fault
    return parse_settings(data, p)


def _merge_recipe_files(config_path: Path, data: dict[str, object]) -> list[str]:
    """Add `cell.recipes_dir/*.toml` to `data["recipes"]` in place; problems as `FILE: key: reason` lines."""
    cell = data.get("cell")
    if not isinstance(cell, dict) or not cell.get("recipes_dir"):
        return []
    folder = Path(str(cell["recipes_dir"]))
    if not folder.is_absolute():
        folder = config_path.parent / folder
    if not folder.is_dir():
        return [f"{config_path}: cell.recipes_dir: not a directory: {folder}"]
    recipes = data.setdefault("recipes", {})
    if not isinstance(recipes, dict):
        return []  # pydantic reports the wrong type
    problems = []
    for f in sorted(folder.glob("*.toml")):
        try:
            recipe = tomllib.loads(f.read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            problems.append(f"{f}: (syntax): not valid TOML: {exc}")
            continue
        if f.stem in recipes:
            problems.append(f"{config_path}: recipes.{f.stem}: defined both inline and in {f}")
            continue
        recipes[f.stem] = recipe
    return problems


def problems_of(fault: ConfigInvalid) -> list[str]:
    """The problem lines carried by a ConfigInvalid raised here."""
    return list(getattr(fault, "problems", [fault.message]))
