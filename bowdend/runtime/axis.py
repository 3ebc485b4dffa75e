"""One cable as the loop sees it: the unit the tick iterates over.

An Axis holds the motor drive and the joint encoder (each sample through its gate, each
command through the guard), the optional tension sensor, the controller with its state,
the reference, what this tick computed, and the cable's own statistics. The daemon
(bowdend.runtime.daemon) keeps only the loop: the clock, the buses, the phases and the
log; every per-cable decision is made here, so several cables in one loop need no
change to the tick's shape.
"""

from __future__ import annotations

import collections
import math
from typing import Any, NamedTuple

import can

from bowdend.config import Config
from bowdend.control import adaptive as ad
from bowdend.control import modes
from bowdend.control.backlash import Backlash
from bowdend.control.metrics import RunningStats
from bowdend.drivers.guard import CommandGuard
from bowdend.log import schema
from bowdend.control.setpoints import DROPPED
from bowdend.runtime import build, refsource, trajfile
from bowdend.runtime.gate import SampleGate, TickClock

NAN = math.nan
Flag = schema.Flag
# Plain ints for the per-tick flag arithmetic (IntFlag's | runs Python code).
_STALE_MOTOR, _STALE_JOINT, _HOLD, _FAULT = (int(f) for f in (Flag.STALE_MOTOR, Flag.STALE_JOINT, Flag.HOLD,
                                                               Flag.FAULT))
# Start-up refuses a device whose samples come slower than this many per loop tick (measured
# while the gates confirm): a drive that sends estimates every 10 ms cannot feed a 1 kHz loop.
MIN_SAMPLES_PER_TICK = 0.3
WINDOW_BLOCK = 100             # ticks per block of the status's 10 s RMSE window
STREAM_KEYS = frozenset({"reference.kind", "reference.offset"})   # the settable keys a stream uses


class Step(NamedTuple):
    """What one RUNNING tick's controller step gave (or the spin before it ran ahead)."""
    ctrl: Any                  # the controller's new state
    out: ad.ControllerOutput
    reference: float
    reference_velocity: float
    target: float
    target_velocity: float
    ref_flags: int             # the reference source's tick flags (stale, clipped, blending)
    ref_token: Any             # what the source keeps of this tick (committed with the step)
    switch_velocity: float = NAN   # θ̇_d at the side switch's horizon (NaN: the target's)
    preview_s: float = NAN         # how far ahead the target was taken


class Prepared(NamedTuple):
    """A step run ahead in the spin, valid for ``tick`` while ``rx`` frames had been received."""
    tick: int
    rx: int                    # frames and setpoints received when it was computed
    step: Step
    token: Any                 # the guard's token of its frames (None: build them at the deadline)


