"""Tests for bowdend.log: schema codec, background MCAP writer, fast reader."""

from __future__ import annotations

import io
import math
import struct
import threading
import time
import warnings

import numpy as np
import pytest
from mcap.reader import make_reader

from bowdend.log import reader as reader_mod
from bowdend.log import schema
from bowdend.log import writer as writer_mod
from bowdend.log.reader import TruncatedLogWarning, read_ticks
from bowdend.log.schema import DTYPE, FIELDS, Flag, Phase, TickRecord, decode, encode
from bowdend.log.writer import TickLogWriter, write_log

META = {"config": "loop:\n  rate_hz: 1000\n  gain: 0.5\n", "version": "0.1.0", "unicode": "θ_d ✓"}


def make_records(n: int, seed: int = 0, start_tick: int = 0) -> list[TickRecord]:
    """Varied records: extreme ints, negative/tiny/huge floats, every flag and phase."""
    rng = np.random.default_rng(seed)
    floats = rng.standard_normal((n, 11)) * np.logspace(-12, 12, 11)
    floats[::97, 3] = -0.0
    floats[5 % n, 4] = 1e308
    floats[7 % n, 5] = -5e-324  # subnormal
    ticks = start_tick + np.cumsum(rng.integers(1, 4, n))  # jumps over skipped ticks
    out = []
    for i in range(n):
        t = int(ticks[i])
        out.append(
            TickRecord(
                tick=t if i != n - 1 else 2**64 - 1,
                t_ns=1_000_000 * t + 123,
                reference=float(floats[i, 0]),
                reference_velocity=float(floats[i, 1]),
                target=float(floats[i, 2]),
                target_velocity=float(floats[i, 3]),
                command=float(floats[i, 4]),
                motor_position=float(floats[i, 5]),
                joint_position=float(floats[i, 6]),
                error=float(floats[i, 7]),
                m=float(floats[i, 8]),
                c_r=float(floats[i, 9]),
                c_l=float(floats[i, 10]),
                wake_late_ns=int(rng.integers(-(2**62), 2**62)) if i % 3 == 0 else i,
                step_ns=int(rng.integers(0, 10**6)),
                flags=int(rng.integers(0, 128)) if i != 1 else 0xFFFFFFFF,
                phase=i % 4 if i != 2 else 255,
            )
        )
    # t_ns must grow for log_time; keep the huge last tick's t_ns in order.
    return out


def expected_columns(recs: list[TickRecord]) -> dict[str, np.ndarray]:
    arr = np.array([tuple(r) for r in recs], dtype=DTYPE)
    return {name: arr[name] for name, _ in FIELDS}


def assert_table_equals(table, recs: list[TickRecord]) -> None:
    assert len(table) == len(recs)
    assert table.recovered_ticks == len(recs)
    exp = expected_columns(recs)
    assert table.keys() == [name for name, _ in FIELDS]
    for name, col in exp.items():
        got = table[name]
        assert got.shape == (len(recs),), name
        assert got.dtype == col.dtype, name
        # Bitwise equality (distinguishes -0.0, keeps subnormals).
        assert got.tobytes() == np.ascontiguousarray(col).tobytes(), name


def write_file(path, recs, **kw) -> writer_mod.WriterStats:
    w = TickLogWriter(path, metadata=META, **kw)
    w.start()
    for r in recs:
        w.write(r)
    return w.close()


# --------------------------------------------------------------------------- schema


def test_schema_constants():
    assert [n for n, _ in FIELDS] == list(TickRecord._fields)
    assert DTYPE.names == TickRecord._fields
    assert DTYPE.itemsize == 15 * 8 + 4 + 1
    assert not DTYPE.isalignedstruct
    assert DTYPE == DTYPE.newbyteorder("<")  # little-endian on any host
    assert schema.parse_schema_fields(schema.SCHEMA_TEXT) == FIELDS
    assert schema.SCHEMA_TEXT.isascii()
    assert int(Flag.STALE_MOTOR) == 1 and int(Flag.HOLD) == 64
    assert [int(f) for f in Flag] == [1 << b for b in range(12)]
    assert [p.name for p in Phase] == ["STARTING", "ENABLING", "RUNNING", "STOPPING"]
    assert [int(p) for p in Phase] == [0, 1, 2, 3]


def test_flag_holds_every_bit_the_controller_sets_and_the_schema_comment_names_them():
    from bowdend.control import adaptive as ad
    for name in ("RATE_LIMITED", "PROJECTED", "ADAPT_SKIPPED", "LIMITED", "DIVERGED"):
        assert int(getattr(Flag, name)) == getattr(ad, name)
    comment = schema.SCHEMA_TEXT.split("uint32 flags", 1)[1].splitlines()[0]
    assert [int(w[3:]) for w in comment.replace(",", " ").split() if w.startswith("bit")] == list(range(len(Flag)))


