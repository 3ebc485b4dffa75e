"""`bowdend identify`: fit the backlash (m, c_r, c_l) and the delays from a log.

Model (docs/control.md, Eqn 2), in the log's own frames (joint-side rad, the motor zero
aligned to the joint at start, as the controller sees them)::

    motor(k) ≈ command(k − d_m)                 d_m: command → motor sample, in ticks,
                                                     = transport ticks + the drive's lag
    joint(k) ≈ m · B(motor(k − d_j); c_r, c_l)  B: the play operator of Eqn 2,
                                                     d_j: motor → joint (cable compliance)

Both delays are fractional (linear interpolation). Each is fitted with
``scipy.optimize.least_squares`` after a coarse scan over whole ticks; the backlash
fit starts from the band the data itself shows (with Eqn 2, v − u/m stays within
[c_l, c_r]). The YAML printed is what to paste into a rig config:
``controller.initial`` = the fitted (m, c_r, c_l) and ``controller.preview_s`` =
d_m − transport_ticks, the drive's position-loop lag (docs/configuration.md: preview_s).

`bowdend identify --model hysteresis` fits instead the Su/Do asymmetric hysteresis
model that ``controller.mode: hysteresis`` inverts (``control.hysteresis``:
joint(k) ≈ w(motor(k − L)), validity enforced) and prints ``controller.hysteresis``
with the same drive fit's ``preview_s``.

A log of several axes (an ``axes:`` config) is fitted axis by axis and printed as the
config's ``axes:`` list, each fit under its axis's ``name`` (JSON: ``axes``, one object per
axis); ``--axis NAME`` fits that one only.

`bowdend identify --live -c RIG.yaml` first drives a slow triangular sweep on the
rig with the controller off (mode none, feedback off) and logs it, then fits that log.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bowdend.analysis.identify_fit import (  # noqa: F401 - the fitting maths, re-exported
    MAX_FIT_SAMPLES,
    count_reversals,
    delayed,
    drive_response,
    fit_backlash,
    fit_motor_delay,
    lag_tau,
    play,
    quantum,
)
from bowdend.analysis.axes import axis_config, axis_of
from bowdend.commands import plain_text
from bowdend.errors import UsageError
from bowdend.log.reader import TickTable
from bowdend.log.schema import Flag, Phase

MAX_DELAY_S = 0.1          # delays beyond this are not searched
SWEEP_FREQUENCY = 0.2      # Hz, --live default: 0.2 rad at 0.2 Hz is 0.16 rad/s
SWEEP_PERIODS = 3.0


@dataclass(frozen=True)
class Identification:
    m: float
    c_r: float
    c_l: float
    joint_delay_s: float         # motor → joint
    motor_delay_s: float         # command → motor sample: pure delay (transport included) ...
    drive_tau_s: float           # ... then a first-order lag (the drive's position loop)
    transport_ticks: int
    preview_s: float             # motor_delay_s − transport_ticks · period, ≥ 0
    period_s: float
    ticks: int                   # samples used
    reversals: int
    joint_rms: float             # RMS residual of the backlash fit, rad
    motor_rms: float             # RMS residual of the delay fit, rad
    joint_quantum: float         # encoder step seen in the log (0: not quantised)
    motor_quantum: float
    skipped_deadlines: int = 0   # in the fitted span (they bias the lags by their share of ticks)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def yaml(self, source: str = "") -> str:
        T = self.period_s
        lines = [
            f"# bowdend identify {source}: {self.ticks} RUNNING ticks ({self.ticks * T:.1f} s), {self.reversals} "
            f"reversals, {self.skipped_deadlines} skipped deadlines",
            f"# joint = m * B(motor delayed {self.joint_delay_s * 1e3:.2f} ms): RMS residual {self.joint_rms:.2e} rad"
            + (f" (joint encoder step {self.joint_quantum:.2e} rad)" if self.joint_quantum else ""),
            f"# command -> motor: delay {self.motor_delay_s * 1e3:.2f} ms ({self.transport_ticks} transport ticks = "
            f"{self.transport_ticks * T * 1e3:.1f} ms) + lag tau {self.drive_tau_s * 1e3:.2f} ms "
            f"(RMS residual {self.motor_rms:.2e} rad)",
            "# preview_s = the drive's lag beyond the transport ticks = tau + delay - transport",
            "# c_r, c_l: in the logged motor frame (motor zero aligned to the joint at start), as the",
            f"# controller uses them; band width c_r - c_l = {self.c_r - self.c_l:.4f} rad",
        ]
        if self.joint_rms > 0.05 * max(self.c_r - self.c_l, 1e-9):
            share = self.joint_rms / (self.c_r - self.c_l)
            lines.append(f"# WARNING: the residual is {share:.0%} of the band: the plant "
                         "changed during the log (bend?) or is far from Eqn 2; fit a sweep at one configuration")
        lines += [
            "controller:",
            f"  initial: {{m: {self.m:.4f}, c_r: {self.c_r:.5f}, c_l: {self.c_l:.5f}}}",
            f"  preview_s: {self.preview_s:.4f}",
        ]
        return "\n".join(lines)


# --- the log's columns ------------------------------------------------------------------

def skipped_deadlines(table: TickTable, rows: np.ndarray) -> int:
    t = table["tick"][rows].astype(np.int64)
    return int(np.sum(np.diff(t) - 1)) if len(t) > 1 else 0


def transport_ticks_of(table: TickTable) -> int:
    """controller.transport_ticks of the log's config (2, the default, if unreadable)."""
    from bowdend import config
    text = table.metadata.get("bowdend", {}).get("config")
    if text:
        try:
            return axis_config(config.parse(text, "<log>"), axis_of(table)).controller.transport_ticks
        except Exception:  # noqa: BLE001 - a config of another version: fall back to the default
            pass
    return 2


