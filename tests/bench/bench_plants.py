"""The plant matrix (issue 18): every mode, with the defaults a new user gets, on plants nobody tuned to.

    python -m tests.bench.bench_plants [--duration 40] [--plants a,b] [--modes none,adaptive,...]
                                       [--json out.json] [--md out.md] [--jobs 1]

Offline closed loop, as ``tests/bench/bench_rivals.py``: no bus and no clock, the rig's timing
(the encoders sampled on SYNC *before* the plant steps with the command it holds, so the command
of tick k is first seen in the sample of tick k + 2), the motor frame aligned to the joint at
start as the daemon does. The plants and their references are ``tests/bench/plants.py``.

**Defaults are never tuned per plant.** Every controller comes from the product's builder,
``bowdend.runtime.build.controller(cfg, peak_velocity)``, with ``cfg`` loaded
(``bowdend.config.load``) from a minimal YAML that sets ``controller.mode`` and nothing else:
no ``preview_s``, no transport ticks, no gains; what a new user gets, not the embedded default
(whose ``preview_s: 0.010`` is the project's own rig). κ follows the reference's peak velocity,
as it does in the daemon. Modes:

* ``none``, ``adaptive``, ``bouc-wen``: the builder's defaults.
* ``hysteresis``: ``identify_hysteresis`` on this plant's own mode-``none`` run (the motor and
  joint samples as logged, quantised), given to the builder as ``controller.hysteresis``
  (what ``bowdend identify --model hysteresis`` prints). Validity enforced by the fit.
* ``adaptive+pi``: adaptive with one joint PI for every plant, ``controller.feedback =
  {kp: 0.2, ki: 15, limit: 0.15}``, chosen a priori from the worst loop delay of the matrix:
  2 transport ticks + 25 ms drive lag + 15 ms compliance ≈ 42 ms (a 3 rad/s motor adds little
  at these speeds). An integrator on a unit-gain plant with delay L crosses over at ω_c ≈ k_i,
  with phase margin 90° − ω_c·L: k_i = 15 s⁻¹ gives 15 · 0.042 ≈ 0.63 rad ≈ 36° of delay, ≥ 50°
  margin left on the worst plant (bench_rivals' 30 s⁻¹ was for its 15 ms loop). k_p = 0.2 keeps
  the P path alone far below unit loop gain, so no delay can destabilise it; |correction| ≤
  0.15 rad is half the widest band (the feedforward, not the PI, crosses the band).

Columns (one table, a row per plant and mode): last-half RMSE and peak |e| (e: the controller's
error output), the ratios none/mode, and for the adaptive modes the final drive-lag estimate and
its convergence time (the first time after which |estimate − drive_tau| ≤ max(1 ms, 10 %) to the
end; nan when never) when the controller exposes one.

Controller API shim (the controller is being changed in parallel; both shapes work):
``Controller.horizon(state) -> (preview_s, switch_s)`` when present, else preview = switch =
``delay_ticks``·T (today's main, the daemon's ``Axis.preview_s``); the target (position,
velocity) is the reference at t + preview, the switch velocity its velocity at t + switch.
``ControllerInput`` gets ``motor``, ``motor_fresh``, ``switch_velocity`` by keyword only when
its ``_fields`` has ``motor``. The lag estimate: ``bowdend.control.lag.estimate(state)`` (on
``.inner`` for feedback-wrapped state) when that module exists.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from bowdend import config
from bowdend.control import adaptive as ad
from bowdend.control import hysteresis as hy
from bowdend.control import metrics
from bowdend.control import modes
from bowdend.errors import BowdendError
from bowdend.runtime import build
from drivers.sim import plant as plant_mod
from tests.bench import plants as pm

RATE_HZ = 1000.0
T = 1.0 / RATE_HZ
MODES = ("none", "adaptive", "bouc-wen", "hysteresis", "adaptive+pi")
PI = "{kp: 0.2, ki: 15, limit: 0.15}"
INPUT = ad.ControllerInput
NEW_INPUT = "motor" in INPUT._fields
# modes.Controller.lag(state) -> (τ̂ s, transport, D) | None, on the new code only
LAG_ESTIMATE = "lag" in {f.name for f in dataclasses.fields(modes.Controller)}


def api() -> str:
    """Which controller API the shim found (for the table's header)."""
    probe = build.controller(base_config("none"), 1.0)
    parts = ["horizon" if hasattr(probe, "horizon") else "delay_ticks·T preview",
             "motor/switch inputs" if NEW_INPUT else "6-field input",
             "Controller.lag" if LAG_ESTIMATE else "no lag estimate"]
    return ", ".join(parts)


# ---------------------------------------------------------------- the product's controllers
_BASE: dict[str, config.Config] = {}


def base_config(mode: str) -> config.Config:
    """``config.load`` of a YAML holding only ``controller.mode`` (cached per process)."""
    if mode not in _BASE:
        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, "bench-plants.yaml")
            with open(path, "w", encoding="utf-8") as f:
                f.write(f"controller:\n  mode: {mode}\n")
            _BASE[mode] = config.load(path)
    return _BASE[mode]


