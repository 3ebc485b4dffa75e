"""`bowdend replay --compare A.mcap B.mcap …`: one row per log, the columns of the paper's Table 1.

Why a module of its own: the same ``row`` computes the rig-modes benchmark's table
(``tests/bench/bench_rig_modes.py``) and the table users get from their own logs, so
the two can be compared number for number.

Columns, all over the RUNNING ticks of a log (time = deadline index since the first
RUNNING tick times the period, so skipped deadlines keep their place):

* ``mode``: the ``controller_mode`` metadata, ``+fb`` when joint feedback was on
  (``controller_feedback`` metadata present);
* ``rmse``, ``peak``, ``rmse_last_half``, ``peak_last_half``: the run summary's numbers
  (``metrics.summarize``, the same ``RunningStats`` the loop feeds);
* ``t_conv_s``, the **convergence time**: the error is cut into windows of ``window_s``
  (1 s by default); t_conv is the start of the first window from which on *every*
  window's RMSE stays below ``CONV_FACTOR`` (2) × the last-half RMSE. A trailing window
  holding less than half a window of ticks is left out (one tick is not an RMSE).
  NaN (``n/a``) when even the last window is above: the run had not settled. It is
  relative to the run's own final level, so read it with the last-half RMSE: a mode
  that never improves (``none``) "converges" at 0 s to its large error;
* ``travel_rad``, the **command travel**: Σ |command(k) − command(k−1)| over
  consecutive RUNNING ticks, rad at the joint (what the drive is asked to move; a
  chattering or switching inverse shows here).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from bowdend.control import metrics
from bowdend.log.reader import TickTable
from bowdend.log.schema import Phase
from bowdend.analysis.verify import metadata_of, mode_label, period_s

CONV_WINDOW_S = 1.0
CONV_FACTOR = 2.0


def running_time(table: TickTable) -> tuple[np.ndarray, np.ndarray]:
    """(RUNNING rows, seconds since the first RUNNING tick by deadline index)."""
    run = np.flatnonzero(table["phase"] == Phase.RUNNING)
    if not len(run):
        return run, np.zeros(0)
    tick = table["tick"][run].astype(np.int64)
    return run, (tick - tick[0]).astype(np.float64) * period_s(table)


def convergence_time(seconds: np.ndarray, errors: np.ndarray, level: float,
                     window_s: float = CONV_WINDOW_S, factor: float = CONV_FACTOR) -> float:
    """Start (s) of the first window after which every window's RMSE stays below
    ``factor · level``; NaN if the last full window is not below (see module docstring)."""
    if not len(errors) or not math.isfinite(level):
        return math.nan
    starts, counts, rmse, _ = metrics.window_stats(seconds, errors, window_s)
    full = window_s / float(np.median(np.diff(seconds))) if len(seconds) > 1 else 1.0
    if len(counts) > 1 and counts[-1] < 0.5 * full:
        starts, rmse = starts[:-1], rmse[:-1]
    above = np.flatnonzero(~(rmse < factor * level) & ~(rmse == 0.0))
    first = int(above[-1]) + 1 if len(above) else 0
    return float(starts[first]) if first < len(starts) else math.nan


def command_travel(command: np.ndarray) -> float:
    """Σ |Δcommand| over consecutive samples (rad); NaN samples are skipped."""
    c = np.asarray(command, dtype=np.float64)
    c = c[np.isfinite(c)]
    return float(np.sum(np.abs(np.diff(c)))) if len(c) > 1 else 0.0


def row(table: TickTable, window_s: float = CONV_WINDOW_S) -> dict[str, Any]:
    """The comparison row of one log (keys as in the module docstring, plus ``file``,
    ``running_ticks``, ``tracking_s`` and ``missed_deadlines``)."""
    run, secs = running_time(table)
    e = table["error"][run]
    s = metrics.summarize(e)
    tick = table["tick"][run].astype(np.int64)
    return {
        "file": str(table.path), "mode": mode_label(metadata_of(table)),
        "rmse": s.rmse, "peak": s.peak, "rmse_last_half": s.rmse_last_half, "peak_last_half": s.peak_last_half,
        "t_conv_s": convergence_time(secs, e, s.rmse_last_half, window_s),
        "travel_rad": command_travel(table["command"][run]),
        "running_ticks": int(len(run)), "tracking_s": float(secs[-1] + period_s(table)) if len(run) else 0.0,
        "missed_deadlines": metrics.missed_deadlines(tick),
        "window_s": window_s,
    }


#: (header, key, format) of the table; ``lead`` columns of a caller go before them.
COLUMNS = (("mode", "mode", "{}"), ("RMSE", "rmse", "{:.2e}"), ("peak", "peak", "{:.2e}"),
           ("RMSE 2nd half", "rmse_last_half", "{:.2e}"), ("peak 2nd half", "peak_last_half", "{:.2e}"),
           ("t_conv s", "t_conv_s", "{:.0f}"), ("travel rad", "travel_rad", "{:.2f}"),
           ("missed", "missed_deadlines", "{}"))


def _cell(v: Any, fmt: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return fmt.format(v)


LEAD = (("log", "file", "{}"),)


def format_table(rows: Sequence[dict[str, Any]], lead: Sequence[tuple[str, str, str]] = LEAD,
                 markdown: bool = False) -> str:
    """The rows as aligned text (or a Markdown table); ``file`` cells show the file name."""
    cols = list(lead) + list(COLUMNS)
    body = [[Path(r[k]).name if k == "file" else _cell(r.get(k, "-"), f) for _, k, f in cols] for r in rows]
    heads = [h for h, _, _ in cols]
    if markdown:
        lines = ["| " + " | ".join(heads) + " |", "|" + "|".join("---" if i < len(lead) + 1 else "---:"
                                                             for i in range(len(cols))) + "|"]
        return "\n".join(lines + ["| " + " | ".join(b) + " |" for b in body])
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(heads)]
    fmt = "  ".join(("{:<%d}" if i <= len(lead) else "{:>%d}") % w for i, w in enumerate(widths))
    return "\n".join([fmt.format(*heads)] + [fmt.format(*b) for b in body])


def files_of(paths: Sequence[str | Path]) -> list[Path]:
    """The logs named: files as given, a folder as its *.mcap files (sorted)."""
    out: list[Path] = []
    for p in map(Path, paths):
        out += sorted(p.glob("*.mcap")) if p.is_dir() else [p]
    return out


def cmd(args: Any) -> int:
    """`bowdend replay [FILE] --compare A.mcap B.mcap … [--plot OUT] [--json] [--window S] [--axis NAME]`
    (a log of several axes: a row per axis, or only --axis NAME's)."""
    from bowdend.errors import UsageError
    from bowdend.errors import EXIT_DAMAGED
    from bowdend.log.jsonsafe import jsonable
    from bowdend.log.load import load
    if args.verify or args.csv or args.set or args.plant:
        raise UsageError("--compare makes one table (and --plot an overlay): --verify, --csv, --set and "
                         "--plant take one log FILE")
    files = files_of(([args.path] if args.path else []) + list(args.compare))
    if not files:
        raise UsageError("--compare: no *.mcap logs in the folders given")
    from bowdend.analysis.axes import is_multi, names
    tables, notes = [], []
    for f in files:
        for name in names(f, getattr(args, "axis", None)):    # a log of several axes: one row per axis
            table, warn = load(f, axis=name)
            tables.append(table)
            notes += [f"{f.name}: {w}" for w in warn if f"{f.name}: {w}" not in notes]
    window = args.window or CONV_WINDOW_S
    rows = [row(t, window) for t in tables]
    for r, t in zip(rows, tables):
        if is_multi(t):
            r["axis"] = t.axis
    if args.plot:
        from bowdend.analysis import plots
        plots.save_compare(tables, [f"{Path(r['file']).name}{' ' + r['axis'] if 'axis' in r else ''} ({r['mode']})"
                                    for r in rows], args.plot)
        print(f"wrote {args.plot} (comparison plot)", file=sys.stderr)
    if args.json:
        import json
        print(json.dumps(jsonable({"window_s": window, "factor": CONV_FACTOR, "rows": rows, "warnings": notes}),
                         indent=2))
    else:
        print(format_table(rows, LEAD + ((("axis", "axis", "{}"),) if any("axis" in r for r in rows) else ())))
        print(f"t_conv: start of the first {window:g} s window after which every window's RMSE stays below "
              f"{CONV_FACTOR:g}x the last-half RMSE; travel: sum |command step| over RUNNING ticks")
        for n in notes:
            print(f"warning: {n}")
    # A damaged log is in the table with what could be read; the exit code says it is damaged.
    return EXIT_DAMAGED if any(t.damaged_chunks or t.data_crc_ok is False for t in tables) else 0
