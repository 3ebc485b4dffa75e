"""Pacing of the tick-log writer thread: its work goes in small sub-batches between loop ticks.

The writer thread's Python work (encoding, ``mcap.Writer.add_message``, chunk
indexing) holds the GIL; a loop thread waking up meanwhile waits for it (up to the
interpreter's switch interval).  With ``pace=True`` (default) the writer therefore
works in small sub-batches placed *between* loop ticks: the newest queued record's
``t_ns`` is the deadline of the tick the loop just finished, so the next wake-up is one
period later, and a sub-batch only starts if it is expected to end
``_PACE_MARGIN_NS`` before it.  Chunk compression runs in zstandard/lz4 C code with
the GIL released.  Pacing switches itself off when ``t_ns`` is not on this process's
``time.monotonic_ns`` clock (replays, tests) and during ``TickLogWriter.close``.
"""

from __future__ import annotations

import collections
import struct
import time
from typing import Any, Callable

from bowdend.log import schema
from bowdend.log.sink import EVENT, TICK, McapSink

# Pacing: the writer thread writes at most this many records between two loop ticks
# per sub-batch, and finishes each sub-batch this long before the next loop deadline.
_PACE_BATCH = 8
_PACE_MARGIN_NS = 100_000
# The log writer process (encoded records) keeps also out of the loop's spin before a deadline
# (loop.spin_us, 200 µs by default, plus its wake-up).
_LOOP_LEAD_NS = 250_000
# Records waiting beyond which the writer catches up unpaced (~0.5 s of one axis at 1 kHz with
# its preview; the pipe's batches alone are 16).
_PACE_BACKLOG = 1024
_TICK_FIELDS = len(schema.FIELDS)
# Encoded records (the log writer process: (kind, CDR payload)): where a tick payload holds the
# fields pacing reads. A tick of any axis has kind TICK in its low bits (bowdend.log.sink).
_HDR = len(schema.CDR_HEADER)
_TICK_T = struct.Struct("<Q")
_I64 = struct.Struct("<q")
_OFF_TICK = _HDR + schema._offset(schema.DTYPE, "tick")
_OFF_T = schema.T_NS_OFFSET
_OFF_LATE = _HDR + schema._offset(schema.DTYPE, "wake_late_ns")
_OFF_STEP = _HDR + schema._offset(schema.DTYPE, "step_ns")
_TICK_SIZE = _HDR + schema.DTYPE.itemsize


def tick_time(item: Any, encoded: bool) -> tuple[int, int] | None:
    """(tick, t_ns) of a queued record (every record but an event starts with its tick and t_ns,
    in a payload too), None for an event or a record too short to read."""
    if encoded:
        kind, data = item
        if kind == EVENT or len(data) < _OFF_T + 8:
            return None
        return _TICK_T.unpack_from(data, _OFF_TICK)[0], _I64.unpack_from(data, _OFF_T)[0]
    return int(item[0]), int(item[1])


def late_step(item: Any, encoded: bool) -> int:
    """wake_late_ns + step_ns of a tick record (-1 for any other record)."""
    if encoded:
        kind, data = item
        if kind & 7 != TICK or len(data) != _TICK_SIZE:
            return -1
        return _I64.unpack_from(data, _OFF_LATE)[0] + _I64.unpack_from(data, _OFF_STEP)[0]
    return int(item[13]) + int(item[14]) if len(item) == _TICK_FIELDS else -1