def controller(mode: str, peak: float, model: hy.HysteresisModel | None = None) -> Any:
    """``build.controller`` for a bench mode (``adaptive+pi``: adaptive with the fixed PI)."""
    if mode == "adaptive+pi":
        return build.controller(config.override(base_config("adaptive"), [f"controller.feedback={PI}"]), peak)
    if mode == "hysteresis":
        if model is None:
            raise ValueError("hysteresis needs an identified model")
        h = ", ".join(f"{k}: {getattr(model, k)!r}" for k in ("alpha_up", "c_up", "b_up", "alpha_dn", "c_dn", "b_dn"))
        # a file with mode hysteresis and no model is refused: set both on the minimal "none" file
        cfg = config.override(base_config("none"), ["controller.mode=hysteresis", f"controller.hysteresis={{{h}}}"])
        return build.controller(cfg, peak)
    return build.controller(base_config(mode), peak)


def lag_of(ctrl: Any, state: Any) -> float:
    """The controller's drive-lag estimate in s (nan when it has none)."""
    fn = getattr(ctrl, "lag", None)
    est = fn(state) if fn is not None else None
    return math.nan if est is None else float(est[0])


# ---------------------------------------------------------------- the closed loop
@dataclass
class Run:
    errors: np.ndarray
    motor: np.ndarray
    joint: np.ndarray
    lag: np.ndarray          # the lag estimate per tick (nan: none)
    final: Any
    seconds: float


def closed_loop(plant: pm.Plant, ctrl: Any, duration: float, track_lag: bool = False) -> Run:
    """``duration`` s of ``ctrl`` (a ``modes.Controller``) on ``plant``, the rig's timing."""
    pp = plant.params
    qj, qm = pm.quantum(plant.joint_bits), pm.quantum(plant.motor_bits)
    ps = plant_mod.initial_state(pp, 0.0)
    joint0 = round(ps.joint / qj) * qj
    align = joint0 - round(ps.motor / qm) * qm        # motor zero shifted to read the joint
    ref, _peak = pm.reference_for(plant.ref, joint0)
    at = ref.at
    state = ctrl.initial_state(ctrl.params, round(ps.motor / qm) * qm + align)
    step, params, p_step = ctrl.step, ctrl.params, plant_mod.step
    horizon = getattr(ctrl, "horizon", None)
    fixed = ctrl.delay_ticks * T
    estimate = track_lag and getattr(ctrl, "lag", None) is not None
    held = ps.motor                                   # the drive holds where it is
    n = int(round(duration * RATE_HZ))
    err, mot, jnt, lag = np.empty(n), np.empty(n), np.empty(n), np.full(n, math.nan)
    Input, new_input = INPUT, NEW_INPUT
    t0 = time.perf_counter()
    for k in range(n):
        y = round(ps.joint / qj) * qj                 # SYNC k: sample ...
        x = round(ps.motor / qm) * qm + align
        ps = p_step(pp, ps, held, T)                  # ... then step with the command held
        t = k * T
        if horizon is None:
            preview = switch = fixed
        else:
            preview, switch = horizon(state)
        r, _ = at(t)
        tgt, tgt_v = at(t + preview)
        if new_input:
            sv = tgt_v if switch == preview else at(t + switch)[1]
            inp = Input(r, tgt, tgt_v, y, True, 0.0, motor=x, motor_fresh=True, switch_velocity=sv)
        else:
            inp = Input(r, tgt, tgt_v, y, True)
        state, out = step(params, state, inp)
        held = out.command - align
        err[k], mot[k], jnt[k] = out.error, x, y
        if estimate:
            lag[k] = lag_of(ctrl, state)
    return Run(err, mot, jnt, lag, state, time.perf_counter() - t0)


