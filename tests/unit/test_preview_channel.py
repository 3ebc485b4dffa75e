"""The log's /bowdend/preview channel (the controller's delay estimate, issue #18): the codec
(golden bytes from the documented table), both writers (thread and process), write_log,
open_writer, rotation, and a log without the channel."""

from __future__ import annotations

import io
import math
import struct
import time

import numpy as np
import pytest

from bowdend import config
from bowdend.log import schema
from bowdend.log.channels import has_channel, read_events, read_preview, read_tension
from bowdend.log.proc import BATCH, ProcessLogWriter
from bowdend.log.reader import read_ticks
from bowdend.log.schema import EventRecord, PreviewRecord, TickRecord
from bowdend.log.sink import PREVIEW, TICK, McapSink, tick_sink
from bowdend.log.writer import TickLogWriter, write_log
from bowdend.runtime.logfile import open_writer

NAN = math.nan
WRITERS = [TickLogWriter, ProcessLogWriter]


def tick(i: int) -> TickRecord:
    return TickRecord(i, 5_000 + i * 1_000_000, 0.1 * i, 0.0, 0.0, 0.0, -0.5 * i, 0.0, 0.0, 0.0,
                      1.0, 0.05, -0.05, 3, 40_000, 0, 2)


def preview(i: int) -> PreviewRecord:
    """Values that a lossy path would change: NaN, -0.0, subnormals, a large uint32."""
    return PreviewRecord(i, 5_000 + i * 1_000_000, 0.001 * i, NAN if i % 3 == 0 else -0.25 * i,
                         NAN if i % 5 == 0 else 5e-324 * i, -0.0 if i == 1 else 2.5 + 0.01 * i,
                         NAN if i % 2 else -0.004 * i, (0, 1, 7, 2**32 - 1)[i % 4])


def row_bytes(rows: np.ndarray) -> list[bytes]:
    return [r.tobytes() for r in rows]


def expected(recs: list[PreviewRecord]) -> list[bytes]:
    return row_bytes(np.array([tuple(r) for r in recs], dtype=schema.PREVIEW_DTYPE))


# --------------------------------------------------------------------------- codec


def test_preview_payload_matches_the_documented_layout():
    """CDR header 00 01 00 00, then uint64 tick, int64 t_ns, float64 preview_s, switch_velocity,
    drive_lag_s, delay_ticks, residual_lag_s, uint32 transport_ticks, little-endian, no padding:
    64 bytes."""
    rec = PreviewRecord(9, 0x0102030405060708, 0.25, NAN, 0.0625, -2.5, 0.75, 3)
    golden = bytes.fromhex(
        "00010000"
        "0900000000000000"             # tick 9
        "0807060504030201"             # t_ns
        "000000000000d03f"             # preview_s 0.25
        "000000000000f87f"             # switch_velocity NaN (the target's)
        "000000000000b03f"             # drive_lag_s 0.0625
        "00000000000004c0"             # delay_ticks -2.5
        "000000000000e83f"             # residual_lag_s 0.75
        "03000000")                    # transport_ticks 3
    assert schema.encode_preview(rec) == golden and schema.PREVIEW_PAYLOAD_SIZE == len(golden) == 64
    back = schema.decode_preview(golden)
    assert back[:2] == rec[:2] and back[4:] == rec[4:] and back.preview_s == 0.25 and math.isnan(back.switch_velocity)
    assert isinstance(back, PreviewRecord)
    assert struct.unpack_from("<q", golden, schema.T_NS_OFFSET)[0] == rec.t_ns   # where the process writer looks
    row = np.frombuffer(golden, dtype=schema.PREVIEW_DTYPE, offset=4)[0]
    assert (int(row["tick"]), int(row["transport_ticks"]), float(row["delay_ticks"])) == (9, 3, -2.5)


