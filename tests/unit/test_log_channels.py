"""The log's /bowdend/setpoint_in and /bowdend/event channels and the REF_* flag bits: codecs
(golden bytes from the documented tables), both writers (thread and process), rotation,
truncation, and a log without setpoints."""

from __future__ import annotations

import json
import math
import shutil
import struct
import time

import numpy as np
import pytest

from bowdend.log import schema
from bowdend.log.channels import has_channel, read_events, read_setpoints, read_tension
from bowdend.log.events import MAX_EVENT_BYTES, EventError, decode_event, encode_event, pack_event, unpack_event
from bowdend.log.proc import BATCH, ProcessLogWriter
from bowdend.log.reader import read_ticks
from bowdend.log.schema import EventRecord, Flag, SetpointRecord, TickRecord
from bowdend.log.writer import TickLogWriter

NAN = math.nan
WRITERS = [TickLogWriter, ProcessLogWriter]


def tick(i: int, period_ns: int = 1_000_000) -> TickRecord:
    return TickRecord(i, 5_000 + i * period_ns, 0.1 * i, 0.0, 0.0, 0.0, -0.5 * i, 0.0, 0.0, 0.0,
                      1.0, 0.05, -0.05, 3, 40_000, int(Flag.REF_STALE) if i % 7 == 0 else 0, 2)


def setpoint(i: int, period_ns: int = 1_000_000) -> SetpointRecord:
    return SetpointRecord(i, 5_000 + i * period_ns, 1000 + i, 0.001 * i - 0.3, NAN if i % 3 else -1e-300 * i,
                          NAN if i % 2 else 12.5 + i, i % 2, (1, 0, 4, 5)[i % 4])


def event(i: int, period_ns: int = 1_000_000) -> EventRecord:
    return EventRecord(i, 5_000 + i * period_ns, "reference.amplitude", 0.25 + i, 0.125 * i,
                       {"blend_s": 0.5, "by": "bowdend set", "n": i})


def sp_bytes(rows: np.ndarray) -> list[bytes]:
    return [r.tobytes() for r in rows]


def expected_sp(recs: list[SetpointRecord]) -> list[bytes]:
    return sp_bytes(np.array([tuple(r) for r in recs], dtype=schema.SETPOINT_DTYPE))


# --------------------------------------------------------------------------- codecs


def test_setpoint_payload_matches_the_documented_layout():
    """CDR header 00 01 00 00, then int64 tick, t_ns, seq, float64 position, velocity,
    sender_t, uint8 source, status, little-endian, no padding: 54 bytes."""
    rec = SetpointRecord(5, 0x0102030405060708, 7, 1.0, -2.0, NAN, 1, 4)
    golden = bytes.fromhex(
        "00010000"
        "0500000000000000"             # tick 5
        "0807060504030201"             # t_ns
        "0700000000000000"             # seq 7
        "000000000000f03f"             # position 1.0
        "00000000000000c0"             # velocity -2.0
        "000000000000f87f"             # sender_t NaN (not sent)
        "01"                           # source 1: foxglove
        "04")                          # status 4: clipped
    assert schema.encode_setpoint(rec) == golden and schema.SETPOINT_PAYLOAD_SIZE == len(golden) == 54
    back = schema.decode_setpoint(golden)
    assert back[:5] == rec[:5] and math.isnan(back.sender_t) and back[6:] == (1, 4)
    assert schema.parse_schema_fields(schema.SETPOINT_SCHEMA_TEXT) == schema.SETPOINT_FIELDS
    assert schema.SETPOINT_SCHEMA_TEXT.isascii()
    row = np.frombuffer(golden, dtype=schema.SETPOINT_DTYPE, offset=4)[0]
    assert (int(row["tick"]), int(row["t_ns"]), int(row["seq"]), int(row["status"])) == (5, 0x0102030405060708, 7, 4)
    assert struct.unpack_from("<q", golden, schema.T_NS_OFFSET)[0] == rec.t_ns   # where the process writer looks
    with pytest.raises(struct.error):
        schema.encode_setpoint(rec._replace(status=256))
    with pytest.raises(ValueError):
        schema.decode_setpoint(golden[:-1])
    assert [int(s) for s in schema.SetpointStatus] == [1, 2, 4]


def test_the_reference_flag_bits_and_the_schema_comment():
    assert (int(Flag.REF_STALE), int(Flag.REF_CLIPPED), int(Flag.REF_BLEND)) == (512, 1024, 2048)
    assert [int(f) for f in Flag] == [1 << b for b in range(12)]
    comment = schema.SCHEMA_TEXT.split("uint32 flags", 1)[1].splitlines()[0]
    assert [int(w[3:]) for w in comment.replace(",", " ").split() if w.startswith("bit")] == list(range(12))