def convergence_time(lag: np.ndarray, true_s: float) -> float:
    """First time after which |estimate − true| ≤ max(1 ms, 10 %) holds to the end (nan: never)."""
    ok = np.abs(lag - true_s) <= max(1e-3, 0.1 * true_s)      # nan compares False
    if not len(ok) or not ok[-1]:
        return math.nan
    bad = np.flatnonzero(~ok)
    return 0.0 if not len(bad) else float(bad[-1] + 1) * T


# ---------------------------------------------------------------- one plant, every mode
def bench_plant(plant: pm.Plant, modes: tuple[str, ...], duration: float) -> list[dict[str, Any]]:
    peak = pm.peak_velocity(plant.ref)
    runs: dict[str, Run | str] = {}
    ctrls = {"none": controller("none", peak)}
    runs["none"] = closed_loop(plant, ctrls["none"], duration)
    model: hy.HysteresisModel | None = None
    for mode in modes:
        if mode == "none":
            continue
        if mode == "hysteresis":
            base = runs["none"]
            assert isinstance(base, Run)
            try:
                model = hy.identify_hysteresis(base.motor, base.joint, T)
                ctrls[mode] = controller(mode, peak, model)
                runs[mode] = closed_loop(plant, ctrls[mode], duration)
            except (ValueError, BowdendError) as exc:
                runs[mode] = f"identification refused: {exc}"
            continue
        ctrls[mode] = controller(mode, peak)
        runs[mode] = closed_loop(plant, ctrls[mode], duration, track_lag=mode.startswith("adaptive"))
    none = runs["none"]
    assert isinstance(none, Run)
    s0 = metrics.summarize(none.errors)
    rows = []
    for mode in ("none",) + tuple(m for m in modes if m != "none"):
        run = runs[mode]
        row: dict[str, Any] = {"plant": plant.name, "mode": mode, "drive_tau": plant.params.drive_tau,
                               "band": plant.band, "joint_bits": plant.joint_bits, "reference": plant.ref.describe(),
                               "peak_velocity": peak}
        if isinstance(run, str):
            row.update(rmse_last_half=math.nan, peak_last_half=math.nan, rmse_ratio=math.nan, peak_ratio=math.nan,
                       lag_final=math.nan, lag_t_conv=math.nan, note=run)
            rows.append(row)
            continue
        s = metrics.summarize(run.errors)
        lag_final = float(run.lag[-1])
        ctrl_est = [float(v) for v in ctrls[mode].estimates(run.final)] if mode != "none" else None
        row.update(rmse=s.rmse, peak=s.peak, rmse_last_half=s.rmse_last_half, peak_last_half=s.peak_last_half,
                   rmse_ratio=s0.rmse_last_half / s.rmse_last_half, peak_ratio=s0.peak_last_half / s.peak_last_half,
                   lag_final=lag_final,
                   lag_t_conv=convergence_time(run.lag, plant.params.drive_tau) if math.isfinite(lag_final)
                   else math.nan,
                   estimates=ctrl_est, us_per_tick=1e6 * run.seconds / len(run.errors))
        if mode == "hysteresis" and model is not None:
            row["model"] = repr(model)
        rows.append(row)
    return rows


