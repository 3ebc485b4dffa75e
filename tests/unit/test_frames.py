"""Raw CAN frames in the log (#20, bowdend.log.frames): the can_msgs/msg/Frame CDR codec and the
loop's batch layout against bytes written out by hand, and the candump -L lines."""

from __future__ import annotations

import struct
from decimal import Decimal

import can
import pytest

from bowdend.analysis.candump import line
from bowdend.log import frames, schema

# can_msgs/msg/Frame (ros-industrial/ros_canopen): std_msgs/Header header (builtin_interfaces/Time
# stamp {int32 sec, uint32 nanosec}, string frame_id), uint32 id, bool is_rtr, bool is_extended,
# bool is_error, uint8 dlc, uint8[8] data. CDR (XCDR1, little-endian): a string is a uint32 length
# that counts its NUL, then the bytes and the NUL; a uint32 aligns to 4 counted from after the
# 4-byte encapsulation header; bools, uint8 and a fixed uint8[8] need no alignment.
GOLDEN_CAN0 = bytes.fromhex(
    "00010000"              # encapsulation: CDR_LE, options 0
    "00f15365"              # stamp.sec 1700000000 = 0x6553F100
    "15cd5b07"              # stamp.nanosec 123456789 = 0x075BCD15
    "05000000"              # frame_id: length 5 ("can0" + NUL)
    "63616e3000"            # "can0\0" (ends at offset 17 after the encapsulation)
    "000000"                # pad to 20
    "23010000"              # id 0x123
    "00" "00" "00"          # is_rtr, is_extended, is_error
    "04"                    # dlc
    "deadbeef00000000"      # data[8]
)
STAMP = 1_700_000_000_123_456_789


def test_one_frame_encodes_to_the_bytes_written_out_by_hand():
    got = frames.encode(STAMP, frames.frame_id_prefix("can0"), 0x123, 0, 4, b"\xde\xad\xbe\xef")
    assert got == GOLDEN_CAN0 and len(got) == 40


def test_the_hand_written_bytes_decode_to_the_frame():
    f = frames.decode(GOLDEN_CAN0)
    assert f == frames.Frame(STAMP, "can0", 0x123, False, False, False, 4, b"\xde\xad\xbe\xef\x00\x00\x00\x00")
    assert f.payload == b"\xde\xad\xbe\xef"


def test_an_extended_remote_request_sets_its_booleans_in_wire_order():
    # bus "vcan01": length 7, string ends at offset 8+4+7 = 19 -> 1 pad byte
    got = frames.encode(5_000_000_001, frames.frame_id_prefix("vcan01"), 0x18FF50E5,
                        frames.EXTENDED | frames.RTR, 3, b"")
    assert got == bytes.fromhex("00010000" "05000000" "01000000" "07000000" "7663616e303100" "00"
                                "e550ff18" "01" "01" "00" "03" "0000000000000000")
    f = frames.decode(got)
    assert (f.is_rtr, f.is_extended, f.is_error, f.dlc, f.payload) == (True, True, False, 3, b"")


@pytest.mark.parametrize("name", ["a", "ab", "abc", "abcd", "can0", "bus_17"])
def test_id_is_aligned_to_4_after_the_header_for_every_name_length(name):
    got = frames.encode(1, frames.frame_id_prefix(name), 0xABC, frames.ERROR, 8, b"12345678")
    id_at = 4 + 8 + 4 + len(name) + 1
    id_at += -(id_at - 4) % 4
    assert struct.unpack_from("<I", got, id_at)[0] == 0xABC
    assert got[id_at + 4:id_at + 8] == b"\x00\x00\x01\x08" and got[id_at + 8:] == b"12345678"
    assert frames.decode(got).frame_id == name


def test_the_schema_is_the_ros2_concatenated_definition():
    from mcap_ros2._dynamic import generate_dynamic
    decode = generate_dynamic(frames.SCHEMA_NAME, frames.SCHEMA_TEXT)[frames.SCHEMA_NAME]
    m = decode(GOLDEN_CAN0)
    assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (1_700_000_000, 123_456_789, "can0")
    assert (m.id, m.is_rtr, m.is_extended, m.is_error, m.dlc) == (0x123, False, False, False, 4)
    assert bytes(m.data) == b"\xde\xad\xbe\xef\x00\x00\x00\x00"


@pytest.mark.parametrize("bad", [GOLDEN_CAN0[:-1], GOLDEN_CAN0 + b"\x00", b"\x00\x00\x00\x00" + GOLDEN_CAN0[4:],
                                 GOLDEN_CAN0[:12] + b"\xff\x00\x00\x00" + GOLDEN_CAN0[16:], b""])
def test_what_is_not_a_frame_is_a_value_error(bad):
    with pytest.raises(ValueError):
        frames.decode(bad)


