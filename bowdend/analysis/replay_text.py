"""The text of `bowdend replay`: the report of one log (or one axis of a log), the table of
several (a folder, or the axes of a log of several), and how damage reads. Kept apart from
the analysis and the command (:mod:`bowdend.analysis.replay`, which re-exports these names).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from bowdend.log.reader import TickTable
from bowdend.textfmt import micros, step_line
from bowdend.textfmt import number as _f

def damage_of(table: TickTable) -> list[dict[str, Any]]:
    """Each damaged stretch of the log: where, why, how many ticks it held (from its
    MessageIndex records, when they survive) and between which read ticks they belonged."""
    tick = table["tick"]
    n = len(table)
    out = []
    for d in table.damage:
        after = int(tick[d.row - 1]) if 0 < d.row <= n else None
        before = int(tick[d.row]) if d.row < n else None
        out.append({**d.as_dict(), "after_tick": after, "before_tick": before,
                    "lost": _lost_text(after, before, d.messages)})
    return out


def _lost_text(after: int | None, before: int | None, messages: int | None) -> str:
    count = f"{messages} ticks lost" if messages is not None else "ticks lost"
    if after is None and before is None:
        return f"{count}, no tick around them could be read"
    if after is None:
        return f"{count}, up to tick {before - 1}"
    if before is None:
        return f"{count}, from tick {after + 1}"
    if before - after > 1:
        return f"{count}, ticks {after + 1}-{before - 1}"
    return f"{count}, between ticks {after} and {before}"


# --- output -----------------------------------------------------------------------------

def _log_status(r: dict[str, Any]) -> str:
    parts = []
    if r["damaged"]:
        lost = "; ".join(d["lost"] for d in r["damage"])
        text = f"DAMAGED: {r['damaged_chunks']} damaged chunk(s) skipped" + (f": {lost}" if lost else "")
        if r["data_crc_ok"] is False:
            text += "; the data section fails its CRC"
        parts.append(text + f"; {r['recovered_ticks']} ticks read")
    if r["truncated"]:
        parts.append(f"TRUNCATED: recovered {r['recovered_ticks']} ticks ({r['duration_s']:.3f} s) up to the last "
                     f"complete chunk")
    return "; ".join(parts) if parts else "complete"


def _fault_text(r: dict[str, Any]) -> str:
    if not r["fault"]:
        return "none"
    return (f"FAULT flag on {r['fault_ticks']} ticks, first at tick {r['first_fault_tick']} "
            f"({r['first_fault_phase']})")


def format_report(r: dict[str, Any]) -> str:
    phases = ", ".join(f"{k} {v}" for k, v in r["phases"].items())
    lines = [
        f"file             {r['file']} (bowdend {r['version'] or '?'}, mode {r['mode'] or '?'})",
        *([f"axis             {r['axis']}"] if "axis" in r else []),
        f"log              {_log_status(r)}",
        f"duration         {r['duration_s']:.3f} s, {r['ticks']} ticks ({r['running_ticks']} tracking, "
        f"{r['tracking_s']:.3f} s), missed deadlines {r['missed_deadlines']}",
        f"tracking RMSE    {_f(r['rmse'], unit=' rad')} (last half {_f(r['rmse_last_half'], unit=' rad')})",
        f"peak error       {_f(r['peak'], unit=' rad')} (last half {_f(r['peak_last_half'], unit=' rad')})",
        f"estimates        m={_f(r['m'], '.4f')} c_r={_f(r['c_r'], '+.4f')} c_l={_f(r['c_l'], '+.4f')} rad (final)",
        step_line(r["step_ns_p50"], r["step_ns_p99"], 1.0 / r["period_s"] if r.get("period_s") else None,
                  f"wake late p50 {micros(r['wake_late_ns_p50'])}, p99 {micros(r['wake_late_ns_p99'])}"),
        f"phases           {phases}; last record {r['last_phase']}",
        f"faults           {_fault_text(r)}",
        f"flags (tracking) stale motor {r['stale_motor_ticks']}, stale joint {r['stale_joint_ticks']}, "
        f"rate-limited {r['rate_limited_ticks']}, projected {r['projected_ticks']}, "
        f"adaptation skipped {r['adapt_skipped_ticks']}",
    ]
    for w in r["warnings"]:
        lines.append(f"warning          {w}")
    if r["windows"]:
        lines += ["", f"  window ({r['window_s']:g} s)    ticks   RMSE [rad]   peak [rad]"]
        for w in r["windows"]:
            span = f"{w['t_s']:g}-{w['t_s'] + r['window_s']:g} s"
            lines.append(f"  {span:<18}{w['ticks']:>6}   {_f(w['rmse']):>10}   {_f(w['peak']):>10}")
    if "verify" in r:
        lines += ["", r["verify"]["text"]]
    return "\n".join(lines)


ROW_COLUMNS = (("file", "file", "{}"), ("dur s", "duration_s", "{:.1f}"), ("ticks", "ticks", "{}"),
               ("missed", "missed_deadlines", "{}"), ("RMSE", "rmse", "{:.3e}"),
               ("RMSE 2nd half", "rmse_last_half", "{:.3e}"), ("peak", "peak", "{:.3e}"),
               ("m", "m", "{:.4f}"), ("c_r", "c_r", "{:+.4f}"), ("c_l", "c_l", "{:+.4f}"),
               ("step p99 us", "step_ns_p99", "{:.0f}"), ("faults", "fault_ticks", "{}"))


#: The columns a row of one axis of a log of several adds after ``file`` (a one-axis log has none).
AXIS_COLUMNS = (("axis", "axis", "{}"), ("mode", "mode", "{}"))


def format_rows(rows: list[dict[str, Any]]) -> str:
    """One line per log (a folder) or per axis of a log (a log of several axes: the axis and its
    mode follow the file name)."""
    columns = ROW_COLUMNS[:1] + (AXIS_COLUMNS if any("axis" in r for r in rows) else ()) + ROW_COLUMNS[1:]
    headers = [h for h, _, _ in columns] + ["log"]
    if any("verify" in r for r in rows):
        headers.append("verify")
    table: list[list[str]] = []
    for r in rows:
        if "error" in r:
            table.append([Path(r["file"]).name] + ["-"] * (len(headers) - 2) + [f"error: {r['error']}"])
            continue
        cells = []
        for _, key, fmt in columns:
            v = r.get(key, "-") if key in ("axis", "mode") else r[key]
            if key == "file":
                v = Path(v).name
            elif key == "step_ns_p99" and isinstance(v, float) and math.isfinite(v):
                v = v / 1e3
            cells.append("n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v))
        cells.append("damaged" if r["damaged"] else ("truncated" if r["truncated"] else "ok"))
        if "verify" in headers:
            cells.append(_verify_cell(r["verify"]) if "verify" in r else "-")
        table.append(cells)
    widths = [max(len(h), *(len(row[i]) for row in table)) if table else len(h) for i, h in enumerate(headers)]
    fmt_row = "  ".join("{:<%d}" % w if i == 0 else "{:>%d}" % w for i, w in enumerate(widths))
    return "\n".join([fmt_row.format(*headers)] + [fmt_row.format(*row) for row in table])


def _verify_cell(v: dict[str, Any]) -> str:
    if v["ok"]:
        return "ok (continued)" if v.get("continued_from") else "ok"
    if v.get("unverifiable"):
        return "cannot (damaged)" if "damaged" in v["unverifiable"] else "cannot (mid-run)"
    return f"FAIL tick {v['first_difference']['tick']}"
