"""drivers/scan.py: what `bowdend scan` makes of the frames it hears, from golden bytes.

Vectors (tags of tests/data/golden_sources.md): CiA 301 heartbeats quoted from [C4] (EAO trace:
`0x70b 00`, `0x70b 7F`, `0x70b 05`), [C6] (`701 05`) and [C9] (boot-up `720 00`); the
node-guarding toggle in bit 7 [C3]. ODrive heartbeats quoted from [O2] (candump `001 [8] 00 00
00 00 01 00 00 00`, `021 [8] 00 00 00 00 08 00 00 00`), [O8] (`021 01 00 00 80 08 00 01 00`,
read with the 0.6 layout [O3]) and hand-built (`041 00 00 00 02 01 02 00 00`). SDO upload of
0x1000 as christiansandberg/canopen's NodeScanner.search sends it: `40 00 10 00 00 00 00 00`.
"""

from __future__ import annotations

import random

import can
import pytest

from bowdend.drivers import scan


def frame(can_id: int, data: bytes = b"", *, rtr: bool = False, dlc: int | None = None, ext: bool = False,
          err: bool = False) -> can.Message:
    return can.Message(arbitration_id=can_id, data=None if rtr else data, is_remote_frame=rtr,
                       dlc=len(data) if dlc is None else dlc, is_extended_id=ext, is_error_frame=err)


def tally_of(*frames: can.Message) -> scan.Tally:
    t = scan.Tally()
    for f in frames:
        t.feed(f)
    return t


def node(report: dict, protocol: str, node_id: int) -> dict:
    found = [n for n in report["nodes"] if n["protocol"] == protocol and n["node_id"] == node_id]
    assert found, f"no {protocol} node {node_id} in {report['nodes']}"
    return found[0]


def by_id(report: dict) -> dict[str, dict]:
    return {i["id"]: i for i in report["ids"]}


# --- CiA 301 heartbeat / boot-up -------------------------------------------------------------

def test_canopen_boot_up_then_pre_operational_then_operational_c4():
    r = tally_of(frame(0x70B, bytes.fromhex("00")), frame(0x70B, bytes.fromhex("7F")),
                 frame(0x70B, bytes.fromhex("05"))).report(1.0)
    n = node(r, "canopen", 0x0B)
    assert n["state"] == "OPERATIONAL" and n["state_code"] == 5
    assert n["boot_up_seen"] is True
    assert n["heartbeat_hz"] == pytest.approx(3.0)
    assert len(r["nodes"]) == 1


@pytest.mark.parametrize("can_id, data, node_id, state", [
    (0x701, "05", 1, "OPERATIONAL"),              # [C6]
    (0x720, "00", 0x20, "BOOTUP"),                 # [C9]
    (0x70B, "04", 0x0B, "STOPPED"),                # hand-built [C7]
    (0x77F, "7F", 0x7F, "PRE_OPERATIONAL"),
    (0x70B, "FF", 0x0B, "PRE_OPERATIONAL"),        # node-guarding reply, toggle bit set [C3]
    (0x70B, "85", 0x0B, "OPERATIONAL"),
])
def test_canopen_heartbeat_states(can_id, data, node_id, state):
    r = tally_of(frame(can_id, bytes.fromhex(data))).report(1.0)
    assert node(r, "canopen", node_id)["state"] == state
    assert by_id(r)[f"0x{can_id:03X}"]["owner"] == f"canopen {node_id} heartbeat"


@pytest.mark.parametrize("can_id, data", [
    (0x70B, "03"),          # no NMT state
    (0x70B, "0500"),        # DLC 2
    (0x700, "05"),          # node 0 does not exist
])
def test_not_a_canopen_heartbeat(can_id, data):
    r = tally_of(frame(can_id, bytes.fromhex(data))).report(1.0)
    assert [n for n in r["nodes"] if n["protocol"] == "canopen"] == []
    assert by_id(r)[f"0x{can_id:03X}"]["owner"] is None


def test_node_guarding_request_alone_reveals_no_node():
    r = tally_of(frame(0x70B, rtr=True, dlc=1)).report(1.0)
    assert r["nodes"] == []
    assert by_id(r)["0x70B"]["rtr"] == 1


# --- ODrive CANSimple heartbeat ----------------------------------------------------------------

def test_odrive_heartbeats_quoted_candump_o2():
    r = tally_of(frame(0x001, bytes.fromhex("0000000001000000")),
                 frame(0x021, bytes.fromhex("0000000008000000"))).report(1.0)
    a, b = node(r, "odrive", 0), node(r, "odrive", 1)
    assert a["axis_state"] == "IDLE" and a["axis_error"] == 0 and a["errors"] == []
    assert b["axis_state"] == "CLOSED_LOOP_CONTROL"
    assert b["procedure_result"] == "SUCCESS" and b["trajectory_done"] is False
    assert by_id(r)["0x021"]["owner"] == "odrive 1 Heartbeat"


