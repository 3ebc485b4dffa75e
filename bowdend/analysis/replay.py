"""`bowdend replay`: numbers, plots, bit-exact re-runs and what-if runs of MCAP logs.

    bowdend replay LOG.mcap                      table: duration, ticks, missed deadlines, RMSE/peak
                                                 (all, last half, per window), final estimates,
                                                 step_ns p50/p99, faults and phases
    bowdend replay LOG.mcap --json               the same as JSON
    bowdend replay LOG.mcap --plot out.png       the paper's Fig. 5/6 layout (PNG or SVG)
    bowdend replay LOG.mcap --verify             re-run the controller on the logged inputs; exit 1
                                                 and name the first tick whose command differs
    bowdend replay LOG.mcap --csv out.csv        the tick table as CSV
    bowdend replay LOG.mcap --candump out.log    the raw CAN frames (log.frames: true) as a candump -L log
    bowdend replay LOG.mcap --set controller.gamma=0.2 --plant fit|sim
                                                 what-if: close the loop offline on a plant model
    bowdend replay logs/                         every *.mcap in a folder, one row each
    bowdend replay LOG.mcap|logs/ --parquet OUT  the ticks as Parquet: one file, or for a folder a dataset
                                                 partitioned by log (OUT/log=<run>/…; docs/parquet.md)
    bowdend replay LOG.mcap --axis knee          a log of several axes (an axes: config) has one row per
                                                 axis; --axis NAME reports that one in full (every option
                                                 above, --compare too, takes it); --csv/--plot write
                                                 OUT-<axis>.csv/.png per axis when several are reported
    bowdend replay --compare A.mcap B.mcap …     one table: mode, RMSE, peak, last-half RMSE/peak, convergence
                [--plot overlay.png] [--json]    time, command travel (see bowdend/compare.py); overlay plot

Every chunk's CRC is checked. A damaged chunk (CRC, compression, a broken record
header) costs only its own ticks: the rest is read and reported, with the tick ranges lost.
A log cut short by a crash (no summary) is read up to its last complete chunk; that is not
damage.

Exit codes: 0 done, 1 --verify found a difference (or a log in a folder could not
be read), 2 usage error (no such file, not a bowdend log, bad option), 4 the log is
damaged (what could be read is reported; --verify does not verify a damaged log).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from bowdend.commands import plain_text
from bowdend.control import metrics
from bowdend.errors import EXIT_DAMAGED, UsageError
from bowdend.log.jsonsafe import jsonable
from bowdend.log.load import load
from bowdend.log.reader import TickTable
from bowdend.log.schema import FIELD_NAMES, Flag, Phase
from bowdend.analysis.axes import axis_of, is_multi, output_path
from bowdend.analysis.axes import names as axis_names
from bowdend.analysis.replay_text import (  # noqa: F401 - the report's text, re-exported from its old home
    AXIS_COLUMNS,
    ROW_COLUMNS,
    damage_of,
    format_report,
    format_rows,
)
from bowdend.analysis.verify import metadata_of, mode_label, mode_of, period_s

NICE_WINDOWS_S = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0)
MAX_WINDOWS = 12
PHASE_NAMES = {int(p): p.name.lower() for p in Phase}


def _auto_window(seconds: float) -> float:
    for w in NICE_WINDOWS_S:
        if seconds / w <= MAX_WINDOWS:
            return w
    return NICE_WINDOWS_S[-1]


def analyse(table: TickTable, window_s: float | None = None, notes: list[str] | None = None) -> dict[str, Any]:
    """Everything the table and --json show for one log (metrics from bowdend.control.metrics)."""
    meta = metadata_of(table)
    T = period_s(table)
    n = len(table)
    tick = table["tick"].view(np.int64) if table["tick"].dtype == np.uint64 else table["tick"].astype(np.int64)
    phase = table["phase"]
    flags = table["flags"]
    run = np.flatnonzero(phase == Phase.RUNNING)
    e = table["error"][run]
    summary = metrics.summarize(e)
    mode = mode_label(meta) if mode_of(meta) else None
    out: dict[str, Any] = {
        "file": table.path, "version": meta.get("version"), "mode": mode, "period_s": T,
        "ticks": n, "running_ticks": len(run),
        "duration_s": float(tick[-1] - tick[0] + 1) * T if n else 0.0,
        "tracking_s": float(tick[run[-1]] - tick[run[0]] + 1) * T if len(run) else 0.0,
        "missed_deadlines": metrics.missed_deadlines(tick),
        "missed_deadlines_running": metrics.missed_deadlines(tick[run]),
        **{k: v for k, v in summary.as_dict().items() if k != "ticks"},
    }
    last = run[-1] if len(run) else (n - 1 if n else None)
    for name in ("m", "c_r", "c_l"):
        out[name] = float(table[name][last]) if last is not None else math.nan
    out["step_ns_p50"], out["step_ns_p99"] = metrics.percentiles(table["step_ns"])
    out["wake_late_ns_p50"], out["wake_late_ns_p99"] = metrics.percentiles(table["wake_late_ns"])
    # Per-window tracking error, by time since the first RUNNING tick.
    secs = (tick[run] - tick[run[0]]).astype(np.float64) * T if len(run) else np.zeros(0)
    width = window_s or _auto_window(out["tracking_s"])
    starts, counts, w_rmse, w_peak = metrics.window_stats(secs, e, width)
    out["window_s"] = width
    out["windows"] = [{"t_s": float(s), "ticks": int(c), "rmse": float(r), "peak": float(p)}
                      for s, c, r, p in zip(starts, counts, w_rmse, w_peak)]
    # Phases, faults and flags.
    counts_by_phase = np.bincount(phase.astype(np.int64), minlength=4) if n else np.zeros(4, dtype=np.int64)
    out["phases"] = {PHASE_NAMES.get(i, str(i)): int(c) for i, c in enumerate(counts_by_phase) if c or i < 4}
    out["last_phase"] = PHASE_NAMES.get(int(phase[-1]), str(int(phase[-1]))) if n else None
    fault = np.flatnonzero(flags & int(Flag.FAULT))
    out["fault"] = bool(len(fault))
    out["fault_ticks"] = int(len(fault))
    out["first_fault_tick"] = int(tick[fault[0]]) if len(fault) else None
    out["first_fault_phase"] = PHASE_NAMES.get(int(phase[fault[0]])) if len(fault) else None
    for key, bit in (("stale_motor_ticks", Flag.STALE_MOTOR), ("stale_joint_ticks", Flag.STALE_JOINT),
                     ("rate_limited_ticks", Flag.RATE_LIMITED), ("projected_ticks", Flag.PROJECTED),
                     ("adapt_skipped_ticks", Flag.ADAPT_SKIPPED)):
        out[key] = int(np.count_nonzero(flags[run] & int(bit)))
    out["truncated"] = bool(table.truncated)
    out["recovered_ticks"] = int(table.recovered_ticks)
    out["damaged_chunks"] = int(table.damaged_chunks)
    out["damage"] = damage_of(table)
    out["data_crc_ok"] = table.data_crc_ok
    out["damaged"] = bool(table.damaged_chunks) or table.data_crc_ok is False
    out["warnings"] = list(notes or [])
    return out


def write_csv(table: TickTable, path: str | Path) -> None:
    """The tick table, one row per tick, columns in schema order (floats round-trip)."""
    cols = [table[name] for name in FIELD_NAMES]
    fmts = ["%.17g" if c.dtype.kind == "f" else "%d" for c in cols]
    with open(path, "w", encoding="ascii", newline="") as f:
        f.write(",".join(FIELD_NAMES) + "\n")
        block = 100_000
        for s in range(0, len(table), block):
            parts = [np.char.mod(fmt, c[s:s + block]) for fmt, c in zip(fmts, cols)]
            f.write("\n".join(",".join(row) for row in zip(*parts)))
            f.write("\n")


def _progress(what: str) -> Any:
    def show(done: int, total: int) -> None:
        end = "\n" if done + 100_000 >= total else ""
        print(f"\r{what}: {done / max(total, 1):4.0%} of {total} ticks", end=end, file=sys.stderr, flush=True)
    return show


# --- the command ------------------------------------------------------------------------

_PART = re.compile(r"^(?P<root>.*)-(?P<n>\d{4})$")


def _part_key(path: Path) -> tuple[str, int]:
    """Sort key that puts a run's first file before its rotated parts (run.mcap, run-0001.mcap, …)."""
    m = _PART.match(path.stem)
    return (m["root"], int(m["n"])) if m else (path.stem, 0)


