"""What-if runs: close the loop offline on a plant model with changed settings.

``bowdend replay LOG --set controller.gamma=0.2 --plant fit|sim`` runs the same
controller code (``adaptive.step``, with the daemon's reference, preview and rate
limit) against

- ``fit``: the plant identified from the log itself (``bowdend.analysis.identify``: the
  drive as delay + first-order lag from command to motor, docs/control.md, Eqn 2 backlash with a
  motor → joint delay, the encoder steps seen in the log), or
- ``sim``: the simulated rig's plant (``drivers.sim.plant``) of the log's config
  (``sim.plant``; ``--set sim.plant.…`` changes it too), with the rig's timing:
  the encoders are sampled on SYNC *before* the plant is stepped, so a command sent
  at tick k is first seen in the samples read at tick k + 2, and the rig's encoder
  resolution and float32 CAN fields.

Each run is done twice, with the logged settings and with the changed ones, so the
report separates the model's own error (logged vs model, same settings) from the
effect of the change (model, logged vs changed settings). Skipped deadlines, stale
samples and faults are not simulated: every tick is on time.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from bowdend.runtime import build, refsource, trajfile
from bowdend import config
from bowdend.control import adaptive as ad
from bowdend.control import metrics
from bowdend.errors import UsageError
from bowdend.log.reader import TickTable
from bowdend.log.schema import FIELD_NAMES, Flag, Phase
from bowdend.analysis.axes import axis_of, logged_config
from bowdend.analysis.verify import metadata_of, params_from_metadata, period_s

_F32 = struct.Struct("<f")


def _f32(x: float) -> float:
    return _F32.unpack(_F32.pack(x))[0]


@dataclass
class WhatIf:
    table: TickTable          # the model run with the changed settings (same columns as a log)
    baseline: TickTable       # the model run with the logged settings
    label: str
    report: dict[str, Any]


class _SimPlant:
    """drivers.sim.plant with the simulated rig's sampling, quantisation and CAN float32 fields."""

    def __init__(self, cfg: config.Config, ticks_before: int) -> None:
        from bowdend.drivers.sim import plant as plant_mod
        try:
            self.params = plant_mod.params_from_mapping(cfg.sim.plant)
        except ValueError as exc:
            raise UsageError(f"sim.plant: {exc}") from None
        self.mod = plant_mod
        self.dt = cfg.period_s
        # As the rig: at rest at 0 from t = 0, stepped on every SYNC before tracking starts
        # (the drive holds where it is), so the bend schedule and the plant state match it.
        self.state = self.latched = plant_mod.initial_state(self.params, 0.0)
        for _ in range(ticks_before):
            self.latched = self.state
            self.state = plant_mod.step(self.params, self.state, self.state.motor, self.dt)
        self.rpt = cfg.motor.rad_per_turn
        self.cpt = cfg.sim.motor_counts_per_turn
        self.cpr = cfg.joint.counts_per_rev
        self.sign = cfg.joint.sign
        self.joint_scale = self.sign * 2.0 * math.pi / self.cpr
        self.joint_offset = cfg.joint.offset_rad
        self.motor_offset = 0.0
        self.describe = {"kind": self.params.kind, **{k: v for k, v in asdict(self.params).items() if k != "kind"}}

    def _motor(self, x: float) -> float:
        return round(x / self.rpt * self.cpt) / self.cpt * self.rpt + self.motor_offset

    def _joint(self, y: float) -> float:
        return round(self.sign * y * self.cpr / (2.0 * math.pi)) * self.joint_scale + self.joint_offset

    def start(self) -> tuple[float, float]:
        """(motor, joint) as read when tracking starts; aligns the motor zero to the joint like the daemon."""
        joint = self._joint(self.latched.joint)
        self.motor_offset += joint - self._motor(self.latched.motor)
        return self._motor(self.latched.motor), joint

    def read(self) -> tuple[float, float]:
        return self._motor(self.latched.motor), self._joint(self.latched.joint)

    def sync(self, command: float) -> None:
        """The SYNC after a tick's command: latch the samples, then step with the command."""
        self.latched = self.state
        drive = _f32((command - self.motor_offset) / self.rpt) * self.rpt
        self.state = self.mod.step(self.params, self.state, drive, self.dt)