def test_a_batch_is_the_layout_written_out_by_hand():
    rx = can.Message(timestamp=1_700_000_000.5, arbitration_id=0x705, data=b"\x05", is_extended_id=False)
    tx = can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02", is_extended_id=True)
    got = frames.pack(42, 7_000_000, [rx], [(123_456_789, tx)])
    assert got == bytes.fromhex(
        "02000000" "2a00000000000000" "c0cf6a0000000000"                 # count 2, tick 42, t_ns 7e6
        "00002040fc54d941" "05070000" "00" "01" "0500000000000000"       # rx: f64 1700000000.5 s, 0x705
        "15cd5b0700000000" "debc1a00" "19" "02" "0102000000000000")      # tx: TX|MONO|EXTENDED
    assert struct.unpack_from("<q", got, schema.T_NS_OFFSET)[0] == 7_000_000     # where the writer reads t_ns
    tick, t_ns, items = frames.unpack(got)
    assert (tick, t_ns) == (42, 7_000_000)
    assert list(items) == [(1_700_000_000_500_000_000, 0x705, 0, 1, b"\x05" + bytes(7)),
                           (123_456_789, 0x1ABCDE, frames.TX | frames.MONO | frames.EXTENDED, 2,
                            b"\x01\x02" + bytes(6))]


def test_a_received_timestamp_becomes_the_ns_its_float_holds():
    m = can.Message(timestamp=1_700_000_000.25, arbitration_id=0x1, data=b"", is_extended_id=False)
    _, _, items = frames.unpack(frames.pack(1, 2, [m], []))
    assert items[0][0] == 1_700_000_000_250_000_000          # int(ts * 1e9) would give ...249999872
    for ts in (1_797_497_849.534993, 0.000001, 1_700_000_000.999999999, 12.5):
        assert frames.wall_ns(ts) == round(Decimal(ts) * 10**9)       # the float's exact value, to the ns


@pytest.mark.parametrize("ts", [float("nan"), float("inf"), -1.0, 1e12])
def test_a_received_timestamp_that_is_no_time_is_refused(ts):
    payload = frames.HEAD.pack(1, 0, 0) + frames.RX_FRAME.pack(ts, 1, 0, 0, b"")
    with pytest.raises(ValueError):
        frames.unpack(payload)


def test_a_received_frame_without_a_timestamp_takes_the_ticks_on_the_monotonic_clock():
    m = can.Message(timestamp=0.0, arbitration_id=0x181, data=b"\x00" * 8, is_extended_id=False)
    _, _, items = frames.unpack(frames.pack(1, 99, [m], []))
    assert [(t, fl) for t, _, fl, _, _ in items] == [(99, frames.MONO)]


def test_expand_puts_sent_frames_on_tx_moved_onto_the_wall_clock():
    rx = can.Message(timestamp=1_700_000_000.25, arbitration_id=0x10, data=b"\x01", is_extended_id=False)
    tx = can.Message(arbitration_id=0x20, data=b"", is_extended_id=False, is_remote_frame=True, dlc=8)
    out = frames.expand(frames.pack(3, 5, [rx], [(1_000, tx)]), 10**18, 7, 8, frames.frame_id_prefix("can0"))
    assert [(ch, t) for ch, t, _ in out] == [(8, 1_700_000_000_250_000_000), (7, 10**18 + 1_000)]
    assert frames.decode(out[1][2]) == frames.Frame(10**18 + 1_000, "can0", 0x20, True, False, False, 8, bytes(8))


@pytest.mark.parametrize("payload", [b"", b"\x01\x00\x00\x00" + bytes(16), frames.HEAD.pack(2, 0, 0) + bytes(22)])
def test_a_batch_that_does_not_hold_its_frames_is_refused(payload):
    with pytest.raises(ValueError):
        frames.unpack(payload)


@pytest.mark.parametrize("bad", [[("a/b", "{}")], [("can0", "{}"), ("can0", "{}")], [("", "{}")], [("c an", "{}")],
                                 [(f"b{i}", "{}") for i in range(frames.MAX_BUSES + 1)]])
def test_bus_names_that_cannot_be_topics_are_refused(bad):
    with pytest.raises(ValueError):
        frames.buses(bad)


# candump -L (can-utils lib.c sprint_canframe): (sec.usec) iface id#data; 3 hex digits for an 11-bit
# id, 8 for a 29-bit one and for an error frame (CAN_ERR_FLAG 0x20000000 set), R[dlc] for a remote
# request, data upper-case hex.
@pytest.mark.parametrize("frame, text", [
    (frames.Frame(0, "", 0x123, False, False, False, 4, b"\xde\xad\xbe\xef" + bytes(4)), "123#DEADBEEF"),
    (frames.Frame(0, "", 0x5, False, False, False, 0, bytes(8)), "005#"),
    (frames.Frame(0, "", 0xA001, False, True, False, 2, b"\x01\x02" + bytes(6)), "0000A001#0102"),
    (frames.Frame(0, "", 0x701, True, False, False, 0, bytes(8)), "701#R"),
    (frames.Frame(0, "", 0x18FF50E5, True, True, False, 3, bytes(8)), "18FF50E5#R3"),
    (frames.Frame(0, "", 0x004, False, False, True, 8, b"\x00\x04" + bytes(6)), "20000004#0004000000000000"),
])
def test_candump_lines(frame, text):
    assert line(1_700_000_000_123_456_789, "can0", frame) == f"(1700000000.123456) can0 {text}\n"


def test_candump_time_is_truncated_to_microseconds_with_leading_zeros():
    f = frames.Frame(0, "", 0x80, False, False, False, 0, bytes(8))
    assert line(1_700_000_001_000_999_999, "vcan0", f) == "(1700000001.000999) vcan0 080#\n"