def earlier_parts(path: Path) -> list[Path] | None:
    """The files that precede a rotated part of the same run (the log writer names them
    ``run.mcap``, ``run-0001.mcap``, …), or None if ``path`` is not a part or one is missing."""
    m = _PART.match(path.stem)
    if not m:
        return None
    names = [m["root"] + path.suffix] + [f"{m['root']}-{i:04d}{path.suffix}" for i in range(1, int(m["n"]))]
    parts = [path.with_name(n) for n in names]
    return parts if all(p.is_file() for p in parts) else None


def verify_file(path: Path, table: TickTable, cache: dict[Any, Any]) -> Any:
    """verify() of one log (one axis of it); a rotated part continues the controller state of
    the parts before it (the same axis of each)."""
    from bowdend.analysis.verify import VerifyResult, verify
    axis = axis_of(table)
    key = (path.resolve(), axis)
    if key in cache:
        return cache[key]
    if table.damaged_chunks or table.data_crc_ok is False:
        lost = "; ".join(d["lost"] for d in damage_of(table)) or "the data section fails its CRC"
        meta = metadata_of(table)
        cache[key] = VerifyResult(0, 0, None, mode_label(meta) if mode_of(meta) else "?", unverifiable=(
            f"the log is damaged ({lost}): the controller cannot be re-run through ticks that are lost; "
            "the ticks that could be read are reported"))
        return cache[key]
    state, previous = None, None
    if len(table) and int(table["phase"][0]) == int(Phase.RUNNING):
        parts = earlier_parts(path)
        if parts:
            prev = parts[-1]
            prev_result = cache.get((prev.resolve(), axis)) or verify_file(prev, load(prev, axis=axis)[0], cache)
            if prev_result.ok and prev_result.final_state is not None:
                state, previous = prev_result.final_state, prev.name
    show = _progress(f"verify {path.name}") if len(table) > 500_000 and sys.stderr.isatty() else None
    result = verify(table, progress=show, state=state, continued_from=previous)
    cache[key] = result
    return result


