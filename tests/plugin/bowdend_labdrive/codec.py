"""The LabDrive CAN protocol: two 8-byte frames, little-endian (the table of README.md).

Command, host → drive, id ``command_base + node`` (default 0x300), DLC 8:

    bytes 0-3  target position     int32   motor counts (counts_per_turn a turn)
    bytes 4-5  velocity feed-fwd   int16   0.01 turn/s
    byte  6    control             uint8   0 disable, 1 enable (track the target), 2 clear fault
    byte  7    reserved            0

Status, drive → host, id ``status_base + node`` (default 0x380), DLC 8, on every SYNC (0x080):

    bytes 0-3  actual position     int32   motor counts
    bytes 4-5  actual velocity     int16   0.01 turn/s
    byte  6    state               uint8   0 disabled, 1 enabled, 2 fault
    byte  7    error               uint8   ERRORS (0 none)
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import can

from bowdend.drivers.base import Frame
from bowdend.drivers.errors import payload

DISABLE, ENABLE, CLEAR_FAULT = 0, 1, 2
DISABLED, ENABLED, FAULT = 0, 1, 2
STATES = {DISABLED: "disabled", ENABLED: "enabled", FAULT: "fault"}
ERRORS = {0: "no error", 1: "over-current", 2: "following error", 3: "over-temperature"}

_FMT = struct.Struct("<ihBB")
INT32 = (-(2**31), 2**31 - 1)
VEL_UNIT = 0.01     # turn/s of one velocity step


@dataclass(frozen=True, slots=True)
class Command:
    counts: int
    velocity: float     # turn/s
    control: int


@dataclass(frozen=True, slots=True)
class Status:
    counts: int
    velocity: float     # turn/s
    state: int
    error: int


def _vel(turn_per_s: float) -> int:
    return max(-32768, min(32767, round(turn_per_s / VEL_UNIT)))


def encode_command(can_id: int, counts: int, velocity: float, control: int) -> can.Message:
    """``counts`` must fit int32 (the adapter checks before it sends)."""
    return Frame(arbitration_id=can_id, is_extended_id=False, data=_FMT.pack(counts, _vel(velocity), control, 0))


def decode_command(msg: can.Message) -> Command:
    counts, vel, control, _ = _FMT.unpack(payload(msg, "labdrive.command", 8, exact=True))
    return Command(counts, vel * VEL_UNIT, control)


def encode_status(can_id: int, counts: int, velocity: float, state: int, error: int) -> can.Message:
    counts = max(INT32[0], min(INT32[1], counts))
    return Frame(arbitration_id=can_id, is_extended_id=False, data=_FMT.pack(counts, _vel(velocity), state, error))


def decode_status(msg: can.Message) -> Status:
    counts, vel, state, error = _FMT.unpack(payload(msg, "labdrive.status", 8, exact=True))
    return Status(counts, vel * VEL_UNIT, state, error)
