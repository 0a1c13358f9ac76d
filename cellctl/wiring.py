"""Builds the daemon's devices and recorder from the settings: the one place that knows the concrete drivers."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cellctl.context import Devices
from cellctl.daemon import Daemon
from cellctl.settings import Settings


def build_devices(settings: Settings) -> Devices:
    """The real transports for every device in the config (the twin serves the same protocols)."""
    from drivers.camera.frame_client import FrameServerCamera
    from drivers.laser.robot_do import RobotDoLaser
    from drivers.plc.modbus import ModbusCellPlc
    from drivers.plc.registers import RegisterMap
    from drivers.ptu.serial import FlirPanTilt
    from drivers.robot.rtde import RtdeRobotArm
    from drivers.robot.rtde_process import RtdeArmProcess
    from drivers.tof.frame_client import FrameServerTof

    r = settings.robot
    arm_kwargs: dict[str, Any] = {
        "frequency_hz": r.frequency_hz,
        "reconnect_attempts": r.reconnect_attempts,
        "reconnect_backoff_s": r.reconnect_backoff_s,
        "power_on_timeout_s": r.power_on_timeout_s,
    }
    robot: RtdeArmProcess | RtdeRobotArm
    if r.client_process:  # its stop thread sends the HALT watch's stop: the watch's priority
        robot = RtdeArmProcess(r.host, stop_nice=settings.plc.halt_watch_nice, **arm_kwargs)
    else:
        robot = RtdeRobotArm(r.host, **arm_kwargs)
    p = settings.plc
    regs = p.registers
    plc = ModbusCellPlc(
        p.host,
        port=p.port,
        unit_id=p.unit_id,
        registers=RegisterMap(
            command=regs.commands,
            plc_status=regs.status,
            plc_heartbeat=regs.heartbeat,
            recipe=regs.recipe,
            state_code=regs.state,
            fault_code=regs.fault,
            cell_status=regs.cell_status,
            cell_heartbeat=regs.cell_heartbeat,
            groups_delivered=regs.groups_delivered,
            last_cycle_ms=regs.last_cycle_ms,
        ),
        poll_period_s=p.poll_period_s,
        heartbeat_timeout_s=p.heartbeat_timeout_s,
        connect_timeout_s=p.connect_timeout_s,
        request_timeout_s=p.request_timeout_s,
        reconnect_backoff_s=(p.reconnect_backoff_min_s, p.reconnect_backoff_max_s),
        recipes=[rec.code for rec in settings.recipes.values()] + [0],
    )
    cameras = {c.id: FrameServerCamera(c.host, c.port, c.id, resolution=c.resolution) for c in settings.cameras}
    ptu = FlirPanTilt(settings.ptu.port, baudrate=settings.ptu.baudrate, timeout_s=settings.ptu.timeout_s)
    laser = RobotDoLaser(robot.set_digital_out, single_do=r.io.single_laser_do, grid_do=r.io.grid_laser_do)
    tof = None
    if settings.tof.enabled:
        tof = FrameServerTof(settings.tof.host, settings.tof.port, device=settings.tof.device)
    return Devices(robot=robot, plc=plc, cameras=cameras, ptu=ptu, laser=laser, tof=tof)


def build_recorder(settings: Settings, config_path: Path | None = None) -> Any:
    """The MCAP recorder, or None when recording is disabled."""
    if not settings.recording.enabled:
        return None
    from cellctl.recording.recorder import Recorder

    rec = settings.recording
    meta: dict[str, Any] = {"config": settings.model_dump(mode="json")}
    if config_path is not None:
        meta["config_path"] = str(config_path)
    return Recorder(
        rec.dir,
        max_file_bytes=int(rec.max_file_mb * 1024**2),
        max_file_s=rec.max_file_s,
        disk_budget_bytes=int(rec.disk_budget_mb * 1024**2),
        flush_period_s=rec.flush_period_s,
        queue_size=rec.queue_size,
        ring_bytes=int(rec.ring_mb * 1024**2),
        writer_nice=rec.writer_nice,
        metadata=meta,
    )


def build_daemon(settings: Settings, config_path: Path | None = None) -> Daemon:
    """The daemon with real devices, the recorder and every state handler."""
    from cellctl.telemetry import Telemetry, attach_log_handler
    from states import HANDLERS

    recorder = build_recorder(settings, config_path)
    telemetry = None
    if recorder is not None:
        telemetry = Telemetry.from_settings(recorder, settings)
        attach_log_handler(recorder)  # after logs.configure (run_command), which replaces the root handlers
    return Daemon(settings, build_devices(settings), HANDLERS, recorder=recorder, telemetry=telemetry)