def test_preview_schema_text_names_the_fields_in_wire_order():
    assert schema.parse_schema_fields(schema.PREVIEW_SCHEMA_TEXT) == schema.PREVIEW_FIELDS
    assert tuple(schema.PREVIEW_DTYPE.names) == PreviewRecord._fields
    assert schema.PREVIEW_SCHEMA_TEXT.isascii()
    assert (schema.PREVIEW_TOPIC, schema.PREVIEW_SCHEMA_NAME) == ("/bowdend/preview", "bowdend/msg/Preview")


def test_preview_round_trips_bit_for_bit_and_refuses_bad_input():
    for i in range(12):
        rec = preview(i)
        back = schema.decode_preview(schema.encode_preview(rec))
        assert struct.pack("<QqdddddI", *back) == struct.pack("<QqdddddI", *rec)      # NaN, -0.0, subnormal kept
    good = schema.encode_preview(preview(4))
    for bad in (preview(4)._replace(transport_ticks=2**32), preview(4)._replace(transport_ticks=-1),
                preview(4)._replace(tick=-1)):
        with pytest.raises(struct.error):
            schema.encode_preview(bad)
    with pytest.raises(ValueError, match="64 bytes"):
        schema.decode_preview(good[:-1])
    with pytest.raises(ValueError, match="header"):
        schema.decode_preview(b"\x01\x00\x00\x00" + good[4:])


# --------------------------------------------------------------------------- writers


def write_run(w, n: int) -> None:
    w.start()
    for i in range(n):
        w.write(tick(i))
        w.write(preview(i))


@pytest.mark.parametrize("cls", WRITERS, ids=["thread", "process"])
def test_the_preview_channel_round_trips_through_both_writers(tmp_path, cls):
    path = tmp_path / "run.mcap"
    n = 20 * BATCH + 5                        # a partial batch at the end too
    w = cls(path, metadata={"config": "x"}, preview=True)
    write_run(w, n)
    st = w.close()
    assert st.error is None and st.written == n and st.dropped == 0 and st.rejected == 0
    t = read_ticks(path)
    assert not t.truncated and list(t["tick"]) == list(range(n)) and t["command"][-1] == -0.5 * (n - 1)
    pv = read_preview(path)
    assert pv.dtype == schema.PREVIEW_DTYPE and len(pv) == n
    assert row_bytes(pv) == expected([preview(i) for i in range(n)])              # bit for bit
    assert has_channel(path, schema.PREVIEW_TOPIC) and not has_channel(path, schema.TENSION_TOPIC)
    assert len(read_tension(path)) == 0


@pytest.mark.parametrize("cls", WRITERS, ids=["thread", "process"])
def test_a_log_without_the_flag_has_no_preview_channel_and_refuses_the_records(tmp_path, cls):
    path = tmp_path / "plain.mcap"
    w = cls(path, metadata={}, tension=True)
    n = 3 * BATCH
    w.start()
    for i in range(n):
        w.write(tick(i))
        w.write(preview(i))                   # no channel for them: counted as rejected
        w.write(schema.TensionRecord(i, tick(i).t_ns, 1.5))
    st = w.close()
    assert st.error is None and st.written == n and st.rejected == n
    assert not has_channel(path, schema.PREVIEW_TOPIC) and has_channel(path, schema.TENSION_TOPIC)
    pv = read_preview(path)
    assert pv.dtype == schema.PREVIEW_DTYPE and pv.shape == (0,)
    assert len(read_tension(path)) == n and len(read_ticks(path)) == n


