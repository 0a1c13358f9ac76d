"""The daemon: one asyncio loop that polls the PLC, runs each state's handler as its own task, fires triggers
through the state table, and is the single place that catches faults.

On a fault it cancels the handler (and any background work it started, `states.background`), stops the robot
(first, before anything else), switches the lasers off, records the fault and writes its code to the PLC, then
fires `fault`. A RETRY fault re-runs the state within a budget instead (fit_corner and locate_gap shift the
pan/tilt unit and `rescan`). PLC HALT or SAFETY_OK lost reaches the robot stop from the PLC driver's poll task
directly, without waiting for the loop's tick.

The systemd watchdog is pinged only from the loop's tick, so a blocked loop stops the pings. The daemon always
starts in `boot` and never resumes motion by itself: after a restart it waits in `idle` for START, or in `fault`
for RESET.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cellctl import activity, logs
from cellctl.context import CellContext, Devices, StateHandler
from cellctl.faults import (
    CellFault,
    PalletMissing,
    PlcHalt,
    SafetyLost,
    Severity,
    StateTimeout,
    as_fault,
)
from cellctl.fsm import CellModel, MachineError, State, build_machine
from cellctl.persist import CellMemory, StateStore
from cellctl.sdnotify import SdNotifier
from cellctl.settings import Settings
from states import background

# States in which the robot may be moving: HALT and SAFETY_OK loss stop it at once there.
MOTION_STATES = frozenset(
    {
        State.HOME,
        State.SURVEY,
        State.SAMPLE,
        State.CALIBRATE_CSM,
        State.LASER_SCAN,
        State.FIT_CORNER,
        State.LOCATE_GAP,
        State.INSERT,
        State.PRESS,
        State.LIFT,
        State.PLACE,
    }
)
RETRY_BUDGET = 2  # re-runs of a state after a RETRY fault before it counts as a stop
# The arm counts as moving (motion time) while its fastest joint turns faster than this, rad/s: the RTDE stream's
# actual joint speeds, sampled every tick. Only the arm: pan/tilt moves, the press stroke, captures and vision
# while the arm stands still are not motion.
ARM_MOVING_RPS = 1e-3
# HALT / SAFETY_OK also on a poll of their own (`plc.halt_watch_period_s`, a thread in the PLC driver, see
# _on_halt_line) at `plc.halt_watch_nice`: a loaded CPU runs it first. That needs RLIMIT_NICE (the unit's
# LimitNICE=30 allows -10) or CAP_SYS_NICE; without them it keeps the daemon's priority.


def moving_share(dt_s: float, was_moving: bool, moving: bool) -> float:
    """How much of a tick interval the arm moved: all of it when seen moving at both ends, half when only at
    one (it started or stopped inside), none when standing at both (a move shorter than a tick is missed)."""
    if dt_s <= 0.0:
        return 0.0
    return dt_s * (int(was_moving) + int(moving)) / 2.0


async def _bounded(coro: Any, timeout_s: float) -> Any:
    """Await with a time limit (TimeoutError past it)."""
    async with asyncio.timeout(timeout_s):
        return await coro


class _Guards:
    """The state table's guards, answered from the latest PLC sample and the cell's memory."""

    def __init__(self, daemon: Daemon) -> None:
        self.d = daemon

    def may_start(self) -> bool:
        i = self.d.plc_inputs
        return bool(i is not None and i.start and i.safety_ok and i.pallet_present and not i.halt and not i.cycle_stop)

    def may_reset(self) -> bool:
        i = self.d.plc_inputs
        if i is None or not i.safety_ok or i.halt:
            return False
        return not self.d.ctx.holding_load

    def must_go_home(self) -> bool:
        return self.d.ctx.cycle_stop_requested or self.d.ctx.pallet_empty

    def must_resample(self) -> bool:
        return self.d.ctx.resample_needed


class Daemon:
    """The cell controller loop.

    Args:
        settings: validated configuration.
        devices: connected-or-not drivers; `boot` connects them.
        handlers: state -> handler (the `states` package's `HANDLERS`).
        recorder: MCAP recorder (or None).
        notifier: systemd notifier (a no-op outside systemd).
    """

    def __init__(
        self,
        settings: Settings,
        devices: Devices,
        handlers: dict[State, StateHandler],
        recorder: Any = None,
        notifier: SdNotifier | None = None,
        telemetry: Any = None,
    ) -> None:
        self.settings = settings
        self.telemetry = telemetry  # cellctl.telemetry.Telemetry (or None): joints, PLC I/O, tf once per tick
        self.devices = devices
        self.handlers = handlers
        self.recorder = recorder
        self.notifier = notifier or SdNotifier()
        self.log = logs.get_logger("cellctl.daemon")
        store = StateStore(settings.cell.state_dir)
        self.ctx = CellContext(settings, devices, recorder, store, CellMemory())
        self.model = CellModel(_Guards(self))
        self.machine = build_machine(self.model)
        self.model.on_change = self._on_change
        self.plc_inputs: Any = None
        self.fault: CellFault | None = None
        self._task: asyncio.Task[str] | None = None
        self._task_state: State | None = None
        self._halting: asyncio.Task[None] | None = None
        self._stop = asyncio.Event()
        self._unsubscribe: Callable[[], None] | None = None
        self.ticks = 0
        self.thread_stops = 0  # stops sent by the HALT watch thread
        self.arm_motion_s = 0.0  # arm moving since boot, wall s (each transition logs it: bench/cycle_breakdown.py)
        self._motion_t: float | None = None  # the last tick that metered the motion
        self._was_moving = False

    # --- lifecycle --------------------------------------------------------------------------------------------

    @property
    def state(self) -> State:
        """The current state."""
        return self.model.current

    def request_stop(self) -> None:
        """Ask the loop to shut down (SIGTERM)."""
        self._stop.set()

    async def run(self) -> None:
        """Boot, then tick until `request_stop`; stops the robot and closes everything on the way out."""
        loop = asyncio.get_running_loop()
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(signal.SIGTERM, self.request_stop)
            loop.add_signal_handler(signal.SIGINT, self.request_stop)
        try:
            await self._boot()
            period = self.settings.cell.loop_period_s
            next_t = time.monotonic()
            while not self._stop.is_set():
                await self._tick()
                next_t += period
                delay = next_t - time.monotonic()
                if delay < -period:  # overran by more than a tick: do not try to catch up in a burst
                    next_t = time.monotonic()
                    delay = 0.0
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(max(delay, 0.0)):
                        await self._stop.wait()
        finally:
            await self._shutdown()

    async def _boot(self) -> None:
        self.notifier.status("boot")
        await self._record_state(State.BOOT)
        try:
            # Before the PLC link: compiling holds the GIL for seconds, the poll would stall into a stale sample.
            self.notifier.status("boot: compiling the vision kernels")
            await asyncio.to_thread(self._warm_up_kernels)
            self.ctx.memory = self.ctx.store.load()
            await self.devices.plc.start()
            unsub_sample = self.devices.plc.subscribe(self._on_plc_sample)
            unsub_link = self.devices.plc.subscribe_link(self._on_plc_link)

            # HALT and SAFETY_OK also on a short poll of their own whose thread sends the robot stop itself:
            # the event loop can be busy (a handler, the GIL behind vision threads) when the main poll reads it.
            watch = getattr(self.devices.plc, "watch_halt", None)
            p = self.settings.plc
            unwatch = watch(self._on_halt_line, p.halt_watch_period_s, p.halt_watch_nice) if watch is not None else None

            def unsubscribe() -> None:
                unsub_sample()
                unsub_link()
                if unwatch is not None:
                    unwatch()

            self._unsubscribe = unsubscribe
            name, recipe = self.settings.cell.default_recipe, self.settings.recipes[self.settings.cell.default_recipe]
            self.ctx.recipe_name, self.ctx.recipe = name, recipe
            await self._connect_devices()
        except Exception as exc:
            fault = as_fault(exc)
            self.notifier.ready(f"fault {fault.code} at boot")
            await self._enter_fault(fault, State.BOOT)
            return
        await self.model.fire("ready")
        self.notifier.ready("idle")

    def _warm_up_kernels(self) -> None:
        """Compile (or load from numba's cache) the vision and workspace kernels, so that their first call is not
        in a survey or a scan (a cold compile takes a minute on a loaded 2-core machine: a StateTimeout)."""
        from cellctl.vision import _jit, workspace

        t0 = time.monotonic()
        per_module = _jit.warm_up()
        ws_s = workspace.warm_up()
        self.log.info(
            "kernels ready",
            seconds=round(time.monotonic() - t0, 3),
            vision_s={k: round(v, 3) for k, v in per_module.items()},
            workspace_s=round(ws_s, 3),
        )

    async def _connect_devices(self) -> None:
        await self.devices.robot.connect()
        await self.devices.ptu.open()
        await self.devices.laser.off()

    async def _shutdown(self) -> None:
        self.notifier.stopping()
        self.log.info("shutting down", state=self.state.label)
        await self._cancel_handler()
        with contextlib.suppress(Exception):
            await _bounded(self.devices.robot.stop(), 2.0)
        if self._unsubscribe is not None:
            self._unsubscribe()
        with contextlib.suppress(Exception):
            self.devices.plc.set_outputs(state_code=0, busy=False, ready=False)
            await asyncio.sleep(2 * self.settings.plc.poll_period_s)  # let the driver write "no cell" once
        await self.devices.close()
        if self.recorder is not None:
            with contextlib.suppress(Exception):
                self.recorder.close()

    # --- the tick ---------------------------------------------------------------------------------------------

    async def _tick(self) -> None:
        self.ticks += 1
        self.notifier.watchdog(progressed=True)
        state = self.state
        try:
            self.plc_inputs = self.devices.plc.inputs()
        except CellFault as fault:
            self.plc_inputs = None
            if state is not State.FAULT:
                await self._on_fault(fault)
            self._write_outputs()
            return
        inputs = self.plc_inputs
        self._watch_plc_commands(inputs)
        state = self.state
        if state is State.IDLE:
            if self.devices.plc.consume_new_pallet_edge():
                self._new_pallet()
            if self.model.guards.may_start():
                self.ctx.cycle_stop_requested = False
                self.ctx.pallet_empty = False
                try:
                    self._select_recipe(inputs.recipe)
                except CellFault as fault:
                    await self._on_fault(fault)
                else:
                    await self._fire("start")
        elif state is State.FAULT:
            if self.devices.plc.consume_reset_edge():
                if self.model.guards.may_reset():
                    self.log.info("reset accepted", fault=self.fault.code if self.fault else 0)
                    self.fault = None
                    # The operator's explicit request: `home` may unlock a protective stop or power the arm on.
                    self.ctx.scratch["operator_reset"] = True
                    await self._fire("reset")
                else:
                    self.log.warning(
                        "reset refused",
                        safety_ok=inputs.safety_ok,
                        halt=inputs.halt,
                        holding_load=self.ctx.holding_load,
                    )
        elif self._task is not None and self._task.done():
            await self._handler_finished(self._task)
        if self.telemetry is not None:
            with contextlib.suppress(Exception):  # recording must never stop the loop
                self.telemetry.tick(self)
        self._write_outputs()

    def _watch_plc_commands(self, inputs: Any) -> None:
        if inputs.cycle_stop and self.state not in (State.IDLE, State.BOOT) and not self.ctx.cycle_stop_requested:
            self.ctx.cycle_stop_requested = True
            self.log.info("cycle stop requested: finishing the group in hand")
        if self.state in MOTION_STATES and not inputs.pallet_present and not self.ctx.holding_load:
            self._schedule_halt(PalletMissing("PALLET_PRESENT dropped during the cycle"))

    def _on_plc_sample(self, sample: Any) -> None:
        """Runs in the PLC poll task: HALT and SAFETY_OK loss stop the robot without waiting for the tick."""
        if self.state is State.FAULT or self.state is State.BOOT:
            return
        if sample.halt:
            self._schedule_halt(PlcHalt("PLC HALT"))
        elif not sample.safety_ok:
            self._schedule_halt(SafetyLost("SAFETY_OK lost"))

    def _on_halt_line(self, reason: str, timing: dict[str, int] | None = None) -> None:
        """Runs in the PLC driver's HALT watch thread: HALT rose or SAFETY_OK fell, so the stop goes out now.

        Only the stop is sent from here; the fault (cancel the handler, code to the PLC) follows on the loop
        when the main poll delivers the same sample (`_on_plc_sample`), which sends the stop a second time.
        """
        t_seen_ns = time.monotonic_ns()
        if self.state not in MOTION_STATES:
            return
        stop_now = getattr(self.devices.robot, "stop_now", None)
        if stop_now is None:
            return
        self.thread_stops += 1
        try:
            stop_now()
        except Exception as exc:  # the loop's own stop follows; a failure here must not end the watch
            self.log.warning("stop from the HALT watch failed", reason=reason, error=repr(exc))
        else:
            # monotonic stamps (system-wide clock): bench/halt_latency.py splits the latency with them
            self.log.info(
                "stop sent from the HALT watch",
                reason=reason,
                state=self.state.label,
                seen_mono_ns=t_seen_ns,
                sent_mono_ns=time.monotonic_ns(),
                poll_mono_ns=timing or {},
            )

    def _on_plc_link(self, fault: CellFault | None) -> None:
        """Runs in the PLC poll task: a lost link stops the robot at once (the PLC's safety view is gone)."""
        if fault is not None and self.state in MOTION_STATES:
            self._schedule_halt(fault)

    def _schedule_halt(self, fault: CellFault) -> None:
        if self._halting is not None and not self._halting.done():
            return
        self._halting = asyncio.get_running_loop().create_task(self._halt(fault))

    async def _halt(self, fault: CellFault) -> None:
        # The stop goes out first. The handler is cancelled as soon as it is on its way (not once the arm has
        # come to rest), so the motion it was waiting for cannot fail into a second fault code meanwhile.
        stopping = None
        if self.state in MOTION_STATES:
            stopping = asyncio.ensure_future(_bounded(self.devices.robot.stop(), 1.0))
            await asyncio.sleep(0)
        await self._cancel_handler()
        if stopping is not None:
            with contextlib.suppress(Exception):
                await stopping
        await self._enter_fault(fault, self.state, trigger="halt")

    # --- handlers ---------------------------------------------------------------------------------------------

    def _start_handler(self, state: State) -> None:
        handler = self.handlers.get(state)
        if handler is None:
            return
        logs.bind_context(state=state.label)

        async def run() -> str:
            # asyncio.timeout, not wait_for: on 3.11 wait_for can swallow a cancel that races completion.
            budget = asyncio.timeout(handler.timeout_s)
            try:
                async with budget:
                    return await handler.run(self.ctx)
            except TimeoutError:
                # Only the state's own budget is a StateTimeout: CameraTimeout, PtuTimeout, OutfeedTimeout ...
                # are TimeoutErrors too and must reach the catch point as themselves (with their severity).
                if not budget.expired():
                    raise
                raise StateTimeout(f"{state.label} took longer than {handler.timeout_s} s", state=state.label) from None

        self._task = asyncio.get_running_loop().create_task(run(), name=f"state:{state.label}")
        self._task_state = state

    async def _cancel_handler(self) -> None:
        task, self._task = self._task, None
        if task is not None and not task.done():
            task.cancel()
            with contextlib.suppress(BaseException):
                await task
        # What the handler started beside itself (the next layer's scan during place) goes with it.
        background.cancel_all(self.ctx)

    async def _handler_finished(self, task: asyncio.Task[str]) -> None:
        self._task = None
        state = self._task_state or self.state
        try:
            trigger = task.result()
        except asyncio.CancelledError:
            return
        except Exception as exc:
            await self._on_fault(as_fault(exc), state)
            return
        try:
            ok = await self._fire(trigger)
        except MachineError as exc:
            await self._on_fault(as_fault(exc), state)
            return
        if not ok:
            await self._on_fault(as_fault(RuntimeError(f"trigger {trigger!r} refused by a guard in {state.label}")))

    async def _fire(self, trigger: str) -> bool:
        ok = await self.model.fire(trigger)
        if ok and self.state is not State.LASER_SCAN:
            # Background work is started in `place` for the `laser_scan` that follows; anywhere else it is stale.
            background.cancel_all(self.ctx)
        if ok and self.state is not State.FAULT:
            self._start_handler(self.state)
        return ok

    def _on_change(self, source: str, dest: str, trigger: str) -> None:
        self.log.info(
            "transition",
            source=source,
            dest=dest,
            trigger=trigger,
            arm_motion_s=round(self.arm_motion_s, 3),
            still_s=activity.METER.totals(),  # cumulative, by what the cell waited on (`cellctl.activity`)
            started=activity.METER.counts(),
            busy_s=activity.METER.busy(),
        )
        logs.bind_context(state=dest)
        if self.recorder is not None:
            self.recorder.state(dest)
        self.notifier.status(dest)

    async def _record_state(self, state: State) -> None:
        if self.recorder is not None:
            self.recorder.state(state.label)

    # --- faults -----------------------------------------------------------------------------------------------

    async def _on_fault(self, fault: CellFault, state: State | None = None) -> None:
        state = state or self.state
        background.cancel_all(self.ctx)  # a re-run starts its own; a stop leaves nothing running
        key = state.label
        if fault.severity is Severity.RETRY and state in MOTION_STATES:
            used = self.ctx.retries.get(key, 0)
            budget = self.settings.vision.max_rescans if state in (State.FIT_CORNER, State.LOCATE_GAP) else RETRY_BUDGET
            if used < budget:
                self.ctx.retries[key] = used + 1
                self._record_fault(fault, state, retried=True)
                self.log.warning("retrying", state=key, attempt=used + 1, fault=fault.code, reason=fault.message)
                if state in (State.FIT_CORNER, State.LOCATE_GAP):
                    self.ctx.scan_shift += 1
                    await self._fire("rescan")
                elif state is State.CALIBRATE_CSM:
                    # The same samples give the same model: take fresh ones instead.
                    self.ctx.samples = None
                    await self._fire("resample")
                else:
                    self._start_handler(state)
                return
        await self._cancel_handler()
        with contextlib.suppress(Exception):
            await _bounded(self.devices.robot.stop(), 2.0)
        with contextlib.suppress(Exception):
            await _bounded(self.devices.laser.off(), 1.0)
        await self._enter_fault(fault, state)

    async def _enter_fault(self, fault: CellFault, state: State, trigger: str = "fault") -> None:
        if self.fault is None:
            self.fault = fault  # the first fault is the one the PLC sees until reset
        self._record_fault(fault, state, retried=False)
        self.log.error(
            "fault",
            code=fault.code,
            name=type(fault).__name__,
            severity=fault.severity.name.lower(),
            reason=fault.message,
            state=state.label,
        )
        if self.state is not State.FAULT:
            with contextlib.suppress(MachineError):
                await self.model.fire(trigger)
        self._write_outputs()

    def _record_fault(self, fault: CellFault, state: State, retried: bool) -> None:
        entry = fault.to_dict()
        entry["context"] = {**entry["context"], "retried": retried, "group": self.ctx.group_index}
        entry.update(state=state.label, retried=retried, group=self.ctx.group_index, t_s=time.time())
        if self.recorder is not None:
            self.recorder.fault(entry)

    # --- PLC outputs and memory -------------------------------------------------------------------------------

    def _select_recipe(self, code: int) -> None:
        """The bag type the PLC selected (register 3; 0 = the default recipe), fixed for the run."""
        try:
            name, recipe = self.settings.recipe_by_code(code)
        except KeyError as exc:
            from cellctl.faults import PlcRegisterInvalid

            raise PlcRegisterInvalid(f"recipe register: {exc.args[0]}", recipe=code) from None
        if name != self.ctx.recipe_name:
            self.log.info("recipe selected", recipe=name, code=code)
            self.ctx.recipe_name, self.ctx.recipe = name, recipe

    def _new_pallet(self) -> None:
        self.ctx.memory = self.ctx.memory.new_pallet()
        self.ctx.store.save(self.ctx.memory)
        self.ctx.survey = None
        self.ctx.groups_left = None
        self.ctx.pallet_empty = False
        self.ctx.resample_needed = True
        self.log.info("new pallet", pallet_id=self.ctx.memory.pallet_id)

    def _meter_motion(self, robot_state: Any) -> None:
        """Motion time: the time since the last tick while the arm's joints turn (`moving_share`)."""
        now = time.monotonic()
        try:
            moving = robot_state is not None and float(max(abs(v) for v in robot_state.qd)) > ARM_MOVING_RPS
        except (AttributeError, TypeError, ValueError):
            moving = False
        if self._motion_t is not None:
            dt = moving_share(now - self._motion_t, self._was_moving, moving)
            self.arm_motion_s += dt
            self.ctx.motion_s += dt
            activity.METER.charge(now - self._motion_t - dt)  # the rest of the tick: what the cell waited on
        self._motion_t, self._was_moving = now, moving

    def _write_outputs(self) -> None:
        state = self.state
        robot_state = None
        with contextlib.suppress(Exception):
            robot_state = self.devices.robot.state()
        at_home = False
        self._meter_motion(robot_state)
        if robot_state is not None:
            q = robot_state.q
            at_home = bool(max(abs(a - b) for a, b in zip(q, self.settings.robot.home_q_rad, strict=True)) < 0.01)
        with contextlib.suppress(Exception):
            self.devices.plc.set_outputs(
                state_code=int(state),
                fault_code=self.fault.code if self.fault is not None else 0,
                ready=state is State.IDLE,
                busy=state in MOTION_STATES,
                holding_load=self.ctx.holding_load,
                pallet_empty=self.ctx.pallet_empty,
                reset_required=state is State.FAULT,
                at_home=at_home,
                groups_delivered=self.ctx.memory.groups_delivered,
                last_cycle_ms=min(self.ctx.memory.last_cycle_ms, 65535),
            )


def run_command(config: Path) -> int:
    """`cellctl run --config FILE`: the daemon on the cell's real devices (or the twin's)."""
    import faulthandler

    from cellctl.faults import ConfigInvalid
    from cellctl.settings import load_settings, problems_of

    faulthandler.enable()
    # Vision runs in worker threads: hand the GIL back to the control loop every millisecond, not every 5.
    sys.setswitchinterval(0.001)
    try:
        settings = load_settings(config)
    except ConfigInvalid as fault:
        for line in problems_of(fault):
            print(line)
        return 2
    logs.configure(settings.logging.level)
    from cellctl.wiring import build_daemon

    async def main() -> None:
        daemon = build_daemon(settings, config_path=config)
        await daemon.run()

    asyncio.run(main())
    return 0
