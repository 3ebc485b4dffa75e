"""bowdend's benchmark suite: one command, one table, one JSON file (issue 8).

    python -m tests.bench.run_all [--quick] [--json out.json] [--only timing,tick,...]

Benches (each also runs alone: ``python -m tests.bench.bench_<name> --help``):

  timing    bench_timing   wake lateness + missed deadlines at 1/2/5 kHz: C reference loop
                           vs Ticker vs the daemon, interleaved; host pauses apart
  timing_fifo              the same at 1 kHz with SCHED_FIFO 50 for every loop (root only)
  tick      bench_tick     step_ns and its segments (null and virtual bus, log on/off,
                           1 and 5 kHz); the embedded default for 60 s (runner.run)
  floor     bench_floor    python-can's virtual bus alone (same Ticker, the frames a RUNNING
                           tick sends, the inline rig) side by side with the Daemon, per protocol
  logging   bench_logging  writer µs/tick, bytes/tick, chunk-flush stall in the loop
  memory    bench_memory   RSS over 10 min at 1 kHz (--quick: 60 s)
  busload   bench_busload  frames and bits per second on the bus at 1/2/5 kHz
  profile   bench_profile  micro-benchmarks, hot tick, cProfile, py-spy
  rig_modes bench_rig_modes every controller mode with/without joint feedback on the simulated
                           rig at 90°, 180° and 90°→180° (extended Table 1; 36 runs of 20 s,
                           --quick 6 s); rows from bowdend.analysis.compare.row like replay --compare
  plants    bench_plants   none vs adaptive with a new user's defaults on 16 simulated plants
                           (issue 18; 40 s runs, --quick 20 s); the acceptance as targets
  axes      bench_axes     step_ns for 1, 2, 4, 8 cables in one loop (canned replies and the
                           simulated rig), the cost per extra axis, bus load per configuration

Every result carries ``os.getloadavg()`` at its start: the machine is shared. Timings
are medians of ≥ 3 runs (1 with --quick). Nothing here asserts timing.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import traceback
from pathlib import Path

from tests.bench import common

ORDER = ("busload", "timing", "timing_fifo", "tick", "floor", "logging", "profile", "memory", "rig_modes",
         "plants", "axes")


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run(quick: bool, only: tuple[str, ...]) -> dict:
    from tests.bench import (bench_axes, bench_busload, bench_floor, bench_logging, bench_memory, bench_plants,
                             bench_profile, bench_rig_modes, bench_tick, bench_timing)
    common.quiet_events()
    res: dict = {"header": common.header(), "quick": quick, "results": {}, "errors": {},
                 "rows": [], "targets": []}
    R = res["results"]
    t_start = time.monotonic()
    for name in ORDER:
        if name not in only:
            continue
        _log(f"== {name} (load {common.loadavg()}, {time.monotonic() - t_start:.0f} s in)")
        t0 = time.monotonic()
        try:
            if name == "timing":
                R[name] = bench_timing.run(quick, log=_log)
            elif name == "timing_fifo":
                # The same at 1 kHz with every loop SCHED_FIFO (needs root / CAP_SYS_NICE).
                if os.geteuid() != 0:
                    _log("  not root: SCHED_FIFO timing skipped")
                    continue
                R[name] = bench_timing.run(quick, rates=(1000,), fifo=50, log=_log)
            elif name == "tick":
                R[name] = bench_tick.run(quick, log=_log)
            elif name == "floor":
                R[name] = bench_floor.run(quick, log=_log)
            elif name == "logging":
                R[name] = bench_logging.run(quick, log=_log)
            elif name == "memory":
                R[name] = (bench_memory.run(True, log=_log) if quick else
                           {"runs": {**bench_memory.run(False, 600.0, log_on=(True,), log=_log)["runs"],
                                     **bench_memory.run(False, 240.0, log_on=(False,), log=_log)["runs"]},
                            "seconds": 600.0, "interval_s": 10.0})
            elif name == "busload":
                R[name] = bench_busload.run(quick, log=_log)
            elif name == "profile":
                R[name] = bench_profile.run(quick, log=_log)
            elif name == "rig_modes":
                R[name] = bench_rig_modes.run(quick, log=_log)
            elif name == "plants":
                R[name] = bench_plants.run(quick, log=_log)
            elif name == "axes":
                R[name] = bench_axes.run(quick, log=_log)
            R[name]["elapsed_s"] = time.monotonic() - t0
        except Exception:  # noqa: BLE001 - one broken bench must not lose the others
            res["errors"][name] = traceback.format_exc()
            _log(res["errors"][name])
    emb = R.get("tick", {}).get("embedded")
    for name, mod in (("timing", bench_timing), ("timing_fifo", bench_timing), ("tick", bench_tick),
                      ("floor", bench_floor), ("logging", bench_logging),
                      ("memory", bench_memory), ("busload", bench_busload), ("rig_modes", bench_rig_modes),
                      ("plants", bench_plants), ("axes", bench_axes)):
        if name not in R:
            continue
        try:
            if name == "logging":
                res["rows"] += mod.rows(R[name], emb)
                res["targets"] += mod.targets(R[name], emb)
            else:
                res["rows"] += mod.rows(R[name])
                res["targets"] += mod.targets(R[name])
        except Exception:  # noqa: BLE001
            res["errors"][f"{name}-table"] = traceback.format_exc()
    if "profile" in R:
        p = R["profile"]
        h = p["hot_tick"]
        res["rows"].append({"bench": "profile", "what": "hot tick, null bus, back to back: step_ns p50/p99, whole _tick",
                            "value": f"{h['step_p50_ns'] / 1e3:.1f}/{h['step_p99_ns'] / 1e3:.1f} us, {h['whole_tick_ns'] / 1e3:.1f} us",
                            "loadavg": h["loadavg"]})
    res["header"]["loadavg_end"] = common.loadavg()
    res["header"]["elapsed_s"] = time.monotonic() - t_start
    return res


def table(res: dict) -> str:
    h = res["header"]
    lines = [f"bowdend benchmarks ({'quick' if res['quick'] else 'full'}) — python {h['python']}, {h['cpus']} CPUs, "
             f"{h['platform']}, {h['time']}, load {h['loadavg']} → {h.get('loadavg_end')}", "",
             "| bench | what | value | load (1/5/15 min) |", "|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['bench']} | {r['what']} | {r['value']} | {r['loadavg']} |")
    lines += ["", "| target | measured | holds |", "|---|---|---|"]
    for t in res["targets"]:
        lines.append(f"| {t['target']} | {t['value']} | {'yes' if t['holds'] else '**no**'} |")
    if res["errors"]:
        lines += ["", "errors: " + ", ".join(res["errors"])]
    return "\n".join(lines)


def _clean(x):
    """JSON without NaN/inf (null instead), numpy scalars as floats."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if hasattr(x, "item") and not isinstance(x, (str, bytes)):
        try:
            x = x.item()
        except (ValueError, AttributeError):
            return str(x)
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short smoke run (a few minutes)")
    ap.add_argument("--json", help="write every number here")
    ap.add_argument("--only", default=",".join(ORDER), help=f"comma list of {','.join(ORDER)}")
    args = ap.parse_args(argv)
    only = tuple(x.strip() for x in args.only.split(",") if x.strip())
    bad = set(only) - set(ORDER)
    if bad:
        ap.error(f"unknown bench {sorted(bad)}; choose from {','.join(ORDER)}")
    res = run(args.quick, only)
    text = table(res)
    res["table"] = text
    print(text)
    if "profile" in res["results"]:
        from tests.bench import bench_profile
        print("\n" + bench_profile.report(res["results"]["profile"]))
    if args.json:
        Path(args.json).write_text(json.dumps(_clean(res), indent=1))
        print(f"\nJSON: {args.json}")
    return 1 if res["errors"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
