"""drivers.base.Frame: the driver layer's can.Message, with a deep copy that is one
constructor call (python-can's virtual bus deep-copies every frame it delivers)."""

from __future__ import annotations

import copy

import can
import pytest

from bowdend.drivers import cia301, cia402, cia406, mit, odrive, sdo
from bowdend.drivers.base import Frame

FRAMES = [
    Frame(arbitration_id=0x2C, is_extended_id=False, data=b"\x01\x02\x03\x04\x05\x06\x07\x08"),
    Frame(arbitration_id=0x18FF50E5, is_extended_id=True, data=b"\x39\x30\x00\x00"),
    Frame(arbitration_id=0x29, is_extended_id=False, is_remote_frame=True, dlc=8),
    Frame(arbitration_id=0x040, is_error_frame=True, dlc=8, data=bytes(8)),
    Frame(arbitration_id=0x123, is_extended_id=False, is_fd=True, bitrate_switch=True,
          error_state_indicator=True, data=bytes(range(12)), channel="vcan0", timestamp=12.5, is_rx=False),
]


@pytest.mark.parametrize("f", FRAMES, ids=lambda f: hex(f.arbitration_id))
def test_deep_copy_equals_the_frame_and_owns_its_data(f):
    c = copy.deepcopy(f)
    assert type(c) is Frame and c is not f
    assert c.equals(f, timestamp_delta=None) and c.timestamp == f.timestamp
    assert (c.dlc, c.is_rx, c.is_fd, c.bitrate_switch, c.error_state_indicator) == \
        (f.dlc, f.is_rx, f.is_fd, f.bitrate_switch, f.error_state_indicator)
    ref = can.Message.__deepcopy__(f, {})          # python-can's own copy agrees field by field
    assert c.equals(ref, timestamp_delta=None)
    if c.data:
        assert c.data is not f.data
        c.data[0] ^= 0xFF
        assert f.data[0] != c.data[0]


def test_a_non_scalar_channel_is_deep_copied():
    f = Frame(arbitration_id=1, data=b"\x00", channel=["a", "b"])
    c = copy.deepcopy(f)
    assert c.channel == ["a", "b"] and c.channel is not f.channel


def test_the_encoders_build_frames():
    built = [
        odrive.encode_set_input_pos(1, 0.5), odrive.encode_get_encoder_estimates_request(1),
        cia301.encode_sync(), cia301.encode_nmt(cia301.NmtCommand.START, 5),
        cia301.encode_heartbeat(127, cia301.NmtState.OPERATIONAL),
        cia402.encode_rpdo(0x201, 0x0F, 1234), cia402.encode_tpdo(0x181, 0x0237, -5),
        cia406.encode_position(5, 1000), mit.encode_enter(1), sdo.encode_upload_request(5, 0x6041, 0),
        sdo.encode_download(5, 0x6060, 0, b"\x08"),
    ]
    assert all(type(f) is Frame for f in built)


def test_a_virtual_bus_delivers_an_equal_frame():
    a = can.Bus(interface="virtual", channel="test-frame-copy")
    b = can.Bus(interface="virtual", channel="test-frame-copy")
    try:
        f = odrive.encode_set_input_pos(3, -1.25)
        a.send(f)
        got = b.recv(timeout=1.0)
        assert got is not None and type(got) is Frame
        assert got.equals(f, timestamp_delta=None, check_direction=False, check_channel=False)
        assert bytes(got.data) == bytes(f.data) and got.data is not f.data
    finally:
        a.shutdown()
        b.shutdown()
