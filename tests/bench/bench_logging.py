"""Logging: writer-thread µs per tick, bytes per tick on disk, and the longest stall
a chunk flush causes in the loop.

- Live: the real Daemon at 1 kHz on the null bus (no rig thread, so what the loop
  suffers is the writer's doing) with the MCAP log on, read back from its log.
  Every writer-thread batch (``_McapSink.write_iter``: encode + mcap + chunk
  compression when a chunk fills) is timed from the outside; the ticks whose
  deadline fell inside a batch that finished a chunk (or within one period after
  it) are compared with the ticks no batch touched: max/p99 wake lateness and
  step_ns. The chunk stall is the worst wake lateness plus step_ns of those ticks.
- Bulk: records handed to a TickLogWriter at once and drained with no competing
  thread (pure writer cost), and bytes per tick for zstd / lz4 / none on the same
  records (taken from a live log of the embedded default, so the data is real).
- The embedded default's own numbers come from bench_tick's 60 s runs (run_all).

- ``--sched-ab``: ``log.writer_sched`` choices side by side, interleaved round by round
  (``--scheds normal,yield,idle``; ``yield+loop``: the loop thread also asks for a 0.1 ms slice),
  x ``--volume 1 8`` (TickRecords per tick: the log volume of 8 axes) x ``--priority 0 50``
  (the loop without real-time scheduling / at SCHED_FIFO 50): per chunk flush the worst
  late+step of the ticks it touched, p50/p90/max, and the same statistic over windows with no
  flush (the host's noise in that run).
- ``--chunk-sizes --chunk-kib 256,32``: per chunk size, bytes per tick of a 60 s log of the
  simulated rig and the wall time of ``bowdend replay`` on it (median of ``--runs``).
- ``--kill-loss K``: K SIGKILLs per ``--scheds`` x ``--volume`` beside ``--burners`` CPU-bound
  processes: the ticks the loop had handed to the writer that the finished log lacks.

    python -m tests.bench.bench_logging [--quick] [--seconds 20] [--runs 3] [--json out.json]
    python -m tests.bench.bench_logging --sched-ab --seconds 8 --runs 3 --volume 1 8 --priority 0 50
    python -m tests.bench.bench_logging --kill-loss 4 --volume 1 8 --burners 2 [--chunk-kib 32]
    python -m tests.bench.bench_logging --sched-ab --chunk-kib 256,64,32 --scheds normal,yield --volume 1 8
    python -m tests.bench.bench_logging --chunk-sizes --chunk-kib 256,32 --runs 3
"""

from __future__ import annotations

import argparse
import math
import os
import shutil

import numpy as np

from bowdend.runtime.daemon import Daemon
from bowdend.log import schema
from bowdend.log.writer import TickLogWriter
from tests.bench import common
from tests.bench.bench_flush import SCHEDS, LoopSlice, Volume, chunk_sizes, control_windows, kill_loss, sched_ab
from tests.bench.bench_tick import BatchSpans, stall_stats

META = {"config": "bench", "version": "bench"}


def read_log(path: str) -> np.ndarray:
    """The /bowdend/tick records of a log as a structured array (mcap's own reader; the
    other channels, e.g. /bowdend/event, left out)."""
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        payloads = [m.data[4:] for _, ch, m in make_reader(f).iter_messages(topics=[schema.TOPIC])]
    return np.frombuffer(b"".join(payloads), dtype=schema.DTYPE)


