"""Helpers several commands share (run, sim, start, identify --live): reading the config of a
command line, the run summary, the log path and the live view. The CLI entry (bowdend.cli),
the service and the analysis commands import these; nothing here imports them back."""

from __future__ import annotations

import argparse
import re
import sys

from bowdend import config
from bowdend.errors import UsageError
from bowdend.signals import install as install_signals
from bowdend.textfmt import counters, delay_line, estimate_cells, number, preview_cell, step_line, table

__all__ = ["change_key", "fmt_sci", "plain_text", "install_signals", "live_sinks", "load_config", "print_summary",
           "resolve_log_path", "summary_of_axes"]


def load_config(args: argparse.Namespace) -> config.Config:
    """The config of a command's -c/--config and --set arguments, parsed once."""
    cfg = config.load(args.config)
    if args.set:
        cfg = config.override(cfg, args.set)
    return cfg


def fmt_sci(x: float | None, unit: str = "") -> str:
    """A number as the summaries print it: 3 significant digits, or n/a for None/NaN."""
    return number(x, ".3e", unit)


def print_summary(result, out=sys.stdout) -> None:
    if getattr(result, "axes", None):
        print("\n".join(summary_of_axes(result)), file=out)
        return
    e = result.errors
    est = result.estimates
    lines = [
        f"ticks            {result.ticks} ({result.running_ticks} tracking), missed deadlines {result.missed}",
        f"tracking RMSE    {fmt_sci(e.rmse, ' rad')} (last half {fmt_sci(e.rmse_last_half, ' rad')})",
        f"peak error       {fmt_sci(e.peak, ' rad')} (last half {fmt_sci(e.peak_last_half, ' rad')})",
        f"estimates        m={est.m:.4f} c_r={est.c_r:+.4f} c_l={est.c_l:+.4f} rad",
        *filter(None, [delay_line(getattr(result, "delay", None))]),
        step_line(result.step_ns_p50, result.step_ns_p99, result.rate_hz,
                  f"{result.prepared_ticks} of {result.running_ticks} tracking ticks prepared in the spin"),
        f"drive idle       {'yes' if result.drive_idle else 'NO'}",
        f"log              {result.log_path or '(none)'}",
    ]
    if result.malformed or result.unknown_frames:
        lines.append(f"frames skipped   malformed {result.malformed}, unknown ids {result.unknown_frames}")
    sp = getattr(result, "setpoints", None)
    if sp:
        lines.append("setpoints        " + ", ".join(f"{k} {v}" for k, v in sp.items()))
    for c in getattr(result, "changes", None) or []:
        lines.append(f"changed          tick {c['tick']}: {c['key']} {c['old']!r} -> {c['new']!r}")
    if result.fault:
        lines.append(f"FAULT            {result.fault}")
    else:
        lines.append(f"stopped          {result.stop_reason}")
    print("\n".join(lines), file=out)


def summary_of_axes(result) -> list[str]:
    """The summary of a run of several axes: the loop's lines, then one table row per axis
    (the faulting one marked), each stream axis's counters and every change with its axis."""
    rows = []
    for a in result.axes:
        e = a.get("errors") or {}
        rows.append([a["name"], fmt_sci(e.get("rmse")), fmt_sci(e.get("rmse_last_half")), fmt_sci(e.get("peak")),
                     *estimate_cells(a), preview_cell(a.get("delay")), a.get("reference") or "",
                     "FAULT" if a.get("fault") else ""])
    lines = [
        f"ticks            {result.ticks} ({result.running_ticks} tracking), missed deadlines {result.missed}",
        f"axes             {len(result.axes)} (errors and peak in rad, estimates in rad)",
        *table(["axis", "RMSE", "last half", "peak", "m", "c_r", "c_l", "preview", "reference", ""], rows),
        # the loop counts a prepared step per axis and tick
        step_line(result.step_ns_p50, result.step_ns_p99, result.rate_hz,
                  f"{result.prepared_ticks} of {result.running_ticks * len(result.axes)} axis steps "
                  "prepared in the spin"),
        f"drive idle       {'yes' if result.drive_idle else 'NO'}",
        f"log              {result.log_path or '(none)'}",
    ]
    if result.malformed or result.unknown_frames:
        lines.append(f"frames skipped   malformed {result.malformed}, unknown ids {result.unknown_frames}")
    for a in result.axes:
        if a.get("setpoints"):
            lines.append(f"setpoints        {a['name']}: " + counters(a["setpoints"]))
    for c in result.changes or []:
        lines.append(f"changed          tick {c['tick']}: {change_key(c)} {c['old']!r} -> {c['new']!r}")
    if result.fault:
        who = "" if not result.fault_axis else " (every axis stopped)" if result.fault.startswith(
            f"axis {result.fault_axis}:") else f" (axis {result.fault_axis}; every axis stopped)"
        lines.append(f"FAULT            {result.fault}{who}")
    else:
        lines.append(f"stopped          {result.stop_reason}")
    return lines


def change_key(c: dict) -> str:
    """A change's key as the user addresses it: axis.NAME.KEY when it was one axis's."""
    return f"axis.{c['axis']}.{c['key']}" if c.get("axis") else str(c.get("key"))


def resolve_log_path(cfg: config.Config, log: str | None, no_log: bool):
    from bowdend.runtime.daemon import expand_log_path
    if no_log:
        return None
    template = log or cfg.log.path
    return expand_log_path(template) if template else None


def live_sinks(cfg: config.Config, force: bool = False) -> list:
    """The started live-view sink when --live, live.enabled or live.accept_setpoints (its
    server is the way Foxglove setpoints come in) asks for it (else none); the caller
    closes it after the run."""
    if not (force or cfg.live.enabled or cfg.live.accept_setpoints):
        return []
    from bowdend.live.sink import LiveSink
    # Foxglove setpoints (live.accept_setpoints): at most 2 per loop tick and axis leave the
    # server process; several axes: one tick channel and one setpoint topic per axis
    names = [a.name for a in cfg.axes] if cfg.multi else None
    sink = LiveSink(cfg.live.host, cfg.live.port, cfg.live.rate_hz, accept_setpoints=cfg.live.accept_setpoints,
                    setpoint_max_hz=2.0 * cfg.loop.rate_hz * len(cfg.axes), axes=names)
    try:
        return [sink.start()]
    except OSError as exc:      # port taken: say so before any CAN traffic
        raise UsageError(str(exc)) from None




def plain_text(doc: str | None) -> str:
    """A module docstring as --help shows it: without the reST markup (``x``, `x`, :mod:`x`, ::)."""
    text = doc or ""
    text = re.sub(r":\w+:`~?([^`]+)`", r"\1", text)
    text = text.replace("``", "").replace("`", "")
    return re.sub(r"::$", ":", text, flags=re.M)