def test_odrive_heartbeat_error_bits_and_trajectory_done_o8():
    r = tally_of(frame(0x021, bytes.fromhex("0100008008000100"))).report(1.0)
    n = node(r, "odrive", 1)
    assert n["axis_error"] == 0x80000001
    assert n["errors"] == ["INITIALIZING", "UNKNOWN_0x80000000"]
    assert n["axis_state"] == "CLOSED_LOOP_CONTROL" and n["trajectory_done"] is True


def test_odrive_heartbeat_estop_and_procedure_result():
    r = tally_of(frame(0x041, bytes.fromhex("0000000201020000"))).report(1.0)
    n = node(r, "odrive", 2)
    assert n["errors"] == ["ESTOP_REQUESTED"] and n["axis_state"] == "IDLE"
    assert n["procedure_result"] == "CANCELLED"


def test_the_last_heartbeat_is_the_state():
    r = tally_of(frame(0x021, bytes.fromhex("0000000001000000")),
                 frame(0x021, bytes.fromhex("0000000008000000"))).report(2.0)
    n = node(r, "odrive", 1)
    assert n["axis_state"] == "CLOSED_LOOP_CONTROL" and n["heartbeat_hz"] == pytest.approx(1.0)


def test_heartbeat_id_shared_by_both_protocols_is_told_apart_by_dlc():
    # 0x701 is CANopen node 1's heartbeat and ODrive node 56's (56 << 5 | 1)
    r = tally_of(frame(0x701, bytes.fromhex("0000000008000000"))).report(1.0)
    assert node(r, "odrive", 56)["axis_state"] == "CLOSED_LOOP_CONTROL"
    assert [n for n in r["nodes"] if n["protocol"] == "canopen"] == []
    r = tally_of(frame(0x701, bytes.fromhex("05"))).report(1.0)
    assert node(r, "canopen", 1)["state"] == "OPERATIONAL"
    assert [n for n in r["nodes"] if n["protocol"] == "odrive"] == []


def test_pdo_of_a_canopen_node_heard_is_no_odrive_heartbeat():
    # 0x181 = TPDO1 of CANopen node 1 = ODrive node 12's heartbeat id; an 8-byte PDO with byte 4 = 8
    pdo = frame(0x181, bytes.fromhex("1122334408000000"))
    alone = tally_of(pdo).report(1.0)
    assert node(alone, "odrive", 12)["axis_state"] == "CLOSED_LOOP_CONTROL"    # nothing says otherwise
    with_node = tally_of(frame(0x701, b"\x05"), pdo).report(1.0)
    assert [n for n in with_node["nodes"] if n["protocol"] == "odrive"] == []
    assert by_id(with_node)["0x181"]["owner"] == "canopen 1 TPDO1"


def test_eight_byte_frame_with_no_axis_state_is_unknown():
    r = tally_of(frame(0x021, bytes.fromhex("0000000005000000"))).report(1.0)      # 5 is no 0.6 axis state
    assert r["nodes"] == [] and by_id(r)["0x021"]["owner"] is None


# --- answers to --active ----------------------------------------------------------------------

def test_get_version_answer_of_a_known_odrive():
    # O17 layout: protocol, hw major/minor/variant, fw major/minor/revision, unreleased
    r = tally_of(frame(0x021, bytes.fromhex("0000000001000000")),
                 frame(0x020, bytes.fromhex("0205020000060B00"))).report(1.0)
    assert node(r, "odrive", 1)["version"] == {"hw": "5.2.0", "fw": "0.6.11", "unreleased": False, "protocol": 2}
    assert by_id(r)["0x020"]["owner"] == "odrive 1 Get_Version"


def test_get_version_answer_counts_only_for_a_node_asked_or_heard():
    # 0x0A0 = ODrive node 5's Get_Version id = CANopen node 0x20's EMCY (8 bytes)
    emcy = frame(0x0A0, bytes.fromhex("0000000000000000"))
    assert tally_of(emcy).report(1.0)["nodes"] == []
    t = tally_of(emcy)
    t.probed_odrive.add(5)
    assert node(t.report(1.0), "odrive", 5)["version"]["fw"] == "0.0.0"


def test_sdo_device_type_answer():
    t = tally_of(frame(0x585, bytes.fromhex("4300100096010100")))     # 0x1000 = 0x00010196: CiA 406
    t.probed_canopen.add(5)
    n = node(t.report(1.0), "canopen", 5)
    assert n["device_type"] == "0x00010196" and n["profile"] == 406
    assert n["state"] is None