def test_encode_decode_roundtrip():
    for rec in make_records(200, seed=1):
        payload = encode(rec)
        assert isinstance(payload, bytes)
        assert len(payload) == 4 + DTYPE.itemsize
        assert payload[:4] == b"\x00\x01\x00\x00"
        back = decode(payload)
        assert isinstance(back, TickRecord)
        assert struct.pack("<17d", *map(float, back)) == struct.pack("<17d", *map(float, rec))
        assert back == rec or any(isinstance(v, float) and math.isnan(v) for v in rec)
        # The numpy view of the payload agrees with the struct decoding.
        row = np.frombuffer(payload, dtype=DTYPE, offset=4)[0]
        assert tuple(row.item()) == tuple(back)


def test_encode_accepts_enums_and_rejects_out_of_range():
    rec = make_records(1)[0]._replace(flags=Flag.FAULT | Flag.HOLD, phase=Phase.RUNNING)
    back = decode(encode(rec))
    assert back.flags == 72 and back.phase == 2
    with pytest.raises(struct.error):
        encode(rec._replace(phase=256))
    with pytest.raises(struct.error):
        encode(rec._replace(tick=-1))
    with pytest.raises(ValueError):
        decode(encode(rec)[:-1])
    with pytest.raises(ValueError):
        decode(b"\x00\x00\x00\x00" + encode(rec)[4:])  # big-endian CDR header


# ------------------------------------------------------------ independent decoder


def test_mcap_ros2_decoder_agrees(tmp_path):
    from mcap_ros2.decoder import DecoderFactory

    recs = make_records(1500, seed=2)
    path = tmp_path / "ros2.mcap"
    stats = write_file(path, recs, chunk_size=8 * 1024)
    assert stats.error is None and stats.written == len(recs)
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        header = r.get_header()
        assert header.library.startswith("bowdend/")
        summary = r.get_summary()
        assert summary.statistics.message_count == len(recs)
        assert sorted(c.topic for c in summary.channels.values()) == ["/bowdend/event", "/bowdend/tick"]
        (ch,) = (c for c in summary.channels.values() if c.topic == "/bowdend/tick")
        assert ch.topic == "/bowdend/tick" and ch.message_encoding == "cdr"
        sch = summary.schemas[ch.schema_id]
        assert sch.name == "bowdend/msg/Tick" and sch.encoding == "ros2msg"
        assert sch.data.decode() == schema.SCHEMA_TEXT
        n = 0
        prev_log_time = -1
        for (_s, _c, msg, dec), rec in zip(r.iter_decoded_messages(), recs):
            for name, _ in FIELDS:
                got, want = getattr(dec, name), getattr(rec, name)
                if isinstance(want, float):
                    assert struct.pack("<d", got) == struct.pack("<d", want), name
                else:
                    assert got == want, name
            assert msg.publish_time == msg.log_time
            assert msg.log_time > prev_log_time
            assert msg.sequence == n
            prev_log_time = msg.log_time
            n += 1
        assert n == len(recs)
        # log_time is t_ns shifted onto the wall clock by the recorded offset.
        metas = {m.name: m.metadata for m in r.iter_metadata()}
        off = int(metas["bowdend/clock"]["wall_minus_monotonic_ns"])
        assert metas["bowdend"] == META
        first = next(iter(r.iter_messages()))[2]
        assert first.log_time == recs[0].t_ns + off
        assert abs(off - (time.time_ns() - time.monotonic_ns())) < 10**9


# ------------------------------------------------------------------------- reader


def test_read_ticks_roundtrip_10k(tmp_path):
    recs = make_records(10_000, seed=3)
    path = tmp_path / "sub" / "dir" / "log.mcap"  # parents are created
    stats = write_file(path, recs)
    assert stats.error is None
    assert stats.written == 10_000 and stats.dropped == 0 and stats.rejected == 0
    assert stats.bytes == path.stat().st_size
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        table = read_ticks(path)
    assert not table.truncated
    assert_table_equals(table, recs)
    serial = read_ticks(path, threads=0)  # same result without the decompression pool
    for name in table:
        assert serial[name].tobytes() == table[name].tobytes()
    assert table.metadata["bowdend"] == META
    assert set(table.metadata) == {"bowdend", "bowdend/clock", "bowdend/writer"}
    assert table.metadata["bowdend/writer"] == {"dropped": "0", "rejected": "0", "files": "1"}
    off = int(table.metadata["bowdend/clock"]["wall_minus_monotonic_ns"])
    assert np.array_equal(table.log_time, table["t_ns"].astype(np.uint64) + np.uint64(off))
    assert table.row(17) == recs[17]
    assert table.joint_position is table["joint_position"]
    s = table.to_structured()
    assert s.dtype == DTYPE and s.tobytes() == np.array([tuple(r) for r in recs], dtype=DTYPE).tobytes()


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_read_ticks_compressions(tmp_path, compression):
    pytest.importorskip("lz4.frame") if compression == "lz4" else None
    recs = make_records(3000, seed=4)
    path = tmp_path / f"{compression}.mcap"
    stats = write_file(path, recs, compression=compression, chunk_size=16 * 1024)
    assert stats.error is None
    table = read_ticks(path, validate_crc=True)
    assert not table.truncated
    assert_table_equals(table, recs)


