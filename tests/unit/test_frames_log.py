"""log.frames (#20) through the writers: the thread and the process writer expand each bus's
batches into can_msgs/msg/Frame messages that the ROS 2 decoder of mcap-ros2-support reads,
at the frames' own times; a log without frames has exactly the channels it had before; the
loop records what went over the bus and nothing else."""

from __future__ import annotations

import json

import can
import pytest
import structlog
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from bowdend import config
from bowdend.log import frames, schema
from bowdend.log.proc import ProcessLogWriter
from bowdend.log.reader import read_ticks
from bowdend.log.writer import TickLogWriter
from bowdend.runtime.buses import bus_names
from bowdend.runtime.canio import FrameIO, SendTap

BUSES = [frames.FrameBus("can0", json.dumps({"interface": "socketcan", "channel": "can0"})),
         frames.FrameBus("vcan1", json.dumps({"interface": "virtual", "channel": "vcan1"}))]


def tick(i: int) -> schema.TickRecord:
    return schema.TickRecord(i, 1_000_000 * i, 0.0, 0.0, 0.0, 0.0, 0.01 * i, 0.0, 0.0, 0.0,
                             1.0, 0.05, -0.05, 3, 40_000, 0, 2)


def msg(cid: int, data: bytes, ts: float = 0.0, **kw) -> can.Message:
    return can.Message(timestamp=ts, arbitration_id=cid, data=data, is_extended_id=kw.pop("ext", False), **kw)


def write_run(w, n: int) -> list[tuple[str, str, int, bytes, int]]:
    """n ticks; bus 0 sends a command and receives a reply each tick, bus 1 sends an extended
    frame every other tick. Returns what each topic must hold: (topic, frame_id, id, data, time)."""
    want = []
    w.start()
    p0, p1 = w.frame_port(0), w.frame_port(1)
    for i in range(n):
        w.write(tick(i))
        rx = [msg(0x181, bytes([i % 256, 1]), ts=1_800_000_000.0 + i * 1e-3)]
        tx = [(5_000_000 + i * 1000, msg(0x201, i.to_bytes(4, "little")))]
        p0.write(i, 1_000_000 * i, rx, tx)
        want += [("/bowdend/can/can0/tx", "can0", 0x201, i.to_bytes(4, "little"), None),
                 ("/bowdend/can/can0/rx", "can0", 0x181, bytes([i % 256, 1]), None)]
        if i % 2 == 0:
            p1.write(i, 1_000_000 * i, [], [(6_000_000 + i, msg(0x1ABCDE00 | i, b"", ext=True))])
            want.append(("/bowdend/can/vcan1/tx", "vcan1", 0x1ABCDE00 | i, b"", None))
    st = w.close()
    assert st.error is None and st.dropped == 0 and st.rejected == 0 and st.written == n
    return want


def read_frames(path):
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        clock = {m.name: m.metadata for m in r.iter_metadata()}
        out = [(ch.topic, sch.name, m.log_time, m.sequence, d)
               for sch, ch, m, d in r.iter_decoded_messages(log_time_order=False)
               if ch.topic.startswith("/bowdend/can/")]
    return out, clock


@pytest.mark.parametrize("cls", [TickLogWriter, ProcessLogWriter])
def test_every_frame_is_a_ros2_frame_message_on_its_bus_and_direction(tmp_path, cls):
    path = tmp_path / "f.mcap"
    n = 300                                     # several pipe batches and chunks
    want = write_run(cls(path, metadata={}, frames=BUSES, chunk_size=4096), n)
    got, meta = read_frames(path)
    assert {s for _, s, _, _, _ in got} == {"can_msgs/msg/Frame"}
    for topic in {t for t, *_ in want}:          # per channel: every frame, in the order sent
        exp = [w for w in want if w[0] == topic]
        have = [g for g in got if g[0] == topic]
        assert [(d.header.frame_id, d.id, bytes(d.data[:d.dlc])) for *_, d in have] == \
            [(fid, cid, data) for _, fid, cid, data, _ in exp]
        assert [s for _, _, _, s, _ in have] == list(range(len(exp)))
    offset = int(meta["bowdend/clock"]["wall_minus_monotonic_ns"])
    for topic, _, t, i, d in got:                # i: the channel's sequence, the tick on can0
        stamp = d.header.stamp.sec * 10**9 + d.header.stamp.nanosec
        assert stamp == t
        if topic == "/bowdend/can/can0/rx":      # the receive timestamp, as it came
            assert abs(t - (1_800_000_000 * 10**9 + i * 10**6)) < 1000
        elif topic == "/bowdend/can/can0/tx":    # the send time, moved onto the wall clock
            assert t - offset == 5_000_000 + int.from_bytes(bytes(d.data[:4]), "little") * 1000
    vtx = [d for tp, *_, d in got if tp == "/bowdend/can/vcan1/tx"]
    assert all(d.is_extended and not d.is_rtr and d.dlc == 0 for d in vtx)
    assert meta["bowdend/can"] == {b.name: b.can for b in BUSES}
    assert len(read_ticks(path)) == n            # the ticks are whole beside the frames


@pytest.mark.parametrize("cls", [TickLogWriter, ProcessLogWriter])
def test_without_frames_the_log_has_the_channels_it_had(tmp_path, cls):
    path = tmp_path / "n.mcap"
    w = cls(path, metadata={})
    w.start()
    w.write(tick(0))
    w.close()
    with open(path, "rb") as f:
        r = make_reader(f)
        topics = [c.topic for c in r.get_summary().channels.values()]
        names = [m.name for m in r.iter_metadata()]
    assert topics == ["/bowdend/tick", "/bowdend/event"]
    assert "bowdend/can" not in names
    with pytest.raises(IndexError):
        w.frame_port(0)