class Axis:
    def __init__(self, cfg: Config, name: str, clock: TickClock, period_ns: int,
                 adapters: dict[str, Any] | None = None) -> None:
        """``adapters``: the axis's ``motor``, ``joint`` and ``tension`` adapters the start-up checks
        built (bustopo.plan), used as they are; any missing is built here."""
        made = adapters or {}
        self.name = name
        self.cfg = cfg
        # a file reference is read (and checked) now: a bad file is exit 2 before any command
        self.trajectory = trajfile.load(cfg) if cfg.reference.kind == "file" else None
        self.peak_velocity = build.peak_velocity(cfg, self.trajectory)
        self.controller = build.controller(cfg, self.peak_velocity)
        self.params = self.controller.params
        # preview_s auto: the adaptive family's own estimate, or a rival mode's (modes.with_lag)
        self.lag_estimated = self.controller.lag is not None
        self.logs_preview = bool(getattr(self.params, "paired", False)) or self.lag_estimated   # /bowdend/preview
        self.initial_est = tuple(Backlash.from_theta(build.controller_params(cfg).initial))
        self.motor = made["motor"] if "motor" in made else build.motor(cfg)
        self.encoder = made["joint"] if "joint" in made else build.encoder(cfg)
        # optional cable-tension sensor, on the motor's bus
        self.tension = made["tension"] if "tension" in made else build.tension(cfg)
        self.tension_used = bool(cfg.controller.tension_gain)   # in the feedforward: stale/fault matter
        rate, sc = cfg.loop.rate_hz, cfg.safety
        # Every position command goes out through the guard; every sample comes in through a gate.
        self.out = CommandGuard(self.motor, cfg.controller.rate_limit / rate, sc.motor_limits)

        def gate(adapter: Any, section: Any, what: str) -> SampleGate:
            return SampleGate(adapter, f"{what} ({section.protocol} node {section.node_id})", clock,
                              max_velocity=section.max_velocity, period_s=cfg.period_s, confirm=sc.confirm_samples,
                              max_rejected=sc.max_rejected, max_id_rate=sc.max_id_rate, rate_hz=rate)
        self.motor_gate = gate(self.motor, cfg.motor, "motor")
        self.joint_gate = gate(self.encoder, cfg.joint, "joint")
        self.gates = (self.motor_gate, self.joint_gate)
        # whose fault() ends the run: the tension sensor only when the feedforward uses it
        self.fault_sources = (self.motor, self.encoder) + ((self.tension,) if self.tension_used else ())
        self.prepare_command = self.out.prepare_command
        self.stale_limit = max(1, math.ceil(sc.feedback_timeout * rate))
        self.motor_stale = self.joint_stale = self.tension_stale = 0
        self._motor_seen = self._joint_seen = self._tension_seen = 0
        self.err_ticks = max(1, math.ceil(sc.max_error_s * rate))
        self.err_run = 0
        self.preview_s = self.controller.delay_ticks * period_ns / 1e9    # as verify and what-if re-run it
        self.period_s = period_ns / 1e9
        # the cable's run: its controller state once RUNNING, the reference, the held command
        self.ctrl: Any = None
        self.source: Any = None          # the reference source once RUNNING (bowdend.runtime.refsource)
        self.ref_offset = 0.0
        self.live_cfg = cfg              # the config with the changes made at run time
        self.pending: list[Any] = []     # setpoints that arrived for this tick: (setpoint, source id)
        self.setpoint_log: list[schema.SetpointRecord] = []   # this tick's, for the log
        self.targets: collections.deque[tuple[float, float]] = collections.deque(
            maxlen=max(1, self.controller.delay_ticks))
        self.hold = NAN                 # command while not RUNNING (NaN until one was sent)
        self.commanded = False          # a position was ever sent (never hold a position we never set)
        self.prep: Prepared | None = None   # the step run ahead in the spin
        self._last: Step | None = None      # the last RUNNING tick's step
        self._uncommitted: Step | None = None   # this tick's step, until its source state is kept
        self._ref_cache: tuple[Any, Any, Any] | None = None   # ((tick, setpoints), sample, token)
        self.source_event: dict | None = None   # how a stream source started (logged, for verify)
        # this tick's: the command and flags for the record, the controller step
        self.command = NAN
        self.flags = 0
        self.step: Step | None = None
        # statistics: the whole run, and 10 s of blocks for status
        self.stats = RunningStats()
        self.win: collections.deque[tuple[float, int]] = collections.deque(
            maxlen=max(1, math.ceil(10.0 * rate / WINDOW_BLOCK)))
        self._win_sq, self._win_n = 0.0, 0
        # set by bowdend.runtime.buses: this tick's outgoing frames on the motor's and the
        # encoder's bus, the motor's bus itself (the safe stop), and both buses' names
        self.tx: list[can.Message] = []
        self.jtx: list[can.Message] = []
        self.motor_bus: Any = None
        self.bus_keys: tuple[str, str] = ("", "")
        self.log: Any = None            # the log writer's view of this axis's channels (writer.axis(i))
        self.warned = 0                 # drive warnings logged so far (adapter.warnings)
        self.said_cleared = False

    # --- wiring ---------------------------------------------------------------------------
    def routes(self) -> tuple[dict[int, Any], dict[int, Any]]:
        """(motor-bus routes, joint-bus routes): received id -> handler."""
        motor = {i: self.motor_gate.on_frame for i in self.motor.rx_ids}
        if self.tension is not None:
            motor.update({i: self.tension.on_frame for i in self.tension.rx_ids})
        return motor, {i: self.joint_gate.on_frame for i in self.encoder.rx_ids}

    def estimates(self) -> tuple[float, float, float]:
        return self.controller.estimates(self.ctrl) if self.ctrl is not None else self.initial_est

    # --- every tick -----------------------------------------------------------------------
    def begin_tick(self) -> None:
        self.step = None
        self.flags = 0

    def refresh(self) -> None:
        """After the deadline's drain: how many ticks each device has been silent."""
        motor, encoder = self.motor, self.encoder
        self.motor_stale = 0 if motor.samples != self._motor_seen else self.motor_stale + 1
        self.joint_stale = 0 if encoder.samples != self._joint_seen else self.joint_stale + 1
        self._motor_seen, self._joint_seen = motor.samples, encoder.samples
        if self.tension is not None:
            self.tension_stale = 0 if self.tension.samples != self._tension_seen else self.tension_stale + 1
            self._tension_seen = self.tension.samples

    def faults(self) -> list[str]:
        """What the devices and the gates report now."""
        found = [r for r in (node.fault() for node in self.fault_sources) if r]
        return found + [g.fault for g in self.gates if g.fault]

    def new_warnings(self) -> list[str]:
        warnings = self.motor.warnings
        fresh = list(warnings[self.warned:])
        self.warned = len(warnings)
        return fresh

    def cleared_fault(self) -> str | None:
        """A leftover drive fault cleared at start-up (e.g. the drive's own watchdog had
        tripped: a killed session), reported once."""
        note = self.motor.cleared_fault
        if note is not None and not self.said_cleared:
            self.said_cleared = True
            return note
        return None

    def drive_state(self) -> str:
        return self.motor.state_text()

    # --- start-up -------------------------------------------------------------------------
    def confirmed(self) -> bool:
        """Both positions confirmed (the gates hold them back until several agree) and the
        samples' rate known."""
        return (self.motor.position is not None and self.encoder.position is not None
                and all(g.rate_per_tick() is not None for g in self.gates))

    def slow_device(self) -> str | None:
        """A device whose samples come too slowly for the loop rate (None: fine or not yet known)."""
        rate = self.cfg.loop.rate_hz
        for g in self.gates:
            r = g.rate_per_tick()
            if r is not None and r < MIN_SAMPLES_PER_TICK:
                return (f"{g.name} sends a sample every {1 / (r * rate) * 1e3:.1f} ms; the loop runs every "
                        f"{1e3 / rate:g} ms: set the device's message rate to the loop period (or lower loop.rate_hz)")
        return None

    def missing(self) -> list[str]:
        n = self.cfg.safety.confirm_samples
        return [g.name + (f" ({g.seen} samples, never {n} in a row that agree)" if g.seen else "")
                for g in self.gates if g.adapter.position is None]

    def enable(self) -> list[can.Message]:
        """Align, arm the guard at the confirmed position and ask the drive to enable there
        (CommandRejected: the motor is outside its limits)."""
        if self.cfg.motor.align_to_joint:
            self.motor.align(self.encoder.position)
            self.motor_gate.rebase()
        self.out.arm(self.motor.position)
        self.hold = self.motor.position
        self.commanded = True
        return self.out.enable_frames(self.hold)

    def reference_fault(self) -> str | None:
        """A file whose absolute range leaves the joint limits once the joint's position is known."""
        return self._placement_fault(self.trajectory, self.live_cfg)

    def _placement_fault(self, traj: Any, cfg: Config) -> str | None:
        """Where ``traj`` would be placed now (as refsource places it: reference.offset, else
        from the reference when tracking, else from the joint), leaving safety.joint_limits?"""
        if traj is None:
            return None
        r = cfg.reference
        last = self.last_sample()
        if r.offset is not None:
            offset = r.offset
        elif last is not None and self.source is not None:
            offset = last[0] - traj.first
        elif self.encoder.position is not None:
            offset = self.encoder.position - traj.first
        else:
            return None                         # not confirmed yet: checked before enabling
        return trajfile.check_at_start(traj, offset, cfg)

    def start_tracking(self) -> None:
        self.source, self.ref_offset = refsource.at_start(self.live_cfg, self.trajectory, self.encoder.position,
                                                          self.preview_s, self.controller.delay_ticks)
        self._ref_cache = None
        self.source_event = refsource.stream_start(self.source)
        # From the command held while enabling (the confirmed position): the first
        # tracking command is rate-limited from it like every later one.
        self.ctrl = self.controller.initial_state(self.params, self.hold)

    # --- tracking -------------------------------------------------------------------------
    def control(self, tick: int, t_s: float, joint_fresh: bool, motor_fresh: bool) -> Step:
        """The controller step of ``tick`` (``t_s`` of the run) from what the adapters and the
        setpoints that came hold now. Changes nothing: the spin before the deadline may run it ahead."""
        # The reference depends on the tick and its setpoints only, not on the CAN frames: a
        # step recomputed at the deadline because a frame came takes the spin's reference as is
        # (the horizon comes from the state the previous tick left).
        key = (tick, len(self.pending))
        cached = self._ref_cache
        if cached is not None and cached[0] == key:
            sample, token, switch_v, preview = cached[1], cached[2], cached[3], cached[4]
        else:
            preview, switch = self.horizon()
            sample, token = self.source.step(tick, t_s, self.pending, preview)
            switch_v = self.source.velocity_at(t_s + switch) if switch is not None else NAN
            if preview is None:
                preview = self.preview_s
            self._ref_cache = (key, sample, token, switch_v, preview)
        ref, ref_v, tgt, tgt_v, rflags = sample
        tension = self.tension.value if self.tension_used and self.tension.value is not None else 0.0
        motor = self.motor.position
        ctrl, out = self.controller.step(self.params, self.ctrl,
                                         ad.ControllerInput(ref, tgt, tgt_v, self.encoder.position, joint_fresh,
                                                            tension, NAN if motor is None else motor, motor_fresh,
                                                            switch_v))
        return Step(ctrl, out, ref, ref_v, tgt, tgt_v, rflags, token, switch_v, preview)

    def horizon(self) -> tuple[float | None, float | None]:
        """(preview, switch) s ahead for this tick: the preview when it is estimated (None: the
        source's fixed one), the side switch's when it leads the target (None: it does not)."""
        hz = self.controller.horizon
        if hz is None or self.ctrl is None:
            return None, None
        preview, switch = hz(self.ctrl)
        return (preview if self.lag_estimated else None), (switch if switch != preview else None)

    def prepare(self, tick: int, rx: int, t_s: float) -> bool:
        """In the spin: run ``tick``'s step ahead and build its frames (unless done for the
        same frames and setpoints already). Returns whether it computed."""
        prep = self.prep
        rx += len(self.pending) << 32
        if prep is None or prep.tick != tick or prep.rx != rx:
            self.prep = None
            step = self.control(tick, t_s, self.encoder.samples != self._joint_seen,
                                self.motor.samples != self._motor_seen)
            self.prep = Prepared(tick, rx, step, self.prepare_command(step.out.command))
            return True
        return False

    def track(self, tick: int, rx: int, t_s: float) -> tuple[list[can.Message], bool]:
        """The RUNNING tick: the prepared step if no frame came since, else computed now;
        its frames through the guard. Returns (frames, prepared)."""
        prep, self.prep = self.prep, None
        rx += len(self.pending) << 32
        if prep is not None and prep.tick == tick and prep.rx == rx:
            step, token = prep.step, prep.token
        else:
            step, token = self.control(tick, t_s, self.joint_stale == 0, self.motor_stale == 0), None
        frames = self.out.prepared_frames(token) if token is not None else self.out.command_frames(step.out.command)
        self.ctrl, self.step = step.ctrl, step
        self._last = self._uncommitted = step      # the source keeps it after the send (tracking_faults)
        self.hold = self.command = step.out.command      # only once the guard let it through
        self.flags = step.out.flags | step.ref_flags
        return frames, token is not None

    def take_setpoints(self, tick: int, t_ns: int) -> None:
        """After the step: this tick's setpoints, with what the stream made of them, for the log."""
        pending, self.pending = self.pending, []
        if not pending:
            return
        step = self.step
        statuses = getattr(step.ref_token, "statuses", None) if step is not None else None
        for i, (sp, src) in enumerate(pending):
            status = statuses[i] if statuses is not None and i < len(statuses) else DROPPED
            self.setpoint_log.append(schema.SetpointRecord(tick, t_ns, sp.seq, sp.position, sp.velocity, sp.t,
                                                           src, status))

    def refusal(self, prepared: Any) -> str | None:
        """Why a change cannot be applied now (None: it can): a file placed where the reference
        is now must stay within safety.joint_limits, as one chosen at start must."""
        if not prepared.reference_changed:
            return None
        return self._placement_fault(prepared.trajectory, prepared.cfg)

    def apply(self, prepared: Any, t_s: float) -> None:
        """A change made at run time (bowdend.runtime.changes), at this tick's boundary: the
        new controller parameters keep the controller's state; a new reference starts where
        the old one is (refsource.after_change). A stream keeps playing through a change of
        keys it does not use."""
        old_kind = self.live_cfg.reference.kind
        self.live_cfg = cfg = prepared.cfg
        if prepared.controller is not None:
            self.controller = prepared.controller
            self.params = prepared.controller.params
            if self.ctrl is not None:
                self.ctrl = modes.carry_state(self.controller, self.ctrl)
            self.prepare_command = self.out.prepare_command
            self.out.set_rate_limit(cfg.controller.rate_limit / cfg.loop.rate_hz)
        keys = {c.key for c in prepared.changes}
        same_stream = old_kind == cfg.reference.kind == "stream" and not keys & STREAM_KEYS
        if prepared.reference_changed and not same_stream:
            self.trajectory = prepared.trajectory
            last = self.last_sample()
            if self.source is not None and last is not None:
                preview = self.horizon()[0]       # the estimate in use now (None: fixed)
                self.source, self.ref_offset = refsource.after_change(
                    cfg, self.trajectory, last, list(self.targets), t_s, self.period_s,
                    self.preview_s if preview is None else preview,
                    self.controller.delay_ticks, self.ref_offset, old_kind)
                self.source_event = refsource.stream_start(self.source)
        self.prep = self._ref_cache = None

    def last_sample(self) -> tuple[float, float, float, float] | None:
        """The last RUNNING tick's (θ_d, θ̇_d, target, target velocity)."""
        s = self._last
        return None if s is None else (s.reference, s.reference_velocity, s.target, s.target_velocity)

    def reference_ended(self, t_s: float) -> bool:
        return self.source is not None and self.source.ended(t_s)

    def reference_ends(self) -> bool:
        """Whether this axis's reference ends the run by itself (a file played once, then held)."""
        r = self.live_cfg.reference
        return r.kind == "file" and not r.repeat and r.hold_s is not None

    def tracking_faults(self) -> list[str]:
        """After the command is out: statistics, and what this tick's result means for the
        next one. Nothing here changes this tick's command."""
        done = self._uncommitted
        if done is not None:
            self._uncommitted = None
            self.source.commit(done.ref_token, done.ref_flags)
            self.targets.append((done.target, done.target_velocity))
        err = self.step.out.error if self.step is not None else NAN
        self.stats.add(err)
        self._win_sq += err * err
        self._win_n += 1
        if self._win_n >= WINDOW_BLOCK:
            self.win.append((self._win_sq, self._win_n))
            self._win_sq, self._win_n = 0.0, 0
        found = self.faults()
        sc = self.cfg.safety
        if sc.max_error is not None and abs(err) > sc.max_error:
            self.err_run += 1
            if self.err_run >= self.err_ticks:
                found.append(f"following error {err:+.4f} rad beyond safety.max_error {sc.max_error} rad "
                             f"for {self.err_run} ticks")
        else:
            self.err_run = 0
        joint, lim = self.encoder.position, sc.joint_limits
        if lim is not None and joint is not None and not lim[0] <= joint <= lim[1]:
            found.append(f"joint position {joint:.4f} rad outside safety.joint_limits [{lim[0]}, {lim[1]}]")
        if not self.motor.is_enabled():
            found.append(f"drive left closed-loop control (axis state {self.drive_state()})")
        for what, stale, used in (("motor", self.motor_stale, True), ("joint", self.joint_stale, True),
                                  ("tension", self.tension_stale, self.tension_used)):
            if used and stale >= self.stale_limit:
                found.append(f"{what} feedback stale for {stale} ticks (limit {self.stale_limit})")
        return found

    def rmse_10s(self) -> float | None:
        blocks = list(self.win)
        n = sum(b[1] for b in blocks)
        return math.sqrt(sum(b[0] for b in blocks) / n) if n else None

    # --- the record -----------------------------------------------------------------------
    def record(self, tick: int, t_ns: int, late_ns: int, step_ns: int, phase: int, fault: bool) -> schema.TickRecord:
        flags = self.flags
        if self.motor_stale:
            flags |= _STALE_MOTOR
        if self.joint_stale:
            flags |= _STALE_JOINT
        if phase != schema.Phase.RUNNING:
            flags |= _HOLD
        if fault:
            flags |= _FAULT
        m, c_r, c_l = self.estimates()
        s = self.step
        mp, jp = self.motor.position, self.encoder.position
        if s is None:
            ref = ref_v = tgt = tgt_v = err = NAN
        else:
            ref, ref_v, tgt, tgt_v, err = s.reference, s.reference_velocity, s.target, s.target_velocity, s.out.error
        return schema.TickRecord(tick, t_ns, ref, ref_v, tgt, tgt_v, self.command,
                                 NAN if mp is None else mp, NAN if jp is None else jp, err,
                                 m, c_r, c_l, late_ns, step_ns, int(flags), int(phase))

    def delay(self) -> dict[str, Any]:
        """The preview in use and, with preview_s auto, what it is made of (status, summary)."""
        if self.ctrl is None or self.controller.lag is None or (est := self.controller.lag(self.ctrl)) is None:
            return {"preview_s": self.preview_s, "estimated": False}
        lag_s, n, d, residual = est
        return {"preview_s": d * self.period_s, "estimated": True, "transport_ticks": n, "drive_lag_s": lag_s,
                "residual_lag_s": residual}

    def preview_record(self, tick: int, t_ns: int) -> schema.PreviewRecord | None:
        """This RUNNING tick's preview and the lag estimate after its step (None: not RUNNING, or
        a controller without either)."""
        s = self.step
        if s is None or not self.logs_preview:
            return None
        est = self.controller.lag(s.ctrl) if self.controller.lag is not None else None
        lag_s, n, d, residual = est if est is not None else (NAN, self.cfg.controller.transport_ticks,
                                                             float(self.controller.delay_ticks), NAN)
        return schema.PreviewRecord(tick, t_ns, s.preview_s, s.switch_velocity, lag_s, d, residual, n)

    def tension_record(self, tick: int, t_ns: int) -> schema.TensionRecord | None:
        if self.tension is None:
            return None
        tv = self.tension.value
        return schema.TensionRecord(tick, t_ns, NAN if tv is None else tv)
