"""The log writer's chunk flushes vs the loop, and the SIGKILL loss, per ``log.writer_sched``
(issue 19: N axes write N times the records). Run through bench_logging (``--sched-ab``,
``--kill-loss``): see its docstring."""

from __future__ import annotations

import math
import os
import shutil

import numpy as np

from bowdend.log import schema
from bowdend.log.writer import TickLogWriter
from tests.bench import common


class Volume:
    """Every TickRecord the loop logs written ``n`` times (the volume of ``n`` axes on one channel,
    until the loop has several): wraps the writers' ``write`` in this process for the block."""

    def __init__(self, n: int) -> None:
        self.n = n

    def __enter__(self):
        from bowdend.log.proc import ProcessLogWriter
        self._origs = {cls: cls.write for cls in (ProcessLogWriter, TickLogWriter)}
        if self.n > 1:
            extra, tick = range(self.n - 1), schema.TickRecord
            for cls, orig in self._origs.items():
                def write(w, rec, _orig=orig):  # type: ignore[no-untyped-def]
                    _orig(w, rec)
                    if rec.__class__ is tick:
                        for _ in extra:
                            _orig(w, rec)
                cls.write = write
        return self

    def __exit__(self, *exc):
        for cls, orig in self._origs.items():
            cls.write = orig


class LoopSlice:
    """The loop thread asks for a short EEVDF slice (``child.ask_slice(ns, this_thread=True)``
    right after its setup_realtime) for the block: what the loop side could add (a waking task
    with a shorter slice than the running one preempts it). Bench-only, for the comparison."""

    def __init__(self, ns: int | None) -> None:
        self.ns = ns

    def __enter__(self):
        from bowdend import child
        from bowdend.runtime import daemon
        self._orig = orig = daemon.setup_realtime
        if self.ns:
            ns = self.ns

            def setup(*a, **k):  # type: ignore[no-untyped-def]
                rep = orig(*a, **k)
                child.ask_slice(ns, this_thread=True)
                return rep
            daemon.setup_realtime = setup
        return self

    def __exit__(self, *exc):
        from bowdend.runtime import daemon
        daemon.setup_realtime = self._orig


def control_windows(t: np.ndarray, spans, period: int, shift_ns: int = 100_000_000) -> dict:
    """The chunk-flush statistic over windows with no flush: each chunk flush's window moved
    ``shift_ns`` later (between two flushes at any volume here): the worst late+step of the
    ticks in each, p50/p90/max. What the host's noise alone gives that statistic in this run."""
    dl = t["t_ns"].astype(np.int64)
    done = t["wake_late_ns"].astype(np.int64) + t["step_ns"].astype(np.int64)
    order = np.argsort(dl)
    dl, done = dl[order], done[order]
    worst = []
    for s0, e0, chunk in spans:
        if not chunk:
            continue
        a, b = np.searchsorted(dl, [s0 + shift_ns, e0 + shift_ns + period])
        if b > a and done[a:b].max() < common.PAUSE_NS:
            worst.append(done[a:b].max() / 1e3)
    w = np.asarray(worst, dtype=float)
    return {"windows": len(w), "p50_us": common.pct(w, 50), "p90_us": common.pct(w, 90),
            "max_us": float(w.max()) if len(w) else math.nan}


SCHEDS = ("normal", "yield", "idle")


