"""The numbers people read (issue #20): durations in µs with the unit, the loop rate, and the
step-time line the summary, status and replay print."""

from __future__ import annotations

import io
import math

from bowdend.commands import print_summary
from bowdend.control.metrics import ErrorSummary
from bowdend.control.backlash import Backlash
from bowdend.runtime.result import RunResult
from bowdend.textfmt import micros, rate, step_line


def test_microseconds_and_rates():
    assert micros(21540) == "21.5 µs" and micros(21540.0) == "21.5 µs"
    assert micros(None) == "n/a" and micros(math.nan) == "n/a"
    assert rate(1000.0) == "1000 Hz" and rate(200) == "200 Hz" and rate(5000.0) == "5 kHz"
    assert rate(math.nan) == "n/a" and rate(None) == "n/a" and rate(0) == "n/a"
    assert step_line(21540, 48300, 1000.0) == "step time        p50 21.5 µs, p99 48.3 µs at 1000 Hz"
    assert step_line(21540, 48300, None, "x") == "step time        p50 21.5 µs, p99 48.3 µs (x)"


def test_the_run_summary_says_microseconds_and_the_loop_rate():
    r = RunResult(ticks=100, running_ticks=90, rate_hz=1000.0, step_ns_p50=21540.0, step_ns_p99=48300.0,
                  errors=ErrorSummary(90, 1e-3, 2e-3, 5e-4, 1e-3),
                  estimates=Backlash(1.0, 0.05, -0.05), drive_idle=True, prepared_ticks=88)
    out = io.StringIO()
    print_summary(r, out=out)
    assert "step time        p50 21.5 µs, p99 48.3 µs at 1000 Hz (88 of 90 tracking ticks prepared" in out.getvalue()
    assert "step_ns" not in out.getvalue()