def _running_columns(table: TickTable, period_s: float | None
                     ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(period, RUNNING rows, command, motor, joint) of a log (UsageError if it cannot be fitted).

    Fitted per executed tick (record), not per deadline: the samples read at a tick are the
    ones latched on the previous tick's SYNC, so the transport delay counts executed ticks.
    Skipped deadlines (a few % on a loaded host) then bias the lags by that fraction."""
    from bowdend.analysis.verify import period_s as log_period
    T = period_s or log_period(table)
    run = np.flatnonzero(table["phase"] == Phase.RUNNING)
    if len(run) < 100:
        raise UsageError(f"{table.path}: {len(run)} RUNNING ticks: too few to identify the plant")
    command, motor, joint = (table[name][run].astype(np.float64)
                             for name in ("command", "motor_position", "joint_position"))
    finite = np.isfinite(motor) & np.isfinite(joint)
    if not np.all(finite):
        raise UsageError(f"{table.path}: motor or joint position missing in RUNNING ticks: cannot identify")
    return T, run, command, motor, joint


def _need_reversals(table: TickTable, motor: np.ndarray, band: float) -> int:
    threshold = max(1.2 * band, 10.0 * quantum(motor), 1e-3)
    reversals = count_reversals(motor, threshold)
    if reversals < 2:
        raise UsageError(f"{table.path}: the motor reverses {reversals} time(s) by more than {threshold:.3g} rad: "
                         "identification needs motion through the gap in both directions "
                         "(record a sweep: bowdend identify --live)")
    return reversals


def _drive(table: TickTable, run: np.ndarray, command: np.ndarray, motor: np.ndarray,
           T: float) -> tuple[float, float, float, int, float]:
    """(motor delay s, drive τ s, RMS residual, transport ticks, preview_s) of command → motor."""
    fresh = (table["flags"][run] & int(Flag.STALE_MOTOR)) == 0     # a stale sample is an older one
    d_m, a, motor_rms = fit_motor_delay(command, motor, 20.0, fresh)
    tau = lag_tau(a, T)
    transport = transport_ticks_of(table)
    return d_m * T, tau, motor_rms, transport, max(0.0, tau + (d_m - transport) * T)


def identify(table: TickTable, period_s: float | None = None) -> Identification:
    """Fit the plant to the RUNNING ticks of a log (UsageError if it cannot be done)."""
    T, run, command, motor, joint = _running_columns(table, period_s)
    max_delay = MAX_DELAY_S / T
    m, c_r, c_l, d_j, joint_rms = fit_backlash(motor, joint, max_delay)
    reversals = _need_reversals(table, motor, c_r - c_l)
    motor_delay, tau, motor_rms, transport, preview = _drive(table, run, command, motor, T)
    return Identification(m=m, c_r=c_r, c_l=c_l, joint_delay_s=d_j * T, motor_delay_s=motor_delay, drive_tau_s=tau,
                          transport_ticks=transport, preview_s=preview, period_s=T,
                          ticks=len(motor), skipped_deadlines=skipped_deadlines(table, run), reversals=reversals,
                          joint_rms=joint_rms, motor_rms=motor_rms,
                          joint_quantum=quantum(joint), motor_quantum=quantum(motor))


HYSTERESIS_KEYS = ("alpha_up", "c_up", "b_up", "alpha_dn", "c_dn", "b_dn")


@dataclass(frozen=True)
class HysteresisIdentification:
    """The Su/Do model of ``controller.mode: hysteresis`` fitted to a log, and the drive's lag."""
    model: Any                   # control.hysteresis.HysteresisModel
    v_span: float                # max |motor| of the fit: the model is valid for |v| ≤ v_span
    motor_delay_s: float
    drive_tau_s: float
    transport_ticks: int
    preview_s: float
    period_s: float
    ticks: int
    reversals: int
    motor_rms: float
    joint_quantum: float
    skipped_deadlines: int = 0

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = {k: getattr(self.model, k) for k in (*HYSTERESIS_KEYS, "lag_s", "rms")}
        d["asymptotes"] = dict(zip(("m", "c_r", "c_l"), self.model.asymptotes()))
        d["sharpness"] = list(self.model.sharpness(self.v_span))
        d["violations"] = self.model.violations(self.v_span)
        return d

    def yaml(self, source: str = "") -> str:
        """What to paste into a rig config: ``controller.mode``, ``controller.hysteresis``
        (exactly the keys the mode reads, full precision) and ``controller.preview_s``."""
        h, T = self.model, self.period_s
        m, c_r, c_l = h.asymptotes()
        r_up, r_dn = h.sharpness(self.v_span)
        lines = [
            f"# bowdend identify --model hysteresis {source}: {self.ticks} RUNNING ticks ({self.ticks * T:.1f} s), "
            f"{self.reversals} reversals, {self.skipped_deadlines} skipped deadlines",
            f"# joint = w(motor delayed {h.lag_s * 1e3:.1f} ms), Su/Do asymmetric hysteresis: RMS residual "
            f"{h.rms:.2e} rad" + (f" (joint encoder step {self.joint_quantum:.2e} rad)" if self.joint_quantum else ""),
            f"# asymptotes (equivalent backlash): m={m:.4f} c_r={c_r:+.5f} c_l={c_l:+.5f} rad; corner sharpness "
            f"r_up={r_up:.3f} r_dn={r_dn:.3f} (valid <= 1 for |motor| <= {self.v_span:.3f} rad)",
            f"# command -> motor: delay {self.motor_delay_s * 1e3:.2f} ms ({self.transport_ticks} transport ticks) "
            f"+ lag tau {self.drive_tau_s * 1e3:.2f} ms (RMS residual {self.motor_rms:.2e} rad)",
        ]
        bad = h.violations(self.v_span)
        if bad:
            lines.append("# WARNING: " + "; ".join(bad))
        lines += [
            "controller:",
            "  mode: hysteresis",
            "  hysteresis: {" + ", ".join(f"{k}: {getattr(h, k)!r}" for k in HYSTERESIS_KEYS) + "}",
            f"  preview_s: {self.preview_s:.4f}",
        ]
        return "\n".join(lines)


def identify_hysteresis_log(table: TickTable, period_s: float | None = None) -> HysteresisIdentification:
    """Fit the Su/Do model (``control.hysteresis.identify_hysteresis``) to motor → joint of the
    RUNNING ticks, and the drive (command → motor) as ``identify`` does."""
    from bowdend.control.hysteresis import identify_hysteresis
    T, run, command, motor, joint = _running_columns(table, period_s)
    try:
        model = identify_hysteresis(motor, joint, T)
    except ValueError as exc:
        raise UsageError(f"{table.path}: {exc}") from None
    _, c_r, c_l = model.asymptotes()
    reversals = _need_reversals(table, motor, c_r - c_l)
    motor_delay, tau, motor_rms, transport, preview = _drive(table, run, command, motor, T)
    return HysteresisIdentification(model=model, v_span=float(np.max(np.abs(motor))), motor_delay_s=motor_delay,
                                    drive_tau_s=tau, transport_ticks=transport, preview_s=preview, period_s=T,
                                    ticks=len(motor), reversals=reversals, motor_rms=motor_rms,
                                    joint_quantum=quantum(joint), skipped_deadlines=skipped_deadlines(table, run))


# --- command line -----------------------------------------------------------------------

def read_log(path: str | Path, axis: str | None = None) -> TickTable:
    """The log (one axis of it: ``axis`` None is the first); its reader warnings (truncation,
    damage) go to stderr."""
    from bowdend.log.load import load
    table, notes = load(path, axis=axis)
    for note in notes:
        print(f"bowdend: warning: {note}", file=sys.stderr)
    return table


def sweep(cfg: Any, log_path: str | Path, frequency: float = SWEEP_FREQUENCY, amplitude: float | None = None,
          duration: float | None = None, attach: Any = None) -> Any:
    """Drive the slow triangular sweep identification needs (controller off: mode none) on
    the rig of ``cfg`` through ``runner.run`` and log it to ``log_path``; the RunResult.
    Shared by ``identify --live`` and the benches that identify their own rig."""
    from bowdend import config
    from bowdend.runtime import runner
    ref = ["reference.kind=triangle", f"reference.frequency={frequency}"]
    if amplitude is not None:
        ref.append(f"reference.amplitude={amplitude}")
    if getattr(cfg, "multi", False):     # each axis has its own reference: every axis sweeps
        ref = [f"axis.{ax.name}.{s}" for ax in cfg.axes for s in ref]
    sets = ["controller.mode=none", "controller.feedback={kp: 0, ki: 0, kd: 0}", *ref]
    cfg = config.override(cfg, sets)
    duration = duration if duration is not None else SWEEP_PERIODS / frequency
    print(f"bowdend identify: sweeping {cfg.reference.amplitude} rad at {frequency} Hz (triangle, "
          f"controller off) for {duration:g} s, log {log_path}", file=sys.stderr)
    return runner.run(cfg, duration=duration, log_path=log_path, attach=attach)


def _live(args: argparse.Namespace) -> tuple[Path, int]:
    from bowdend import config
    from bowdend.commands import install_signals
    cfg = config.load(args.config)
    if args.set:
        cfg = config.override(cfg, args.set)
    from bowdend.runtime.daemon import expand_log_path
    log_path = expand_log_path(args.log or "logs/bowdend-identify-{time}.mcap")
    log_path.parent.mkdir(parents=True, exist_ok=True)
    result = sweep(cfg, log_path, args.frequency, args.amplitude, args.duration,
                   attach=lambda d: install_signals(d.request_stop))
    if result.fault:
        print(f"bowdend identify: the sweep ended on a fault: {result.fault}", file=sys.stderr)
    return log_path, result.exit_code


def cmd_identify(args: argparse.Namespace) -> int:
    from bowdend.extras import require
    require("scipy", "analysis", "identify")    # before a sweep moves the rig, not after it
    code = 0
    if args.live:
        if args.file:
            raise UsageError("identify --live records its own log: give -c CONFIG, not a FILE")
        path, code = _live(args)
    else:
        if not args.file:
            raise UsageError("identify needs a log FILE (or --live -c CONFIG to record a sweep)")
        if args.set or args.config:
            raise UsageError("-c/--set only apply to identify --live")
        path = Path(args.file)
    from bowdend.analysis.axes import is_multi, names
    fits = []
    for name in names(path, args.axis):
        table = read_log(path, name)
        try:
            ident = identify_hysteresis_log(table) if args.model == "hysteresis" else identify(table)
        except UsageError as exc:
            raise UsageError(f"axis {name}: {exc}" if is_multi(table) else str(exc)) from None
        fits.append((name if is_multi(table) else None, ident))
    if fits[0][0] is None:          # a one-axis log: as it always was
        ident = fits[0][1]
        print(json.dumps({"file": str(path), **ident.as_dict()}, indent=2) if args.json else ident.yaml(str(path)))
    elif args.json:
        print(json.dumps({"file": str(path), "axes": [{"axis": n, **i.as_dict()} for n, i in fits]}, indent=2))
    else:
        print(axes_yaml([(str(n), i.yaml(f"{path} --axis {n}")) for n, i in fits]))
    return code


def axes_yaml(blocks: list[tuple[str, str]]) -> str:
    """The fits of several axes as the ``axes:`` list of a config (each axis's block, comments
    included, under its ``name``), so each pastes where that axis is configured."""
    lines = ["axes:"]
    for name, text in blocks:
        lines.append(f"  - name: {name}")
        lines += [f"    {line}" for line in text.splitlines()]
    return "\n".join(lines)


def register(sub: Any) -> None:
    p = sub.add_parser("identify", help="fit the backlash m, c_r, c_l (or the hysteresis model) and the delays "
                                        "from a log",
                       description=plain_text(__doc__), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", nargs="?", help="MCAP log of a run with motion through the gap in both directions")
    p.add_argument("--json", action="store_true", help="print the fit as JSON instead of YAML")
    p.add_argument("--axis", metavar="NAME", help="a log of several axes (axes: config): fit only this axis "
                   "(default: every axis, printed as the axes: list)")
    p.add_argument("--model", choices=("backlash", "hysteresis"), default="backlash",
                   help="backlash: m, c_r, c_l of controller.initial (default); hysteresis: the Su/Do model of "
                        "controller.mode hysteresis (controller.hysteresis)")
    p.add_argument("--live", action="store_true", help="drive a slow triangular sweep on the rig, log it, fit it")
    p.add_argument("-c", "--config", help="--live: rig config (default: the embedded simulated rig)")
    p.add_argument("--duration", type=float, help=f"--live: seconds of sweep (default {SWEEP_PERIODS:g} periods)")
    p.add_argument("--frequency", type=float, default=SWEEP_FREQUENCY, help="--live: sweep frequency, Hz")
    p.add_argument("--amplitude", type=float, help="--live: sweep amplitude, rad (default: reference.amplitude)")
    p.add_argument("--log", help="--live: where to save the sweep log ({time} is expanded)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="--live: config override")
    p.set_defaults(func=cmd_identify)
