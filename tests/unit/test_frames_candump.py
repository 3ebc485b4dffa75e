"""The candump export (#20) of MCAP files written here by hand with mcap's Writer: another
writer's frame_id, the time order across channels, frames logged far out of order, and
channels that only look like frame channels."""

from __future__ import annotations

import can
from mcap.writer import Writer

from bowdend.analysis import candump
from bowdend.log import frames

T0 = 1_800_000_000 * 10**9


def _log(path, messages, schema_name=frames.SCHEMA_NAME):
    """messages: (topic, log_time, payload); channels in order of first use."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(schema_name, frames.SCHEMA_ENCODING, frames.SCHEMA_TEXT.encode())
        chans: dict[str, int] = {}
        for topic, t, payload in messages:
            if topic not in chans:
                chans[topic] = w.register_channel(topic, frames.MESSAGE_ENCODING, sid)
            w.add_message(chans[topic], t, payload, t)
        w.finish()


def _frame(t, frame_id, cid, data=b"", flags=0):
    return frames.encode(t, frames.frame_id_prefix(frame_id), cid, flags, len(data), data.ljust(8, b"\0"))


def test_frames_of_every_channel_in_time_order_whatever_their_frame_id(tmp_path):
    msgs = [("/bowdend/can/can0/tx", T0 + 3000, _frame(T0 + 3000, "can0", 0x10, b"\x03")),
            ("/bowdend/can/can0/rx", T0 + 1000, _frame(T0 + 1000, "a-much-longer-frame-id", 0x11, b"\x01")),
            ("/bowdend/can/can1/rx", T0 + 2000, _frame(T0 + 2000, "x", 0x1ABCDEF, b"\x02", frames.EXTENDED)),
            ("/bowdend/can/can0/tx", T0 + 3000, _frame(T0 + 3000, "can0", 0x12, b"\x04"))]    # a tie: file order
    _log(tmp_path / "a.mcap", msgs)
    ex = candump.export(tmp_path / "a.mcap", str(tmp_path / "a.log"))
    assert (tmp_path / "a.log").read_text().splitlines() == [
        "(1800000000.000001) can0 011#01", "(1800000000.000002) can1 01ABCDEF#02",
        "(1800000000.000003) can0 010#03", "(1800000000.000003) can0 012#04"]
    assert ex.counts == {"can0": [2, 1], "can1": [0, 1]} and ex.out_of_order == 0
    got = list(can.LogReader(str(tmp_path / "a.log")))
    assert [(m.arbitration_id, m.is_extended_id, m.channel) for m in got] == \
        [(0x11, False, "can0"), (0x1ABCDEF, True, "can1"), (0x10, False, "can0"), (0x12, False, "can0")]


def test_a_frame_logged_after_frames_more_than_the_window_later_is_counted(tmp_path):
    late = T0 + 1000
    msgs = [("/bowdend/can/can0/rx", T0 + candump.REORDER_WINDOW_NS + 5000, _frame(0, "can0", 0x1)),
            ("/bowdend/can/can0/rx", T0 + 2 * candump.REORDER_WINDOW_NS + 10_000, _frame(0, "can0", 0x2)),
            ("/bowdend/can/can0/rx", late, _frame(0, "can0", 0x3))]
    _log(tmp_path / "b.mcap", msgs)
    ex = candump.export(tmp_path / "b.mcap", str(tmp_path / "b.log"))
    ids = [ln.split()[2] for ln in (tmp_path / "b.log").read_text().splitlines()]
    assert ids == ["001#", "003#", "002#"] and ex.out_of_order == 1


def test_channels_that_only_look_like_frames_are_not_exported(tmp_path):
    _log(tmp_path / "c.mcap", [("/bowdend/can/can0/rx", T0, _frame(T0, "can0", 0x1))], schema_name="my/Other")
    ex = candump.Export()
    assert list(candump.frames_of(tmp_path / "c.mcap", ex)) == [] and ex.channels == 0


def test_a_message_that_is_not_a_frame_is_counted_and_left_out(tmp_path):
    _log(tmp_path / "d.mcap", [("/bowdend/can/can0/rx", T0, b"\x00\x01\x00\x00nonsense"),
                              ("/bowdend/can/can0/rx", T0 + 1, _frame(T0, "can0", 0x7))])
    ex = candump.Export()
    got = list(candump.frames_of(tmp_path / "d.mcap", ex))
    assert [g[3] for g in got] == [0x7] and ex.bad_frames == 1
