"""Numbers as the operator-facing tables print them (run summary, status, watch, replay):
one rule for "no value", so every table says n/a the same way for None, NaN and inf."""

from __future__ import annotations

import math
from typing import Any


def number(x: Any, spec: str = ".3e", unit: str = "") -> str:
    """``format(x, spec) + unit``, or ``n/a`` for None or a non-finite float."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return format(x, spec) + unit


def micros(ns: Any) -> str:
    """A duration in ns as people read it: microseconds with the unit (``21.5 µs``), n/a if none."""
    if ns is None or (isinstance(ns, float) and not math.isfinite(ns)):
        return "n/a"
    return f"{float(ns) / 1e3:.1f} µs"


def rate(hz: Any) -> str:
    """A loop rate: ``1000 Hz``, ``2.5 kHz`` above 1 kHz, n/a if unknown."""
    if hz is None or not isinstance(hz, (int, float)) or not math.isfinite(hz) or hz <= 0:
        return "n/a"
    return f"{hz / 1e3:g} kHz" if hz > 1000 else f"{hz:g} Hz"


def step_line(p50_ns: Any, p99_ns: Any, rate_hz: Any = None, more: str = "") -> str:
    """The summary's, status's and replay's line of the loop's step time (wake to command sent)."""
    at = f" at {rate(rate_hz)}" if rate(rate_hz) != "n/a" else ""
    return f"step time        p50 {micros(p50_ns)}, p99 {micros(p99_ns)}{at}" + (f" ({more})" if more else "")


def delay_line(delay: dict | None) -> str | None:
    """The preview line of the summary and of `bowdend status` (docs/control.md, Eqns 7, 14, 17)."""
    if not delay or delay.get("preview_s") is None:
        return None
    ms = 1e3 * float(delay["preview_s"])
    if not delay.get("estimated"):
        return f"preview          {ms:.1f} ms (controller.preview_s fixed)"
    return (f"preview          {ms:.1f} ms (auto): {delay.get('transport_ticks')} transport ticks, drive lag "
            f"{number(1e3 * delay['drive_lag_s'], '.1f', ' ms')}, residual "
            f"{number(1e3 * delay['residual_lag_s'], '+.1f', ' ms')}")


def table(header: list[str], rows: list[list[str]], indent: str = "  ") -> list[str]:
    """Columns aligned to their widest cell: the one-row-per-axis tables of the summary and
    `bowdend status` for a config with several axes."""
    widths = [max(len(str(c)) for c in col) for col in zip(header, *rows)]
    return [indent + "  ".join(str(c).ljust(w) for c, w in zip(line, widths)).rstrip() for line in [header, *rows]]


def preview_cell(delay: dict | None) -> str:
    """The preview of one axis in a table cell: ``12.0 ms`` (fixed) or ``12.0 ms auto``."""
    if not delay or delay.get("preview_s") is None:
        return "n/a"
    return f"{1e3 * float(delay['preview_s']):.1f} ms" + (" auto" if delay.get("estimated") else "")


def estimate_cells(a: dict) -> list[str]:
    """m, c_r, c_l of one axis (a dict with those keys, or with ``estimates`` holding them)."""
    e = a.get("estimates") or a
    return [number(e.get("m"), ".4f"), number(e.get("c_r"), "+.4f"), number(e.get("c_l"), "+.4f")]


def counters(d: dict) -> str:
    """A dict of counters as one line's text: ``received 10, malformed 0``."""
    return ", ".join(f"{k} {v}" for k, v in d.items())
