"""MCAP topic names (DESIGN.md section 5) and the protobuf messages the recorder writes.

Foxglove well-known schemas are used where one fits (images, annotations, point clouds, transforms, scene, log);
the cell's own messages (`cell.CellState`, `cell.Decision`, `cell.Fault`, `cell.PlcIo`, `cell.RobotJoints`,
`cell.CsmModel`, `cell.SimTruth`) are built at import time from a `FileDescriptorProto`, so no protoc is needed.
mcap-protobuf-support writes the whole FileDescriptorSet (timestamp.proto included) into each schema record, so
Foxglove and `cellctl replay` decode them without our code.
"""

from __future__ import annotations

from typing import Any, Final

# Pitfall (ecosystem notes 1.1): timestamp.proto must be in the default pool before our file that depends on it.
import google.protobuf.timestamp_pb2  # noqa: F401
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from cellctl.fsm import State

# --- topics ---------------------------------------------------------------------------------------------------

STATE: Final = "/cell/state"
DECISION: Final = "/cell/decision"
FAULT: Final = "/cell/fault"
PLC_IO: Final = "/plc/io"
ROBOT_JOINTS: Final = "/robot/joints"
TF: Final = "/tf"
TOF_DEPTH: Final = "/tof/depth"
TOF_IR: Final = "/tof/ir"
TOF_POINTS: Final = "/tof/points"
CSM_MODEL: Final = "/csm/model"
VISION_SPOTS: Final = "/vision/spots"
VISION_SCENE: Final = "/vision/scene"
LOG: Final = "/log"
SIM_TRUTH: Final = "/sim/truth"

ROOT_FRAME: Final = "world"
"""The one root of every transform tree (the robot base frame, DESIGN.md)."""


def camera_image(cam_id: str) -> str:
    """Topic of one ceiling camera's raw images, `/camera/<id>/image`."""
    return f"/camera/{cam_id}/image"


def camera_annotations(cam_id: str) -> str:
    """Topic of one camera's spot annotations, `/camera/<id>/annotations`."""
    return f"/camera/{cam_id}/annotations"


def camera_id_of(topic: str) -> str | None:
    """The camera id in a `/camera/<id>/...` topic, else None."""
    parts = topic.split("/")
    if len(parts) == 4 and parts[1] == "camera":
        return parts[2]
    return None


FRAME_TOPICS_FIXED: Final = frozenset({TOF_DEPTH, TOF_IR, TOF_POINTS, VISION_SPOTS})


def is_frames_topic(topic: str) -> bool:
    """True for the bulky topics (images, depth, point clouds) that go to the frames file, not the events file."""
    return topic in FRAME_TOPICS_FIXED or (topic.startswith("/camera/") and topic.endswith("/image"))


def is_cell_topic(topic: str) -> bool:
    """True for a topic of DESIGN.md section 5: tells our recordings from other MCAP files."""
    fixed = {STATE, DECISION, FAULT, PLC_IO, ROBOT_JOINTS, TF, TOF_DEPTH, TOF_IR, TOF_POINTS, CSM_MODEL}
    fixed |= {VISION_SPOTS, VISION_SCENE, LOG, SIM_TRUTH}
    return topic in fixed or camera_id_of(topic) is not None


# --- our own messages -----------------------------------------------------------------------------------------

STATES: Final = tuple(s.label for s in State)
"""FSM states (DESIGN.md section 3), in the order of their enum numbers 1..14 (0 is UNKNOWN)."""

_F = descriptor_pb2.FieldDescriptorProto
_SCALARS = {
    "double": _F.TYPE_DOUBLE,
    "float": _F.TYPE_FLOAT,
    "int64": _F.TYPE_INT64,
    "uint64": _F.TYPE_UINT64,
    "int32": _F.TYPE_INT32,
    "uint32": _F.TYPE_UINT32,
    "bool": _F.TYPE_BOOL,
    "string": _F.TYPE_STRING,
    "bytes": _F.TYPE_BYTES,
}