def live(seconds: float, bus_kind: str = "null", writer: str = "thread", *overrides: str, volume: int = 1,
         loop_slice_ns: int | None = None) -> dict:
    # the flush-collision analysis times the writer's batches (BatchSpans: in this process for
    # the thread writer, in the writer process for the process writer)
    cfg = common.bench_cfg(f"log.writer={writer}", *overrides)
    tmp = common.tmpdir()
    path = os.path.join(tmp, "live.mcap")
    la = common.loadavg()
    if bus_kind == "null":
        bus, rig = common.NullBus(cfg), None
    else:
        bus, rig_bus, rig = common.open_rig(cfg)
    try:
        with BatchSpans() as spans, Volume(volume), LoopSlice(loop_slice_ns):
            d = Daemon(cfg, bus, duration=seconds, log_path=path, after_tick=common.rig_hook(cfg, rig))
            r = d.run()
    finally:
        if rig is not None:
            common.close_rig(bus, rig_bus, rig)
        else:
            bus.shutdown()
    st = d.writer.close()
    t = read_log(path)
    shutil.rmtree(tmp, ignore_errors=True)
    if volume > 1:                      # each tick once (its copies carry the same numbers)
        t = t[np.unique(t["tick"], return_index=True)[1]]
    period = round(1e9 / cfg.loop.rate_hz)
    s = stall_stats(t, spans.spans, period)
    s["control"] = control_windows(t, spans.spans, period)
    chunk = s["chunk"]
    # how far past its deadline each tick's command went out
    done = t["wake_late_ns"].astype(np.int64) + t["step_ns"].astype(np.int64)
    return {"bus": bus_kind, "seconds": seconds, "volume": volume, "loadavg": la, "ticks": r.ticks, "fault": r.fault,
            "written": st.written, "bytes": st.bytes, "bytes_per_tick_gross": st.bytes / max(st.written, 1),
            "writer_busy_us_per_tick": st.busy_ns / max(st.written, 1) / 1e3,
            "max_queue_depth": st.max_queue_depth, "dropped": st.dropped,
            "stall": s, "done_us_max_all": float(done.max() / 1e3),
            "chunk_batch_us_max": chunk["batch_us_max"], "rest_late_us_max": s["rest"]["late_us_max"]}


WRITERS = ("off", "thread", "process")


def tail_run(seconds: float, writer: str, priority: int | None = None) -> dict:
    """One Daemon run on the null bus with the log off or on (``log.writer``): the tail of
    late+step (how far past its deadline each command went out) over the RUNNING ticks,
    from the daemon's own rings; host pauses (>= 10 ms) counted apart."""
    ov = [f"log.writer={'process' if writer == 'off' else writer}"] + ([f"loop.priority={priority}"] if priority else [])
    cfg = common.bench_cfg(*ov)
    tmp = common.tmpdir()
    path = None if writer == "off" else os.path.join(tmp, "tail.mcap")
    bus = common.NullBus(cfg)
    la = common.loadavg()
    try:
        d = Daemon(cfg, bus, duration=seconds, log_path=path)
        r = d.run()
    finally:
        bus.shutdown()
        shutil.rmtree(tmp, ignore_errors=True)
    n = min(r.ticks, len(d._step_ring))
    sl = slice(max(0, n - r.running_ticks - 3) + 1000, n - 3)      # RUNNING, the first second dropped
    done = d._late_ring[sl].astype(np.int64) + d._step_ring[sl].astype(np.int64)
    pause = done >= common.PAUSE_NS
    ok = done[~pause]
    return {"writer": writer, "loadavg": la, "fault": r.fault, "missed": r.missed, "pauses": int(pause.sum()),
            "p50_us": common.pct(ok, 50) / 1e3, "p99_us": common.pct(ok, 99) / 1e3,
            "p999_us": common.pct(ok, 99.9) / 1e3, "max_us": float(ok.max()) / 1e3 if len(ok) else math.nan}


def tails(seconds: float, runs: int, log=print, priority: int | None = None) -> dict:
    """off / thread / process interleaved, ``runs`` rounds: what the log adds to the tail.
    ``priority``: the loop thread at SCHED_FIFO (as the service runs it), so the writer
    process cannot preempt it."""
    out: dict = {w: [] for w in WRITERS}
    for i in range(runs):
        for w in WRITERS:
            out[w].append(tail_run(seconds, w, priority))
    med = {w: {k: common.med(x[k] for x in out[w]) for k in ("p50_us", "p99_us", "p999_us", "max_us", "missed")}
           for w in WRITERS}
    for w in WRITERS:
        m = med[w]
        log(f"  logging tail null bus{f' SCHED_FIFO {priority}' if priority else ''}, log {w}: late+step p50/p99/p99.9/max {m['p50_us']:.0f}/{m['p99_us']:.0f}/"
            f"{m['p999_us']:.0f}/{m['max_us']:.0f} us, missed {m['missed']:g}")
    return {"runs": out, "median": med, "seconds": seconds, "priority": priority}