def test_read_ticks_slow_path_mixed_channels(tmp_path):
    """Chunks that also hold other channels' messages go through per-record parsing."""
    from mcap.writer import Writer

    recs = make_records(700, seed=5)
    path = tmp_path / "mixed.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=8 * 1024)
        w.start()
        w.add_metadata("bowdend", META)
        other_schema = w.register_schema("Other", "jsonschema", b"{}")
        other = w.register_channel("/other", "json", other_schema)
        sid = w.register_schema(schema.SCHEMA_NAME, "ros2msg", schema.SCHEMA_TEXT.encode())
        tick = w.register_channel(schema.TOPIC, "cdr", sid)
        for i, r in enumerate(recs):
            w.add_message(tick, r.t_ns, encode(r), r.t_ns, i)
            if i % 50 == 0:
                w.add_message(other, r.t_ns, b'{"x": 1}', r.t_ns, i)
        w.finish()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        table = read_ticks(path)
    assert not table.truncated
    assert_table_equals(table, recs)
    assert table.metadata == {"bowdend": META}


def test_read_ticks_unchunked(tmp_path):
    from mcap.writer import Writer

    recs = make_records(300, seed=6)
    path = tmp_path / "flat.mcap"
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        sid = w.register_schema(schema.SCHEMA_NAME, "ros2msg", schema.SCHEMA_TEXT.encode())
        tick = w.register_channel(schema.TOPIC, "cdr", sid)
        for i, r in enumerate(recs):
            w.add_message(tick, r.t_ns, encode(r), r.t_ns, i)
        w.finish()
    table = read_ticks(path)
    assert not table.truncated
    assert_table_equals(table, recs)


def test_read_ticks_rejects_other_files(tmp_path):
    p = tmp_path / "not.mcap"
    p.write_bytes(b"hello world, not an mcap file")
    with pytest.raises(ValueError, match="not an MCAP"):
        read_ticks(p)
    from mcap.writer import Writer

    p2 = tmp_path / "otherschema.mcap"
    with open(p2, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(schema.SCHEMA_NAME, "ros2msg", b"uint64 tick\nfloat32 x\n")
        ch = w.register_channel(schema.TOPIC, "cdr", sid)
        w.add_message(ch, 1, b"\x00\x01\x00\x00" + bytes(12), 1, 0)
        w.finish()
    with pytest.raises(ValueError, match="schema"):
        read_ticks(p2)


def test_read_empty_log(tmp_path):
    path = tmp_path / "empty.mcap"
    stats = write_file(path, [])
    assert stats.written == 0 and stats.error is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        table = read_ticks(path)
    assert len(table) == 0 and not table.truncated
    assert table["tick"].dtype == np.uint64 and table["tick"].shape == (0,)
    assert table.metadata["bowdend"] == META


# --------------------------------------------------------------------- truncation


def _chunk_layout(path):
    """[(chunk_end_offset, n_messages_in_chunk)] and the summary start, via the mcap library."""
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        log_times = np.array([m.log_time for _s, _c, m in r.iter_messages()])
    layout = []
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        k = int(np.count_nonzero((log_times >= ci.message_start_time) & (log_times <= ci.message_end_time)))
        layout.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, k))
    data = path.read_bytes()
    summary_start, _, _ = struct.unpack_from("<QQI", data, len(data) - 8 - 29 + 9)
    return layout, summary_start, len(data)