# (name, type, repeated); a type that is not a scalar is a fully qualified message or enum name.
_MESSAGES: dict[str, list[tuple[str, str, bool]]] = {
    "CellState": [
        ("timestamp", ".google.protobuf.Timestamp", False),
        ("state", ".cell.State", False),
        ("previous", ".cell.State", False),
        ("trigger", "string", False),
        ("group_index", "int32", False),
        ("cycle_id", "string", False),
    ],
    "Decision": [
        ("timestamp", ".google.protobuf.Timestamp", False),
        ("name", "string", False),
        ("inputs_json", "string", False),
        ("outcome_json", "string", False),
        ("reason", "string", False),
        ("group_index", "int32", False),
        ("cycle_id", "string", False),
        ("seq", "uint64", False),
        ("state", "string", False),
    ],
    "Fault": [
        ("timestamp", ".google.protobuf.Timestamp", False),
        ("code", "int32", False),
        ("name", "string", False),
        ("severity", "string", False),
        ("message", "string", False),
        ("context_json", "string", False),
        ("state", "string", False),
        ("group_index", "int32", False),
    ],
    "PlcIo": [
        ("timestamp", ".google.protobuf.Timestamp", False),
        ("plc_to_cell", "uint32", True),
        ("cell_to_plc", "uint32", True),
        ("start", "bool", False),
        ("cycle_stop", "bool", False),
        ("reset", "bool", False),
        ("halt", "bool", False),
        ("safety_ok", "bool", False),
        ("pallet_present", "bool", False),
        ("outfeed_ready", "bool", False),
        ("new_pallet", "bool", False),
        ("plc_heartbeat", "uint32", False),
        ("recipe", "uint32", False),
        ("state_code", "uint32", False),
        ("fault_code", "uint32", False),
    ],
    "RobotJoints": [
        ("timestamp", ".google.protobuf.Timestamp", False),
        ("q_rad", "double", True),
        ("qd_rps", "double", True),
        ("tcp_pose", "double", True),
        ("digital_out", "uint64", False),
        ("digital_in", "uint64", False),
        ("tool_digital_in", "uint32", False),
        ("mode", "string", False),
    ],
    "CsmCamera": [
        ("camera_id", "string", False),
        ("params", "double", True),
        ("residual_px", "double", False),
        ("n_samples", "uint32", False),
    ],
    "CsmModel": [
        ("timestamp", ".google.protobuf.Timestamp", False),
        ("cameras", ".cell.CsmCamera", True),
        ("origin_m", "double", True),
        ("group_index", "int32", False),
        ("summary_json", "string", False),
    ],
    "SimTruth": [
        ("timestamp", ".google.protobuf.Timestamp", False),
        ("group_index", "int32", False),
        ("corner_m", "double", True),
        ("gap_center_m", "double", True),
        ("gap_height_m", "double", False),
        ("clearance_m", "double", False),
        ("contact", "bool", False),
        ("truth_json", "string", False),
    ],
}

PROTO_FILE: Final = "cellctl/cell.proto"


def _build_file() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=PROTO_FILE, package="cell", syntax="proto3")
    fdp.dependency.append("google/protobuf/timestamp.proto")
    enum = fdp.enum_type.add(name="State")
    enum.value.add(name="UNKNOWN", number=0)
    for i, s in enumerate(STATES, start=1):
        enum.value.add(name=s.upper(), number=i)
    for msg_name, fields in _MESSAGES.items():
        msg = fdp.message_type.add(name=msg_name)
        for number, (fname, ftype, repeated) in enumerate(fields, start=1):
            label = _F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL
            if ftype in _SCALARS:
                msg.field.add(name=fname, number=number, label=label, type=_SCALARS[ftype])
            else:
                kind = _F.TYPE_ENUM if ftype == ".cell.State" else _F.TYPE_MESSAGE
                msg.field.add(name=fname, number=number, label=label, type=kind, type_name=ftype)
    return fdp


def _load() -> dict[str, Any]:
    pool = descriptor_pool.Default()
    try:
        pool.FindFileByName(PROTO_FILE)
    except KeyError:
        pool.Add(_build_file())
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"cell.{name}")) for name in _MESSAGES}


_classes = _load()
CellState: Any = _classes["CellState"]
Decision: Any = _classes["Decision"]
Fault: Any = _classes["Fault"]
PlcIo: Any = _classes["PlcIo"]
RobotJoints: Any = _classes["RobotJoints"]
CsmCamera: Any = _classes["CsmCamera"]
CsmModel: Any = _classes["CsmModel"]
SimTruth: Any = _classes["SimTruth"]


def state_number(name: str) -> int:
    """The `cell.State` enum number of an FSM state name.

    Raises:
        ValueError: not a state of DESIGN.md section 3.
    """
    try:
        return STATES.index(name) + 1
    except ValueError:
        raise ValueError(f"unknown cell state {name!r}; known: {', '.join(STATES)}") from None


def state_name(number: int) -> str:
    """The FSM state name of a `cell.State` enum number ('unknown' for 0 or out of range)."""
    return STATES[number - 1] if 1 <= number <= len(STATES) else "unknown"


__all__ = [
    "CSM_MODEL",
    "DECISION",
    "FAULT",
    "LOG",
    "PLC_IO",
    "ROBOT_JOINTS",
    "ROOT_FRAME",
    "SIM_TRUTH",
    "STATE",
    "STATES",
    "TF",
    "TOF_DEPTH",
    "TOF_IR",
    "TOF_POINTS",
    "VISION_SCENE",
    "VISION_SPOTS",
    "CellState",
    "CsmCamera",
    "CsmModel",
    "Decision",
    "Fault",
    "FrameTransforms",
    "ImageAnnotations",
    "Log",
    "PlcIo",
    "PointCloud",
    "RawImage",
    "RobotJoints",
    "SceneUpdate",
    "SimTruth",
    "camera_annotations",
    "camera_id_of",
    "camera_image",
    "is_cell_topic",
    "is_frames_topic",
    "state_name",
    "state_number",
]