class _PacedDrain:
    """The writer thread's drain of the queue, paced (a mixin of :class:`~bowdend.log.writer.TickLogWriter`,
    which sets these attributes)."""

    _q: collections.deque[Any]
    _sink: McapSink | None
    encoded: bool
    _stop: bool
    _period_ns: int
    _rec_cost_ns: int
    _chunk_cost_ns: int
    _dropped_thread: int
    _busy_ns: int
    _t_ns: Callable[[Any], int | None]     # TickLogWriter's: the t_ns of a queued record

    def _drain(self, n: int, pace: bool) -> None:
        """Write the ``n`` oldest queued records, in small sub-batches when pacing. A backlog of
        more than ``_PACE_BACKLOG`` records is written unpaced: pacing must never cost throughput
        (a writer that cannot keep up within the loop's windows, e.g. several axes with raw frames,
        would otherwise fall behind until the queue drops records)."""
        if n > _PACE_BACKLOG:
            pace = False
        q = self._q
        pop = q.popleft
        sink = self._sink
        assert sink is not None
        perf = time.perf_counter_ns
        write = sink.write_encoded if self.encoded else sink.write_iter
        if pace and n >= 2:  # the loop period, from the queued ticks (robust to skipped ticks)
            try:
                a, b = tick_time(q[0], self.encoded), tick_time(q[n - 1], self.encoded)
                if a is not None and b is not None:
                    dtick = b[0] - a[0]
                    if dtick > 0 and 0 < b[1] - a[1] < dtick * 10**9:
                        self._period_ns = int((b[1] - a[1]) // dtick)
            except Exception:  # malformed records are the sink's business (rejected)
                pass
        left = n
        while left:
            if pace:
                k = self._pace_batch()
                k = min(left, k)
                try:
                    self._wait_for_window(k, sink.will_finish_chunk(k))
                except Exception:  # a malformed record must not stop the logging
                    pass
            else:
                k = left
            batch = [pop() for _ in range(k)]
            left -= k
            done0 = sink.written + sink.rejected + sink.extra_written
            chunks0 = sink.chunks
            t0 = perf()
            try:
                write(batch)
            except BaseException:
                # Records of this sub-batch the sink did not get to are lost.
                self._dropped_thread += k - (sink.written + sink.rejected + sink.extra_written - done0)
                self._busy_ns += perf() - t0
                raise
            dt = perf() - t0
            self._busy_ns += dt
            if pace:  # learn what a record and a chunk finish cost, for the pacing
                if sink.chunks == chunks0:
                    self._rec_cost_ns += (dt // k - self._rec_cost_ns) >> 3
                else:
                    extra = max(dt - k * self._rec_cost_ns, 0)
                    self._chunk_cost_ns += (extra - self._chunk_cost_ns) >> 2

    def _pace_batch(self) -> int:
        room = self._period_ns * 6 // 10 - _PACE_MARGIN_NS
        return max(1, min(_PACE_BATCH, room // max(self._rec_cost_ns, 1)))

    def _wait_for_window(self, k: int, finishing: bool) -> None:
        """Sleep until ``k`` records can be written before the loop's next deadline.

        The newest queued record's ``t_ns`` is the deadline of the tick the loop last
        completed; the next one is ``period`` later.  Python work on this thread holds
        the GIL, and a loop thread waking meanwhile waits up to the switch interval, so
        batches are placed between the loop's write() and its next wake-up.  Gives up
        (proceeds anyway) if the loop does not produce a record within a few periods, or
        if ``t_ns`` is not on this process's monotonic clock.
        """
        q = self._q
        mono = time.monotonic_ns
        sleep = time.sleep
        period = self._period_ns
        need = k * self._rec_cost_ns + (self._chunk_cost_ns if finishing else 0) + _PACE_MARGIN_NS
        if self.encoded:    # another process: its loop is already awake and spinning before the deadline
            need += _LOOP_LEAD_NS
        if need > period - _PACE_MARGIN_NS:
            need = period - _PACE_MARGIN_NS  # can never fit: aim for right after write()
        now = mono()
        give_up = now + 3 * period
        while not self._stop:
            tail = q[-1]
            t_last = self._t_ns(tail)
            if t_last is None:
                return
            since = now - t_last
            if since < 0 or since > 50 * period:
                return  # not a live loop on our clock
            next_deadline = t_last + period
            if self.encoded and now >= next_deadline:
                # The log writer process: the loop's records come through the pipe in batches, so
                # the newest may be several ticks old; its deadlines stay on the same grid.
                next_deadline = t_last + (since // period + 1) * period
            if now + need <= next_deadline:
                return
            if now >= give_up:
                return
            # The loop wakes at next_deadline and calls write() after its step: sleep
            # until then (step time from the record itself), then poll for the record.
            if now < next_deadline:
                # wake_late_ns + step_ns of the last tick (the tail may be another record: tension,
                # setpoint, event, whose t_ns is its tick's too)
                after = late_step(tail, self.encoded)
                if not 0 <= after < period // 2:
                    after = period // 10
                sleep((next_deadline - now + after + 20_000) * 1e-9)
            else:
                # The loop is late with this tick: check back coarsely (every wake-up
                # of this thread asks for the GIL, which the loop may be holding).
                sleep(max(period // 4, 100_000) * 1e-9)
            now = mono()