def test_sdo_abort_answer_still_reveals_the_node():
    t = tally_of(frame(0x585, bytes.fromhex("8000100000000106")))     # abort 0x06010000
    t.probed_canopen.add(5)
    n = node(t.report(1.0), "canopen", 5)
    assert n["sdo_abort"].startswith("0x06010000 (unsupported access")


def test_sdo_answer_of_a_node_nobody_asked_is_no_node():
    r = tally_of(frame(0x585, bytes.fromhex("4300100096010100"))).report(1.0)
    assert r["nodes"] == []


# --- other ids, rates, bounds -------------------------------------------------------------------

def test_unknown_ids_with_their_rates():
    t = tally_of(*[frame(0x123, b"\x01\x02") for _ in range(50)], *[frame(0x456, rtr=True, dlc=4)] * 3)
    ids = by_id(t.report(0.5))
    assert ids["0x123"] == {"id": "0x123", "extended": False, "frames": 50, "rtr": 0, "hz": 100.0, "dlc": 2,
                            "owner": None}
    assert ids["0x456"]["rtr"] == 3 and ids["0x456"]["frames"] == 3


def test_broadcast_ids_are_named():
    ids = by_id(tally_of(frame(0x080), frame(0x000, b"\x01\x00"), frame(0x100, bytes(6))).report(1.0))
    assert (ids["0x080"]["owner"], ids["0x000"]["owner"], ids["0x100"]["owner"]) == ("SYNC", "NMT", "TIME")


def test_extended_ids_are_capped_and_the_rest_counted():
    t = tally_of(*[frame(0x1000000 + i, b"\x00", ext=True) for i in range(scan.MAX_EXTENDED + 44)],
                 frame(0x1000000, b"\x00", ext=True))
    r = t.report(1.0)
    ext = [i for i in r["ids"] if i["extended"]]
    assert len(ext) == scan.MAX_EXTENDED and r["untracked_frames"] == 44
    assert by_id(r)["0x01000000"]["frames"] == 2           # a tracked id is still counted
    assert r["frames"] == scan.MAX_EXTENDED + 45


def test_error_frames_are_counted_not_tracked():
    r = tally_of(frame(0x020000, bytes(8), err=True, ext=True)).report(1.0)
    assert r["error_frames"] == 1 and r["ids"] == []


def test_a_flood_of_random_frames_stays_bounded_and_is_reported():
    rng = random.Random(20)
    t = scan.Tally()
    t.probed_canopen.update(range(1, 128))
    t.probed_odrive.update(range(64))
    for _ in range(60_000):
        ext = rng.random() < 0.3
        rtr = rng.random() < 0.05
        n = rng.randrange(9)
        t.feed(frame(rng.randrange(1 << 29 if ext else 1 << 11), bytes(rng.randrange(256) for _ in range(n)),
                     rtr=rtr, dlc=n, ext=ext, err=rng.random() < 0.01))
    assert len(t.ids) <= 2048 and len(t.extended) == scan.MAX_EXTENDED
    r = t.report(1.0)
    assert r["frames"] == 60_000 and r["untracked_frames"] > 0
    assert sum(i["frames"] for i in r["ids"]) + r["untracked_frames"] + r["error_frames"] == 60_000


# --- the --active requests ------------------------------------------------------------------------

def test_probes_golden_bytes_and_no_nmt():
    p = scan.plan_probes(scan.Tally())
    frames = {(f.arbitration_id, f.is_remote_frame): f for f in p.frames}
    sdo5 = frames[(0x605, False)]
    assert bytes(sdo5.data) == bytes.fromhex("4000100000000000") and sdo5.dlc == 8
    ver1 = frames[(0x020, True)]
    assert ver1.dlc == 8 and not ver1.data
    assert all(f.arbitration_id not in (0x000, 0x080, 0x100) for f in p.frames)     # no NMT, SYNC, TIME
    assert p.canopen == set(range(1, 128)) and p.odrive == set(range(64)) - {0, 4, 8}
    assert len(p.frames) == 127 + 61 and len(p.skipped) == 3
    # every ODrive request is a remote frame; every data frame is an SDO upload request
    assert all(f.is_remote_frame for f in p.frames if f.arbitration_id < 0x600)
    assert all(bytes(f.data[:4]) == bytes.fromhex("40001000") for f in p.frames if not f.is_remote_frame)


def test_odrive_node_0_asked_once_its_heartbeat_is_heard():
    p = scan.plan_probes(tally_of(frame(0x001, bytes.fromhex("0000000001000000"))))
    assert 0 in p.odrive and any(f.arbitration_id == 0x000 and f.is_remote_frame for f in p.frames)


