"""The cell's fault taxonomy: every failure the daemon knows, with a code for the PLC and a severity.

Codes are stable (they go to PLC register 101 and into reports); add new ones, never renumber. Severity tells
the daemon's single catch point what to do:

- RETRY: the state may be re-entered within a budget (a rescan, a re-sample), then it escalates to STOP.
- STOP: motion stops, the cell waits in `fault` for a PLC RESET.
- HALT: motion stops at once (robot stop is the first thing sent), the cell waits in `fault` for a PLC RESET.

Anything raised that is not a `CellFault` is a bug and is reported as `InternalError` (code 99, HALT).
"""

from __future__ import annotations

import enum
from typing import Any, ClassVar


class Severity(enum.IntEnum):
    """How hard a fault stops the cell. Ordered: a higher value is more severe."""

    RETRY = 1
    STOP = 2
    HALT = 3


class CellFault(Exception):
    """Base of every fault the cell knows.

    Args:
        message: what went wrong, for people.
        **context: structured details (camera id, register address, residual, ...) for the log and MCAP.
    """

    code: ClassVar[int] = 98
    severity: ClassVar[Severity] = Severity.STOP

    def __init__(self, message: str = "", **context: Any) -> None:
        super().__init__(message or self.__class__.__name__)
        self.message = message or self.__class__.__name__
        self.context = context

    def to_dict(self) -> dict[str, Any]:
        """The fault as plain data for logs, MCAP and reports."""
        return {
            "code": self.code,
            "name": type(self).__name__,
            "severity": self.severity.name.lower(),
            "message": self.message,
            "context": {k: _plain(v) for k, v in self.context.items()},
        }


def _plain(value: Any) -> Any:
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    return repr(value)


# --- PLC and safety (1-9) -------------------------------------------------------------------------------------


class PlcLinkLost(CellFault, ConnectionError):
    """Modbus TCP link to the PLC is down or does not answer."""

    code = 1
    severity = Severity.HALT


class PlcHeartbeatStale(CellFault):
    """The PLC's heartbeat register stopped changing for longer than the configured limit."""

    code = 2
    severity = Severity.HALT


class PlcRegisterInvalid(CellFault, ValueError):
    """A PLC register holds a value outside its meaning (unknown command bits, unknown recipe, ...)."""

    code = 3
    severity = Severity.STOP


class PlcHalt(CellFault):
    """The PLC commanded HALT."""

    code = 4
    severity = Severity.HALT


class SafetyLost(CellFault):
    """SAFETY_OK dropped: the PLC's safety chain is open."""

    code = 5
    severity = Severity.HALT


class PalletMissing(CellFault):
    """PALLET_PRESENT dropped while the cell was working on it."""

    code = 6
    severity = Severity.STOP


# --- robot (10-19) --------------------------------------------------------------------------------------------


class RobotLinkLost(CellFault, ConnectionError):
    """RTDE / dashboard connection to the UR controller is lost and did not come back within the budget."""

    code = 10
    severity = Severity.HALT


class ProtectiveStop(CellFault):
    """The robot's safety controller raised a protective stop (contact, limit)."""

    code = 11
    severity = Severity.STOP


class RobotMotionFailed(CellFault):
    """A motion command was refused or did not complete."""

    code = 12
    severity = Severity.STOP


class RobotNotReady(CellFault):
    """Robot not powered, brakes on, program not running, or in a mode other than RUNNING."""

    code = 13
    severity = Severity.STOP


class NoIkSolution(CellFault, ValueError):
    """No joint solution reaches the requested pose within the joint limits."""

    code = 14
    severity = Severity.STOP


class PressFeedbackMissing(CellFault, TimeoutError):
    """The press actuator did not report its end position in time."""

    code = 15
    severity = Severity.STOP


class UnexpectedForce(CellFault):
    """Force or torque beyond the limit during a motion that should be free (insert, lift)."""

    code = 16
    severity = Severity.STOP


class EmergencyStop(CellFault):
    """The robot reports an emergency or safeguard stop."""

    code = 17
    severity = Severity.HALT


class ToolNotEmpty(CellFault):
    """The tool holds a load where it must be empty (at reset, before a pick)."""

    code = 18
    severity = Severity.STOP


# --- camera-space manipulation (20-29) ------------------------------------------------------------------------


class CsmFitFailed(CellFault):
    """View-parameter estimation did not converge or its residual is above the limit."""

    code = 20
    severity = Severity.RETRY


class CsmTooFewSamples(CellFault):
    """A camera has fewer usable cue samples than the model needs."""

    code = 21
    severity = Severity.RETRY


class CsmTargetOutsideModel(CellFault):
    """The target lies outside the region the samples cover: re-sample near it."""

    code = 22
    severity = Severity.RETRY