def sched_ab(seconds: float, runs: int, log=print, scheds: tuple[str, ...] = SCHEDS, volumes: tuple[int, ...] = (1,),
             priorities: tuple[int | None, ...] = (None,), chunks: tuple[int | None, ...] = (None,)) -> dict:
    """log.writer_sched choices side by side, interleaved (every configuration once per round):
    the worst late+step of the ticks each chunk flush of the writer process touched, and the
    untouched ticks. Configurations: each sched x volume (TickRecords per tick, see Volume) x
    loop priority (None: no real-time scheduling; N: the loop at SCHED_FIFO N) x chunk size
    (``log.chunk_kib``; None: the configured default)."""
    from tests.bench.bench_logging import live
    confs = [(s, v, p, k) for p in priorities for v in volumes for k in chunks for s in scheds]
    out: dict = {_key(*c): [] for c in confs}
    for i in range(runs):
        for sched, vol, prio, kib in confs:
            # "yield+loop": log.writer_sched yield and the loop thread at a 0.1 ms slice (LoopSlice)
            name, _, loop = sched.partition("+")
            ov = ([f"log.writer_sched={name}"] + ([f"loop.priority={prio}"] if prio else [])
                  + ([f"log.chunk_kib={kib}"] if kib else []))
            x = live(seconds, "null", "process", *ov, volume=vol, loop_slice_ns=100_000 if loop else None)
            c, rest = x["stall"]["chunk"], x["stall"]["rest"]
            key = _key(sched, vol, prio, kib)
            out[key].append({
                "p50_us": c["event_done_us_p50"], "p90_us": c["event_done_us_p90"], "max_us": c["event_done_us_max"],
                "flushes": c["batches"], "flush_us_p50": c["batch_us_p50"],
                "batch_p90_us": x["stall"]["batch"]["event_done_us_p90"], "control_p90_us": x["stall"]["control"]["p90_us"],
                "rest_p99_us": rest["done_us_p99"], "rest_p999_us": rest["done_us_p999"],
                "dropped": x["dropped"], "max_queue_depth": x["max_queue_depth"], "loadavg": x["loadavg"],
                "bytes_per_tick": x["bytes"] / max(x["ticks"], 1)})
            log(f"  {key} run {i + 1}/{runs}: worst late+step per chunk flush p50/p90/max "
                f"{c['event_done_us_p50']:.0f}/{c['event_done_us_p90']:.0f}/{c['event_done_us_max']:.0f} us "
                f"({c['batches']} flushes, {c['batch_us_p50']:.0f} us each); other batches p90 "
                f"{x['stall']['batch']['event_done_us_p90']:.0f} us; no-flush windows p90 "
                f"{x['stall']['control']['p90_us']:.0f} us; untouched ticks p99/p99.9 "
                f"{rest['done_us_p99']:.0f}/{rest['done_us_p999']:.0f} us; load {x['loadavg'][0]:.2f}")
    fields = ("p50_us", "p90_us", "max_us", "batch_p90_us", "control_p90_us", "rest_p99_us", "rest_p999_us", "flushes",
              "flush_us_p50", "bytes_per_tick")
    med = {k: {f: common.med(r[f] for r in v) for f in fields} for k, v in out.items()}
    for k, m in med.items():
        log(f"  {k} (median of {runs}): per chunk flush p50/p90/max {m['p50_us']:.0f}/{m['p90_us']:.0f}/"
            f"{m['max_us']:.0f} us; other batches p90 {m['batch_p90_us']:.0f} us; no-flush windows p90 "
            f"{m['control_p90_us']:.0f} us; untouched p99/p99.9 "
            f"{m['rest_p99_us']:.0f}/{m['rest_p999_us']:.0f} us")
    return {"runs": out, "median": med, "seconds": seconds}


def _key(sched: str, volume: int, priority: int | None, chunk_kib: int | None = None) -> str:
    return (f"writer_sched {sched}, volume x{volume}, loop {f'SCHED_FIFO {priority}' if priority else 'SCHED_OTHER'}"
            + (f", chunk {chunk_kib} KiB" if chunk_kib else ""))


def serve(path: str, sched: str, volume: int, seconds: float, chunk_kib: int = 0) -> None:
    """A Daemon on the null bus logging to ``path`` (``volume`` TickRecords per tick), until killed:
    the process kill_loss SIGKILLs. The t_ns of the last TickRecord the loop handed to the writer
    goes to ``path + ".handed"`` (a shared mapping: it survives the SIGKILL). ``chunk_kib``: 0 for
    the configured log.chunk_kib."""
    import mmap
    import struct
    from bowdend.log.ports import ProcAxis
    from bowdend.runtime.daemon import Daemon
    common.quiet_events()
    cfg = common.bench_cfg("log.writer=process", f"log.writer_sched={sched}",
                           *([f"log.chunk_kib={chunk_kib}"] if chunk_kib else []))
    bus = common.NullBus(cfg)
    with open(path + ".handed", "w+b") as f:
        f.write(bytes(8))
        f.flush()
        mm = mmap.mmap(f.fileno(), 8)
    put, tick = struct.Struct("<q").pack_into, schema.TickRecord
    with Volume(volume):
        orig = ProcAxis.write       # the loop writes every axis's records through its port (issue 19)

        def write(port, rec):  # type: ignore[no-untyped-def]
            orig(port, rec)
            if rec.__class__ is tick:
                put(mm, 0, rec.t_ns)
        ProcAxis.write = write      # type: ignore[method-assign]
        try:
            Daemon(cfg, bus, duration=seconds, log_path=path).run()
        finally:
            ProcAxis.write = orig   # type: ignore[method-assign]


