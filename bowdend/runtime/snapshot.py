"""What the daemon tells about itself: the status snapshot another thread reads while it runs,
and the result summary it fills when the loop has ended. Apart from the loop (bowdend.runtime.daemon)
because neither is on a tick's path.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bowdend.control.backlash import Backlash

STEP_RING = 1 << 17            # step_ns / wake_late_ns samples the daemon keeps (~131 s at 1 kHz)


def status(d: Any) -> dict:
    """A snapshot for `bowdend status`. Reads attributes the loop thread replaces
    whole (no locking needed under the GIL) and costs the loop nothing."""
    r = d.result
    n = min(r.ticks, STEP_RING)
    recent = min(n, 10_000)
    idx = (np.arange(r.ticks - recent, r.ticks) % STEP_RING) if recent else np.zeros(0, dtype=int)
    steps = d._step_ring[idx]
    p50 = p99 = None
    if recent:   # one percentile call: status runs in the loop's sleep, keep it short
        p50, p99 = (float(x) for x in np.percentile(steps, [50, 99]))
    est = Backlash(*d.axis.estimates())
    st = {
        "state": d.phase.name.lower(),
        "uptime_s": (d.clock() - d.started_ns) / 1e9 if d.started_ns else 0.0,
        "ticks": r.ticks, "running_ticks": r.running_ticks, "missed": d.ticker.missed,
        "step_ns_p50": p50, "step_ns_p99": p99, "loop_rate_hz": d.cfg.loop.rate_hz,
        "m": est.m, "c_r": est.c_r, "c_l": est.c_l,
        "rmse_10s": d.axis.rmse_10s(),
        "fault": r.fault, "log": d.writer.paths[-1] if d.writer else None,
        "malformed": d._io_total("malformed"),
        "bus_errors": d._io_total("bus_errors"), "unknown_frames": d._io_total("unknown"),
        "send_errors": d._io_total("send_errors"), "realtime_refused": list(r.realtime_refused),
        "reference": d.axis.live_cfg.reference.kind, "setpoints": d.inputs.counts(),
        "changes": list(d.inputs.events[-20:]), "delay": d.axis.delay(),
    }
    if d.cfg.multi:
        # every axis; the keys above that are one axis's (m, c_r, c_l, rmse_10s, reference,
        # setpoints, delay) stay the first axis's, for readers of a one-axis status
        st["fault_axis"] = r.fault_axis
        st["axes"] = [axis_status(d, i, ax) for i, ax in enumerate(d.axes)]
    return st


def axis_status(d: Any, i: int, ax: Any) -> dict:
    """One axis of a status of several: what `bowdend status` shows per cable."""
    est = Backlash(*ax.estimates())
    r = d.result
    return {"name": ax.name, "rmse_10s": ax.rmse_10s(), "m": est.m, "c_r": est.c_r, "c_l": est.c_l,
            "delay": ax.delay(), "reference": ax.live_cfg.reference.kind, "setpoints": d.inputs.counts(i),
            "fault": r.fault if r.fault_axis == ax.name else None}


def axis_result(d: Any, i: int, ax: Any) -> dict:
    """One axis of a result of several: its errors, estimates, preview, reference, setpoints."""
    kind = ax.live_cfg.reference.kind
    e = ax.stats.summary()
    return {"name": ax.name, "errors": e.as_dict() if e is not None else None,
            "estimates": Backlash(*ax.estimates())._asdict(), "delay": ax.delay(), "reference": kind,
            "setpoints": d.inputs.counts(i) if kind == "stream" or d.inputs.receivers[i] else {},
            "fault": d.result.fault if d.result.fault_axis == ax.name else None}


def finish(d: Any) -> None:
    """The run's result summary from the loop's counters, once the loop has ended; closes the log."""
    r = d.result
    r.missed = d.ticker.missed
    r.reference = d.axis.live_cfg.reference.kind
    r.setpoints = d.inputs.counts() if r.reference == "stream" or d.inputs.receiver else {}
    r.changes = list(d.inputs.events)
    if d.cfg.multi:
        r.axes = [axis_result(d, i, ax) for i, ax in enumerate(d.axes)]
    d.inputs.close()
    r.errors = d.axis.stats.summary()
    r.estimates = Backlash(*d.axis.estimates())
    r.delay = d.axis.delay()
    t = d._io_total
    r.malformed, r.bus_errors, r.unknown_frames = t("malformed"), t("bus_errors"), t("unknown")
    r.send_errors, r.receive_errors = t("send_errors"), t("receive_errors")
    r.frames_received, r.frames_handled = t("received"), t("handled")
    r.rate_hz = float(d.cfg.loop.rate_hz)
    n = min(r.ticks, STEP_RING)
    if n:
        r.step_ns_p50, r.step_ns_p99 = (float(x) for x in np.percentile(d._step_ring[:n], [50, 99]))
        r.wake_late_ns_p50, r.wake_late_ns_p99 = (float(x) for x in np.percentile(d._late_ring[:n], [50, 99]))
    if d.writer is not None:
        d.writer.close()
        r.log_dropped = d.writer.dropped
        r.log_files = list(d.writer.paths)
        err = d.writer.error
        if err and not d._log_failed:
            d._log_failed = True
            r.log_error = repr(err)
            d.log.error("log_write_failed", error=repr(err), path=r.log_path, when="closing")
    d.log.info("loop_end", ticks=r.ticks, missed=r.missed, fault=r.fault, reason=r.stop_reason,
               drive_idle=r.drive_idle)