def bulk(records: list, compression: str, runs: int, tmp: str) -> dict:
    """Writer-thread cost (busy_ns / record) and bytes per tick, nothing else running."""
    costs, sizes = [], []
    for i in range(runs):
        path = os.path.join(tmp, f"bulk_{compression}_{i}.mcap")
        w = TickLogWriter(path, metadata=META, compression=compression, max_queue=len(records) + 1,
                          flush_interval=3600)
        w.start()
        for rec in records:
            w.write(rec)
        st = w.close()
        costs.append(st.busy_ns / max(st.written, 1) / 1e3)
        sizes.append(st.bytes)
        os.unlink(path)
    empty = os.path.join(tmp, "empty.mcap")
    w = TickLogWriter(empty, metadata=META, compression=compression)
    w.start()
    base = w.close().bytes
    os.unlink(empty)
    return {"compression": compression, "writer_us_per_tick": common.med(costs),
            "bytes_per_tick": (common.med(sizes) - base) / len(records)}


def layout_sizes(records: list, tmp: str) -> dict:
    """Bytes per tick (zstd) for chunk sizes and with/without MessageIndex records (16 B per
    message, outside the compressed chunk; bowdend's reader walks the chunks and does not
    need them), straight through mcap.Writer; and the Python heap the Writer keeps per
    chunk until finish() (chunk indexes), by tracemalloc."""
    import gc
    import tracemalloc
    from mcap.writer import CompressionType, IndexType, Writer
    out = {}
    for chunk_kib in (64, 256, 1024):
        for mi in (True, False):
            path = os.path.join(tmp, "layout.mcap")
            idx = IndexType.ALL if mi else IndexType.ALL & ~IndexType.MESSAGE
            with open(path, "wb") as f:
                w = Writer(f, chunk_size=chunk_kib * 1024, compression=CompressionType.ZSTD, index_types=idx)
                w.start()
                sid = w.register_schema(schema.SCHEMA_NAME, schema.SCHEMA_ENCODING, schema.SCHEMA_TEXT.encode())
                ch = w.register_channel(schema.TOPIC, schema.MESSAGE_ENCODING, sid)
                if chunk_kib == 64 and mi:
                    gc.collect()
                    tracemalloc.start()
                    base = tracemalloc.take_snapshot()
                for i, r in enumerate(records):
                    w.add_message(ch, r[1], schema.encode(r), r[1], i)
                if chunk_kib == 64 and mi:
                    w.flush() if hasattr(w, "flush") else None
                    gc.collect()
                    snap = tracemalloc.take_snapshot()
                    tracemalloc.stop()
                    grown = sum(x.size_diff for x in snap.compare_to(base, "filename"))
                    chunks = len(getattr(w, "_Writer__chunk_indices", []))
                    out["writer_heap_bytes_per_chunk"] = grown / max(chunks, 1)
                    out["chunks_64k"] = chunks
                    out["ticks_per_chunk_64k"] = len(records) / max(chunks, 1)
                w.finish()
            out[f"{chunk_kib}KiB{'' if mi else ' no MessageIndex'}"] = os.path.getsize(path) / len(records)
            os.unlink(path)
    return out