def test_event_json_is_the_documented_object():
    rec = EventRecord(12, 34, "reference.amplitude", 0.2, 0.1, None)
    golden = b'{"tick":12,"t_ns":34,"key":"reference.amplitude","old":0.2,"new":0.1,"detail":null}'
    assert encode_event(rec) == golden
    assert decode_event(golden) == rec
    packed = pack_event(rec)
    assert packed[:8] == (34).to_bytes(8, "little") and unpack_event(packed) == (34, golden)


def test_event_values_are_made_json_safe():
    class Thing:
        def __str__(self) -> str:
            return "a thing"

    rec = EventRecord(np.int64(3), 4, "controller.rate_limit", math.inf, (1, -math.inf, np.float64(0.5)),
                      {"nan": NAN, "arr": np.array([1.5, 2.5]), "set": {3, 1, 2}, "obj": Thing(), 7: "int key"})
    got = decode_event(encode_event(rec))
    assert got == EventRecord(3, 4, "controller.rate_limit", "inf", [1, "-inf", 0.5],
                              {"nan": None, "arr": [1.5, 2.5], "set": [1, 2, 3], "obj": "a thing", "7": "int key"})
    # a detail that is not a dict is wrapped; a key that is not a string is its str
    assert decode_event(encode_event(EventRecord(1, 2, 5, None, None, [1]))) == EventRecord(1, 2, "5", None, None,
                                                                                           {"value": [1]})


def test_an_event_that_cannot_be_json_is_refused_with_event_error_only():
    class Bad:
        def __str__(self) -> str:
            raise RuntimeError("no")

    loop: list = []
    loop.append(loop)
    bad = [EventRecord(1, 2, "k", Bad(), 0, None), EventRecord(1, 2, "k", loop, 0, None),
           EventRecord(True, 2, "k", 0, 0, None), EventRecord(1, 2.5, "k", 0, 0, None),
           EventRecord(1, 2**63, "k", 0, 0, None), EventRecord(1, 2, "k", "x" * MAX_EVENT_BYTES, 0, None),
           EventRecord(1, 2, "k", 0, 0, {"big": 10**5000}), None, 42]
    for rec in bad:
        with pytest.raises(EventError):
            pack_event(rec)
    for data in (b"[1]", b'{"tick": 1}', b"\xff", b'{"tick":"1","t_ns":2,"key":"k","old":0,"new":0,"detail":null}'):
        with pytest.raises(ValueError):
            decode_event(data)


# --------------------------------------------------------------------------- writers


def write_run(w, n: int, *, every: int = 1, events_at=(), extra=None, sleep_every: int = 0,
              sleep_s: float = 0.005) -> None:
    """n ticks; a setpoint after every ``every``-th tick; the events at their ticks."""
    w.start()
    for i in range(n):
        w.write(tick(i))
        if i % every == 0:
            w.write(setpoint(i))
        if i in events_at:
            w.write(event(i))
        if extra is not None:
            extra(w, i)
        if sleep_every and i % sleep_every == sleep_every - 1:
            if hasattr(w, "wake"):
                w.wake()
            time.sleep(sleep_s)


@pytest.mark.parametrize("cls", WRITERS, ids=["thread", "process"])
def test_ticks_setpoints_and_events_round_trip_in_order_with_exact_values(tmp_path, cls):
    path = tmp_path / "run.mcap"
    n = 20 * BATCH + 5
    events_at = (0, 17, 18, 200, n - 1)
    big = EventRecord(150, tick(150).t_ns, "reference.path", "/a/" + "x" * 9000, "/b/" + "y" * 9000,
                      {"note": "above PIPE_BUF: the process writer's pipe takes it in parts"})

    def extra(w, i):
        if i == 150:
            w.write(big)
            w.write(EventRecord(i, tick(i).t_ns, "bad", _Unprintable(), 0, None))  # rejected

    w = cls(path, metadata={"config": "x"}, setpoints=True)
    write_run(w, n, events_at=events_at, extra=extra)
    st = w.close()
    assert st.error is None and st.written == n and st.dropped == 0 and st.rejected == 1
    t = read_ticks(path)
    assert not t.truncated and list(t["tick"]) == list(range(n)) and t["command"][-1] == -0.5 * (n - 1)
    assert list(t["flags"][:8]) == [512, 0, 0, 0, 0, 0, 0, 512]
    sp = read_setpoints(path)
    assert sp.dtype == schema.SETPOINT_DTYPE and len(sp) == n
    assert sp_bytes(sp) == expected_sp([setpoint(i) for i in range(n)])      # bit for bit (NaN, -0, tiny)
    ev = read_events(path)
    want = [event(i) for i in events_at if i < 150] + [big] + [event(i) for i in events_at if i > 150]
    assert [tuple(e) for e in ev] == [tuple(json.loads(json.dumps(tuple(x)))) for x in want]
    assert has_channel(path, schema.SETPOINT_TOPIC) and has_channel(path, schema.EVENT_TOPIC)
    assert len(read_tension(path)) == 0