def _one(path: Path, args: argparse.Namespace, cache: dict[Any, Any] | None = None, axis: str | None = None,
         several: bool = False) -> tuple[dict[str, Any], int]:
    """The report of one axis of a log (``axis`` None: the first); ``several``: other axes of
    the same log are written too, so its --csv / --plot file names carry the axis."""
    table, notes = load(path, axis=axis)
    report = analyse(table, args.window, notes)
    if is_multi(table):
        report["axis"] = table.axis
    code = 0
    if args.verify:
        v = verify_file(path, table, {} if cache is None else cache)
        report["verify"] = {**v.as_dict(), "text": v.describe()}
        code = 0 if v.ok else 1
    if report["damaged"]:
        code = EXIT_DAMAGED
    if args.csv:
        out = output_path(args.csv, table.axis, several)
        write_csv(table, out)
        _wrote(out, f"CSV, {len(table)} ticks")
    after = None
    if args.set or args.plant:
        from bowdend.analysis import whatif
        w = whatif.run(table, args.set, args.plant or "fit")
        report["whatif"] = w.report
        after = w
    if args.plot:
        from bowdend.analysis import plots
        out = output_path(args.plot, table.axis, several)
        plots.save(table, out, whatif=after)
        _wrote(out, "plot")
    return report, code


def _wrote(path: str | Path, what: str) -> None:
    """Where a file went (stderr: stdout stays the report, JSON with --json)."""
    print(f"wrote {path} ({what})", file=sys.stderr)


def _log(path: Path, args: argparse.Namespace, cache: dict[Any, Any] | None = None) -> list[tuple[dict[str, Any], int]]:
    """The report of each axis --axis selects (every axis by default), in the log's order."""
    chosen = axis_names(path, getattr(args, "axis", None))
    return [_one(path, args, cache, name, len(chosen) > 1) for name in chosen]


def _print_rows(rows: list[dict[str, Any]]) -> None:
    """The table of several logs or axes, then what does not fit in a cell: the warnings (once
    per file), the reason of a failed verify and the what-if tables."""
    from bowdend.analysis import whatif
    print(format_rows(rows))
    seen: set[tuple[str, str]] = set()
    for r in rows:
        label = Path(r["file"]).name + (f" axis {r['axis']}" if "axis" in r else "")
        for w in r.get("warnings", []):
            if (r["file"], w) not in seen:
                seen.add((r["file"], w))
                print(f"warning: {w}")
        if "verify" in r and not r["verify"]["ok"]:  # the reason, in full
            print(f"{label}: {r['verify']['text']}")
        if "whatif" in r:
            print(f"\n{label}: " + whatif.format_side_by_side(r, r["whatif"]))