def test_a_batch_that_cannot_be_packed_is_counted_not_raised(tmp_path):
    w = ProcessLogWriter(tmp_path / "r.mcap", metadata={}, frames=BUSES[:1])
    w.start()
    w.write(tick(0))
    w.frame_port(0).write(0, 0, [object()], [])
    w.frame_port(0).write(0, 0, [], [(1, msg(0x1, b"\x01"))])
    st = w.close()
    assert st.rejected == 1 and st.error is None
    got, _ = read_frames(tmp_path / "r.mcap")
    assert [(t, d.id) for t, _, _, _, d in got] == [("/bowdend/can/can0/tx", 1)]


class _Bus:
    def __init__(self, fail: bool = False) -> None:
        self.queue = [msg(0x10, b"\x01", ts=1.5), msg(0x11, b"\x02", ts=2.5)]
        self.fail = fail
        self.sent: list = []

    def recv(self, timeout=None):
        return self.queue.pop(0) if self.queue else None

    def send(self, m, timeout=None):
        if self.fail:
            raise can.CanOperationError("ENOBUFS")
        self.sent.append(m)

    def set_filters(self, filters=None):
        return "filters"


def _io(bus) -> FrameIO:
    return FrameIO(bus, {0x10: lambda m: None}, structlog.get_logger(), 1000, 100, 3)


def test_a_recording_frameio_keeps_what_was_received_and_what_was_sent():
    bus = _Bus()
    io = _io(bus)
    assert io.rx_log is None and io.tx_log is None          # off: nothing is kept
    io.record()
    assert io.drain(0) == 2                                 # the unknown 0x11 too: it was on the bus
    a = msg(0x20, b"")
    io.send([a])
    assert [m.arbitration_id for m in io.rx_log] == [0x10, 0x11] and bus.sent == [a]
    assert io.tx_log[0][1] is a and io.tx_log[0][0] > 0


def test_a_send_that_failed_is_not_recorded():
    io = _io(_Bus(fail=True))
    io.record()
    io.send([msg(0x20, b"")])
    assert io.tx_log == [] and io.send_errors == 1


def test_the_emergency_stops_sends_on_the_motor_bus_are_recorded_too():
    bus = _Bus()
    io = _io(bus)
    io.record()
    tap = SendTap(bus, io)
    tap.send(msg(0x21, b"\x07"), 0)
    assert bus.sent[0].arbitration_id == 0x21 and io.tx_log[0][1].arbitration_id == 0x21
    assert tap.set_filters() == "filters"                    # the rest is the bus's own
    with pytest.raises(can.CanOperationError):
        SendTap(_Bus(fail=True), io).send(msg(0x22, b""), 0)
    assert len(io.tx_log) == 1


def test_at_most_max_pending_are_kept_the_rest_counted(monkeypatch):
    monkeypatch.setattr("bowdend.runtime.canio.MAX_PENDING", 3)
    bus = _Bus()
    bus.queue = [msg(0x10, b"") for _ in range(5)]
    io = _io(bus)
    io.record()
    io.drain(0)
    for i in range(5):
        io.send([msg(i, b"")])
    io.drain(1)                                            # the cap applies at the next call
    io.send([])
    assert len(io.rx_log) == 3 and len(io.tx_log) == 3 and io.frames_lost == 2 + 2


def test_bus_names_are_their_channels_made_topic_safe_and_unique():
    assert bus_names([{"channel": "can0"}, {"channel": "/dev/ttyACM0"}, {"interface": "pcan"}, {"channel": 0}]) == \
        ["can0", "dev_ttyACM0", "bus2", "0"]
    assert bus_names([{"channel": "can0", "interface": "socketcan"}, {"channel": "can0", "interface": "virtual"}]) == \
        ["can0-0", "can0-1"]
    names = bus_names([{"channel": "a b"}, {"channel": "a_b"}, {"channel": "a_b-1"}])
    assert len(set(names)) == 3 and frames.buses([(n, "{}") for n in names])


def test_log_frames_is_a_key_off_by_default():
    assert config.load(None).log.frames is False
    assert config.override(config.load(None), ["log.frames=true"]).log.frames is True


def test_the_writer_process_reads_a_frames_batch_behind_its_tag_and_length(tmp_path, monkeypatch):
    """The pipe, byte by byte: tag 0x0D = kind 5 (frames) | bus 1 << 3, a u32 length, the batch;
    a length no daemon writes ends the read (garbage), the file is still finished."""
    import io as _io_mod

    from bowdend.log import proc
    monkeypatch.setattr(proc.signal, "signal", lambda *a: None)     # the child ignores SIGINT: not pytest
    path = tmp_path / "pipe.mcap"
    args = {"path": str(path), "metadata": {}, "frames": [list(b) for b in BUSES]}
    batch = frames.pack(0, 0, [], [(5_000, msg(0x7, b"\x01"))])
    stream = (json.dumps(args).encode() + b"\n"
              + b"\x00" + schema.encode(tick(0))
              + b"\x0d" + len(batch).to_bytes(4, "little") + batch
              + b"\x0d" + (1 << 30).to_bytes(4, "little") + b"never read")
    out = _io_mod.StringIO()
    assert proc._child(_io_mod.BytesIO(stream), out) == 0
    stats = json.loads(out.getvalue().splitlines()[-1])["stats"]
    assert stats["written"] == 1 and stats["rejected"] == 0
    got, _ = read_frames(path)
    assert [(t, d.header.frame_id, d.id, d.dlc) for t, _, _, _, d in got] == [("/bowdend/can/vcan1/tx", "vcan1", 7, 1)]