class _Unprintable:
    def __str__(self) -> str:
        raise ValueError("cannot print me")

    def __repr__(self) -> str:
        raise ValueError("cannot print me")


@pytest.mark.parametrize("cls", WRITERS, ids=["thread", "process"])
def test_a_log_without_setpoints_has_no_setpoint_channel_but_the_event_channel(tmp_path, cls):
    path = tmp_path / "plain.mcap"
    w = cls(path, metadata={})
    write_run(w, 3 * BATCH)              # a SetpointRecord per tick: no channel for them, rejected
    st = w.close()
    assert st.error is None and st.written == 3 * BATCH and st.rejected == 3 * BATCH
    assert not has_channel(path, schema.SETPOINT_TOPIC) and has_channel(path, schema.EVENT_TOPIC)
    sp = read_setpoints(path)
    assert len(sp) == 0 and sp.dtype == schema.SETPOINT_DTYPE
    assert read_events(path) == []
    assert list(read_ticks(path)["tick"]) == list(range(3 * BATCH))


@pytest.mark.parametrize("cls", WRITERS, ids=["thread", "process"])
def test_a_rotated_log_keeps_every_setpoint_and_event(tmp_path, cls):
    path = tmp_path / "rot.mcap"
    n = 3500
    events_at = tuple(range(0, n, 250))
    kw = {"pace": False, "flush_interval": 0.001} if cls is TickLogWriter else {}
    w = cls(path, metadata={}, setpoints=True, rotate_s=1.0, **kw)

    def bad(w, i):
        if i in (100, 1800, 3300):       # one in each of three parts: every part's rejects are counted
            w.write(tick(i)._replace(phase=999))

    write_run(w, n, every=2, events_at=events_at, extra=bad, sleep_every=100, sleep_s=0.02)
    st = w.close()
    assert st.error is None and st.written == n and st.rejected == w.rejected == 3
    assert len(w.paths) >= 3, w.paths
    sp = read_setpoints(w.paths)
    assert sp_bytes(sp) == expected_sp([setpoint(i) for i in range(0, n, 2)])
    assert [e.tick for e in read_events(w.paths)] == list(events_at)
    assert sum(len(read_events(p)) for p in w.paths) == len(events_at)
    for p in w.paths:   # each part: the setpoints of its ticks (a rotation may fall between a tick and its setpoint)
        ticks = read_ticks(p)["tick"].astype(np.int64)
        rows = read_setpoints(p)
        assert len(rows) and ticks[0] - 2 <= rows["tick"].min() and rows["tick"].max() <= ticks[-1]