def kill_loss(kills: int, scheds: tuple[str, ...], volumes: tuple[int, ...], burners: int, log=print,
              chunks: tuple[int | None, ...] = (None,)) -> dict:
    """SIGKILL the daemon at a random moment (0.5-2.5 s after its loop started logging) with
    ``burners`` CPU-bound processes at normal priority beside it (a saturated machine), each
    sched x volume interleaved. Lost: the ticks the loop had handed to the writer (serve's
    ".handed") but the log does not hold, read once the writer process finished the file; and
    the time from the last tick in the file to the kill, as test_kill reads it (at once)."""
    import random
    import signal
    import struct
    import subprocess
    import sys
    import time
    import warnings
    from bowdend.log.reader import read_ticks
    rng = random.Random(20261217)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(burners)]
    out: dict = {}
    tmp = common.tmpdir()
    code = ("import sys; from tests.bench.bench_flush import serve; "
            "serve(sys.argv[1], sys.argv[2], int(sys.argv[3]), 60.0, int(sys.argv[4]))")

    def handed(path: str) -> int:
        try:
            with open(path + ".handed", "rb") as f:
                return struct.unpack("<q", f.read(8))[0]
        except (OSError, struct.error):
            return 0
    try:
        for i, kib, sched, vol in ((i, k, s, v) for i in range(kills) for k in chunks for s in scheds for v in volumes):
            name = f"{sched} x{vol}" + (f" {kib} KiB" if kib else "")
            path = os.path.join(tmp, f"k-{sched}-{vol}-{kib}-{i}.mcap")
            proc = subprocess.Popen([sys.executable, "-c", code, path, sched, str(vol), str(kib or 0)],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not handed(path):
                time.sleep(0.02)
            time.sleep(rng.uniform(0.5, 2.5))
            kill_ns = time.monotonic_ns()
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(30)
            last_handed = handed(path)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                t0 = read_ticks(path)
                end = time.monotonic() + 60
                t = read_ticks(path)
                while t.truncated and time.monotonic() < end:
                    time.sleep(0.1)
                    t = read_ticks(path)
            last = int(t["t_ns"][-1]) if len(t) else 0
            r = {"lost_ticks": round((last_handed - last) / 1e6), "finished": not t.truncated,
                 "lost_ms_at_once": (kill_ns - int(t0["t_ns"][-1])) / 1e6 if len(t0) else math.inf}
            out.setdefault(name, []).append(r)
            log(f"  kill {name} {i + 1}/{kills}: {r['lost_ticks']} ticks handed to the writer "
                f"not in the log ({'finished' if r['finished'] else 'NOT finished'}); last tick in "
                f"the file {r['lost_ms_at_once']:.0f} ms before the kill (read at once)")
            os.unlink(path)
            os.unlink(path + ".handed")
    finally:
        for h in hogs:
            h.kill()
            h.wait()
        shutil.rmtree(tmp, ignore_errors=True)
    summ = {k: {"lost_ticks_median": common.med(r["lost_ticks"] for r in v), "lost_ticks_max": max(r["lost_ticks"] for r in v),
                "lost_ms_at_once_max": max(r["lost_ms_at_once"] for r in v),
                "unfinished": sum(not r["finished"] for r in v)} for k, v in out.items()}
    for k, m in summ.items():
        log(f"  kill {k}: ticks lost median/max {m['lost_ticks_median']:.0f}/{m['lost_ticks_max']:.0f}; "
            f"last tick in the file at most {m['lost_ms_at_once_max']:.0f} ms before the kill; "
            f"{m['unfinished']} files not finished")
    return {"runs": out, "summary": summ, "burners": burners}


def chunk_sizes(kibs: tuple[int, ...], seconds: float = 60.0, replays: int = 3, log=print) -> dict:
    """Per ``log.chunk_kib``: a ``seconds`` run of the Daemon on the simulated rig (real data,
    the product's writer) logged at that chunk size, its bytes per tick on disk (zstd, the
    whole file), and the wall time of ``bowdend replay LOG --json`` on it (a fresh process
    each, ``replays`` times, the sizes interleaved; median)."""
    import subprocess
    import sys
    import time
    from bowdend.log.reader import read_ticks
    from bowdend.runtime.daemon import Daemon
    exe = os.path.join(os.path.dirname(sys.executable), "bowdend")   # the console script, as a user runs it
    tmp = common.tmpdir()
    out: dict = {}
    try:
        for kib in kibs:
            cfg = common.bench_cfg(f"log.chunk_kib={kib}")
            path = os.path.join(tmp, f"c{kib}.mcap")
            la = common.loadavg()
            bus, rig_bus, rig = common.open_rig(cfg)
            try:
                r = Daemon(cfg, bus, duration=seconds, log_path=path, after_tick=common.rig_hook(cfg, rig)).run()
            finally:
                common.close_rig(bus, rig_bus, rig)
            n = len(read_ticks(path))
            out[kib] = {"ticks": n, "running_ticks": r.running_ticks, "bytes": os.path.getsize(path),
                        "bytes_per_tick": os.path.getsize(path) / max(n, 1), "loadavg_run": la, "replay_s": [],
                        "replay_loadavg": []}
            log(f"  chunk {kib} KiB: {seconds:g} s on the simulated rig, {n} ticks, "
                f"{out[kib]['bytes_per_tick']:.1f} B/tick on disk (zstd), load {la[0]:.2f}")
        for i in range(replays):
            for kib in kibs:
                path = os.path.join(tmp, f"c{kib}.mcap")
                la = common.loadavg()
                t0 = time.perf_counter()
                p = subprocess.run([exe, "replay", path, "--json"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                dt = time.perf_counter() - t0
                if p.returncode:
                    raise RuntimeError(f"bowdend replay exited {p.returncode}: {p.stderr.strip()}")
                out[kib]["replay_s"].append(dt)
                out[kib]["replay_loadavg"].append(la[0])
                log(f"  replay chunk {kib} KiB run {i + 1}/{replays}: {dt:.2f} s, load {la[0]:.2f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for kib, m in out.items():
        m["replay_s_median"] = common.med(m["replay_s"])
        log(f"  chunk {kib} KiB: {m['bytes_per_tick']:.1f} B/tick, replay median {m['replay_s_median']:.2f} s")
    return out