class _FitPlant:
    """The identified plant: command → delay + lag → motor; Eqn 2 backlash; motor → joint delay."""

    def __init__(self, ident: Any, motor0: float, joint0: float, period: float) -> None:
        self.ident = ident
        self.d_m = max(1.0, ident.motor_delay_s / period)      # the command of tick k is not seen at tick k
        self.a = 1.0 if ident.drive_tau_s <= 0.0 else -math.expm1(-period / ident.drive_tau_s)
        self.d_j = ident.joint_delay_s / period
        self.m, self.c_r, self.c_l = ident.m, ident.c_r, ident.c_l
        self.qm, self.qj = ident.motor_quantum, ident.joint_quantum
        self.x0 = motor0
        self.commands: list[float] = []
        self.xs: list[float] = []
        self.x = motor0
        self.z = min(max(joint0 / self.m, motor0 - self.c_r), motor0 - self.c_l)
        self.joint0 = joint0
        self.describe = {"kind": "fit", **ident.as_dict()}

    @staticmethod
    def _at(hist: list[float], pos: float, before: float) -> float:
        """hist interpolated at fractional index pos (``before`` for pos < 0)."""
        if pos < 0.0:
            return before if pos <= -1.0 or not hist else before + (hist[0] - before) * (pos + 1.0)
        i = int(pos)
        f = pos - i
        if i + 1 >= len(hist):
            return hist[-1]
        return hist[i] + (hist[i + 1] - hist[i]) * f

    def _q(self, v: float, q: float, base: float) -> float:
        return base + round((v - base) / q) * q if q > 0.0 else v

    def start(self) -> tuple[float, float]:
        return self.read()

    def read(self) -> tuple[float, float]:
        k = len(self.commands)
        c = self._at(self.commands, k - self.d_m, self.x0)
        self.x = self.x + self.a * (c - self.x)
        self.xs.append(self.x)
        xd = self._at(self.xs, k - self.d_j, self.x0)
        if xd - self.c_r > self.z:
            self.z = xd - self.c_r
        elif xd - self.c_l < self.z:
            self.z = xd - self.c_l
        return self._q(self.x, self.qm, self.x0), self._q(self.m * self.z, self.qj, self.joint0)

    def sync(self, command: float) -> None:
        self.commands.append(command)