def test_a_crash_truncated_log_yields_the_complete_setpoints_and_events(tmp_path):
    """Every cut of a log (as a crash leaves it: chunks closed by age, no summary) reads as a
    prefix of what was written, and a cut late in the file still has most of it."""
    path = tmp_path / "full.mcap"
    n = 1200
    events_at = tuple(range(5, n, 60))
    w = TickLogWriter(path, metadata={}, setpoints=True, chunk_size=4096, max_chunk_age_s=0.05, pace=False)
    write_run(w, n, events_at=events_at)
    assert w.close().error is None
    data = path.read_bytes()
    want_sp = expected_sp([setpoint(i) for i in range(n)])
    want_ev = [decode_event(encode_event(event(i))) for i in events_at]
    cut = tmp_path / "cut.mcap"
    got_at = {}
    for size in list(range(0, len(data), max(1, len(data) // 97))) + [len(data) - 1]:
        cut.write_bytes(data[:size])
        sp, ev = sp_bytes(read_setpoints(cut)), read_events(cut)
        assert sp == want_sp[:len(sp)] and ev == want_ev[:len(ev)], size
        got_at[size] = (len(sp), len(ev))
    late = max(s for s in got_at if s < len(data) * 0.9)
    assert got_at[late][0] > n * 0.7 and got_at[late][1] > len(events_at) * 0.7
    cut.write_bytes(data)
    assert sp_bytes(read_setpoints(cut)) == want_sp and read_events(cut) == want_ev


def test_a_damaged_message_is_skipped_not_fatal(tmp_path):
    path = tmp_path / "d.mcap"
    w = TickLogWriter(path, metadata={}, compression="none")
    write_run(w, 10, every=100, events_at=(2, 5))
    assert w.close().error is None
    data = path.read_bytes()
    first = encode_event(event(2))
    assert data.count(first) == 1
    path.write_bytes(data.replace(first, b"[" + first[1:]))        # same length, not an event any more
    assert [e.tick for e in read_events(path)] == [5]


def test_loop_side_write_never_raises(tmp_path):
    """Garbage handed to either writer is counted (rejected or dropped), never raised."""
    for cls in WRITERS:
        w = cls(tmp_path / f"{cls.__name__}.mcap", metadata={}, setpoints=True)
        w.start()
        for junk in (setpoint(1)._replace(seq="x"), tick(1)._replace(phase=999),
                     EventRecord(1, 2, "k", _Unprintable(), 0, None), schema.TensionRecord(1, 2, 3.0)):
            w.write(junk)
        w.write(tick(2))
        st = w.close()
        assert st.error is None and st.written == 1 and st.rejected == 4, cls


def test_copies_of_the_log_read_the_same(tmp_path):
    """read_* take a sequence: the parts in the order given."""
    path = tmp_path / "a.mcap"
    w = TickLogWriter(path, metadata={}, setpoints=True)
    write_run(w, 5, events_at=(1,))
    w.close()
    shutil.copyfile(path, tmp_path / "b.mcap")
    assert len(read_setpoints([path, tmp_path / "b.mcap"])) == 10
    assert [e.tick for e in read_events((str(path), tmp_path / "b.mcap"))] == [1, 1]


def test_a_batch_above_pipe_buf_goes_through_a_full_pipe_in_parts(tmp_path):
    """A large event makes a batch bigger than the pipe: the loop side writes what fits and the
    rest later (never blocking), and the child reads every frame whole."""
    import fcntl
    import io
    import os
    import signal

    from bowdend.log import proc

    rfd, wfd = os.pipe()
    try:
        try:
            fcntl.fcntl(wfd, proc._F_SETPIPE_SZ, 4096)
        except OSError:
            pass
        os.set_blocking(wfd, False)
        w = ProcessLogWriter(tmp_path / "unused.mcap", metadata={}, setpoints=True)
        w._fd = wfd                              # the pipe to a child, here read by the test
        big = EventRecord(3, tick(3).t_ns, "reference.path", "/old/" + "p" * 40_000, "/new.csv", None)
        got = bytearray()
        for i in range(400):
            w.write(tick(i))
            if i == 4:        # the event's batch went at the next tick's first record
                assert w.queue_depth > 0 and w.pipe_full >= 1   # it did not all fit: kept, not blocked
            w.write(setpoint(i))
            if i == 3:
                w.write(big)
            if i % 40 == 39:
                got += os.read(rfd, 1 << 20)     # the child drains now and then
        w._flush()                               # the partial batch too
        while w.queue_depth:                     # the rest: what is left waits for the child to read
            got += os.read(rfd, 1 << 20)
            w._flush()
        os.close(wfd)
        wfd = -1
        while chunk := os.read(rfd, 1 << 20):
            got += chunk
    finally:
        os.close(rfd)
        if wfd >= 0:
            os.close(wfd)
    assert w.queue_depth == 0 and w._head_sent == 0
    path = tmp_path / "child.mcap"
    args = json.dumps({"path": str(path), "metadata": {}, "setpoints": True}).encode() + b"\n"
    out = io.StringIO()
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        assert proc._child(io.BytesIO(args + bytes(got)), out) == 0     # the child's loop, in this process
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])
    assert '"rejected": 0' in out.getvalue() and '"written": 400' in out.getvalue()
    assert list(read_ticks(path)["tick"]) == list(range(400))
    assert sp_bytes(read_setpoints(path)) == expected_sp([setpoint(i) for i in range(400)])
    (ev,) = read_events(path)
    assert ev == big


def test_write_log_writes_the_side_channels_too(tmp_path):
    from bowdend.log.writer import write_log
    path = tmp_path / "offline.mcap"
    recs = [r for i in range(50) for r in (tick(i), setpoint(i), *((event(i),) if i == 20 else ()))]
    st = write_log(path, recs, metadata={}, setpoints=True)
    assert st.written == 50
    assert sp_bytes(read_setpoints(path)) == expected_sp([setpoint(i) for i in range(50)])
    assert read_events(path) == [decode_event(encode_event(event(20)))]
    with pytest.raises(ValueError, match="1 records could not be encoded"):
        write_log(tmp_path / "no.mcap", [tick(0), setpoint(0)], metadata={})     # no setpoint channel
