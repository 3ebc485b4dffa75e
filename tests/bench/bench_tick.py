"""Per-tick cost: step_ns (wake → command sent) and where it goes, for the ODrive +
CiA 406 path, measured on the real Daemon from the outside.

Two buses:

- ``null``: :class:`tests.bench.common.NullBus`, a ``can.BusABC`` with canned
  replies to every SYNC (no rig thread, no message copies): the daemon's own cost.
- ``virtual``: python-can's ``virtual`` bus with the simulated rig in a thread
  (the embedded default): adds the bus's deep copies and the rig's GIL share.

each with and without the MCAP writer, at 1 and 5 kHz. Plain runs give step_ns as
the daemon measures it; an instrumented run per case wraps, from the outside, the
calls a tick makes and reports p50/p99 per segment:

    recv     bus.recv() calls of the drain (python-can BusABC.recv + the interface)
    decode   the adapters' on_frame handlers (struct unpack, state update)
    drain    the rest of FrameIO.drain (loop, counters, routing)
    control  the phase handler minus encode (reference, ad.step, checks)
    encode   motor.command_frames, or prepared_frames with loop.prepare (struct pack + Frame)
    send     FrameIO.send (bus.send of the command and the SYNC)
    other    the rest of step_ns (stale counters, stop check, SYNC append, poll_frames)
    record   after step_ns: flags, TickRecord, rings, counters (and the log write)
    write    TickLogWriter.write (the queue append)
    prep     before the deadline, outside step_ns: the spin window's work (loop.prepare):
             the drains that took frames and the controller step and frames built ahead
             (the empty drains that fill the rest of the spin are not counted)

The wrappers cost ~0.2 µs per wrapped call, so instrumented step_ns reads higher
than the plain runs; segment shares are what they are for.

Also the real thing: ``bowdend.runtime.runner.run(config.load(None), duration=60)`` (the
embedded default, logging to a temp dir), read back from its MCAP log: step_ns
median and p99 while RUNNING, wake lateness, missed deadlines (host pauses apart).

    python -m tests.bench.bench_tick [--quick] [--seconds 5] [--runs 3]
        [--embedded-seconds 60] [--embedded-runs 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from tests.support import spans as spans_mod

from bowdend import config
from bowdend.runtime import runner
from bowdend.runtime.daemon import Daemon
from bowdend.log import schema
from bowdend.log import writer as writer_mod
from tests.bench import common

SEGMENTS = ("recv", "decode", "drain", "control", "encode", "send", "other", "record", "write", "prep")
RUNNING = int(schema.Phase.RUNNING)


class TickProbe:
    """Times the calls one Daemon tick makes by wrapping them on the instances."""

    def __init__(self, d: Daemon, n: int) -> None:
        self.d = d
        self.n = n
        self.i = 0
        self.cols = {k: np.zeros(n, dtype=np.int64) for k in SEGMENTS + ("step", "tick", "phase_h")}
        self.keep = np.zeros(n, dtype=bool)
        acc = self.acc = dict.fromkeys(("recv", "decode", "drain", "phase", "encode", "send", "write"), 0)
        perf = time.perf_counter_ns

        def timed(name, fn):
            def w(*a, **k):
                t0 = perf()
                try:
                    return fn(*a, **k)
                finally:
                    acc[name] += perf() - t0
            return w

        ios = list(getattr(d, "ios", None) or [d.io])   # one FrameIO per bus
        for io in ios:
            io.bus.recv = timed("recv", io.bus.recv)
            for cid, h in list(io.routes.items()):
                io.routes[cid] = timed("decode", h)
            io.drain = timed("drain", io.drain)
            io.send = timed("send", io.send)
        d.axis.motor.command_frames = timed("encode", d.axis.motor.command_frames)
        if hasattr(d.axis.motor, "prepared_frames"):
            d.axis.motor.prepared_frames = timed("encode", d.axis.motor.prepared_frames)
        for ph, h in list(d._handlers.items()):
            d._handlers[ph] = timed("phase", h)
        self._write_wrapped = False
        spin = [0]
        orig_idle = d._idle

        def idle(*a):
            rx, prep = d._rx_total(), d.axis.prep
            t0 = perf()
            orig_idle(*a)
            if d._rx_total() != rx or d.axis.prep is not prep:    # work, not an empty poll
                spin[0] += perf() - t0
        d._idle = idle
        orig_tick = d._tick
        cols, keep = self.cols, self.keep

        def tick(wake):
            if not self._write_wrapped and d.writer is not None:
                d.writer.write = timed("write", d.writer.write)
                self._write_wrapped = True
            for k in acc:
                acc[k] = 0
            prep, spin[0] = spin[0], 0
            t0 = perf()
            orig_tick(wake)
            total = perf() - t0
            i = self.i
            if i >= n:
                return
            rec = d.latest
            step = rec.step_ns
            cols["tick"][i] = total
            cols["step"][i] = step
            cols["recv"][i] = acc["recv"]
            cols["decode"][i] = acc["decode"]
            cols["drain"][i] = acc["drain"] - acc["recv"] - acc["decode"]
            cols["control"][i] = acc["phase"] - acc["encode"]
            cols["encode"][i] = acc["encode"]
            cols["send"][i] = acc["send"]
            cols["other"][i] = step - acc["drain"] - acc["phase"] - acc["send"]
            cols["record"][i] = total - step - acc["write"]
            cols["write"][i] = acc["write"]
            cols["prep"][i] = prep
            cols["phase_h"][i] = acc["phase"]
            keep[i] = rec.phase == RUNNING
            self.i = i + 1

        d._tick = tick

    def stats(self) -> dict:
        m = self.keep[:self.i]
        out = {}
        for k in SEGMENTS + ("step", "tick"):
            a = self.cols[k][:self.i][m]
            out[k] = {"p50_ns": common.pct(a, 50), "p99_ns": common.pct(a, 99), "mean_ns": float(a.mean()) if len(a) else math.nan}
        return out


def run_case(bus_kind: str, rate: int, seconds: float, log: bool, instrument: bool,
             overrides: tuple[str, ...] = ()) -> dict:
    """One Daemon run; step_ns (RUNNING ticks) and, if instrumented, the segments."""
    cfg = common.bench_cfg(*overrides, rate_hz=rate)
    tmp = common.tmpdir() if log else None
    log_path = os.path.join(tmp, "tick.mcap") if tmp else None
    rig = None
    if bus_kind == "null":
        bus = common.NullBus(cfg)
    else:
        bus, rig_bus, rig = common.open_rig(cfg)
    la = common.loadavg()
    try:
        d = Daemon(cfg, bus, duration=seconds, log_path=log_path, after_tick=common.rig_hook(cfg, rig))
        n = int((seconds + 3) * rate)
        probe = TickProbe(d, n) if instrument else None
        wakes = common.WakeRecorder(d.ticker, n)
        r = d.run()
    finally:
        if rig is not None:
            common.close_rig(bus, rig_bus, rig)
        else:
            bus.shutdown()
    period = round(1e9 / rate)
    steps = common.daemon_steps(d)
    # RUNNING ticks: the last running_ticks before the stop (STOPPING is 1-2 ticks).
    run_steps = steps[-(r.running_ticks + 3):-3] if r.running_ticks > 10 else steps
    late, sk = wakes.arrays(skip_first=min(5, wakes.i))
    out = {"bus": bus_kind, "rate_hz": rate, "log": log, "instrumented": instrument, "loadavg": la,
           "overrides": list(overrides),
           "ticks": r.ticks, "running_ticks": r.running_ticks, "fault": r.fault,
           "step_p50_ns": common.pct(run_steps, 50), "step_p99_ns": common.pct(run_steps, 99),
           "step_max_ns": float(run_steps.max()) if len(run_steps) else math.nan,
           "timing": common.timing_stats(late, sk, period)}
    if probe is not None:
        out["segments"] = probe.stats()
    if d.writer is not None:
        st = d.writer.close()
        out["writer"] = {"written": st.written, "bytes": st.bytes, "busy_us_per_tick": st.busy_ns / max(st.written, 1) / 1e3,
                         "max_queue_depth": st.max_queue_depth, "dropped": st.dropped}
    if tmp:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


CASES = [("null", False), ("null", True), ("virtual", False), ("virtual", True)]

UDP_YAML = """\
can: {{interface: udp_multicast, channel: 239.74.163.2, port: 43113}}
loop: {{rate_hz: {rate}}}
motor: {{protocol: odrive, node_id: 1, rad_per_turn: 6.283185307}}
joint: {{protocol: cia406, node_id: 5, counts_per_rev: 16384}}
controller: {{mode: adaptive, preview_s: 0.010}}
reference: {{kind: sine, amplitude: 0.2, frequency: 0.5}}
safety: {{feedback_timeout: 0.05}}
sim: {{enabled: false}}
log: {{path: null}}
"""
NETNS_SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"


def child_udp(cfg_path: str, seconds: float, log: bool, instrument: bool) -> dict:
    """In the private netns: the daemon on udp_multicast, the rig in another process."""
    from bowdend.runtime import build
    cfg = config.load(cfg_path)
    rate = int(cfg.loop.rate_hz)
    tmp = common.tmpdir() if log else None
    bus = build.open_bus(cfg)
    la = common.loadavg()
    try:
        d = Daemon(cfg, bus, duration=seconds, log_path=os.path.join(tmp, "udp.mcap") if tmp else None)
        n = int((seconds + 3) * rate)
        probe = TickProbe(d, n) if instrument else None
        wakes = common.WakeRecorder(d.ticker, n)
        r = d.run()
    finally:
        bus.shutdown()
    steps = common.daemon_steps(d)
    run_steps = steps[-(r.running_ticks + 3):-3] if r.running_ticks > 10 else steps
    late, sk = wakes.arrays(skip_first=min(5, wakes.i))
    out = {"bus": "udp", "rate_hz": rate, "log": log, "instrumented": instrument, "loadavg": la,
           "ticks": r.ticks, "running_ticks": r.running_ticks, "fault": r.fault,
           "step_p50_ns": common.pct(run_steps, 50), "step_p99_ns": common.pct(run_steps, 99),
           "step_max_ns": float(run_steps.max()) if len(run_steps) else math.nan,
           "timing": common.timing_stats(late, sk, round(1e9 / rate))}
    if probe is not None:
        out["segments"] = probe.stats()
    if d.writer is not None:
        st = d.writer.close()
        out["writer"] = {"busy_us_per_tick": st.busy_ns / max(st.written, 1) / 1e3, "bytes": st.bytes}
    if tmp:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def run_udp_case(rate: int, seconds: float, log: bool, instrument: bool) -> dict | None:
    """The daemon with the simulated rig in another process (`bowdend sim`), on python-can's
    udp_multicast inside a private network namespace (docs/runtime.md, "Two processes, no hardware"):
    no GIL shared with the rig. None if unshare -n is not permitted here."""
    import subprocess
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        cfgp = os.path.join(tmp, "udp.yaml")
        Path(cfgp).write_text(UDP_YAML.format(rate=rate))
        py = sys.executable
        child = (f"{py} -m tests.bench.bench_tick --child-udp {cfgp} --seconds {seconds}"
                 + (" --child-log" if log else "") + (" --child-instrument" if instrument else ""))
        script = (f"{NETNS_SETUP} && ({py} -m bowdend.cli sim -c {cfgp} --duration {seconds + 8} 2>/dev/null &) "
                  f"&& sleep 1 && {child}")
        p = subprocess.run(["unshare", "-n", "sh", "-c", script], capture_output=True, text=True,
                           cwd=Path(__file__).resolve().parents[2])
        if p.returncode != 0:
            return {"error": (p.stderr or p.stdout)[-500:]}
        return json.loads(p.stdout.strip().splitlines()[-1])


def _case(plain: list[dict], inst: dict, log_on: bool) -> dict:
    """Medians over the plain runs of one case, with its instrumented run beside them."""
    case = {
        "step_p50_ns": common.med(p["step_p50_ns"] for p in plain),
        "step_p99_ns": common.med(p["step_p99_ns"] for p in plain),
        "missed_share": common.med(p["timing"]["missed_share"] for p in plain),
        "wake_p90_ns": common.med(p["timing"]["p90_ns"] for p in plain),
        "pauses": sum(p["timing"]["pauses"] for p in plain),
        "faults": [p["fault"] for p in plain if p["fault"]],
        "loadavg": plain[0]["loadavg"], "runs": plain, "instrumented": inst,
    }
    if log_on:
        case["writer_busy_us_per_tick"] = common.med(p["writer"]["busy_us_per_tick"] for p in plain)
    return case


def run_segments(quick: bool, seconds: float | None = None, runs: int | None = None,
                 rates=(1000, 5000), log=print) -> dict:
    seconds = seconds or (1.5 if quick else 5.0)
    runs = runs or (1 if quick else 3)
    out: dict = {"seconds": seconds, "runs": runs, "cases": {}}
    for rate in rates:
        for bus_kind, lg in CASES:
            name = f"{bus_kind}{'+log' if lg else ''}@{rate}"
            plain = [run_case(bus_kind, rate, seconds, lg, False) for _ in range(runs)]
            inst = run_case(bus_kind, rate, seconds, lg, True)
            case = out["cases"][name] = _case(plain, inst, lg)
            seg = inst["segments"]
            log(f"  tick {name}: step p50 {case['step_p50_ns'] / 1e3:.1f}us p99 {case['step_p99_ns'] / 1e3:.1f}us"
                f" missed {case['missed_share']:.2%} | instrumented: " +
                " ".join(f"{k} {seg[k]['p50_ns'] / 1e3:.1f}" for k in SEGMENTS))
    if 1000 in rates and shutil.which("unshare"):
        for lg in (False, True):
            name = f"udp{'+log' if lg else ''}@1000"
            plain = [run_udp_case(1000, seconds, lg, False) for _ in range(runs)]
            if any(p is None or "error" in p for p in plain):
                out["udp_error"] = next(p for p in plain if p is None or "error" in p)
                log(f"  tick {name}: skipped ({out['udp_error']})")
                break
            inst = run_udp_case(1000, seconds, lg, True)
            case = out["cases"][name] = _case(plain, inst, lg)
            seg = inst.get("segments", {})
            log(f"  tick {name} (rig in another process): step p50 {case['step_p50_ns'] / 1e3:.1f}us "
                f"p99 {case['step_p99_ns'] / 1e3:.1f}us missed {case['missed_share']:.2%} | instrumented: " +
                " ".join(f"{k} {seg[k]['p50_ns'] / 1e3:.1f}" for k in SEGMENTS if k in seg))
    return out


# ------------------------------------------------------------------ the real thing


class BatchSpans:
    """(start, end, finished_a_chunk) monotonic ns of every batch the log writer wrote, in
    this process (``log.writer: thread``) and in the writer process (``log.writer: process``,
    which saves them at its end when $BOWDEND_BENCH_LOG_SPANS names a file). Read
    ``spans`` after the block, once the run closed its writer."""

    def __init__(self) -> None:
        self.spans: list[tuple[int, int, bool]] = []

    def __enter__(self):
        import tempfile
        self._here, self._undo = spans_mod.record_batch_spans()
        fd, self._path = tempfile.mkstemp(prefix="bowdend-spans-", suffix=".json")
        os.close(fd)
        os.unlink(self._path)
        spans_mod.set_child_env(self._path)
        return self

    def __exit__(self, *exc):
        self._undo()
        spans_mod.set_child_env(None)
        self.spans = [tuple(x) for x in self._here]
        if os.path.exists(self._path):
            with open(self._path) as f:
                self.spans += [tuple(x) for x in json.load(f)]
            os.unlink(self._path)


def read_log(path: str) -> np.ndarray:
    """All tick records of a bowdend MCAP log as a structured array (mcap's own reader,
    so this does not depend on bowdend.log.reader)."""
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        payloads = [m.data[4:] for _, _, m in make_reader(f).iter_messages(topics=[schema.TOPIC])]
    return np.frombuffer(b"".join(payloads), dtype=schema.DTYPE)


def stall_stats(t: np.ndarray, spans, period: int) -> dict:
    """Wake lateness and step_ns of the ticks whose deadline fell inside (or one period
    after) a writer batch, for chunk-finishing batches and the others, vs the rest.
    Ticks right after a host pause (a deadline jump or lateness >= 10 ms) are left out.
    Per batch ("event"): the worst late + step of the ticks it touched."""
    dl = t["t_ns"].astype(np.int64)
    late = t["wake_late_ns"].astype(np.int64)
    step = t["step_ns"].astype(np.int64)
    ticks = t["tick"].astype(np.int64)
    jump = np.concatenate([[0], np.diff(ticks) - 1]) * period + late
    paused = jump >= common.PAUSE_NS
    done = late + step
    out = {"paused_ticks_excluded": int(paused.sum())}
    hit_any = np.zeros(len(dl), dtype=bool)
    for label, sel in (("chunk", True), ("batch", False)):
        sp = np.array([(s, e) for s, e, c in spans if c == sel], dtype=np.int64).reshape(-1, 2)
        hit = np.zeros(len(dl), dtype=bool)
        ev = []
        if len(sp):
            sp = sp[np.argsort(sp[:, 0])]
            idx = np.searchsorted(sp[:, 0], dl + period, side="right") - 1   # batch started before deadline+period
            ok = idx >= 0
            hit[ok] = sp[idx[ok], 1] + period >= dl[ok]
            hit &= ~paused
            dur = (sp[:, 1] - sp[:, 0]) / 1e3
            ev_idx = idx[hit]
            if len(ev_idx):
                worst = np.zeros(len(sp), dtype=np.int64) - 1
                np.maximum.at(worst, ev_idx, done[hit])
                ev = worst[worst >= 0] / 1e3
        else:
            dur = np.zeros(0)
        ev = np.asarray(ev, dtype=float)
        hit_any |= hit
        out[label] = {"batches": int(len(sp)), "batch_us_p50": common.pct(dur, 50),
                      "batch_us_max": float(dur.max()) if len(dur) else math.nan,
                      "ticks_hit": int(hit.sum()),
                      "late_us_max": float(late[hit].max() / 1e3) if hit.any() else math.nan,
                      "late_us_p99": common.pct(late[hit], 99) / 1e3,
                      "step_us_max": float(step[hit].max() / 1e3) if hit.any() else math.nan,
                      "step_us_p99": common.pct(step[hit], 99) / 1e3,
                      "event_done_us_p50": common.pct(ev, 50), "event_done_us_p90": common.pct(ev, 90),
                      "event_done_us_max": float(ev.max()) if len(ev) else math.nan}
    rest = ~hit_any & ~paused
    out["rest"] = {"ticks": int(rest.sum()), "late_us_max": float(late[rest].max() / 1e3) if rest.any() else math.nan,
                   "late_us_p99": common.pct(late[rest], 99) / 1e3,
                   "step_us_max": float(step[rest].max() / 1e3) if rest.any() else math.nan,
                   "step_us_p99": common.pct(step[rest], 99) / 1e3,
                   "done_us_p99": common.pct(done[rest], 99) / 1e3,
                   "done_us_p999": common.pct(done[rest], 99.9) / 1e3}
    return out


def embedded_run(seconds: float) -> dict:
    """`bowdend run --duration S` on the embedded default (log to a temp dir), in this
    process, via bowdend.runtime.runner.run, read back from the log."""
    common.quiet_events()
    cfg = config.load(None)
    tmp = common.tmpdir()
    path = os.path.join(tmp, "embedded.mcap")
    held = []
    la = common.loadavg()
    t0 = time.monotonic()
    with BatchSpans() as spans:
        r = runner.run(cfg, duration=seconds, log_path=path, attach=held.append)
    wall = time.monotonic() - t0
    d = held[0]
    wst = d.writer.close()
    size = os.path.getsize(path)
    t = read_log(path)
    period = round(1e9 / cfg.loop.rate_hz)
    run_m = t["phase"] == RUNNING
    tr = t[run_m]
    ticks = t["tick"].astype(np.int64)
    skipped = np.concatenate([[0], np.diff(ticks) - 1])
    timing = common.timing_stats(t["wake_late_ns"].astype(np.int64), skipped, period)
    # bytes on disk per tick: file minus an empty log of the same config
    empty = os.path.join(tmp, "empty.mcap")
    from bowdend.runtime.daemon import log_metadata
    from bowdend.runtime import build
    w = writer_mod.TickLogWriter(empty, metadata=log_metadata(cfg, build.controller_params(cfg)),
                                 chunk_size=cfg.log.chunk_kib * 1024, compression=cfg.log.compression)
    w.start()
    base = w.close().bytes
    shutil.rmtree(tmp, ignore_errors=True)
    return {
        "seconds": seconds, "wall_s": wall, "loadavg": la, "loadavg_end": common.loadavg(),
        "ticks": r.ticks, "running_ticks": r.running_ticks, "missed": r.missed, "fault": r.fault,
        "exit_code": r.exit_code, "log_dropped": r.log_dropped,
        "summary_step_ns_p50": r.step_ns_p50, "summary_step_ns_p99": r.step_ns_p99,
        "step_p50_ns": common.pct(tr["step_ns"], 50), "step_p90_ns": common.pct(tr["step_ns"], 90),
        "step_p99_ns": common.pct(tr["step_ns"], 99), "step_max_ns": float(tr["step_ns"].max()),
        "timing": timing,
        "rmse_last_half": r.errors.rmse_last_half if r.errors else None,
        "log": {"bytes": size, "bytes_empty": base, "ticks": len(t),
                "bytes_per_tick": (size - base) / max(len(t), 1),
                "writer_busy_us_per_tick": wst.busy_ns / max(wst.written, 1) / 1e3,
                "max_queue_depth": wst.max_queue_depth, "dropped": wst.dropped,
                "stall": stall_stats(t, spans.spans, period)},
    }


def run_embedded(quick: bool, seconds: float | None = None, runs: int | None = None, log=print) -> dict:
    seconds = seconds or (10.0 if quick else 60.0)
    runs = runs or (1 if quick else 3)
    rs = []
    for i in range(runs):
        e = embedded_run(seconds)
        rs.append(e)
        log(f"  embedded default {seconds:g} s run {i + 1}/{runs}: step p50 {e['step_p50_ns'] / 1e3:.1f}us "
            f"p99 {e['step_p99_ns'] / 1e3:.1f}us missed {e['timing']['missed_share']:.3%} "
            f"(raw {e['missed']}/{e['ticks'] + e['missed']}), pauses {e['timing']['pauses']}, "
            f"load {e['loadavg']}")
    keys = ("step_p50_ns", "step_p90_ns", "step_p99_ns", "step_max_ns")
    summary = {k: common.med(e[k] for e in rs) for k in keys}
    for k in ("p50_ns", "p90_ns", "p99_ns", "max_ns", "missed_share", "pauses", "pause_total_ms"):
        summary[f"wake_{k}"] = common.med(e["timing"][k] for e in rs)
    summary["missed_share_raw"] = common.med(e["missed"] / (e["ticks"] + e["missed"]) for e in rs)
    summary["bytes_per_tick"] = common.med(e["log"]["bytes_per_tick"] for e in rs)
    summary["writer_busy_us_per_tick"] = common.med(e["log"]["writer_busy_us_per_tick"] for e in rs)
    summary["chunk_stall_late_us_max"] = common.med(e["log"]["stall"]["chunk"]["late_us_max"] for e in rs)
    summary["chunk_stall_step_us_max"] = common.med(e["log"]["stall"]["chunk"]["step_us_max"] for e in rs)
    return {"seconds": seconds, "runs": rs, "median": summary}


def run(quick: bool = False, log=print, **kw) -> dict:
    return {"segments": run_segments(quick, log=log), "embedded": run_embedded(quick, log=log)}


def _fmt_seg(seg: dict) -> str:
    return " ".join(f"{k} {seg[k]['p50_ns'] / 1e3:.1f}/{seg[k]['p99_ns'] / 1e3:.1f}" for k in SEGMENTS)


def rows(res: dict) -> list[dict]:
    out = []
    for name, c in res["segments"]["cases"].items():
        out.append({"bench": "tick", "what": f"step_ns {name} p50/p99 (plain runs)",
                    "value": f"{c['step_p50_ns'] / 1e3:.1f}/{c['step_p99_ns'] / 1e3:.1f} us; missed {c['missed_share']:.2%}"
                             + (f"; writer {c['writer_busy_us_per_tick']:.1f} us/tick" if "writer_busy_us_per_tick" in c else ""),
                    "loadavg": c["loadavg"]})
        seg = c["instrumented"]["segments"]
        out.append({"bench": "tick", "what": f"segments {name} p50/p99 us (instrumented)",
                    "value": _fmt_seg(seg), "loadavg": c["instrumented"]["loadavg"]})
    e = res["embedded"]
    m = e["median"]
    out.append({"bench": "tick", "what": f"embedded default {e['seconds']:g} s (runner.run, log on) step_ns p50/p90/p99/max",
                "value": f"{m['step_p50_ns'] / 1e3:.1f}/{m['step_p90_ns'] / 1e3:.1f}/{m['step_p99_ns'] / 1e3:.1f}/"
                         f"{m['step_max_ns'] / 1e3:.0f} us; missed {m['wake_missed_share']:.3%} "
                         f"(raw {m['missed_share_raw']:.3%}); pauses {m['wake_pauses']:g} ({m['wake_pause_total_ms']:.0f} ms); "
                         f"wake p50/p90/p99 {m['wake_p50_ns'] / 1e3:.1f}/{m['wake_p90_ns'] / 1e3:.1f}/{m['wake_p99_ns'] / 1e3:.1f} us",
                "loadavg": e["runs"][0]["loadavg"]})
    return out


def targets(res: dict) -> list[dict]:
    out = []
    m = res["embedded"]["median"]
    out.append({"target": "step_ns incl. logging median <= 30 us (embedded default, 1 kHz)",
                "value": f"{m['step_p50_ns'] / 1e3:.1f} us", "holds": m["step_p50_ns"] <= 30_000})
    out.append({"target": "step_ns incl. logging p99 <= 100 us (embedded default, 1 kHz)",
                "value": f"{m['step_p99_ns'] / 1e3:.1f} us", "holds": m["step_p99_ns"] <= 100_000})
    cs = res["segments"]["cases"]
    for bus in ("null", "virtual"):
        a, b = cs.get(f"{bus}+log@1000"), cs.get(f"{bus}+log@5000")
        if a and b:
            out.append({"target": f"5 kHz same per-tick cost as 1 kHz ({bus}+log, step p50)",
                        "value": f"{b['step_p50_ns'] / 1e3:.1f} us vs {a['step_p50_ns'] / 1e3:.1f} us; "
                                 f"missed at 5 kHz {b['missed_share']:.2%}",
                        "holds": b["step_p50_ns"] <= 1.2 * a["step_p50_ns"] and b["missed_share"] < 0.01})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seconds", type=float)
    ap.add_argument("--runs", type=int)
    ap.add_argument("--rates", default="1000,5000")
    ap.add_argument("--embedded-seconds", type=float)
    ap.add_argument("--embedded-runs", type=int)
    ap.add_argument("--skip-embedded", action="store_true")
    ap.add_argument("--skip-segments", action="store_true")
    ap.add_argument("--json")
    ap.add_argument("--child-udp", help=argparse.SUPPRESS)
    ap.add_argument("--child-log", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--child-instrument", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    common.quiet_events()
    if args.child_udp:
        print(json.dumps(child_udp(args.child_udp, args.seconds, args.child_log, args.child_instrument),
                         default=float))
        return 0
    res: dict = {}
    if not args.skip_segments:
        res["segments"] = run_segments(args.quick, args.seconds, args.runs,
                                       tuple(int(x) for x in args.rates.split(",")))
    if not args.skip_embedded:
        res["embedded"] = run_embedded(args.quick, args.embedded_seconds, args.embedded_runs)
    both = "segments" in res and "embedded" in res
    common.report(res, rows(res) if both else [], targets(res) if both else [], args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
