"""The controller daemon: one fixed-rate loop that owns the clock and the bus.

Per tick: drain received frames (non-blocking) into the adapters, step the phase machine
(STARTING → ENABLING → RUNNING → STOPPING) over the axes (bowdend.runtime.axis: one per
cable), send every axis's frames and the SYNC back to back, hand each axis's TickRecord to
the log writer. Phases are a table of methods over an Enum, each stepped once per tick;
nothing here ever blocks waiting for a node.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from enum import IntEnum
from pathlib import Path
from typing import Any

import can
import numpy as np

from bowdend import events
from bowdend.config import Config
from bowdend.drivers.errors import CommandRejected
from bowdend.log import schema
from bowdend.log.writer import TickLogWriter
from bowdend.runtime.axis import Axis
from bowdend.runtime.buses import Buses
from bowdend.runtime.bustopo import bus_key, joint_args
from bowdend.runtime.logfile import open_writer
from bowdend.runtime.safestop import STOP_REPEAT_S, emergency_stop
from bowdend.runtime.canio import MAX_DRAIN
from bowdend.runtime.gate import TickClock
from bowdend.runtime import changes, snapshot
from bowdend.runtime.snapshot import STEP_RING
from bowdend.runtime.inputs import Inputs
from bowdend.runtime.refsource import STREAM_START
from bowdend.runtime.result import RunResult, expand_log_path, log_metadata  # noqa: F401 - re-exported
from bowdend.runtime.result import log_metadata_axes, plugin_metadata
from bowdend.runtime.timing import Ticker, Wake, setup_realtime, teardown_realtime

NAN = math.nan
# The spin-window work stops this close to the deadline (one drain of a few frames fits), and
# the controller step is only run ahead with at least PREP_GUARD_NS left (a cold step fits).
IDLE_GUARD_NS = 15_000
PREP_GUARD_NS = 60_000
# The spin widens to hold every axis's step run ahead (several cables): the longest recent
# prepare of all axes (a peak that decays by 1/64 a tick), the guard, and this much for the
# sleep's wake-up to come late; never beyond half the period. loop.spin_us is the least.
WAKE_MARGIN_NS = 40_000
MISSED_BLOCK = 100             # ticks between two samples of the missed-deadline window


class Phase(IntEnum):
    STARTING = schema.Phase.STARTING
    ENABLING = schema.Phase.ENABLING
    RUNNING = schema.Phase.RUNNING
    STOPPING = schema.Phase.STOPPING
    DONE = 99


class Daemon:
    def __init__(self, cfg: Config, bus: can.BusABC, *, joint_bus: can.BusABC | None = None,
                 buses: dict[str, can.BusABC] | None = None, duration: float | None = None,
                 log_path: str | Path | None = None, retention_glob: str | None = None, realtime: bool = True,
                 sinks: list | None = None, after_tick=None, adapters: dict[str, dict[str, Any]] | None = None,
                 clock=time.monotonic_ns, sleep=time.sleep) -> None:
        self.cfg = cfg
        self.bus = bus
        self.duration = duration
        self.realtime = realtime
        self.log = events.get()
        self.period_ns = round(1e9 / cfg.loop.rate_hz)
        self._now = TickClock()
        # ``adapters``: axis name -> the adapters the start-up checks built (runner.run), not built twice
        self.axes = [Axis(a.cfg, a.name, self._now, self.period_ns, (adapters or {}).get(a.name)) for a in cfg.axes]
        self.axis = self.axes[0]        # the first cable (the only one of a one-axis config)
        # setpoints from other programs and changes at run time (bowdend set)
        self.inputs = Inputs(cfg, self.axes, sinks or [], self.log)
        self._missed_ticks = max(MISSED_BLOCK, math.ceil(cfg.safety.missed_window_s * cfg.loop.rate_hz))
        self._missed_hist: collections.deque[tuple[int, int]] = collections.deque()
        self._stop_repeat = max(1, round(STOP_REPEAT_S * cfg.loop.rate_hz))
        self.ticker = Ticker(self.period_ns, round(cfg.loop.spin_us * 1e3), clock, sleep)
        self._spin_base_ns = self.ticker.spin_ns      # loop.spin_us; _widen_spin makes room for the axes
        self._prep_peak_ns = 0
        self.clock = clock
        self.sleep = sleep
        self.log_path = Path(log_path) if log_path else None
        self.retention_glob = retention_glob
        # Extra consumers of every TickRecord (e.g. a live viewer); like the log writer each
        # sink's write(rec) must be O(1) and never block: it queues and returns.
        self.sinks = list(sinks or [])
        # Work for the loop thread's idle time after each tick (the inline simulated rig).
        self.after_tick = after_tick
        self.writer: TickLogWriter | None = None
        self.phase = Phase.STARTING
        self.phase_started = 0          # ticker tick at which the phase began
        self.result = RunResult(log_path=str(self.log_path) if self.log_path else None)
        self.run_tick0 = 0
        self._stop_reason: str | None = None
        self._stop_first: int | None = None     # STOPPING: the tick of the first stop request
        self._stop_next = 0                     # and when it is due again
        self._log_failed = False
        self._stop_lock = threading.Lock()
        # np.full writes every page now, not on the loop thread over the first 131 s (RSS stays flat)
        self._step_ring = np.full(STEP_RING, 0, dtype=np.int64)
        self._late_ring = np.full(STEP_RING, 0, dtype=np.int64)
        # the buses by name (bowdend.runtime.bustopo.bus_key): ``bus`` is the top-level ``can``,
        # ``joint_bus`` the first axis's ``joint.can``, ``buses`` any other an axis names
        opened = dict(buses or {})
        opened.setdefault(bus_key(cfg.can), bus)
        if joint_bus is not None:
            opened.setdefault(bus_key(joint_args(self.axis.cfg)), joint_bus)
        self.buses = Buses(cfg, opened, bus, self.axes, self.log)
        self.ios, self.motor_io = self.buses.ios, self.buses.motor_io
        self._handlers = {Phase.STARTING: self._starting, Phase.ENABLING: self._enabling,
                          Phase.RUNNING: self._running, Phase.STOPPING: self._stopping}
        self.latest: schema.TickRecord | None = None
        self._checks = -1               # the tick whose RUNNING checks run after its send
        self.last_tick_ns = 0           # monotonic time the last tick finished (for health checks)
        self.started_ns = 0

    def _io_total(self, name: str):
        return self.buses.total(name)

    # --- control from other threads (signals, status server) ------------------------------
    def submit_changes(self, assignments: list[str]) -> changes.Pending:
        """Validate ``KEY=VALUE`` changes now (ConfigError: nothing changed) and queue them for
        the next tick boundary (bowdend.runtime.inputs)."""
        return self.inputs.submit(assignments, stopping=self.phase in (Phase.STOPPING, Phase.DONE)
                                  or self._stop_reason is not None)

    def request_stop(self, reason: str = "stop requested") -> None:
        with self._stop_lock:
            if self._stop_reason is None:
                self._stop_reason = reason

    # --- phases ---------------------------------------------------------------------------
    def _enter(self, phase: Phase, wake: Wake) -> None:
        self.log.info("phase", phase=phase.name.lower(), tick=wake.tick)
        self.phase, self.phase_started = phase, wake.tick

    def _elapsed_s(self, wake: Wake) -> float:
        return (wake.tick - self.phase_started) * self.period_ns / 1e9

    def _fault(self, reason: str, ax: Axis | None = None) -> None:
        """The run stops, every axis with it (the cables usually share a mechanism); with
        several axes the reason names the one that faulted."""
        if ax is not None and self.cfg.multi:
            reason = f"axis {ax.name}: {reason}"
        if self.result.fault is None:
            self.result.fault = reason
            self.result.fault_axis = ax.name if ax is not None else None
            self.log.error("fault", reason=reason, phase=self.phase.name.lower(),
                           **({"axis": ax.name} if ax is not None and self.cfg.multi else {}))
        self.request_stop(f"fault: {reason}")

    def _named(self, ax: Axis, what: str) -> str:
        return f"axis {ax.name} {what}" if self.cfg.multi else what

    def _check(self, ax: Axis) -> None:
        """An axis's device and gate faults, and what its drive has to say (once)."""
        for reason in ax.faults():
            self._fault(reason, ax)
        for w in ax.new_warnings():
            self.log.warning("drive_warning", node=ax.motor_gate.name, warning=w)

    def _starting(self, wake: Wake) -> None:
        for ax in self.axes:
            if wake.tick == self.phase_started:
                ax.tx += ax.motor.start_frames()
                ax.jtx += ax.encoder.start_frames()
            ax.tx += ax.motor.poll_frames()
            self._check(ax)
            ax.command = ax.motor.position if ax.motor.position is not None else NAN
        if self.result.fault is None and all(ax.confirmed() for ax in self.axes):
            for ax in self.axes:
                slow = ax.slow_device() or ax.reference_fault()
                if slow:
                    self._fault(slow, ax)
                    return
            enable: list[tuple[Axis, list[can.Message]]] = []
            for ax in self.axes:                # every axis or none
                try:
                    enable.append((ax, ax.enable()))
                except CommandRejected as exc:
                    self._fault(f"motor at start: {exc}", ax)
                    return
                ax.command = ax.hold
            for ax, frames in enable:
                ax.tx += frames
            self.result.commanded = True
            self._enter(Phase.ENABLING, wake)
            return
        if self._elapsed_s(wake) > self.cfg.safety.startup_timeout and self.result.fault is None:
            missing = [(ax, m) for ax in self.axes for m in ax.missing()]
            what = " and ".join(self._named(ax, m) for ax, m in missing) if missing else \
                "the devices at a rate the loop can use"
            self._fault(f"no feedback from {what} within {self.cfg.safety.startup_timeout} s",
                        missing[0][0] if missing else None)

    def _enabling(self, wake: Wake) -> None:
        for ax in self.axes:
            self._check(ax)
            note = ax.cleared_fault()
            if note:
                self.log.warning("drive_watchdog_error_cleared", note=note)
        if self.result.fault is None and all(ax.motor.is_enabled() for ax in self.axes):
            self._enter(Phase.RUNNING, wake)
            self.run_tick0 = wake.tick
            for ax in self.axes:
                ax.start_tracking()
            self._running(wake)
            return
        late = [ax for ax in self.axes if self._elapsed_s(wake) > ax.cfg.motor.enable_timeout_s
                and not ax.motor.is_enabled()]
        if late:
            states = ", ".join(self._named(ax, ax.drive_state()) for ax in late)
            self._fault(f"drive did not enter closed-loop control within {late[0].cfg.motor.enable_timeout_s} s "
                        f"(axis state {states})", late[0])
        for ax in self.axes:
            ax.command = ax.hold
            ax.tx += ax.out.command_frames(ax.hold)

    def _run_time_s(self, tick: int) -> float:
        """Time since RUNNING began, on the tick grid (what the reference is sampled at)."""
        return (tick - self.run_tick0) * (self.period_ns / 1e9)     # k·T: verify and what-if re-run this

    def _rx_total(self) -> int:
        return self.buses.received()

    def _idle(self, tick: int, remaining_ns: int) -> None:
        """Spin-window work before ``tick``'s deadline: take the frames that are there and,
        RUNNING, compute each axis's step and build its frames from them. The deadline uses
        them only if no frame came since."""
        clock = self.clock
        last = clock() + remaining_ns - PREP_GUARD_NS    # an axis not started by then is computed at the deadline
        self._now.tick = tick
        for io in self.ios:
            io.drain(tick)
        if self.phase != Phase.RUNNING or self._stop_reason is not None or remaining_ns <= PREP_GUARD_NS:
            return
        self.inputs.take_setpoints(True, tick, spin=True)
        rx, t = self._rx_total(), self._run_time_s(tick)
        start = clock()
        computed = False
        for ax in self.axes:
            if computed and clock() >= last:
                break
            computed = ax.prepare(tick, rx, t) or computed
        if computed:
            self._widen_spin(clock() - start)

    def _widen_spin(self, prep_ns: int) -> None:
        """The spin as wide as the axes' steps run ahead need (WAKE_MARGIN_NS)."""
        cap = max(self._spin_base_ns, self.period_ns // 2)
        prep_ns = min(prep_ns, cap)             # a VM pause inside it is no step's cost
        decayed = self._prep_peak_ns - (self._prep_peak_ns >> 6)
        self._prep_peak_ns = peak = prep_ns if prep_ns > decayed else decayed
        self.ticker.spin_ns = min(max(self._spin_base_ns, peak + PREP_GUARD_NS + WAKE_MARGIN_NS), cap)

    def _running(self, wake: Wake) -> None:
        rx, t = self._rx_total(), self._run_time_s(wake.tick)
        for ax in self.axes:
            try:
                f, prepared = ax.track(wake.tick, rx, t)
            except (CommandRejected, ValueError) as exc:
                exc.axis = ax           # type: ignore[union-attr] # the refused axis, for the fault
                raise
            ax.tx += f
            self.result.prepared_ticks += prepared
        self._checks = wake.tick

    def _running_checks(self, wake: Wake) -> None:
        """After the commands are out: what this RUNNING tick's result means for the next
        one (statistics, faults, the run's end). Nothing here changes this tick's commands."""
        for ax in self.axes:
            for reason in ax.tracking_faults():
                self._fault(reason, ax)
        hist = self._missed_hist
        if not hist or wake.tick - hist[-1][0] >= MISSED_BLOCK:
            hist.append((wake.tick, self.ticker.missed))
            while wake.tick - hist[0][0] > self._missed_ticks:
                hist.popleft()
            span = wake.tick - hist[0][0]
            sc = self.cfg.safety
            if span >= self._missed_ticks - MISSED_BLOCK:
                share = (self.ticker.missed - hist[0][1]) / span
                if share > sc.max_missed:
                    self._fault(f"{share:.0%} of the deadlines of the last {span / self.cfg.loop.rate_hz:.1f} s "
                                f"missed (safety.max_missed {sc.max_missed:.0%}): the loop does not run at "
                                f"{self.cfg.loop.rate_hz:g} Hz")
        if self.duration is not None and self._run_time_s(wake.tick) >= self.duration:
            self.request_stop("duration elapsed")
        t = self._run_time_s(wake.tick)
        ends = [ax.reference_ended(t) for ax in self.axes if ax.reference_ends()]
        if ends and all(ends):      # an axis whose file ended holds its last point meanwhile
            self.request_stop("reference ended (the file's last point held reference.hold_s)")

    def _stopping(self, wake: Wake) -> None:
        n = wake.tick - self.phase_started
        commanded = any(ax.commanded for ax in self.axes)
        for ax in self.axes:
            ax.command = ax.hold
        if n == 0:
            self._stop_first = None
            if commanded:               # hold the last commanded position for one tick
                for ax in self.axes:
                    if ax.commanded:
                        ax.tx += ax.out.command_frames(ax.hold)
                return
        # No deadline to protect now: take everything there is (a flood must not hide the
        # drives' confirmation), within half a period.
        budget = self.clock() + self.period_ns // 2
        for io in self.ios:
            while io.drain(wake.tick) == MAX_DRAIN and self.clock() < budget:
                pass
        idle = all(ax.motor.is_idle() for ax in self.axes)
        # The stop request goes out on the first tick after the hold, whatever its index (a
        # loop that misses deadlines skips indices), then again every STOP_REPEAT_S until the
        # drive confirms: measured on the tick grid, never on one exact index.
        first = self._stop_first is None
        due = first or (not idle and wake.tick >= self._stop_next)
        for ax in self.axes:
            ax.tx += ax.motor.poll_frames()
            if due and (first or not ax.motor.is_idle()):
                ax.tx += ax.motor.disable_frames()
        if due:
            if first:
                self._stop_first = wake.tick
            self._stop_next = wake.tick + self._stop_repeat
        if (not first and idle) or self._elapsed_s(wake) > self.cfg.safety.stop_timeout:
            self.result.drive_idle = idle
            for ax in self.axes:
                if ax.commanded and not ax.motor.is_idle():
                    self.log.critical("drive_stop_unconfirmed", node=ax.motor_gate.name,
                                      waited_s=round(self._elapsed_s(wake), 3),
                                      note="the drive did not confirm it stopped: it may still hold a position")
            self.phase = Phase.DONE

    # --- the tick ---------------------------------------------------------------------------
    def _tick(self, wake: Wake) -> None:
        woke = self.clock()
        self._now.tick = wake.tick
        for io in self.ios:
            io.drain(wake.tick)
            if io.fault is not None:
                self._fault(io.fault)
        axes = self.axes
        for ax in axes:
            ax.refresh()
            ax.begin_tick()
        self.inputs.take_setpoints(self.phase == Phase.RUNNING, wake.tick)
        if self.inputs.changes:
            stopping = self.phase == Phase.STOPPING or self._stop_reason is not None
            t_s = self._run_time_s(wake.tick) if self.phase == Phase.RUNNING else 0.0
            self.inputs.apply_changes(wake.tick, wake.deadline_ns, t_s, stopping, self.writer)
        if self._stop_reason is not None and self.phase in (Phase.STARTING, Phase.ENABLING, Phase.RUNNING):
            self.result.stop_reason = self._stop_reason
            self.log.info("stopping", reason=self._stop_reason)
            self._enter(Phase.STOPPING, wake)
        self._checks = -1
        try:
            self._handlers[self.phase](wake)
        except (CommandRejected, ValueError) as exc:
            # The last guard (or a codec) refused a command: nothing is sent for the drives
            # this tick; each holds the last command that did go out, and we stop.
            self._fault(f"command refused: {exc}", getattr(exc, "axis", None))
            for ax in axes:
                if ax.out.last is not None:
                    ax.hold = ax.out.last
                ax.command, ax.flags = ax.hold, 0
            self.buses.clear()
        for ax in axes:
            ax.jtx += ax.encoder.poll_frames()
        # The record carries the phase that produced this tick's command (ENABLING → RUNNING
        # switches inside the tick); DONE only ever follows a STOPPING tick.
        phase = self.phase if self.phase != Phase.DONE else Phase.STOPPING
        self.buses.send()
        step_ns = self.clock() - woke
        if self._checks == wake.tick:
            self._running_checks(wake)
        fault = self.result.fault is not None
        writer = self.writer
        for i, ax in enumerate(axes):
            rec = ax.record(wake.tick, wake.deadline_ns, wake.late_ns, step_ns, int(phase), fault)
            self.latest = rec
            out = ax.log
            if out is not None:
                out.write(rec)
                tension = ax.tension_record(wake.tick, wake.deadline_ns)
                if tension is not None:
                    out.write(tension)
                preview = ax.preview_record(wake.tick, wake.deadline_ns)
                if preview is not None:
                    out.write(preview)
            for sink in self.sinks:
                if i == 0:
                    sink.write(rec)
                else:
                    sink.write_axis(i, rec)
            if ax.source_event is not None:
                if writer is not None:
                    detail = {**ax.source_event, "axis": ax.name} if self.cfg.multi else ax.source_event
                    writer.write(schema.EventRecord(wake.tick, wake.deadline_ns, STREAM_START, None, None, detail))
                ax.source_event = None
            if ax.pending:
                ax.take_setpoints(wake.tick, wake.deadline_ns)
            if ax.setpoint_log:
                if out is not None:
                    for sp in ax.setpoint_log:
                        out.write(sp)
                ax.setpoint_log.clear()
        if self.buses.recording:        # log.frames: this tick's frames, after its records
            self.buses.log_frames(wake.tick, wake.deadline_ns)
        if writer is not None and writer.error is not None and not self._log_failed:
            self._on_log_error(writer.error)
        i = self.result.ticks % STEP_RING
        self._step_ring[i] = step_ns
        self._late_ring[i] = wake.late_ns
        self.result.ticks += 1
        if phase == Phase.RUNNING:
            self.result.running_ticks += 1
        self.last_tick_ns = self.clock()
        if self.after_tick is not None:
            self.after_tick()

    def _on_log_error(self, err: BaseException) -> None:
        self._log_failed = True
        self.result.log_error = repr(err)
        self.log.error("log_write_failed", error=repr(err), path=self.result.log_path,
                       policy=self.cfg.log.on_error)
        if self.cfg.log.on_error == "stop":
            self._fault(f"log write failed: {err}")

    # --- read from other threads (status server, watchdog); never touches the bus ----------
    def status(self) -> dict:
        """A snapshot for `bowdend status` (bowdend.runtime.snapshot); costs the loop nothing."""
        return snapshot.status(self)

    def sample_counts(self) -> tuple[int, ...]:
        """Samples taken so far of every axis's motor and joint (the watchdog wants them moving)."""
        return tuple(n for ax in self.axes for n in (ax.motor.samples, ax.encoder.samples))

    def healthy(self, now_ns: int | None = None, max_age_ticks: int = 20) -> bool:
        """True while tracking with on-time ticks and fresh feedback: what feeds the
        systemd watchdog. A stalled loop, a dead bus or a fault makes it False."""
        now_ns = self.clock() if now_ns is None else now_ns
        rec = self.latest
        return (self.phase == Phase.RUNNING and self.result.fault is None and rec is not None
                and now_ns - self.last_tick_ns < max_age_ticks * self.period_ns
                and all(ax.motor_stale < ax.stale_limit and ax.joint_stale < ax.stale_limit for ax in self.axes))

    def run(self) -> RunResult:
        if self.log_path is not None:
            main, per_axis = log_metadata_axes(self.cfg, [(ax.name, ax.controller) for ax in self.axes],
                                               self.cfg.multi)
            main.update(plugin_metadata(self.cfg))
            channels = [schema.AxisChannels(ax.name, tension=ax.tension is not None,
                                            setpoints=True,    # a change may make it a stream
                                            preview=ax.logs_preview) for ax in self.axes]
            self.writer = open_writer(self.cfg, self.log_path, main, self.retention_glob, axes=channels,
                                      multi=self.cfg.multi, axis_metadata=per_axis,
                                      frames=self.buses.frame_buses())
            for i, ax in enumerate(self.axes):
                ax.log = self.writer.axis(i)
            self.buses.record_frames(self.writer)      # log.frames: every bus's frames (else nothing)
        lp = self.cfg.loop
        if self.realtime:
            rt = setup_realtime(lp.priority, lp.cpus, lp.lock_memory, lp.gc_freeze)
            self.result.realtime_applied, self.result.realtime_refused = rt.applied, rt.refused
            if rt.refused:
                self.log.warning("realtime_not_permitted", refused=rt.refused, applied=rt.applied)
        self.log.info("loop_start", rate_hz=lp.rate_hz, mode=self.axis.controller.mode,
                      delay_ticks=self.axis.controller.delay_ticks, log=self.result.log_path)
        try:
            self.started_ns = self.clock()
            idle = self._idle if lp.prepare else None
            self.ticker.start()
            while self.phase != Phase.DONE:
                self._tick(self.ticker.wait(idle, IDLE_GUARD_NS))
        except BaseException as exc:
            # A bug or an interrupt inside the tick: make the drive safe before anything else.
            self.result.fault = self.result.fault or f"internal error: {exc!r}"
            self.log.error("loop_crashed", error=repr(exc))
            self._emergency_stop()
            if not isinstance(exc, Exception):
                raise
        finally:
            if self.realtime:
                teardown_realtime()
            self._finish()
        return self.result

    def _emergency_stop(self) -> None:
        self.result.drive_idle = emergency_stop(self.axes, self.ios, self.cfg.safety.stop_timeout,
                                                self.ticker.next_tick, self.period_ns, self.clock, self.sleep,
                                                self.log)
        if self.buses.recording:        # the safe stop's frames, before the writer closes
            self.buses.log_frames(self.ticker.next_tick, self.clock())

    def _finish(self) -> None:
        snapshot.finish(self)
