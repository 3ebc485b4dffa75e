"""CiA 301 (CANopen) communication objects used by every CANopen node: NMT, SYNC,
heartbeat and EMCY. Build-then-send codecs; the loop owns the bus."""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

import can

from .base import Frame
from .errors import payload

NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO_BASE = (0x180, 0x280, 0x380, 0x480)
RPDO_BASE = (0x200, 0x300, 0x400, 0x500)
SDO_TX_BASE = 0x580
SDO_RX_BASE = 0x600
HEARTBEAT_BASE = 0x700


class NmtCommand(IntEnum):
    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


@dataclass(frozen=True, slots=True)
class Nmt:
    command: int
    node_id: int


@dataclass(frozen=True, slots=True)
class Heartbeat:
    node_id: int
    state: int


@dataclass(frozen=True, slots=True)
class Emcy:
    node_id: int
    error_code: int
    error_register: int
    manufacturer: bytes


def check_node_id(node_id: int) -> int:
    if not 1 <= node_id <= 127:
        raise ValueError(f"CANopen node id {node_id} outside 1..127")
    return node_id


def encode_nmt(command: int, node_id: int = 0) -> can.Message:
    """node_id 0 addresses every node."""
    if not 0 <= node_id <= 127:
        raise ValueError(f"NMT node id {node_id} outside 0..127")
    return Frame(arbitration_id=NMT_ID, is_extended_id=False, data=bytes((int(command), node_id)))


def decode_nmt(msg: can.Message) -> Nmt:
    data = payload(msg, "nmt", 2, exact=True)
    return Nmt(data[0], data[1])


def encode_sync(counter: int | None = None) -> can.Message:
    data = b"" if counter is None else bytes((counter,))
    return Frame(arbitration_id=SYNC_ID, is_extended_id=False, data=data, dlc=len(data))


def encode_heartbeat(node_id: int, state: int) -> can.Message:
    return Frame(arbitration_id=HEARTBEAT_BASE + node_id, is_extended_id=False, data=bytes((int(state),)))


def decode_heartbeat(msg: can.Message) -> Heartbeat:
    data = payload(msg, "heartbeat", 1, exact=True)
    return Heartbeat(msg.arbitration_id - HEARTBEAT_BASE, data[0] & 0x7F)  # bit 7: node-guarding toggle


def encode_emcy(node_id: int, error_code: int, error_register: int, manufacturer: bytes = b"") -> can.Message:
    data = struct.pack("<HB", error_code, error_register) + manufacturer[:5].ljust(5, b"\x00")
    return Frame(arbitration_id=EMCY_BASE + check_node_id(node_id), is_extended_id=False, data=data)


def decode_emcy(msg: can.Message) -> Emcy:
    data = payload(msg, "emcy", 8, exact=True)
    code, reg = struct.unpack_from("<HB", data)
    return Emcy(msg.arbitration_id - EMCY_BASE, code, reg, data[3:8])
