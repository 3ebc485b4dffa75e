"""The text `bowdend scan` prints (bowdend/service/scan.py print_report)."""

from __future__ import annotations

import io

import can

from bowdend.drivers import scan as scanlib
from bowdend.service import scan


def text_of(tally: scanlib.Tally, window: float = 1.0, **extra) -> str:
    r = {"bus": "socketcan:can0", "args": {"interface": "socketcan"}, "receive_errors": 0, **tally.report(window),
         **extra}
    out = io.StringIO()
    scan.print_report(r, out)
    return out.getvalue()


def test_nodes_and_ids_in_words():
    t = scanlib.Tally()
    for _ in range(10):
        t.feed(can.Message(arbitration_id=0x041, data=bytes.fromhex("0000000201020000"), is_extended_id=False))
        t.feed(can.Message(arbitration_id=0x70B, data=b"\x05", is_extended_id=False))
    t.feed(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
    lines = text_of(t, 2.0).splitlines()
    assert lines[0] == "bus socketcan:can0: 21 frames in 2.00 s"
    odrive = next(line for line in lines if line.lstrip().startswith("ODrive"))
    assert odrive.split() == ["ODrive", "2", "IDLE", "ESTOP_REQUESTED", "5", "Hz", "procedure", "CANCELLED"]
    canopen = next(line for line in lines if line.lstrip().startswith("CANopen"))
    assert canopen.split() == ["CANopen", "11", "OPERATIONAL", "5", "Hz"]
    rows = [line.split() for line in lines if line.lstrip().startswith("0x")]
    assert rows == [["0x041", "10", "5", "Hz", "8", "odrive", "2", "Heartbeat"], ["0x123", "1", "0.5", "Hz", "1", "unknown"],
                    ["0x70B", "10", "5", "Hz", "1", "canopen", "11", "heartbeat"]]


def test_a_flood_prints_the_busiest_ids_and_counts_the_rest():
    t = scanlib.Tally()
    for i in range(100):
        for _ in range(1 + (i == 7) * 50):
            t.feed(can.Message(arbitration_id=0x200 + i, data=b"", is_extended_id=False))
    lines = text_of(t).splitlines()
    rows = [line for line in lines if line.lstrip().startswith("0x")]
    assert len(rows) == scan.MAX_ID_ROWS and any(r.split()[:2] == ["0x207", "51"] for r in rows)
    assert lines[-1] == f"  and {100 - scan.MAX_ID_ROWS} more ids, fewer frames each (--json lists every one)"


def test_nothing_heard():
    assert "  nothing heard\n" in text_of(scanlib.Tally())