# ---------------------------------------------------------------- output
def _f(x: float, fmt: str) -> str:
    return "—" if x is None or not math.isfinite(x) else format(x, fmt)


def table(rows: list[dict[str, Any]]) -> str:
    out = ["| plant | lag ms | mode | RMSE 2nd½ | ×RMSE | peak 2nd½ | ×peak | lag est ms | lag t_conv s |",
           "|---|---:|---|---:|---:|---:|---:|---:|---:|"]
    last = None
    for r in rows:
        first = r["plant"] != last
        last = r["plant"]
        out.append(f"| {r['plant'] if first else ''} | {_f(1e3 * r['drive_tau'], '.0f') if first else ''} "
                   f"| {r['mode']} | {_f(r['rmse_last_half'], '.2e')} | {_f(r['rmse_ratio'], '.1f')} "
                   f"| {_f(r['peak_last_half'], '.2e')} | {_f(r['peak_ratio'], '.1f')} "
                   f"| {_f(1e3 * r['lag_final'], '.1f')} | {_f(r['lag_t_conv'], '.1f')} |")
    return "\n".join(out)


def summary(rows: list[dict[str, Any]], modes: tuple[str, ...]) -> list[str]:
    """min and median of every mode's ratios over the plants; adaptive's line last."""
    lines = []
    order = [m for m in modes if m not in ("none", "adaptive")] + (["adaptive"] if "adaptive" in modes else [])
    for mode in order:
        rr = [r["rmse_ratio"] for r in rows if r["mode"] == mode and math.isfinite(r["rmse_ratio"])]
        pr = [r["peak_ratio"] for r in rows if r["mode"] == mode and math.isfinite(r["peak_ratio"])]
        if not rr:
            continue
        lines.append(f"{mode} vs none over {len(rr)} plants: RMSE ratio min {min(rr):.1f} median "
                     f"{statistics.median(rr):.1f}; peak ratio min {min(pr):.1f} median {statistics.median(pr):.1f}")
    return lines


# issue 18's acceptance for adaptive with the defaults: every plant, and the median over them
TARGETS = {"rmse_every": 25.0, "peak_every": 6.0, "rmse_median": 50.0, "peak_median": 12.0}


def acceptance(rows: list[dict[str, Any]], mode: str = "adaptive") -> list[dict[str, Any]]:
    """The four targets of issue 18 for ``mode``: measured value, whether it holds, the plants short."""
    rr = {r["plant"]: r["rmse_ratio"] for r in rows if r["mode"] == mode}
    pr = {r["plant"]: r["peak_ratio"] for r in rows if r["mode"] == mode}
    if not rr:
        return []
    out = []
    for what, ratios, every, median in (("RMSE", rr, TARGETS["rmse_every"], TARGETS["rmse_median"]),
                                        ("peak", pr, TARGETS["peak_every"], TARGETS["peak_median"])):
        vals = [v if math.isfinite(v) else 0.0 for v in ratios.values()]
        short = sorted(k for k, v in ratios.items() if not v >= every)
        out.append({"target": f"{mode} {what} ratio vs none >= {every:g}x on every plant",
                    "value": f"min {min(vals):.1f}x" + (f" (short: {', '.join(short)})" if short else ""),
                    "holds": not short})
        out.append({"target": f"{mode} {what} ratio vs none, median >= {median:g}x",
                    "value": f"{statistics.median(vals):.1f}x", "holds": statistics.median(vals) >= median})
    return out


def run(quick: bool = False, log: Any = print) -> dict[str, Any]:
    """For tests.bench.run_all: every plant, modes none and adaptive (``quick``: 20 s runs)."""
    duration = 20.0 if quick else pm.DURATION_S
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=2) as ex:
        parts = list(ex.map(bench_plant, pm.PLANTS, [("none", "adaptive")] * len(pm.PLANTS),
                            [duration] * len(pm.PLANTS)))
    rows = [r for part in parts for r in part]
    log(table(rows))
    return {"duration": duration, "rows": _clean(rows), "wall_s": time.perf_counter() - t0}


