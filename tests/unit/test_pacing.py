"""Pacing of the log writer in its own process (log.writer: process): the writer reads what it
needs from the CDR payloads, and places its work between the loop's deadlines even though the
loop's records reach it through the pipe in batches, several ticks old."""

from __future__ import annotations

import time

from bowdend.log import pacing, schema
from bowdend.log.events import pack_event
from bowdend.log.proc import ProcessLogWriter
from bowdend.log.reader import read_ticks
from bowdend.log.sink import EVENT, PREVIEW, TENSION, TICK
from bowdend.log.writer import TickLogWriter

PERIOD = 1_000_000


def tick(i: int, t_ns: int, late: int = 7_000, step: int = 30_000) -> schema.TickRecord:
    return schema.TickRecord(i, t_ns, 0.1, 0.0, 0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 1.0, 0.05, -0.05, late, step, 0, 2)


def test_payload_and_record_give_the_same_tick_time_and_step():
    r = tick(41, 123_456_789_000, late=11_000, step=29_000)
    for kind, payload in ((TICK, schema.encode(r)), (TICK | 2 << 3, schema.encode(r))):
        assert pacing.tick_time((kind, payload), True) == (41, 123_456_789_000) == pacing.tick_time(r, False)
        assert pacing.late_step((kind, payload), True) == 40_000 == pacing.late_step(r, False)
    ten = schema.TensionRecord(41, 123_456_789_000, 12.5)
    assert pacing.tick_time((TENSION, schema.encode_tension(ten)), True) == (41, 123_456_789_000)
    assert pacing.late_step((TENSION, schema.encode_tension(ten)), True) == -1     # not a tick: no step time
    pre = schema.PreviewRecord(41, 123_456_789_000, 0.02, 0.3, 0.01, 10.0, 0.0, 2)
    assert pacing.tick_time((PREVIEW, schema.encode_preview(pre)), True) == (41, 123_456_789_000)
    ev = pack_event(schema.EventRecord(41, 123_456_789_000, "controller.gamma", 0.1, 0.2, None))
    assert pacing.tick_time((EVENT, ev), True) is None
    assert pacing.tick_time((TICK, b"\x00\x01"), True) is None                    # too short to read


class FakeClock:
    def __init__(self, now: int) -> None:
        self.now = now
        self.slept = 0

    def monotonic_ns(self) -> int:
        return self.now

    def perf_counter_ns(self) -> int:
        return self.now

    def sleep(self, s: float) -> None:
        self.now += int(s * 1e9)
        self.slept += int(s * 1e9)


def _waiting_writer(tmp_path, newest_t: int) -> TickLogWriter:
    w = TickLogWriter(tmp_path / "w.mcap", metadata={"config": "x"}, encoded=True)
    for i in range(16):                 # a pipe batch: the newest record several ticks old
        t = newest_t - (15 - i) * PERIOD
        w._q.append((TICK, schema.encode(tick(i, t))))
    w._period_ns = PERIOD
    w._rec_cost_ns = 5_000
    return w


def test_a_stale_batch_still_places_the_work_between_the_loops_deadlines(tmp_path, monkeypatch):
    """The newest record is 5.7 periods old when the writer wakes: the next deadline is on the
    same grid. The writer works only where its records and the margins fit before that deadline
    (and after the loop's step); before, it took the stale tail for a late loop, polled for
    three periods and then wrote at whatever phase it had reached."""
    base = 10**12
    for phase in (100_000, 450_000, 700_000, 950_000):
        clock = FakeClock(base + 5 * PERIOD + phase)
        monkeypatch.setattr(pacing, "time", clock)
        w = _waiting_writer(tmp_path, base)
        need = 8 * w._rec_cost_ns + pacing._PACE_MARGIN_NS + pacing._LOOP_LEAD_NS
        w._wait_for_window(8, False)
        into = (clock.now - base) % PERIOD            # where in the loop's period the work starts
        assert into + need <= PERIOD, (phase, into)
        assert clock.slept < 2 * PERIOD, (phase, clock.slept)
        if phase + need > PERIOD:                    # no room left in this period: after the step
            assert into >= 37_000, (phase, into)


def test_the_paced_writer_process_keeps_up_with_a_live_1khz_loop(tmp_path):
    """With pacing in the writer process (t_ns on the shared monotonic clock): nothing falls
    behind or is lost, at one record per tick and at eight."""
    for n in (1, 8):
        path = tmp_path / f"live{n}.mcap"
        w = ProcessLogWriter(path, metadata={"config": "x"})
        w.start()
        deadline = time.monotonic_ns() + PERIOD
        for k in range(800):
            dt = deadline - time.monotonic_ns()
            if dt > 0:
                time.sleep(dt * 1e-9)
            late = max(0, time.monotonic_ns() - deadline)
            for j in range(n):
                w.write(tick(k * n + j, deadline, late=late, step=20_000))
            deadline += PERIOD
        st = w.close()
        assert st.error is None and st.dropped == 0 and st.written == 800 * n
        assert read_ticks(path)["tick"].tolist() == list(range(800 * n))


def test_a_backlog_is_written_unpaced(tmp_path, monkeypatch):
    """Pacing never costs throughput: more than _PACE_BACKLOG records waiting are written at once,
    without waiting for the loop's windows; a normal batch is paced."""
    waits: list[int] = []
    # the writer thread sleeps (flush_interval 60 s, nothing wakes it): this test drains by hand
    w = TickLogWriter(tmp_path / "b.mcap", metadata={"config": "x"}, encoded=True, flush_interval=60.0)
    w.start()
    monkeypatch.setattr(w, "_wait_for_window", lambda k, finishing: waits.append(k))
    try:
        t0 = time.monotonic_ns()
        n = pacing._PACE_BACKLOG + 100
        for i in range(n):
            w._q.append((TICK, schema.encode(tick(i, t0 + i * PERIOD))))
        w._drain(n, pace=True)
        assert waits == [] and not w._q
        for i in range(n, n + 16):
            w._q.append((TICK, schema.encode(tick(i, t0 + i * PERIOD))))
        w._drain(16, pace=True)
        assert sum(waits) == 16 and not w._q
    finally:
        st = w.close()
    assert st.error is None and st.written == n + 16
