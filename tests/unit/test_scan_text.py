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


def test_sdo_answers_and_versions_in_words():
    t = scanlib.Tally()
    t.probed_canopen.update({1, 2, 3})
    t.feed(can.Message(arbitration_id=0x581, data=bytes.fromhex("4300100092010200"), is_extended_id=False))
    t.feed(can.Message(arbitration_id=0x582, data=bytes.fromhex("8000100000000206"), is_extended_id=False))
    t.feed(can.Message(arbitration_id=0x583, data=bytes.fromhex("4100100010000000"), is_extended_id=False))
    t.feed(can.Message(arbitration_id=0x021, data=bytes.fromhex("0000000001000000"), is_extended_id=False))
    t.feed(can.Message(arbitration_id=0x020, data=bytes.fromhex("0205020000060B01"), is_extended_id=False))
    text = text_of(t, probes={"sent": 188, "failed": 0, "skipped": ["odrive 0 Get_Version (its id is NMT; ...)"]})
    rows = {tuple(line.split()[:2]): line for line in text.splitlines() if line.lstrip()[:1] in "CO"}
    assert rows[("CANopen", "1")].split()[2:] == ["no", "heartbeat", "-", "device", "type", "0x00020192", "(CiA", "402)"]
    assert "answers SDO: abort 0x06020000 (object does not exist" in rows[("CANopen", "2")]
    assert rows[("CANopen", "3")].endswith("answers SDO (segmented upload of 0x1000)")
    assert rows[("ODrive", "1")].endswith("procedure SUCCESS; fw 0.6.11 unreleased, hw 5.2.0")
    assert "active: 188 requests sent, 0 failed, 1 not sent:\n  odrive 0 Get_Version" in text