def real_records(seconds: float) -> list:
    """Records of a live run on the simulated rig (real-looking data for the sizes)."""
    cfg = common.bench_cfg()
    tmp = common.tmpdir()
    path = os.path.join(tmp, "src.mcap")
    bus, rig_bus, rig = common.open_rig(cfg)
    try:
        r = Daemon(cfg, bus, duration=seconds, log_path=path, after_tick=common.rig_hook(cfg, rig)).run()
        assert r.running_ticks > 0, r.fault   # real records: the rig answered
    finally:
        common.close_rig(bus, rig_bus, rig)
    t = read_log(path)
    shutil.rmtree(tmp, ignore_errors=True)
    cols = [t[n].tolist() for n in schema.FIELD_NAMES]
    return [schema.TickRecord._make(row) for row in zip(*cols)]


def run(quick: bool = False, seconds: float | None = None, runs: int | None = None, log=print) -> dict:
    common.quiet_events()
    seconds = seconds or (5.0 if quick else 20.0)
    runs = runs or (1 if quick else 3)
    lv, lvp = [], []
    for i in range(runs):
        for w, acc in (("thread", lv), ("process", lvp)):
            x = live(seconds, writer=w)
            acc.append(x)
            c = x["stall"]["chunk"]
            log(f"  logging live null+log writer {w} {seconds:g} s run {i + 1}/{runs}: writer {x['writer_busy_us_per_tick']:.1f} us/tick, "
                f"{c['batches']} chunk batches (max {c['batch_us_max']:.0f} us), worst late+step per chunk flush p90 "
                f"{c['event_done_us_p90']:.0f} us; collided ticks late max {c['late_us_max']:.0f} us step max "
                f"{c['step_us_max']:.0f} us vs rest late max {x['stall']['rest']['late_us_max']:.0f} us step max "
                f"{x['stall']['rest']['step_us_max']:.0f} us")
    tl = tails(seconds, runs, log)
    recs = real_records(3.0 if quick else 10.0)
    tmp = common.tmpdir()
    try:
        bk = {c: bulk(recs, c, runs, tmp) for c in ("zstd", "lz4", "none")}
        lay = layout_sizes(recs, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    log("  logging bulk: " + ", ".join(f"{c} {b['writer_us_per_tick']:.1f} us/tick {b['bytes_per_tick']:.1f} B/tick"
                                        for c, b in bk.items()))
    med = {
        "writer_busy_us_per_tick": common.med(x["writer_busy_us_per_tick"] for x in lv),
        "chunk_late_us_max": common.med(x["stall"]["chunk"]["late_us_max"] for x in lv),
        "chunk_step_us_max": common.med(x["stall"]["chunk"]["step_us_max"] for x in lv),
        "chunk_late_us_p99": common.med(x["stall"]["chunk"]["late_us_p99"] for x in lv),
        "batch_late_us_max": common.med(x["stall"]["batch"]["late_us_max"] for x in lv),
        "batch_step_us_max": common.med(x["stall"]["batch"]["step_us_max"] for x in lv),
        "rest_late_us_max": common.med(x["stall"]["rest"]["late_us_max"] for x in lv),
        "rest_step_us_max": common.med(x["stall"]["rest"]["step_us_max"] for x in lv),
        "chunk_batch_us_max": common.med(x["stall"]["chunk"]["batch_us_max"] for x in lv),
        "chunk_batch_us_p50": common.med(x["stall"]["chunk"]["batch_us_p50"] for x in lv),
        "batch_us_p50": common.med(x["stall"]["batch"]["batch_us_p50"] for x in lv),
        "chunk_event_done_us_p50": common.med(x["stall"]["chunk"]["event_done_us_p50"] for x in lv),
        "chunk_event_done_us_max": common.med(x["stall"]["chunk"]["event_done_us_max"] for x in lv),
        "chunk_event_done_us_p90": common.med(x["stall"]["chunk"]["event_done_us_p90"] for x in lv),
        "batch_event_done_us_p90": common.med(x["stall"]["batch"]["event_done_us_p90"] for x in lv),
        "batch_event_done_us_p50": common.med(x["stall"]["batch"]["event_done_us_p50"] for x in lv),
        "rest_done_us_p99": common.med(x["stall"]["rest"]["done_us_p99"] for x in lv),
        "rest_done_us_p999": common.med(x["stall"]["rest"]["done_us_p999"] for x in lv),
    }
    med_p = {k: common.med(x["stall"][part][key] for x in lvp) for k, (part, key) in {
        "chunk_event_done_us_p50": ("chunk", "event_done_us_p50"), "chunk_event_done_us_p90": ("chunk", "event_done_us_p90"),
        "chunk_event_done_us_max": ("chunk", "event_done_us_max"), "chunk_batch_us_p50": ("chunk", "batch_us_p50"),
        "batch_event_done_us_p50": ("batch", "event_done_us_p50"), "batch_event_done_us_p90": ("batch", "event_done_us_p90"),
        "rest_done_us_p99": ("rest", "done_us_p99"), "rest_done_us_p999": ("rest", "done_us_p999")}.items()}
    med_p["chunks"] = common.med(x["stall"]["chunk"]["batches"] for x in lvp)
    log("  logging layout (zstd B/tick): " + ", ".join(f"{k} {v:.1f}" for k, v in lay.items()))
    return {"seconds": seconds, "runs": runs, "live": lv, "median": med, "live_process": lvp, "median_process": med_p,
            "bulk": bk, "bulk_records": len(recs), "layout": lay, "tails": tl}


def rows(res: dict, embedded: dict | None = None) -> list[dict]:
    m = res["median"]
    la = res["live"][0]["loadavg"]
    out = [
        {"bench": "logging", "what": "writer thread us/tick: live (null bus, paced) / bulk zstd / lz4 / none",
         "value": f"{m['writer_busy_us_per_tick']:.1f} / {res['bulk']['zstd']['writer_us_per_tick']:.1f} / "
                  f"{res['bulk']['lz4']['writer_us_per_tick']:.1f} / {res['bulk']['none']['writer_us_per_tick']:.1f} us",
         "loadavg": la},
        {"bench": "logging", "what": "bytes/tick on disk (real records): zstd / lz4 / none",
         "value": f"{res['bulk']['zstd']['bytes_per_tick']:.1f} / {res['bulk']['lz4']['bytes_per_tick']:.1f} / "
                  f"{res['bulk']['none']['bytes_per_tick']:.1f} B", "loadavg": la},
        {"bench": "logging", "what": "file layout, zstd B/tick (gross, incl. summary): chunk size x MessageIndex",
         "value": ", ".join(f"{k} {v:.1f}" for k, v in res.get("layout", {}).items() if "KiB" in k)
                  + (f"; mcap.Writer keeps {res['layout']['writer_heap_bytes_per_chunk']:.0f} B of heap per chunk "
                     f"({res['layout']['ticks_per_chunk_64k']:.0f} ticks/chunk at 64 KiB) until finish()"
                     if "writer_heap_bytes_per_chunk" in res.get("layout", {}) else ""),
         "loadavg": la},
        {"bench": "logging", "what": "late+step tail, null bus, log off / thread / process: p99 | p99.9 | max",
         "value": " / ".join(f"{res['tails']['median'][w]['p99_us']:.0f} | {res['tails']['median'][w]['p999_us']:.0f} | "
                             f"{res['tails']['median'][w]['max_us']:.0f}" for w in WRITERS) + " us", "loadavg": la},
        {"bench": "logging", "what": "log.writer thread: chunk flush vs loop (null bus): worst late+step per flush p50/max",
         "value": f"{m['chunk_event_done_us_p50']:.0f} / {m['chunk_event_done_us_max']:.0f} us per chunk flush "
                  f"(flush batch p50 {m['chunk_batch_us_p50']:.0f} us); other batches p50 {m['batch_event_done_us_p50']:.0f} us "
                  f"(batch {m['batch_us_p50']:.0f} us); untouched ticks late+step p99/p99.9 "
                  f"{m['rest_done_us_p99']:.0f}/{m['rest_done_us_p999']:.0f} us", "loadavg": la},
        {"bench": "logging", "what": "log.writer process (the default): chunk flush in the writer process vs loop (null bus): worst late+step per flush p50/p90/max",
         "value": (lambda mp: f"{mp['chunk_event_done_us_p50']:.0f} / {mp['chunk_event_done_us_p90']:.0f} / "
                              f"{mp['chunk_event_done_us_max']:.0f} us over {mp['chunks']:.0f} flushes per run "
                              f"(flush p50 {mp['chunk_batch_us_p50']:.0f} us); other batches p50/p90 "
                              f"{mp['batch_event_done_us_p50']:.0f}/{mp['batch_event_done_us_p90']:.0f} us; untouched ticks "
                              f"late+step p99/p99.9 {mp['rest_done_us_p99']:.0f}/{mp['rest_done_us_p999']:.0f} us")(res["median_process"])
         if "median_process" in res else "n/a", "loadavg": la},
        {"bench": "logging", "what": "chunk-flush collisions (null bus): wake late max / step max",
         "value": f"chunk batches (max {m['chunk_batch_us_max']:.0f} us long): late {m['chunk_late_us_max']:.0f} us, "
                  f"step {m['chunk_step_us_max']:.0f} us; other batches: late {m['batch_late_us_max']:.0f} us, step "
                  f"{m['batch_step_us_max']:.0f} us; untouched ticks: late {m['rest_late_us_max']:.0f} us, step "
                  f"{m['rest_step_us_max']:.0f} us", "loadavg": la},
    ]
    if embedded:
        e = embedded["median"]
        out.append({"bench": "logging", "what": "embedded default 60 s: B/tick, writer us/tick, chunk-collided late/step max",
                    "value": f"{e['bytes_per_tick']:.1f} B, {e['writer_busy_us_per_tick']:.1f} us, "
                             f"{e['chunk_stall_late_us_max']:.0f} / {e['chunk_stall_step_us_max']:.0f} us",
                    "loadavg": embedded["runs"][0]["loadavg"]})
    return out


def targets(res: dict, embedded: dict | None = None) -> list[dict]:
    m = res["median"]
    stall = m["chunk_late_us_max"]
    # A chunk flush "causes" what the collided ticks show beyond the untouched ones.
    excess_late = m["chunk_late_us_max"] - m["rest_late_us_max"]
    excess_step = m["chunk_step_us_max"] - m["rest_step_us_max"]
    tm = res["tails"]["median"]
    excess = tm["process"]["p999_us"] - tm["off"]["p999_us"]
    out = []
    if "median_process" in res:
        mp = res["median_process"]
        out.append({"target": "logging stall <= 200 us (log.writer process, the default: chunk flush in the writer process vs the loop, null bus: worst late+step of the ticks a flush touched, p90 over flushes)",
                    "value": f"p50 {mp['chunk_event_done_us_p50']:.0f} us, p90 {mp['chunk_event_done_us_p90']:.0f} us, max "
                             f"{mp['chunk_event_done_us_max']:.0f} us (untouched ticks late+step p99.9 {mp['rest_done_us_p999']:.0f} us)",
                    "holds": mp["chunk_event_done_us_p90"] <= 200})
    out += [{"target": "logging tail: p99.9 of late+step with the process writer minus without (null bus; noise-dominated on a shared VM)",
            "value": f"{excess:+.0f} us (p99.9 {tm['process']['p999_us']:.0f} vs {tm['off']['p999_us']:.0f} us; "
                     f"thread writer {tm['thread']['p999_us'] - tm['off']['p999_us']:+.0f} us)",
            "holds": excess <= 200}]
    out += [{"target": "log.writer thread (not the default; for comparison): stall <= 200 us (chunk flush, null bus: worst late+step of the ticks a flush touched, p90 over flushes)",
            "value": f"p50 {m['chunk_event_done_us_p50']:.0f} us, p90 {m.get('chunk_event_done_us_p90', math.nan):.0f} us, "
                     f"max {m['chunk_event_done_us_max']:.0f} us (other batches p50 {m['batch_event_done_us_p50']:.0f} us, "
                     f"untouched ticks late+step p99.9 {m['rest_done_us_p999']:.0f} us); collided ticks "
                     f"late max {stall:.0f} us, step max {m['chunk_step_us_max']:.0f} us (vs untouched ticks "
                     f"{excess_late:+.0f} / {excess_step:+.0f} us)",
            "holds": m.get("chunk_event_done_us_p90", math.inf) <= 200}]
    b = res["bulk"]["zstd"]["bytes_per_tick"]
    out.append({"target": "logging <= 120 bytes/tick on disk (zstd, 64 KiB chunks)",
                "value": f"{b:.1f} B" + (f" (embedded 60 s: {embedded['median']['bytes_per_tick']:.1f} B)" if embedded else ""),
                "holds": b <= 120 and (embedded is None or embedded["median"]["bytes_per_tick"] <= 120)})
    return out


def _dump(res: dict, path: str | None) -> int:
    if path:
        import json
        with open(path, "w") as f:
            json.dump(res, f, indent=1, default=float)
    return 0


def _chunks(arg: str | None) -> tuple[int | None, ...]:
    return tuple(int(k) for k in arg.split(",")) if arg else (None,)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seconds", type=float)
    ap.add_argument("--runs", type=int)
    ap.add_argument("--json")
    ap.add_argument("--tails-only", action="store_true", help="only the off/thread/process tail comparison")
    ap.add_argument("--sched-ab", action="store_true", help="only log.writer_sched choices side by side (chunk-flush collisions), see --scheds --volume --priority")
    ap.add_argument("--priority", type=int, nargs="*",
                    help="with --tails-only: the loop at SCHED_FIFO this priority; with --sched-ab: the loop "
                         "priorities to compare (0: no real-time scheduling)")
    ap.add_argument("--scheds", default=",".join(SCHEDS), help="with --sched-ab: the log.writer_sched choices")
    ap.add_argument("--volume", type=int, nargs="*", default=[1],
                    help="with --sched-ab: TickRecords per tick (8: the volume of 8 axes)")
    ap.add_argument("--chunk-kib", help="with --sched-ab / --kill-loss: log.chunk_kib values to compare, e.g. 256,64,32")
    ap.add_argument("--kill-loss", type=int, metavar="KILLS",
                    help="only the SIGKILL loss: KILLS kills per --scheds x --volume, with --burners")
    ap.add_argument("--chunk-sizes", action="store_true",
                    help="only, per --chunk-kib: B/tick of a --seconds (60) run on the simulated rig and its replay time")
    ap.add_argument("--burners", type=int, default=2, help="with --kill-loss: CPU-bound processes beside it")
    args = ap.parse_args(argv)
    if args.chunk_sizes:
        common.quiet_events()
        res = chunk_sizes(tuple(k for k in _chunks(args.chunk_kib or "256,64,32") if k), args.seconds or 60.0,
                          args.runs or 3)
        return _dump(res, args.json)
    if args.kill_loss:
        res = kill_loss(args.kill_loss, tuple(args.scheds.split(",")), tuple(args.volume), args.burners,
                        chunks=_chunks(args.chunk_kib))
        return _dump(res, args.json)
    if args.sched_ab:
        common.quiet_events()
        prios = tuple(p or None for p in args.priority) if args.priority else (None,)
        res = sched_ab(args.seconds or 15.0, args.runs or 3, scheds=tuple(args.scheds.split(",")),
                       volumes=tuple(args.volume), priorities=prios, chunks=_chunks(args.chunk_kib))
        return _dump(res, args.json)
    if args.tails_only:
        common.quiet_events()
        res = tails(args.seconds or 20.0, args.runs or 3, priority=args.priority[0] if args.priority else None)
        return _dump(res, args.json)
    res = run(args.quick, args.seconds, args.runs)
    common.report(res, rows(res), targets(res), args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
