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