def test_no_data_frame_lands_on_a_command_of_an_odrive_heard():
    # ODrive node 48 (ids 0x600-0x61F) is heard: SDO requests there would be its commands (0x602 Estop,
    # 0x60C Set_Input_Pos, 0x616 Reboot); those CANopen nodes are asked by node guarding instead
    hb48 = frame(48 << 5 | 1, bytes.fromhex("0000000008000000"))
    p = scan.plan_probes(tally_of(hb48))
    assert not [f for f in p.frames if not f.is_remote_frame and f.arbitration_id >> 5 == 48]
    get_version = {n << 5 for n in p.odrive}          # 0x720, 0x740, 0x760: ODrive 57-59's Get_Version
    guard = {f.arbitration_id for f in p.frames if f.is_remote_frame and 0x700 < f.arbitration_id < 0x780} - get_version
    assert guard == set(range(0x701, 0x720))
    assert p.canopen == set(range(1, 128))
    # and with ODrive 56 (0x700-0x71F) heard as well, those nodes are not asked at all
    p = scan.plan_probes(tally_of(hb48, frame(56 << 5 | 1, bytes.fromhex("0000000001000000"))))
    assert not (p.canopen & set(range(1, 32)))
    assert not [f for f in p.frames if f.arbitration_id >> 5 in (48, 56) and f.arbitration_id & 0x1F]
    assert sum("canopen" in s for s in p.skipped) == 31



def test_our_own_requests_heard_back_are_no_nodes():
    # udp_multicast (and SocketCAN with receive_own_messages) loops our frames back: the SDO request
    # to node 1 (0x601) is ODrive node 48's heartbeat id with 8 bytes
    t = scan.Tally()
    p = scan.plan_probes(t)
    for f in p.frames:
        t.sent(f)
    for f in p.frames:
        t.feed(f)
    r = t.report(1.0)
    assert r["nodes"] == [] and r["ids"] == [] and r["echoed"] == len(p.frames) and r["frames"] == 0
    t.feed(p.frames[0])            # the same frame again is somebody's
    assert t.report(1.0)["frames"] == 1


def test_axis_state_undefined_is_no_heartbeat():
    r = tally_of(frame(0x021, bytes.fromhex("0000000000000000"))).report(1.0)
    assert r["nodes"] == []


def test_an_odrive_heartbeat_on_an_sdo_response_id_is_no_sdo_answer():
    # 0x581 = CANopen node 1's SDO response = ODrive node 44's heartbeat; node 1 was asked (--active)
    t = tally_of(frame(0x581, bytes.fromhex("0000000008000000")))
    t.probed_canopen.add(1)
    r = t.report(1.0)
    assert [n for n in r["nodes"] if n["protocol"] == "canopen"] == []
    assert node(r, "odrive", 44)["axis_state"] == "CLOSED_LOOP_CONTROL"


def test_sdo_answer_of_another_object_is_not_ours():
    t = tally_of(frame(0x585, bytes.fromhex("4318100104000000")))     # 0x1018:01 = 4 [S1]: someone else's read
    t.probed_canopen.add(5)
    assert t.report(1.0)["nodes"] == []


def test_an_sdo_answer_on_a_get_version_id_belongs_to_the_canopen_node():
    # 0x5A0 = CANopen node 0x20's SDO response = ODrive node 45's Get_Version: both were asked
    t = tally_of(frame(0x5A0, bytes.fromhex("4300100092010200")))     # device type 0x00020192 (CiA 402)
    t.probed_canopen.add(0x20)
    t.probed_odrive.add(45)
    r = t.report(1.0)
    assert [(n["protocol"], n["node_id"]) for n in r["nodes"]] == [("canopen", 0x20)]
    assert node(r, "canopen", 0x20)["profile"] == 402
    assert by_id(r)["0x5A0"]["owner"] == "canopen 32 SDO response"


@pytest.mark.parametrize("msg", [
    can.Message(arbitration_id=0x021, data=bytes.fromhex("0000"), dlc=8, is_extended_id=False),     # DLC > data
    can.Message(arbitration_id=0x70B, data=b"", dlc=1, is_extended_id=False),
    can.Message(arbitration_id=0x021, data=bytes.fromhex("0000000008000000") + bytes(56), is_fd=True,
                is_extended_id=False),                                                                 # CAN FD
    can.Message(arbitration_id=0x020, data=bytes(3), dlc=8, is_extended_id=False),
    can.Message(arbitration_id=0x585, data=bytes.fromhex("43001000"), dlc=8, is_extended_id=False),
])
def test_frames_whose_dlc_and_data_disagree_reveal_nothing(msg):
    t = tally_of(msg)
    t.probed_canopen.update(range(1, 128))
    t.probed_odrive.update(range(64))
    r = t.report(1.0)
    assert r["nodes"] == [] and r["ids"][0]["frames"] == 1