@pytest.mark.parametrize("cls", WRITERS)
def test_preview_rows_of_a_rotated_run_come_back_in_order(tmp_path, cls):
    path = tmp_path / "rot.mcap"
    n = 1500                                  # 1.5 s of 1 kHz ticks, parts every 0.5 s
    w = cls(path, metadata={}, preview=True, rotate_s=0.5, **({"pace": False} if cls is TickLogWriter else {}))
    w.start()
    for i in range(n):
        if i % 50 == 1 and i > 1:             # a change event comes before its tick's TickRecord,
            w.write(EventRecord(i, tick(i).t_ns, "controller.gamma", 0.1, 0.2, None))
            getattr(w, "wake", lambda: None)()     # and the writer drains right after it (at 500
            time.sleep(0.002)                      # and 1000 a new part is due: 501 is the next)
        w.write(tick(i))
        if i % 7 == 3:                        # the writer drains between a tick's two records
            getattr(w, "wake", lambda: None)()
            time.sleep(0.002)
        w.write(preview(i))
    st = w.close()
    assert st.error is None and len(w.paths) >= 3
    assert all(has_channel(p, schema.PREVIEW_TOPIC) for p in w.paths)           # every part has the channel
    assert row_bytes(read_preview(w.paths)) == expected([preview(i) for i in range(n)])
    events = 0
    for p in w.paths:                         # a part holds whole ticks: verify re-runs a part alone
        ticks = read_ticks(p)["tick"].astype(np.int64).tolist()
        assert read_preview(p)["tick"].astype(np.int64).tolist() == ticks
        evs = read_events(p)
        assert {e.tick for e in evs} <= set(ticks)              # with the tick they belong to
        events += len(evs)
    assert events == n // 50 - 1


def test_write_log_and_open_writer_take_the_preview_flag(tmp_path):
    recs = [x for i in range(40) for x in (tick(i), preview(i))]
    a = tmp_path / "a.mcap"
    st = write_log(a, recs, metadata={}, preview=True)
    assert st.written == 40 and row_bytes(read_preview(a)) == expected([preview(i) for i in range(40)])
    with pytest.raises(ValueError, match="could not be encoded"):               # no channel: refused
        write_log(tmp_path / "b.mcap", recs, metadata={})
    for kind in ("thread", "process"):
        cfg = config.override(config.load(None), [f"log.writer={kind}"])
        path = tmp_path / f"{kind}.mcap"
        w = open_writer(cfg, path, {"config": "x"}, None, tension=False, preview=True)
        assert isinstance(w, ProcessLogWriter if kind == "process" else TickLogWriter)
        for r in recs:
            w.write(r)
        st = w.close()
        assert st.error is None and st.rejected == 0
        assert row_bytes(read_preview(path)) == expected([preview(i) for i in range(40)])
        plain = tmp_path / f"{kind}-plain.mcap"
        open_writer(cfg, plain, {}, None, tension=False).close()
        assert not has_channel(plain, schema.PREVIEW_TOPIC)


# --------------------------------------------------------------------------- the sink


def _sink_file(write, preview_on: bool = True) -> tuple[bytes, McapSink]:
    buf = io.BytesIO()
    sink = tick_sink(buf, metadata={}, chunk_size=4096, compression="zstd", offset_ns=-5_000_000,
                     clock_metadata={"wall_minus_monotonic_ns": "-5000000"}, max_chunk_age_ns=200_000_000,
                     preview=preview_on)
    write(sink)
    sink.finish()
    return buf.getvalue(), sink


def test_encoded_preview_payloads_make_the_same_file_as_the_records():
    """What the process writer does (payloads from the pipe, never decoded) gives the same file,
    byte for byte, as encoding the records; without the channel a payload is rejected."""
    mixed = [x for i in range(2000) for x in (tick(i), preview(i))]
    encoded = [(TICK, schema.encode(x)) if isinstance(x, TickRecord) else (PREVIEW, schema.encode_preview(x))
               for x in mixed]
    a, sa = _sink_file(lambda s: s.write_iter(mixed))
    b, sb = _sink_file(lambda s: s.write_encoded(encoded))
    assert (sa.written, sa.extra_written, sa.rejected) == (sb.written, sb.extra_written, sb.rejected) == (2000, 2000, 0)
    assert sb.chunks > 5 and a == b
    _, sc = _sink_file(lambda s: s.write_encoded(encoded[:10]), preview_on=False)
    assert (sc.written, sc.extra_written, sc.rejected) == (5, 0, 5)
