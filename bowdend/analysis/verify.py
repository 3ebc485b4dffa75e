"""`bowdend replay --verify`: re-run the controller on a log's inputs, compare bit for bit.

The daemon logs, for every RUNNING tick, the inputs of the mode's ``step``
(``reference``, ``target``, ``target_velocity``, ``joint_position`` and, through the
STALE_JOINT flag, ``joint_fresh``) and its outputs (``command``, ``error``, the
controller's flag bits and the estimates after the step). The mode is in the
``controller_mode`` metadata, its resolved parameters in ``controller`` (JSON of the
mode's params dataclass: ``ControllerParams``, ``HysteresisParams`` or
``BoucWenParams``) and, with joint feedback on, the PID gains in
``controller_feedback`` (written and read in ``bowdend.log.metadata``); the initial state is a function
of the first RUNNING tick's ``motor_position``. So the whole RUNNING phase can be
recomputed through the same ``modes.Controller`` the daemon ran: if every output
matches bit for bit, the log is complete and the controller code here computes exactly
what the rig computed. Every mode, with or without feedback, is re-run this way; with
``controller.tension_gain`` the tension fed forward is the log's /bowdend/tension row of
the same tick (the daemon feeds 0 N while the sensor has no value, logged NaN).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from bowdend.analysis.axes import axis_of, events_for
from bowdend.analysis.bits import same
from bowdend.control import adaptive as ad
from bowdend.control import feedback as fbk
from bowdend.control import modes
from bowdend.log.metadata import (  # noqa: F401 - the metadata readers, re-exported from their old home
    PARAMS_OF_MODE,
    controller_from_metadata,
    metadata_of,
    mode_label,
    mode_of,
    params_from_metadata,
    period_s,
    rebuild,
)
from bowdend.log.reader import TickTable
from bowdend.log.schema import Flag, Phase

#: The flag bits that a mode's ``step`` itself sets (the rest come from the daemon).
CONTROLLER_FLAGS = 0
for _name in ("RATE_LIMITED", "PROJECTED", "ADAPT_SKIPPED", "LIMITED", "DIVERGED"):
    CONTROLLER_FLAGS |= int(getattr(ad, _name, 0))
COMPARED = ("command", "error", "m", "c_r", "c_l", "flags")
LAG_COMPARED = ("preview_s", "drive_lag_s", "delay_ticks", "residual_lag_s", "transport_ticks")  # preview auto
PROGRESS_EVERY = 100_000
@dataclass
class Mismatch:
    index: int              # row in the log
    tick: int
    running_index: int      # 0 = first RUNNING tick
    t_s: float              # seconds since the first RUNNING tick
    fields: dict[str, tuple[float, float]]   # name → (logged, recomputed)
    after_gap: bool         # a jump in `tick` lies within the controller's delay before it

    def describe(self) -> str:
        parts = []
        for name, (logged, again) in self.fields.items():
            if name == "flags":
                parts.append(f"flags logged 0x{int(logged):02x}, recomputed 0x{int(again):02x} "
                             f"(controller bits 0x{CONTROLLER_FLAGS:02x})")
            else:
                parts.append(f"{name} logged {logged!r}, recomputed {again!r} "
                             f"(differs by {again - logged:.3g})" if math.isfinite(again - logged)
                             else f"{name} logged {logged!r}, recomputed {again!r}")
        text = (f"first difference at tick {self.tick} (RUNNING tick #{self.running_index}, "
                f"t = {self.t_s:.3f} s): " + "; ".join(parts))
        if self.after_gap:
            text += (". A jump in `tick` comes just before it: skipped deadlines replay fine, so records "
                     "the log writer dropped are the likely cause (the log cannot tell the two apart)")
        return text


@dataclass
class VerifyResult:
    checked: int
    differing: int
    mismatch: Mismatch | None
    mode: str
    notes: list[str] = field(default_factory=list)
    unverifiable: str | None = None             # why the log cannot be re-run on its own
    stream: Any = None                          # verify_stream.StreamCheck of a streamed reference
    continued_from: str | None = None           # the file whose final controller state this one continues
    final_state: Any = field(default=None, repr=False)     # the mode's state after the last tick
    lag_checked: bool = False                   # the /bowdend/preview estimate was re-run and compared too

    @property
    def ok(self) -> bool:
        return self.mismatch is None and self.unverifiable is None and not (self.stream and self.stream.differing)

    def describe(self) -> str:
        if self.unverifiable:
            return f"verify: CANNOT VERIFY: {self.unverifiable}"
        if self.checked == 0:
            return "verify: nothing to verify (the log has no RUNNING tick)"
        stream = f"\n{self.stream.describe()}" if self.stream else ""
        if self.mismatch is None:
            cont = f", continuing the controller state of {self.continued_from}" if self.continued_from else ""
            lag = ", the lag estimate and the preview" if self.lag_checked else ""
            return (f"verify: OK, {self.checked} RUNNING ticks re-run ({self.mode}{cont}): command, error, "
                    f"estimates{lag} and controller flags identical bit for bit" + stream)
        return (f"verify: FAILED, {self.differing} of {self.checked} RUNNING ticks differ; "
                + self.mismatch.describe() + stream)

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"ok": self.ok, "checked": self.checked, "differing": self.differing,
                             "mode": self.mode, "notes": self.notes, "unverifiable": self.unverifiable,
                             "continued_from": self.continued_from}
        if self.stream is not None:
            d["stream"] = {"checked": self.stream.checked, "setpoints": self.stream.setpoints,
                           "differing": self.stream.differing, "first_difference": self.stream.first}
        if self.mismatch is not None:
            m = self.mismatch
            d["first_difference"] = {"tick": m.tick, "running_index": m.running_index, "t_s": m.t_s,
                                     "after_gap": m.after_gap,
                                     "fields": {k: {"logged": a, "recomputed": b} for k, (a, b) in m.fields.items()}}
        return d


def recompute(controller: modes.Controller, state: Any, reference: list[float],
              target: list[float], target_velocity: list[float], joint: list[float], fresh: list[bool],
              progress: Callable[[int, int], None] | None = None, tension: list[float] | None = None,
              motor: list[float] | None = None, motor_fresh: list[bool] | None = None,
              switch: list[float] | None = None, lags: list[tuple[float, ...]] | None = None,
              ) -> tuple[list[float], list[float], list[tuple[float, float, float]], list[int], Any]:
    """Feed logged inputs through the mode's ``step`` from ``state``: (commands, errors,
    logged estimates (m, c_r, c_l) after each step, flags, final state), the estimates
    through the same ``controller.estimates`` the daemon logs. ``tension``: the input of
    the tension feedforward per tick (None: 0, no sensor used); ``motor``, ``motor_fresh``,
    ``switch``: the lag estimate's input and the switch velocity (/bowdend/preview; None: not
    fed). ``lags``, when given, gets per tick (preview used, τ̂, D, residual, transport) of the online
    estimate. ``progress(done, total)`` is called every PROGRESS_EVERY ticks."""
    step, estimates, params, Input = controller.step, controller.estimates, controller.params, ad.ControllerInput
    commands: list[float] = []
    errors: list[float] = []
    est: list[tuple[float, float, float]] = []
    flags: list[int] = []
    total = len(reference)
    nan = math.nan
    tensions = tension if tension is not None else [0.0] * total
    motors = motor if motor is not None else [nan] * total
    mfresh = motor_fresh if motor_fresh is not None else [False] * total
    switches = switch if switch is not None else [nan] * total
    horizon, lag_of = controller.horizon, controller.lag
    if lags is None or horizon is None:
        lag_of = None           # nothing to collect (no /bowdend/preview) or nothing estimated
    for i, (r, tg, tv, j, f, tn, m, mf, sv) in enumerate(zip(reference, target, target_velocity, joint, fresh,
                                                                  tensions, motors, mfresh, switches)):
        if progress is not None and i % PROGRESS_EVERY == 0:
            progress(i, total)
        preview = horizon(state)[0] if lag_of is not None and horizon is not None else nan
        state, out = step(params, state, Input(r, tg, tv, j, f, tn, m, mf, sv))
        commands.append(out.command)
        errors.append(out.error)
        est.append(estimates(state))
        flags.append(out.flags)
        if lag_of is not None and lags is not None:
            lag_s, n, d, residual = lag_of(state)   # type: ignore[misc]
            lags.append((preview, lag_s, d, residual, float(n)))
    return commands, errors, est, flags, state


def _axis(table: TickTable) -> dict[str, str]:
    """The channel readers' ``axis`` argument for the table's axis (none for a one-axis log)."""
    name = axis_of(table)
    return {} if name is None else {"axis": name}


def preview_input(table: TickTable, ticks: np.ndarray) -> dict[str, list[float]] | None:
    """The /bowdend/preview columns at each of ``ticks`` (NaN where a tick has no row), None
    when the log has no such channel (a fixed preview without the #18 switch: nothing to feed)."""
    from bowdend.log.channels import read_preview
    rows = read_preview(table.path, **_axis(table)) if table.path else np.zeros(0)
    if not len(rows):
        return None
    index = {t: i for i, t in enumerate(rows["tick"].astype(np.int64).tolist())}
    pick = [index.get(t, -1) for t in ticks.tolist()]
    out = {}
    for name in ("preview_s", "switch_velocity") + LAG_COMPARED[1:]:
        col = rows[name].astype(np.float64).tolist()
        out[name] = [col[i] if i >= 0 else math.nan for i in pick]
    return out


def tension_input(table: TickTable, ticks: np.ndarray, result: "VerifyResult") -> list[float]:
    """The tension the controller was given at each of ``ticks``: the /bowdend/tension row of
    the same tick, 0.0 where the sensor had no value yet (logged NaN), as the daemon feeds it."""
    from bowdend.log.channels import read_tension
    rows = read_tension(table.path, **_axis(table)) if table.path else np.zeros(0)
    by_tick = dict(zip(rows["tick"].astype(np.int64).tolist(), rows["tension"].tolist())) if len(rows) else {}
    missing = 0
    out = []
    for t in ticks.tolist():
        v = by_tick.get(t)
        if v is None:
            missing += 1
            v = math.nan
        out.append(v if math.isfinite(v) else 0.0)
    if missing:
        result.notes.append(f"{missing} RUNNING ticks have no /bowdend/tension row (taken as 0 N): the "
                            "tension feedforward of those ticks cannot be re-run")
    return out


def controller_changes(events: list[Any], meta: Mapping[str, str]) -> list[tuple[int, modes.Controller]]:
    """(tick, controller) of each run-time change of the controller (its /bowdend/event
    detail carries the resolved parameters, as the metadata does at start)."""
    last: dict[int, Any] = {}           # several sets at one tick: the last one's controller is what ran
    for ev in events:
        if isinstance(ev.detail, dict) and ev.detail.get("controller"):
            last[int(ev.tick)] = ev.detail
    return [(tick, controller_from_metadata({**meta, **detail})) for tick, detail in sorted(last.items())]


def starts_mid_run(table: TickTable) -> bool:
    """The log's first record is a RUNNING tick: a rotated part, or a file whose head was lost."""
    return len(table) > 0 and int(table["phase"][0]) == int(Phase.RUNNING)


def initial_command(table: TickTable, meta: Mapping[str, str], first: int) -> float:
    """Where the daemon started the controller: the command it held while enabling (the
    record before the first RUNNING one; ``initial_command: hold`` in the metadata), or,
    in logs written before that, the motor position at the first RUNNING tick."""
    if meta.get("initial_command") == "hold" and first > 0:
        return float(table["command"][first - 1])
    return float(table["motor_position"][first])


def verify(table: TickTable, params: ad.ControllerParams | modes.Controller | None = None,
           progress: Callable[[int, int], None] | None = None,
           state: Any = None, continued_from: str | None = None) -> VerifyResult:
    """Re-run every RUNNING tick of ``table`` and compare with what was logged.

    ``params``: the controller to re-run (a ``modes.Controller``, or the ``ControllerParams``
    of a backlash mode without feedback); default: rebuilt from the log's metadata.
    ``state``: the controller state at the end of the previous part of the same run (a log
    rotated into several files); without it a log that starts mid-run cannot be verified."""
    meta = metadata_of(table)
    if params is None:
        controller = controller_from_metadata(meta)
        label = mode_label(meta)
    elif isinstance(params, modes.Controller):
        controller = params
        label = controller.mode + ("+fb" if controller.feedback.active else "")
    else:
        controller = modes.adaptive_family(params, fbk.OFF)
        label = controller.mode
    run = np.flatnonzero(table["phase"] == Phase.RUNNING)
    result = VerifyResult(len(run), 0, None, label, continued_from=continued_from)
    if state is None and starts_mid_run(table):
        result.checked = 0
        result.unverifiable = ("the log starts mid-run (its first record is a RUNNING tick: a rotated part, "
                               "or its beginning is lost): the controller state at its start is the end of "
                               "the previous part; verify the parts in order (bowdend replay PART --verify "
                               "chains through the earlier parts found beside it)")
        return result
    if not len(run):
        result.final_state = state
        return result
    if np.any(np.diff(run) != 1):
        result.notes.append("RUNNING ticks are not one contiguous block of records")
    col = {name: table[name][run] for name in ("reference", "target", "target_velocity", "joint_position",
                                               "command", "error", "m", "c_r", "c_l", "flags", "tick")}
    pv = preview_input(table, col["tick"].astype(np.int64))
    lost = np.isnan(np.array(pv["preview_s"], dtype=np.float64)) if pv is not None else None   # no row
    if pv is not None and lost is not None and lost[-1]:
        # a log cut short (a crash, a damaged tail) can end with ticks whose /bowdend/preview row
        # was in the chunk that was lost: what the switch used there is unknown, so they are left out
        have = np.flatnonzero(~lost)
        keep = int(have[-1]) + 1 if len(have) else 0
        result.notes.append(f"the last {len(run) - keep} RUNNING ticks have no /bowdend/preview row (the log "
                            "was cut there): not checked")
        run = run[:keep]
        col = {k: v[:keep] for k, v in col.items()}
        pv = {k: v[:keep] for k, v in pv.items()}
        lost = lost[:keep]
        result.checked = keep
        if not keep:
            result.final_state = state
            return result
    fresh = ((col["flags"] & int(Flag.STALE_JOINT)) == 0).tolist()
    if state is None:
        state = controller.initial_state(controller.params, initial_command(table, meta, int(run[0])))
    tension = (tension_input(table, col["tick"].astype(np.int64), result)
               if getattr(controller.params, "tension_gain", 0.0) else None)
    ticks_all = col["tick"].astype(np.int64)
    # Changes made at run time (bowdend set): from their tick on, the controller they made.
    bounds: list[tuple[int, modes.Controller]] = [(0, controller)]
    from bowdend.log.channels import read_events, read_setpoints
    events = events_for(read_events(table.path), axis_of(table)) if table.path else []     # this axis's
    for tick, changed in controller_changes(events, meta):
        i = int(np.searchsorted(ticks_all, tick))
        if i == 0:
            bounds[0] = (0, changed)        # changed before tracking began: it ran from the start
        elif i < len(run):
            bounds.append((i, changed))
    if len(bounds) > 1:
        result.notes.append(f"{len(bounds) - 1} controller change(s) at run time re-run from the log's events")
    commands, errors, flags = [], [], []
    est: list[tuple[float, float, float]] = []
    motor = table["motor_position"][run].tolist()          # the lag estimate's input (Eqn 14)
    motor_fresh = ((col["flags"] & int(Flag.STALE_MOTOR)) == 0).tolist()
    lags: list[tuple[float, ...]] | None = [] if pv is not None else None
    inputs = (col["reference"].tolist(), col["target"].tolist(), col["target_velocity"].tolist(),
              col["joint_position"].tolist(), fresh, tension, motor, motor_fresh,
              pv["switch_velocity"] if pv is not None else None)
    for n, (lo, ctl) in enumerate(bounds):
        hi = bounds[n + 1][0] if n + 1 < len(bounds) else len(run)
        r, tg, tv, j, f, tn, mo, mf, sv = (x[lo:hi] if x is not None else None for x in inputs)
        c, er, es, fl, state = recompute(ctl, modes.carry_state(ctl, state), r, tg, tv, j, f, progress, tn,
                                         mo, mf, sv, lags)
        commands += c
        errors += er
        est += es
        flags += fl
    result.final_state = state
    if events:
        from bowdend.analysis import verify_stream
        result.stream = verify_stream.check(table, events, read_setpoints(table.path, **_axis(table)))
    e = np.array(est, dtype=np.float64).reshape(-1, 3)
    again = {"command": np.array(commands, dtype=np.float64), "error": np.array(errors, dtype=np.float64),
             "m": e[:, 0], "c_r": e[:, 1], "c_l": e[:, 2]}
    if pv is not None and lags is not None and len(lags) == len(run):
        # the online lag estimate, and the preview it gave each tick, re-run too (#18)
        lg = np.array(lags, dtype=np.float64).reshape(-1, len(LAG_COMPARED))
        for k, name in enumerate(LAG_COMPARED):
            again[name] = lg[:, k]
            col[name] = np.array(pv[name], dtype=np.float64)
        result.lag_checked = True
    bad = np.zeros(len(run), dtype=bool)
    for name, values in again.items():
        bad |= values.view(np.int64) != np.ascontiguousarray(col[name], dtype=np.float64).view(np.int64)
    logged_flags = col["flags"].astype(np.int64) & CONTROLLER_FLAGS
    bad |= logged_flags != np.array(flags, dtype=np.int64)
    if lost is not None:
        if lost.any():
            # a tick whose /bowdend/preview row the writer dropped (a full queue): its switch velocity
            # is unknown, so it is not compared; a difference after it is most likely its consequence
            bad &= ~lost
            result.notes.append(f"{int(lost.sum())} RUNNING ticks have no /bowdend/preview row (dropped by the "
                                "log writer): not compared; a difference after one of them may be its consequence")
    result.differing = int(np.sum(bad))
    if result.differing:
        i = int(np.argmax(bad))
        diff: dict[str, tuple[float, float]] = {}
        for name, values in again.items():
            a, b = float(col[name][i]), float(values[i])
            if not same(a, b):
                diff[name] = (a, b)
        if logged_flags[i] != flags[i]:
            diff["flags"] = (float(logged_flags[i]), float(flags[i]))
        ticks = col["tick"].astype(np.int64)
        lo = max(0, i - controller.delay_ticks - 1)
        gap = bool(np.any(np.diff(ticks[lo:i + 1]) > 1))
        period = period_s(table)
        result.mismatch = Mismatch(int(run[i]), int(ticks[i]), i, float(ticks[i] - ticks[0]) * period, diff, gap)
    return result