def test_truncated_logs(tmp_path):
    recs = make_records(2500, seed=7)
    full = tmp_path / "full.mcap"
    stats = write_file(full, recs, chunk_size=4 * 1024)
    assert stats.error is None
    layout, summary_start, size = _chunk_layout(full)
    assert len(layout) >= 50
    assert sum(k for _a, _b, k in layout) == len(recs)
    data = full.read_bytes()
    first_chunk_start = layout[0][0]

    def expected(cut: int) -> int:
        return sum(k for _a, end, k in layout if end <= cut)

    cuts = {0, 1, 5, 8, 9, 12, 20, first_chunk_start - 1, first_chunk_start, first_chunk_start + 30}
    for start, end, _k in layout[:: max(1, len(layout) // 12)]:
        cuts |= {start, start + 9, end - 1, end, end + 1, (start + end) // 2, end + 12}
    cuts |= {summary_start - 13, summary_start - 1, summary_start, summary_start + 50}
    cuts |= {size - 8 - 29, size - 9, size - 8, size - 1}
    rng = np.random.default_rng(0)
    cuts |= set(int(x) for x in rng.integers(0, size, 40))
    cuts = sorted(c for c in cuts if 0 <= c < size)

    exp_cols = expected_columns(recs)
    prev = -1
    for cut in cuts:
        p = tmp_path / "cut.mcap"
        p.write_bytes(data[:cut])
        with pytest.warns(TruncatedLogWarning, match=r"recovered \d+ ticks"):
            table = read_ticks(p)
        assert table.truncated, cut
        n = expected(cut)
        assert table.recovered_ticks == n == len(table), (cut, table.recovered_ticks, n)
        assert n >= prev, "recovered ticks must be monotone in the cut offset"
        prev = n
        for name in ("tick", "t_ns", "joint_position", "flags", "phase", "c_l"):
            assert table[name].tobytes() == np.ascontiguousarray(exp_cols[name][:n]).tobytes()
        if cut >= first_chunk_start:
            assert table.metadata["bowdend"] == META
    # Cut after the data section: everything is there, but still flagged.
    assert prev == len(recs)
    # The complete file is not truncated and warns about nothing.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        table = read_ticks(full)
    assert not table.truncated and table.recovered_ticks == len(recs)


def test_truncated_warning_counts(tmp_path):
    recs = make_records(1000, seed=8)
    full = tmp_path / "full.mcap"
    write_file(full, recs, chunk_size=4 * 1024)
    layout, _s, _size = _chunk_layout(full)
    start, end, _k = layout[10]
    p = tmp_path / "cut.mcap"
    p.write_bytes(full.read_bytes()[: (start + end) // 2])  # cut inside chunk 11
    n = sum(k for _a, _b, k in layout[:10])
    with pytest.warns(TruncatedLogWarning, match=rf"recovered {n} ticks from 10 complete chunks"):
        table = read_ticks(p)
    assert table.truncated and table.recovered_ticks == n


def test_damaged_chunk_is_skipped(tmp_path):
    recs = make_records(1000, seed=9)
    full = tmp_path / "full.mcap"
    write_file(full, recs, chunk_size=4 * 1024)
    layout, _s, _size = _chunk_layout(full)
    data = bytearray(full.read_bytes())
    start, end, k = layout[3]
    data[end - 40 : end - 20] = b"\xff" * 20  # corrupt compressed bytes of chunk 4
    p = tmp_path / "bad.mcap"
    p.write_bytes(bytes(data))
    with pytest.warns(reader_mod.DamagedLogWarning):
        table = read_ticks(p, validate_crc=True)
    assert table.damaged_chunks == 1
    before = sum(kk for _a, _b, kk in layout[:3])
    assert table.recovered_ticks == len(recs) - k
    assert table["tick"][:before].tolist() == [r.tick for r in recs[:before]]
    assert table["tick"][before:].tolist() == [r.tick for r in recs[before + k :]]


# ------------------------------------------------------------------------- writer


def test_write_from_thread_counts(tmp_path):
    recs = make_records(3000, seed=10)
    path = tmp_path / "thread.mcap"
    w = TickLogWriter(path, metadata=META, chunk_size=8 * 1024)
    w.start()
    durations = []

    def producer():
        perf = time.perf_counter_ns
        for i, r in enumerate(recs):
            t0 = perf()
            w.write(r)
            durations.append(perf() - t0)
            if i % 100 == 0:
                time.sleep(0.001)

    t = threading.Thread(target=producer)
    t.start()
    t.join()
    stats = w.close()
    assert stats.error is None
    assert stats.written == len(recs) and stats.dropped == 0 and stats.rejected == 0
    assert 0 < stats.max_queue_depth <= len(recs)
    assert stats.busy_ns > 0
    assert np.median(durations) < 50_000  # append to a deque: well under 50 µs
    assert w.close() is stats  # idempotent
    assert_table_equals(read_ticks(path), recs)


def _blocking_sink(monkeypatch):
    """Make the writer thread hang inside its first batch until the event is set."""
    gate = threading.Event()
    entered = threading.Event()
    orig = writer_mod.McapSink.write_iter

    def write_iter(self, records):
        entered.set()
        gate.wait(30)
        return orig(self, records)

    monkeypatch.setattr(writer_mod.McapSink, "write_iter", write_iter)
    return gate, entered


def test_write_never_blocks_while_writer_thread_is_stuck(tmp_path, monkeypatch):
    gate, entered = _blocking_sink(monkeypatch)
    recs = make_records(5000, seed=11)
    path = tmp_path / "stuck.mcap"
    w = TickLogWriter(path, metadata=META)
    w.start()
    w.write(recs[0])
    w.wake()
    assert entered.wait(5), "writer thread did not start a batch"
    worst = 0
    t_start = time.perf_counter_ns()
    for r in recs[1:]:
        t0 = time.perf_counter_ns()
        w.write(r)
        worst = max(worst, time.perf_counter_ns() - t0)
    total = time.perf_counter_ns() - t_start
    assert w.queue_depth == len(recs) - 1  # everything queued, nothing written yet
    assert total < 0.5e9 and worst < 20e6  # ~100 ns each; generous bounds for CI noise
    gate.set()
    stats = w.close()
    assert stats.error is None and stats.written == len(recs) and stats.dropped == 0
    assert stats.max_queue_depth >= len(recs) - 1
    assert_table_equals(read_ticks(path), recs)


def test_queue_is_bounded(tmp_path, monkeypatch):
    gate, entered = _blocking_sink(monkeypatch)
    recs = make_records(600, seed=12)
    w = TickLogWriter(tmp_path / "bounded.mcap", metadata=META, max_queue=100)
    w.start()
    w.write(recs[0])
    w.wake()
    assert entered.wait(5)
    for r in recs[1:]:
        w.write(r)
    assert w.queue_depth == 100
    assert w.dropped == len(recs) - 1 - 100
    gate.set()
    stats = w.close()
    assert stats.error is None
    assert stats.written == 101 and stats.dropped == len(recs) - 101
    table = read_ticks(tmp_path / "bounded.mcap")
    assert table["tick"].tolist() == [r.tick for r in recs[:101]]


def test_write_outside_start_close_is_dropped(tmp_path):
    w = TickLogWriter(tmp_path / "x.mcap", metadata=META)
    rec = make_records(1)[0]
    w.write(rec)  # before start
    w.start()
    w.write(rec)
    stats = w.close()
    w.write(rec)  # after close
    assert stats.written == 1 and stats.dropped == 1
    assert w.dropped == 2


def test_unencodable_record_is_rejected_not_fatal(tmp_path):
    recs = make_records(50, seed=13)
    bad = recs[10]._replace(phase=300)
    w = TickLogWriter(tmp_path / "rej.mcap", metadata=META)
    w.start()
    for r in recs[:10] + [bad] + recs[10:]:
        w.write(r)
    stats = w.close()
    assert stats.error is None and stats.rejected == 1 and stats.written == 50
    assert_table_equals(read_ticks(tmp_path / "rej.mcap"), recs)


class _DiskFull(io.BufferedWriter):
    """A file that fails with ENOSPC once `limit` bytes have been written."""

    def __init__(self, raw, limit):
        super().__init__(raw, buffer_size=1024)
        self.limit = limit
        self.n = 0

    def write(self, b):
        if self.n + len(b) > self.limit:
            raise OSError(28, "No space left on device")
        self.n += len(b)
        return super().write(b)


def test_disk_full_is_reported_not_raised(tmp_path, monkeypatch):
    def fake_open(path):
        return _DiskFull(io.FileIO(path, "w"), limit=20_000)

    monkeypatch.setattr(writer_mod, "open_log_file", fake_open)
    recs = make_records(3000, seed=14)
    path = tmp_path / "full_disk.mcap"
    w = TickLogWriter(path, metadata=META, chunk_size=4 * 1024, flush_interval=0.005)
    w.start()
    for i, r in enumerate(recs):
        w.write(r)  # must not raise even after the thread failed
        if i % 200 == 0:
            time.sleep(0.01)
    stats = w.close()
    monkeypatch.undo()
    assert isinstance(stats.error, OSError) and stats.error.errno == 28
    assert w.error is stats.error
    assert stats.written + stats.dropped + stats.rejected == len(recs)
    assert stats.dropped > 0
    # What reached the disk is a truncated log, readable up to the last complete chunk.
    with pytest.warns(TruncatedLogWarning):
        table = read_ticks(path)
    assert table.truncated and 0 < table.recovered_ticks < len(recs)
    assert table["tick"].tolist() == [r.tick for r in recs[: table.recovered_ticks]]


def test_start_fails_loudly(tmp_path):
    (tmp_path / "file").write_text("x")
    w = TickLogWriter(tmp_path / "file" / "log.mcap", metadata=META)  # parent is a file
    with pytest.raises(OSError):
        w.start()
    with pytest.raises(TypeError):
        TickLogWriter(tmp_path / "a.mcap", metadata={"x": 1})  # type: ignore[dict-item]
    with pytest.raises(ValueError):
        TickLogWriter(tmp_path / "a.mcap", metadata={}, compression="bz2")


def test_write_log_sync_matches(tmp_path):
    recs = make_records(2000, seed=15)
    path = tmp_path / "sync.mcap"
    stats = write_log(path, iter(recs), metadata=META, offset_ns=0)
    assert stats.written == len(recs) and stats.bytes == path.stat().st_size
    table = read_ticks(path)
    assert_table_equals(table, recs)
    assert table.log_time.tolist() == [r.t_ns for r in recs]


# ------------------------------------------------------------- robustness / SIGKILL


def test_reader_never_raises_on_corruption(tmp_path):
    """Random byte damage and cuts: a result (maybe truncated) or a ValueError, nothing else."""
    recs = make_records(600, seed=16)
    full = tmp_path / "full.mcap"
    write_file(full, recs, chunk_size=4 * 1024)
    data = full.read_bytes()
    rng = np.random.default_rng(16)
    p = tmp_path / "fuzz.mcap"
    for it in range(300):
        b = bytearray(data)
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
        if it % 3 == 0:
            b = b[: int(rng.integers(0, len(b)))]
        p.write_bytes(bytes(b))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                table = read_ticks(p, validate_crc=bool(it % 2))
            except ValueError:
                continue
        assert len(table) == table.recovered_ticks <= len(recs)
        assert all(len(table[name]) == len(table) for name in table)


_KILL_SCRIPT = r"""
import sys, time
from bowdend.log.schema import TickRecord
from bowdend.log.writer import TickLogWriter
w = TickLogWriter(sys.argv[1], metadata={"who": "killed"}, chunk_size=4096, flush_interval=0.005)
w.start()
i = 0
while True:
    for _ in range(50):
        w.write(TickRecord(i, 1000 + i * 1_000_000, i * 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, -i * 0.25,
                           0.0, 1.0, 0.01, -0.01, 0, 0, 0, 2))
        i += 1
    time.sleep(0.002)
"""


def test_sigkilled_writer_leaves_a_readable_log(tmp_path):
    import os
    import signal
    import subprocess
    import sys

    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(path)])
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if path.exists() and path.stat().st_size > 40_000:
                break
            time.sleep(0.02)
        else:
            pytest.fail("writer subprocess produced no data")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    with pytest.warns(TruncatedLogWarning):
        table = read_ticks(path)
    assert table.truncated
    n = table.recovered_ticks
    assert n > 100
    assert table["tick"].tolist() == list(range(n))
    assert np.array_equal(table["joint_position"], -0.25 * np.arange(n))
    assert table.metadata["bowdend"] == {"who": "killed"}


def test_paced_writer_keeps_up_with_a_live_1khz_loop(tmp_path):
    """t_ns on the monotonic clock turns pacing on; it must not fall behind or lose data."""
    path = tmp_path / "live.mcap"
    w = TickLogWriter(path, metadata=META, chunk_size=8 * 1024)
    w.start()
    base = make_records(1)[0]
    period = 1_000_000
    deadline = time.monotonic_ns() + period
    ticks = []
    for k in range(600):
        dt = deadline - time.monotonic_ns()
        if dt > 0:
            time.sleep(dt * 1e-9)
        late = time.monotonic_ns() - deadline
        w.write(base._replace(tick=k, t_ns=deadline, wake_late_ns=late, step_ns=20_000, joint_position=k * 1e-3))
        ticks.append(k)
        deadline += period
    stats = w.close()
    assert stats.error is None and stats.written == 600 and stats.dropped == 0
    assert abs(w._period_ns - period) < period // 10  # learnt from the records
    assert stats.max_queue_depth < 200
    table = read_ticks(path)
    assert table["tick"].tolist() == ticks


def _records(n, period_ns=1_000_000, start=0):
    from bowdend.log.schema import TickRecord
    return [TickRecord(start + i, (start + i) * period_ns, 0.1 * i, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 2)
            for i in range(n)]


def test_rotation_makes_new_files_without_losing_a_tick(tmp_path):
    from bowdend.log.writer import TickLogWriter
    w = TickLogWriter(tmp_path / "r.mcap", metadata={"config": "x"}, rotate_s=1.0, pace=False,
                      flush_interval=0.001)
    w.start()
    recs = _records(5500)
    for i in range(0, len(recs), 100):
        for r in recs[i:i + 100]:
            w.write(r)
        w.wake()
        import time
        time.sleep(0.005)
    stats = w.close()
    assert stats.error is None and stats.written == 5500
    assert len(w.paths) >= 5 and w.paths[1].endswith("r-0001.mcap")
    ticks = np.concatenate([read_ticks(p)["tick"] for p in w.paths])
    assert np.array_equal(ticks, np.arange(5500))          # every tick, in order, across files
    for p in w.paths:
        t = read_ticks(p)
        assert not t.truncated and t.metadata["bowdend"]["config"] == "x"


def test_retention_removes_the_oldest_files(tmp_path):
    import os
    import time
    from bowdend.log.writer import TickLogWriter
    for i in range(5):
        old = tmp_path / f"bowdend-old{i}.mcap"
        old.write_bytes(b"x" * 100_000)
        os.utime(old, (time.time() - 1000 + i, time.time() - 1000 + i))
    w = TickLogWriter(tmp_path / "bowdend-new.mcap", metadata={}, keep_bytes=250_000,
                      retention_glob=str(tmp_path / "bowdend-*.mcap"))
    w.start()
    w.close()
    left = sorted(p.name for p in tmp_path.glob("bowdend-*.mcap"))
    assert left == ["bowdend-new.mcap", "bowdend-old3.mcap", "bowdend-old4.mcap"]
    assert sorted(os.path.basename(p) for p in w.removed) == ["bowdend-old0.mcap", "bowdend-old1.mcap",
                                                              "bowdend-old2.mcap"]


def test_chunks_close_by_age_so_a_crash_loses_little(tmp_path):
    """At 100 Hz a 64 KiB chunk would span 4 s; max_chunk_age_s closes it after 0.5 s."""
    import shutil
    from bowdend.log.writer import TickLogWriter
    w = TickLogWriter(tmp_path / "a.mcap", metadata={}, max_chunk_age_s=0.5, pace=False)
    w.start()
    for r in _records(300, period_ns=10_000_000):   # 3 s of ticks at 100 Hz
        w.write(r)
    import time
    deadline = time.monotonic() + 10
    while w.queue_depth and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.1)
    cut = tmp_path / "cut.mcap"
    shutil.copyfile(tmp_path / "a.mcap", cut)       # the file as a SIGKILL would leave it
    w.close()
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = read_ticks(cut)
    assert t.truncated
    assert len(t) >= 300 - 51                      # at most one 0.5 s chunk is missing


# ------------------------------------------------- layout: indexes, definitions, damage (#15)

def _top_level_ops(data: bytes) -> list[int]:
    """Opcodes of the records of the data section, in order (up to DataEnd)."""
    ops, pos = [], 8
    while pos + 9 <= len(data):
        op, ln = struct.unpack_from("<BQ", data, pos)
        ops.append(op)
        if op == 0x0F:
            break
        pos += 9 + ln
    return ops


def test_every_chunk_has_message_indexes_and_definitions_precede_the_first_chunk(tmp_path):
    """Foxglove's McapIndexedReader needs a MessageIndex for every chunk; Schema and Channel
    before the first chunk keep the tick channel known when that chunk is lost."""
    recs = make_records(1200, seed=30)
    path = tmp_path / "layout.mcap"
    write_file(path, recs, chunk_size=4 * 1024)
    data = path.read_bytes()
    ops = _top_level_ops(data)
    first_chunk = ops.index(0x06)
    assert 0x03 in ops[:first_chunk] and 0x04 in ops[:first_chunk]
    assert ops.count(0x06) >= 20
    for i, op in enumerate(ops):
        if op == 0x06:
            assert ops[i + 1] == 0x07, f"chunk #{i} without a MessageIndex after it"
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert all(ci.message_index_offsets and ci.message_index_length for ci in summary.chunk_indexes)
    # mcap's own indexed reader reads every message through those indexes
    with open(path, "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == len(recs)


def _damage_first_chunk(data: bytes, how: str) -> bytes:
    layout_pos = _top_level_ops(data)
    pos = 8
    for op in layout_pos:                 # offset of the first chunk
        if op == 0x06:
            break
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
    ln = struct.unpack_from("<Q", data, pos + 1)[0]
    b = bytearray(data)
    if how == "payload":
        b[pos + ln // 2: pos + ln // 2 + 16] = b"\xa5" * 16
    elif how == "length":
        b[pos + 1: pos + 9] = struct.pack("<Q", ln // 3)
    elif how == "opcode":
        b[pos] = 0x07
    return bytes(b)


# Without a summary, a chunk whose opcode became another record's cannot be told from that record.
@pytest.mark.parametrize("how,finished", [("payload", True), ("length", True), ("opcode", True),
                                          ("payload", False), ("length", False)])
def test_losing_the_first_chunk_loses_only_its_ticks(tmp_path, how, finished):
    recs = make_records(1500, seed=31)
    full = tmp_path / "full.mcap"
    write_file(full, recs, chunk_size=4 * 1024)
    layout, _summary_start, _size = _chunk_layout(full)
    data = full.read_bytes()
    if not finished:                       # a crash: no summary, the file ends after chunk 10
        data = data[: layout[10][1]]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(_damage_first_chunk(data, how))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        table = read_ticks(bad, validate_crc=True)
    assert any(issubclass(w.category, reader_mod.DamagedLogWarning) for w in caught)
    k0 = layout[0][2]
    kept = recs[k0:] if finished else recs[k0: sum(k for _a, _b, k in layout[:11])]
    assert table.damaged_chunks == 1 and len(table.damage) == 1
    d = table.damage[0]
    assert d.row == 0 and d.offset == layout[0][0]
    if finished or how == "payload":
        assert d.messages == k0             # from the chunk's MessageIndex (or the summary's chunk index)
    assert table["tick"].tolist() == [r.tick for r in kept]
    assert table["command"].tobytes() == np.array([r.command for r in kept]).tobytes()


def test_a_damaged_middle_chunk_is_reported_with_its_place(tmp_path):
    recs = make_records(1500, seed=32)
    full = tmp_path / "full.mcap"
    write_file(full, recs, chunk_size=4 * 1024)
    layout, _s, _size = _chunk_layout(full)
    data = bytearray(full.read_bytes())
    start, end, k = layout[5]
    data[(start + end) // 2] ^= 0x01          # one flipped bit: only the CRC can tell
    bad = tmp_path / "bit.mcap"
    bad.write_bytes(bytes(data))
    with pytest.warns(reader_mod.DamagedLogWarning, match="CRC"):
        table = read_ticks(bad, validate_crc=True)
    before = sum(kk for _a, _b, kk in layout[:5])
    (d,) = table.damage
    assert (d.row, d.messages) == (before, k)
    assert d.start_ns == recs[before].t_ns + int(table.metadata["bowdend/clock"]["wall_minus_monotonic_ns"])
    assert len(table) == len(recs) - k


def test_a_symlink_at_the_log_path_is_refused_not_written_through(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    link = tmp_path / "run.mcap"
    link.symlink_to(victim)
    w = TickLogWriter(link, metadata=META)
    with pytest.raises(writer_mod.LogPathError, match="symbolic link") as exc:
        w.start()
    assert isinstance(exc.value, OSError)
    with pytest.raises(writer_mod.LogPathError):
        write_log(link, make_records(3), metadata=META)
    assert victim.read_text() == "precious" and link.is_symlink()


def _sink_file(write) -> bytes:
    from bowdend.log.sink import tick_sink
    buf = io.BytesIO()
    sink = tick_sink(buf, metadata=META, chunk_size=4096, compression="zstd", offset_ns=-5_000_000,
                     clock_metadata={"wall_minus_monotonic_ns": "-5000000"}, max_chunk_age_ns=200_000_000,
                     tension=True)
    write(sink)
    sink.finish()
    return buf.getvalue()


def test_encoded_payloads_make_the_same_file_as_the_records():
    """The log writer process hands the pipe's payloads over as they are (write_encoded):
    same messages, times, chunks and summary, byte for byte, as encoding the records."""
    from bowdend.log.sink import TENSION, TICK
    recs = make_records(3000, seed=5)
    tens = [schema.TensionRecord(r.tick, r.t_ns, 0.25 * i) for i, r in enumerate(recs)]
    mixed = [x for pair in zip(recs, tens) for x in pair]
    encoded = [(TICK, encode(x)) if isinstance(x, TickRecord) else (TENSION, schema.encode_tension(x)) for x in mixed]
    stats = {}

    def by_records(sink):
        sink.write_iter(mixed)
        stats["records"] = (sink.written, sink.extra_written, sink.chunks, sink.rejected)

    def by_payloads(sink):
        sink.write_encoded(encoded)
        stats["payloads"] = (sink.written, sink.extra_written, sink.chunks, sink.rejected)

    a, b = _sink_file(by_records), _sink_file(by_payloads)
    assert stats["records"] == stats["payloads"] and stats["payloads"][:2] == (3000, 3000)
    assert stats["payloads"][2] > 5                              # several chunks (size and age) were finished
    assert a == b


def test_an_encoded_tension_payload_without_its_channel_is_rejected(tmp_path):
    from bowdend.log.sink import TENSION, TICK
    recs = make_records(50, seed=6)
    w = TickLogWriter(tmp_path / "e.mcap", metadata=META, encoded=True)
    w.start()
    for r in recs:
        w.write_encoded(TICK, encode(r))
    w.write_encoded(TENSION, schema.encode_tension(schema.TensionRecord(1, 2, 3.0)))
    st = w.close()
    assert st.error is None and st.written == 50 and st.rejected == 1
    assert_table_equals(read_ticks(tmp_path / "e.mcap"), recs)