def cmd_replay(args: argparse.Namespace) -> int:
    if args.window is not None and not args.window > 0:
        raise UsageError("--window must be > 0 seconds")
    if args.plot and Path(args.plot).suffix.lower() not in (".png", ".svg"):
        raise UsageError(f"--plot {args.plot}: give a .png or .svg file name")
    if getattr(args, "parquet", None):
        from bowdend.analysis import parquet
        return parquet.cmd(args)
    if args.compare:
        from bowdend.analysis import compare
        return compare.cmd(args)
    if not args.path:
        raise UsageError("replay needs a log FILE or DIR (or --compare A.mcap B.mcap …)")
    target = Path(args.path)
    if args.candump:
        from bowdend.analysis import candump
        if target.is_dir():
            raise UsageError("--candump takes one log FILE, not a folder")
        return candump.cmd(target, args.candump)
    if target.is_dir():
        if args.plot or args.csv or args.set or args.plant:
            raise UsageError("--plot, --csv, --set and --plant take one log FILE, not a folder")
        files = sorted(target.glob("*.mcap"), key=_part_key)
        if not files:
            raise UsageError(f"{target}: no *.mcap files in this folder")
        rows, code = [], 0
        cache: dict[Any, Any] = {}
        for f in files:
            try:
                results = _log(f, args, cache)
            except UsageError as exc:
                results = [({"file": str(f), "error": str(exc)}, 1)]
            rows += [r for r, _ in results]
            code = max([code] + [c for _, c in results])
        if args.json:
            print(json.dumps(jsonable({"directory": str(target), "logs": rows}), indent=2))
        else:
            _print_rows(rows)
        return code
    results = _log(target, args)
    reports = [r for r, _ in results]
    code = max(c for _, c in results)
    if args.json:       # a log of several axes: one shape, whatever --axis selects
        print(json.dumps(jsonable({"file": str(target), "axes": reports} if "axis" in reports[0] else reports[0]),
                         indent=2))
    elif len(reports) > 1:
        _print_rows(reports)
    else:
        report = reports[0]
        print(format_report(report))
        if "whatif" in report:
            from bowdend.analysis import whatif
            print()
            print(whatif.format_side_by_side(report, report["whatif"]))
    return code


def register(sub: Any) -> None:
    p = sub.add_parser("replay", help="analyse, plot, verify or re-run MCAP logs offline",
                       description=plain_text(__doc__), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("path", metavar="FILE|DIR", nargs="?", help="a bowdend MCAP log, or a folder of them")
    p.add_argument("--compare", nargs="+", metavar="LOG", default=[],
                   help="one table of several logs (mode, RMSE, peak, last-half RMSE/peak, convergence time, "
                        "command travel; a folder = its *.mcap); with --plot an overlay of their joint errors")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--plot", metavar="OUT.png|OUT.svg", help="save the figure (reference/joint, error, "
                   "command/motor, estimates, input-output loop)")
    p.add_argument("--verify", action="store_true",
                   help="re-run the controller on the logged inputs and compare the commands bit for bit")
    p.add_argument("--csv", metavar="OUT.csv", help="export the tick table")
    p.add_argument("--parquet", metavar="OUT", help="export the ticks as Parquet (needs pyarrow): a log to one "
                   "file, a folder of logs to a dataset partitioned by log (OUT/log=<run>/part-NNNN.parquet)")
    p.add_argument("--candump", metavar="OUT.log", help="export the raw CAN frames (a log of log.frames: true) "
                   "as a candump -L log, in time order over every bus ('-': standard output)")
    p.add_argument("--axis", metavar="NAME", help="a log of several axes (axes: config): report only this axis "
                   "(default: every axis, one row each)")
    p.add_argument("--window", type=float, metavar="S", help="window for the per-window RMSE/peak (default: auto)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="what-if: change a config key (e.g. controller.gamma=0.2) and re-run offline")
    p.add_argument("--plant", choices=("fit", "sim"),
                   help="what-if plant: fit = identified from this log (Eqn 2 + delays), "
                        "sim = the simulated rig's plant of the log's config (default: fit)")
    p.set_defaults(func=cmd_replay)