def rows(res: dict[str, Any]) -> list[dict[str, Any]]:
    from tests.bench import common
    rs = [{**r, "rmse_ratio": r["rmse_ratio"] if r["rmse_ratio"] is not None else math.nan,
           "peak_ratio": r["peak_ratio"] if r["peak_ratio"] is not None else math.nan} for r in res["rows"]]
    line = summary(rs, ("none", "adaptive"))
    return [{"bench": "plants", "what": f"{res['duration']:g} s per run, {len(pm.PLANTS)} plants: " + "; ".join(line),
             "value": "see results", "loadavg": common.loadavg()}]


def targets(res: dict[str, Any]) -> list[dict[str, Any]]:
    rs = [{**r, "rmse_ratio": r["rmse_ratio"] if r["rmse_ratio"] is not None else math.nan,
           "peak_ratio": r["peak_ratio"] if r["peak_ratio"] is not None else math.nan} for r in res["rows"]]
    return acceptance(rs)


def _clean(x: Any) -> Any:
    """NaN and inf as null: the JSON stays strict."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--duration", type=float, default=pm.DURATION_S)
    ap.add_argument("--plants", default="", help="comma-separated names (default: all)")
    ap.add_argument("--modes", default=",".join(MODES), help=f"of {','.join(MODES)} (none always runs)")
    ap.add_argument("--json")
    ap.add_argument("--md")
    ap.add_argument("--jobs", type=int, default=1, help="plants run in this many processes")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.duration) and args.duration >= 1.0):
        ap.error("--duration must be at least 1 s")
    modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    bad = [m for m in modes if m not in MODES]
    if bad:
        ap.error(f"unknown mode {bad[0]!r} (known: {', '.join(MODES)})")
    try:
        chosen = pm.by_name(args.plants)
    except ValueError as exc:
        ap.error(str(exc))
    t0 = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs) as ex:
            parts = list(ex.map(bench_plant, chosen, [modes] * len(chosen), [args.duration] * len(chosen)))
    else:
        parts = [bench_plant(p, modes, args.duration) for p in chosen]
    rows = [r for part in parts for r in part]
    wall = time.perf_counter() - t0
    head = (f"{args.duration:g} s at 1 kHz per run, last half scored; {len(chosen)} plants "
            f"(tests/bench/plants.py); controllers from build.controller with a config that sets only "
            f"controller.mode; controller API: {api()}; {wall:.0f} s wall")
    notes = [f"{r['plant']} {r['mode']}: {r['note']}" for r in rows if r.get("note")]
    goals = [f"target: {t['target']}: {t['value']} -> {'holds' if t['holds'] else 'SHORT'}" for t in acceptance(rows)]
    text = "\n".join([head, "", table(rows), "", *notes, *summary(rows, modes), "", *goals])
    print(text)
    if args.md:
        with open(args.md, "w", encoding="utf-8") as f:
            f.write("# Plant matrix (issue 18)\n\n`python -m tests.bench.bench_plants "
                    f"{' '.join(sys.argv[1:] if argv is None else argv)}`\n\n{text}\n\n## Plants\n\n"
                    + "\n".join(f"- **{p.name}**: {p.ref.describe()}, {p.joint_bits}-bit joint, "
                                f"{p.motor_bits}-bit motor; drive τ {1e3 * p.params.drive_tau:g} ms, "
                                f"band {p.band:g} rad, {p.note}" for p in chosen) + "\n")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(_clean({"duration": args.duration, "api": api(), "wall_s": wall, "rows": rows,
                       "plants": {p.name: {"params": repr(p.params), "reference": p.ref.describe(),
                                           "joint_bits": p.joint_bits, "motor_bits": p.motor_bits, "note": p.note}
                                  for p in chosen}}), f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