def _simulate(cfg: config.Config, params: ad.ControllerParams, plant: Any, ticks: int,
              meta: dict[str, str]) -> TickTable:
    T = cfg.period_s
    motor, joint = plant.start()
    if cfg.reference.kind == "stream":
        raise UsageError("what-if re-runs the config's reference, and a streamed one came from another program: "
                         "use a formula or a trajectory file (reference.kind file)")
    traj = trajfile.load(cfg) if cfg.reference.kind == "file" else None
    # the reference as the daemon starts it: offset from the joint when tracking starts
    D = params.delay_ticks
    source, _ = refsource.at_start(cfg, traj, joint, D * T, D)
    state = ad.initial_state(params, motor)
    cols = {name: np.zeros(ticks, dtype=np.float64) for name in FIELD_NAMES}
    flags = np.zeros(ticks, dtype=np.int64)
    step, Input = ad.step, ad.ControllerInput
    for k in range(ticks):
        if k:
            motor, joint = plant.read()
        t = k * T
        preview, switch = ad.horizon(params, state)      # as the daemon asks (Eqns 8, 16)
        (ref, ref_v, tgt, tgt_v, _), _ = source.step(k, t, (), preview if params.lag is not None else None)
        sv = source.velocity_at(t + switch) if switch != preview else math.nan
        state, out = step(params, state, Input(ref, tgt, tgt_v, joint, True, 0.0, motor, True, sv))
        plant.sync(out.command)
        th = state.theta
        for name, v in (("reference", ref), ("reference_velocity", ref_v), ("target", tgt),
                        ("target_velocity", tgt_v), ("command", out.command), ("motor_position", motor),
                        ("joint_position", joint), ("error", out.error), ("m", th[1]),
                        ("c_r", th[0] / th[1]), ("c_l", th[2] / th[1])):
            cols[name][k] = v
        flags[k] = out.flags
    out_cols: dict[str, np.ndarray] = {}
    for name in FIELD_NAMES:
        out_cols[name] = cols[name]
    out_cols["tick"] = np.arange(ticks, dtype=np.uint64)
    out_cols["t_ns"] = (np.arange(ticks, dtype=np.int64) * round(T * 1e9)).astype(np.int64)
    out_cols["wake_late_ns"] = np.zeros(ticks, dtype=np.int64)
    out_cols["step_ns"] = np.zeros(ticks, dtype=np.int64)
    out_cols["flags"] = flags.astype(np.uint32)
    out_cols["phase"] = np.full(ticks, int(Phase.RUNNING), dtype=np.uint8)
    return TickTable(out_cols, out_cols["t_ns"].astype(np.uint64), metadata={"bowdend": meta},
                     truncated=False, recovered_ticks=ticks, path="what-if")


def _metadata(meta: dict[str, str], cfg: config.Config, params: ad.ControllerParams) -> dict[str, str]:
    p = {k: (v.value if isinstance(v, ad.Mode) else v) for k, v in asdict(params).items()}
    for k, v in p.items():
        if isinstance(v, float) and math.isinf(v):
            p[k] = "inf" if v > 0 else "-inf"
    return {**meta, "config": cfg.text, "controller": json.dumps(p), "period_s": repr(cfg.period_s)}


def _numbers(table: TickTable) -> dict[str, Any]:
    run = table["phase"] == Phase.RUNNING
    s = metrics.summarize(table["error"][run]).as_dict()
    idx = np.flatnonzero(run)
    last = idx[-1] if len(idx) else None
    for name in ("m", "c_r", "c_l"):
        s[name] = float(table[name][last]) if last is not None else math.nan
    s["rate_limited_ticks"] = int(np.count_nonzero(table["flags"][run] & int(Flag.RATE_LIMITED)))
    return s


def run(table: TickTable, sets: list[str], plant_kind: str = "fit") -> WhatIf:
    """The what-if for a log: the changed settings ``sets`` on the ``plant_kind`` plant."""
    meta = metadata_of(table)
    if not meta.get("config"):
        raise UsageError("the log has no 'config' metadata: cannot rebuild its settings for a what-if run")
    # the axis's own config (a log of several axes: --set controller.… changes every axis and
    # axis.NAME.… that one, as `bowdend run --set` does)
    _, cfg0 = logged_config(meta, axis_of(table))
    _, cfg1 = logged_config(meta, axis_of(table), sets) if sets else (None, cfg0)
    params0 = params_from_metadata(meta)
    params1 = build.controller_params(cfg1) if sets else params0
    rows = np.flatnonzero(table["phase"] == Phase.RUNNING)
    if len(rows) < 10:
        raise UsageError(f"{table.path}: {len(rows)} RUNNING ticks: nothing to re-run")
    T0 = period_s(table)
    tick = table["tick"].astype(np.int64)
    tracking_s = float(tick[rows[-1]] - tick[rows[0]] + 1) * T0
    startup_s = float(tick[rows[0]] - tick[0]) * T0           # SYNCs the rig saw before tracking

    def plant_for(cfg: config.Config) -> Any:
        if plant_kind == "sim":
            return _SimPlant(cfg, round(startup_s / cfg.period_s))
        if plant_kind == "fit":
            return _FitPlant(ident, float(table["motor_position"][rows[0]]), float(table["joint_position"][rows[0]]),
                             cfg.period_s)
        raise UsageError(f"--plant must be fit or sim, not {plant_kind!r}")

    ident = None
    if plant_kind == "fit":
        from bowdend.analysis.identify import identify
        ident = identify(table)
    runs = []
    for cfg, params in ((cfg0, params0), (cfg1, params1)):
        ticks = max(1, round(tracking_s / cfg.period_s))
        plant = plant_for(cfg)
        runs.append((_simulate(cfg, params, plant, ticks, _metadata(meta, cfg, params)), plant))
    (baseline, plant0), (after, _) = runs
    changed = {k: [v0, v1] for (k, v0), (_, v1) in zip(_plain(params0).items(), _plain(params1).items()) if v0 != v1}
    label = "what-if " + (", ".join(sets) if sets else "(logged settings)") + f", plant {plant_kind}"
    report = {"plant": plant_kind, "plant_model": _json_plain(plant0.describe), "set": list(sets),
              "changed_params": changed, "logged": _numbers(table), "model_logged_settings": _numbers(baseline),
              "model_whatif": _numbers(after), "ticks": len(after)}
    after.path = label
    return WhatIf(after, baseline, label, report)