class CsmNotEnoughCameras(CellFault):
    """A target was seen by fewer than two cameras."""

    code = 23
    severity = Severity.RETRY


# --- cameras, ToF, workspace (30-39) --------------------------------------------------------------------------


class CameraTimeout(CellFault, TimeoutError):
    """A camera did not deliver a frame in time."""

    code = 30
    severity = Severity.RETRY


class FrameInvalid(CellFault, ValueError):
    """A frame has the wrong size, type or content (all black, all saturated)."""

    code = 31
    severity = Severity.RETRY


class TofFailed(CellFault):
    """The ToF camera did not deliver a usable capture."""

    code = 32
    severity = Severity.RETRY


class WorkspaceNotFound(CellFault):
    """No plausible stack top in the ToF capture (no contour, too few points, implausible box)."""

    code = 33
    severity = Severity.RETRY


class CuesNotVisible(CellFault):
    """Too few tool cues were seen by the cameras while sampling."""

    code = 34
    severity = Severity.RETRY


# --- pan/tilt and lasers (40-49) ------------------------------------------------------------------------------


class PtuTimeout(CellFault, TimeoutError):
    """The pan/tilt unit did not answer or did not arrive in time."""

    code = 40
    severity = Severity.RETRY


class PtuError(CellFault):
    """The pan/tilt unit answered with an error (limit, illegal command)."""

    code = 41
    severity = Severity.STOP


class LaserFailed(CellFault):
    """The laser was switched on but no spots appear in any camera."""

    code = 42
    severity = Severity.RETRY


# --- stack geometry (50-59) -----------------------------------------------------------------------------------


class CornerFitFailed(CellFault):
    """Too few spots per face, planes not perpendicular, or residual too high."""

    code = 50
    severity = Severity.RETRY


class GapNotFound(CellFault):
    """No gap where the recipe says one should be."""

    code = 51
    severity = Severity.RETRY


class GapNotVerified(CellFault):
    """The gap was found one way but the second check disagrees: never insert into a doubtful gap."""

    code = 52
    severity = Severity.RETRY


class GapTooSmall(CellFault):
    """The measured gap leaves less clearance for the finger than the recipe allows.

    A retry: more spots from a shifted scan narrow the uncertainty the clearance is computed with. Past the
    rescan budget the cell stops; it never inserts into a gap it cannot prove wide enough.
    """

    code = 53
    severity = Severity.RETRY


# --- handling (60-69) -----------------------------------------------------------------------------------------


class OutfeedTimeout(CellFault, TimeoutError):
    """OUTFEED_READY did not come within the configured time."""

    code = 60
    severity = Severity.STOP


class LoadLost(CellFault):
    """The press feedback dropped while the tool held a group."""

    code = 61
    severity = Severity.STOP


class RetriesExhausted(CellFault):
    """A retryable fault repeated beyond its budget."""

    code = 62
    severity = Severity.STOP


class PlacePathBlocked(CellFault):
    """No checked way to the place pose keeps the held group out of the stack: refused before the arm moved."""

    code = 63
    severity = Severity.STOP


# --- daemon (70-99) -------------------------------------------------------------------------------------------


class ConfigInvalid(CellFault, ValueError):
    """The configuration file is invalid."""

    code = 70
    severity = Severity.HALT


class StateFileCorrupt(CellFault, ValueError):
    """The persisted state in the state directory cannot be read."""

    code = 71
    severity = Severity.STOP


class RecorderFailed(CellFault, OSError):
    """The MCAP recorder cannot write (disk full, I/O error)."""

    code = 80
    severity = Severity.STOP


class StateTimeout(CellFault, TimeoutError):
    """A state handler exceeded its time budget."""

    code = 90
    severity = Severity.STOP


class InternalError(CellFault):
    """Anything that is not a known fault: a bug. Loud, never swallowed."""

    code = 99
    severity = Severity.HALT


def all_faults() -> list[type[CellFault]]:
    """Every concrete fault class, ordered by code."""

    def walk(cls: type[CellFault]) -> list[type[CellFault]]:
        out: list[type[CellFault]] = []
        for sub in cls.__subclasses__():
            out.append(sub)
            out.extend(walk(sub))
        return out

    return sorted({c for c in walk(CellFault)}, key=lambda c: c.code)


def fault_by_code(code: int) -> type[CellFault]:
    """The fault class with this code.

    Raises:
        KeyError: no fault has this code.
    """
    for cls in all_faults():
        if cls.code == code:
            return cls
    raise KeyError(f"no fault with code {code}")


def as_fault(exc: BaseException) -> CellFault:
    """The exception as a cell fault: known faults pass through, anything else becomes `InternalError`."""
    if isinstance(exc, CellFault):
        return exc
    return InternalError(f"{type(exc).__name__}: {exc}", exception=type(exc).__name__)