def _plain(params: ad.ControllerParams) -> dict[str, Any]:
    return {k: (v.value if isinstance(v, ad.Mode) else list(v) if isinstance(v, tuple) else v)
            for k, v in asdict(params).items()}


def _json_plain(d: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            v = _json_plain(v)
        elif isinstance(v, float) and not math.isfinite(v):
            v = str(v)
        out[k] = v
    return out


def format_side_by_side(log_report: dict[str, Any], w: dict[str, Any]) -> str:
    """Before/after table: logged run | model, logged settings | model, changed settings."""
    cols = (w["logged"], w["model_logged_settings"], w["model_whatif"])
    rows = (("tracking RMSE [rad]", "rmse", "{:.3e}"), ("RMSE last half [rad]", "rmse_last_half", "{:.3e}"),
            ("peak error [rad]", "peak", "{:.3e}"), ("peak last half [rad]", "peak_last_half", "{:.3e}"),
            ("final m", "m", "{:.4f}"), ("final c_r [rad]", "c_r", "{:+.4f}"), ("final c_l [rad]", "c_l", "{:+.4f}"),
            ("rate-limited ticks", "rate_limited_ticks", "{}"), ("tracking ticks", "ticks", "{}"))
    heads = ("", "logged (rig)", "model, logged settings", "model, what-if settings")
    settings = ", ".join(w["set"]) if w["set"] else "logged settings (model check)"
    lines = [f"what-if on plant '{w['plant']}': " + settings]
    if w["changed_params"]:
        lines.append("controller parameters changed: " + ", ".join(
            f"{k} {_short(a)} -> {_short(b)}" for k, (a, b) in w["changed_params"].items()))
    pm = w["plant_model"]
    if pm.get("kind") == "fit":
        lines.append(f"fitted plant: m={pm['m']:.4f} c_r={pm['c_r']:+.4f} c_l={pm['c_l']:+.4f} rad, command->motor "
                     f"delay {pm['motor_delay_s'] * 1e3:.1f} ms + lag {pm['drive_tau_s'] * 1e3:.1f} ms, motor->joint "
                     f"delay {pm['joint_delay_s'] * 1e3:.1f} ms")
    else:
        lines.append(f"simulated rig plant: kind {pm.get('kind')}")
    lines.append(f"{heads[0]:<22}{heads[1]:>16}{heads[2]:>26}{heads[3]:>26}")
    for title, key, fmt in rows:
        cells = [("n/a" if c.get(key) is None or (isinstance(c.get(key), float) and not math.isfinite(c[key]))
                  else fmt.format(c[key])) for c in cols]
        lines.append(f"{title:<22}{cells[0]:>16}{cells[1]:>26}{cells[2]:>26}")
    return "\n".join(lines)


def _short(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)
