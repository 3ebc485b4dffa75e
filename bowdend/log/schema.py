"""The per-tick log record: field list, ROS 2 message schema, CDR codec, numpy dtype.

One message per control tick is logged on topic :data:`TOPIC` with schema
:data:`SCHEMA_NAME` (encoding ``ros2msg``) and message encoding ``cdr``.

The CDR payload is XCDR1 little-endian: a 4-byte encapsulation header
``00 01 00 00`` followed by the fields in :data:`FIELDS` order.  All 8-byte fields
come first, then the ``uint32`` and the ``uint8``, so no field needs alignment
padding and every payload has the same size (``4 + DTYPE.itemsize`` bytes).  That
makes the payload directly readable by numpy with :data:`DTYPE` (packed,
little-endian) and by any ROS 2 / Foxglove CDR decoder with :data:`SCHEMA_TEXT`.

Changing a field here changes the on-disk format: other tools rely on the names.
"""

from __future__ import annotations

import enum
import struct
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "TOPIC",
    "SCHEMA_NAME",
    "SCHEMA_ENCODING",
    "MESSAGE_ENCODING",
    "CDR_HEADER",
    "FIELDS",
    "FIELD_NAMES",
    "SCHEMA_TEXT",
    "DTYPE",
    "PAYLOAD_SIZE",
    "T_NS_OFFSET",
    "field_dtype",
    "TickRecord",
    "Flag",
    "Phase",
    "encode",
    "decode",
    "parse_schema_fields",
    "axis_topic",
    "AxisChannels",
]

TOPIC = "/bowdend/tick"
SCHEMA_NAME = "bowdend/msg/Tick"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"

#: XCDR1 (plain CDR) little-endian encapsulation header, options 0 (no padding).
CDR_HEADER = b"\x00\x01\x00\x00"

#: (field name, ROS 2 type) in wire order.
FIELDS: tuple[tuple[str, str], ...] = (
    ("tick", "uint64"),
    ("t_ns", "int64"),
    ("reference", "float64"),
    ("reference_velocity", "float64"),
    ("target", "float64"),
    ("target_velocity", "float64"),
    ("command", "float64"),
    ("motor_position", "float64"),
    ("joint_position", "float64"),
    ("error", "float64"),
    ("m", "float64"),
    ("c_r", "float64"),
    ("c_l", "float64"),
    ("wake_late_ns", "int64"),
    ("step_ns", "int64"),
    ("flags", "uint32"),
    ("phase", "uint8"),
)

FIELD_NAMES: tuple[str, ...] = tuple(name for name, _ in FIELDS)

_COMMENTS = {
    "tick": "tick index since start (jumps over skipped ticks)",
    "t_ns": "monotonic deadline of this tick, ns",
    "reference": "theta_d(k), joint rad",
    "reference_velocity": "d theta_d/dt(k), rad/s",
    "target": "previewed reference the command was computed for, rad",
    "target_velocity": "rad/s",
    "command": "feedforward motor position command v(k), joint-side rad",
    "motor_position": "measured, joint-side rad",
    "joint_position": "measured, rad",
    "error": "joint_position - reference, rad",
    "m": "current estimate m_hat",
    "c_r": "c_r_hat",
    "c_l": "c_l_hat",
    "wake_late_ns": "how late the loop woke vs the deadline, ns",
    "step_ns": "wake -> command sent, ns",
    "flags": "bit0 stale motor, bit1 stale joint, bit2 rate-limited, bit3 fault, "
    "bit4 estimate projected, bit5 adaptation skipped, bit6 hold, "
    "bit7 command clamped to safety.motor_limits, bit8 estimator update not finite, "
    "bit9 reference stream stale (holding), bit10 reference clipped, bit11 reference change blending in",
    "phase": "0 starting, 1 enabling, 2 running, 3 stopping",
}

#: The ``ros2msg`` schema text (ASCII; comments are ignored by decoders).
SCHEMA_TEXT: str = (
    "# bowdend per-tick controller log record (one message per 1 kHz tick)\n"
    + "".join(f"{typ} {name}  # {_COMMENTS[name]}\n" for name, typ in FIELDS)
)

_NP_TYPE = {
    "uint64": "<u8",
    "int64": "<i8",
    "float64": "<f8",
    "uint32": "<u4",
    "uint8": "u1",
}
_STRUCT_CODE = {"uint64": "Q", "int64": "q", "float64": "d", "uint32": "I", "uint8": "B"}

#: numpy dtype of the payload after the 4-byte CDR header (packed, little-endian).
DTYPE: np.dtype = np.dtype([(name, _NP_TYPE[typ]) for name, typ in FIELDS])

#: Size in bytes of one encoded message payload, CDR header included.
PAYLOAD_SIZE: int = len(CDR_HEADER) + DTYPE.itemsize

_STRUCT = struct.Struct("<4s" + "".join(_STRUCT_CODE[typ] for _, typ in FIELDS))
assert _STRUCT.size == PAYLOAD_SIZE

def field_dtype(dt: np.dtype, name: str) -> np.dtype:
    """The dtype of field ``name`` of the structured dtype ``dt``."""
    fields = dt.fields
    assert fields is not None, dt
    return fields[name][0]


def _offset(dt: np.dtype, name: str) -> int:
    fields = dt.fields
    assert fields is not None, dt
    return int(fields[name][1])


#: Byte offset of the little-endian int64 ``t_ns`` in an encoded payload (CDR header
#: included), the same in /bowdend/tick and every fixed-size channel: what the log writer process
#: reads to time a message without decoding it.
T_NS_OFFSET: int = len(CDR_HEADER) + _offset(DTYPE, "t_ns")


class TickRecord(NamedTuple):
    """One control tick, as the loop builds it (field order == wire order)."""

    tick: int
    t_ns: int
    reference: float
    reference_velocity: float
    target: float
    target_velocity: float
    command: float
    motor_position: float
    joint_position: float
    error: float
    m: float
    c_r: float
    c_l: float
    wake_late_ns: int
    step_ns: int
    flags: int
    phase: int


assert TickRecord._fields == FIELD_NAMES


class Flag(enum.IntFlag):
    """Bits of :attr:`TickRecord.flags`."""

    STALE_MOTOR = 1 << 0
    STALE_JOINT = 1 << 1
    RATE_LIMITED = 1 << 2
    FAULT = 1 << 3
    PROJECTED = 1 << 4  # estimate projected back onto its bounds
    ADAPT_SKIPPED = 1 << 5
    HOLD = 1 << 6  # not in the RUNNING phase: command held
    LIMITED = 1 << 7  # command clamped to safety.motor_limits (control.adaptive.LIMITED)
    DIVERGED = 1 << 8  # estimator update not finite: last good estimates kept (control.adaptive.DIVERGED)
    REF_STALE = 1 << 9  # reference stream silent beyond reference.timeout_s: holding its last position
    REF_CLIPPED = 1 << 10  # reference bounded (joint limits, velocity or acceleration)
    REF_BLEND = 1 << 11  # a reference change (bowdend set, stream resuming) blending in


class Phase(enum.IntEnum):
    """Values of :attr:`TickRecord.phase`."""

    STARTING = 0
    ENABLING = 1
    RUNNING = 2
    STOPPING = 3


_pack = _STRUCT.pack
_unpack = _STRUCT.unpack
_make = TickRecord._make


def encode(rec: TickRecord) -> bytes:
    """CDR payload (header included) of one record.

    Raises ``struct.error`` if a field is out of range or of the wrong type.
    """
    return _pack(CDR_HEADER, *rec)


def decode(payload: bytes | bytearray | memoryview) -> TickRecord:
    """Inverse of :func:`encode` (flags and phase come back as plain ints)."""
    if len(payload) != PAYLOAD_SIZE:
        raise ValueError(f"Tick payload must be {PAYLOAD_SIZE} bytes, got {len(payload)}")
    values = _unpack(payload)
    if values[0] != CDR_HEADER:
        raise ValueError(f"unsupported CDR encapsulation header {bytes(values[0]).hex()}")
    return _make(values[1:])


def parse_schema_fields(text: str) -> tuple[tuple[str, str], ...]:
    """(name, type) pairs of a simple ros2msg text (comments and blank lines dropped).

    Used by the reader to check that a file's schema matches :data:`FIELDS`.
    Constants (``TYPE NAME=VALUE``) are ignored; default values are stripped.
    """
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line.startswith("="):  # "====" separates nested definitions
            break
        if not line:
            continue
        parts = line.split()
        if len(parts) < 2 or "=" in parts[1]:
            continue
        out.append((parts[1], parts[0]))
    return tuple(out)


# --- several axes (issue #19) ------------------------------------------------------------------
# A one-axis log (every log before #19, and the one-axis config shorthand) keeps the topics above;
# a log of an ``axes:`` config has each per-axis channel once per axis, the axis name inserted
# before the last path segment, with the same schema. /bowdend/event stays one channel.

def axis_topic(topic: str, name: str, multi: bool) -> str:
    """The topic of channel ``topic`` for axis ``name``: ``topic`` itself in a one-axis log,
    else ``/bowdend/<name>/<last segment>`` ("/bowdend/tick", "hip", True -> "/bowdend/hip/tick")."""
    if not multi:
        return topic
    head, _, tail = topic.rpartition("/")
    return f"{head}/{name}/{tail}"


class AxisChannels(NamedTuple):
    """The channels one axis logs besides its tick channel (which every axis has)."""

    name: str
    tension: bool = False
    setpoints: bool = False
    preview: bool = False


def _fixed_layout(fields: tuple[tuple[str, str], ...]) -> tuple[np.dtype, struct.Struct]:
    """(numpy dtype, struct with the CDR header) of one of the small fixed-size channels; its
    ``t_ns`` sits where the tick's does (the log writer process times messages by that offset)
    and every field is aligned to its size (packed == CDR, no padding)."""
    dt = np.dtype([(name, _NP_TYPE[typ]) for name, typ in fields])
    st = struct.Struct("<4s" + "".join(_STRUCT_CODE[typ] for _, typ in fields))
    assert len(CDR_HEADER) + _offset(dt, "t_ns") == T_NS_OFFSET
    assert all(_offset(dt, n) % field_dtype(dt, n).itemsize == 0 for n, _ in fields)
    return dt, st


# --- /bowdend/tension: the optional cable-tension input, one message per tick -------------
# A channel of its own (only in logs of rigs with a tension sensor), so /bowdend/tick, which
# other tools read, keeps its fields; replay joins the two by ``tick``.

TENSION_TOPIC = "/bowdend/tension"
TENSION_SCHEMA_NAME = "bowdend/msg/Tension"
TENSION_FIELDS: tuple[tuple[str, str], ...] = (
    ("tick", "uint64"),
    ("t_ns", "int64"),
    ("tension", "float64"),
)
TENSION_SCHEMA_TEXT: str = (
    "# bowdend cable tension input, one message per control tick\n"
    "uint64 tick  # the /bowdend/tick message of the same tick\n"
    "int64 t_ns  # monotonic deadline of this tick, ns\n"
    "float64 tension  # N, NaN before the first sample\n"
)
TENSION_DTYPE, _TENSION_STRUCT = _fixed_layout(TENSION_FIELDS)
#: Size in bytes of one encoded /bowdend/tension payload, CDR header included.
TENSION_PAYLOAD_SIZE: int = _TENSION_STRUCT.size


class TensionRecord(NamedTuple):
    tick: int
    t_ns: int
    tension: float


def encode_tension(rec: TensionRecord) -> bytes:
    return _TENSION_STRUCT.pack(CDR_HEADER, *rec)


def _decode_fixed(st: struct.Struct, make: Any, what: str, payload: bytes | bytearray | memoryview) -> Any:
    """A fixed-size CDR payload of one of the small channels: size and header checked."""
    if len(payload) != st.size:
        raise ValueError(f"{what} payload must be {st.size} bytes, got {len(payload)}")
    values = st.unpack(payload)
    if values[0] != CDR_HEADER:
        raise ValueError(f"unsupported CDR encapsulation header {bytes(values[0]).hex()}")
    return make(values[1:])


def decode_tension(payload: bytes | bytearray | memoryview) -> TensionRecord:
    return _decode_fixed(_TENSION_STRUCT, TensionRecord._make, "Tension", payload)


# --- /bowdend/preview: the controller's delay estimate, one message per tick (issue #18) -----
# Optional (the run asks for it), a channel of its own like /bowdend/tension, so /bowdend/tick
# keeps its fields. Seven 8-byte fields, then the uint32: no padding (the rule in the module doc).

PREVIEW_TOPIC = "/bowdend/preview"
PREVIEW_SCHEMA_NAME = "bowdend/msg/Preview"
PREVIEW_FIELDS: tuple[tuple[str, str], ...] = (
    ("tick", "uint64"), ("t_ns", "int64"), ("preview_s", "float64"), ("switch_velocity", "float64"),
    ("drive_lag_s", "float64"), ("delay_ticks", "float64"), ("residual_lag_s", "float64"),
    ("transport_ticks", "uint32"))
PREVIEW_SCHEMA_TEXT: str = (
    "# bowdend preview and delay estimate, one message per control tick\n"
    "uint64 tick  # the /bowdend/tick message of the same tick\n"
    "int64 t_ns  # monotonic deadline of this tick, ns\n"
    "float64 preview_s  # s ahead of the tick's time the target was evaluated at (the controller's delay D*T)\n"
    "float64 switch_velocity  # rad/s: reference velocity at the side switch's horizon (NaN: the target's)\n"
    "float64 drive_lag_s  # the drive's position-loop lag estimate tau_hat, s (NaN: preview_s fixed)\n"
    "float64 delay_ticks  # D in use: transport + drive lag + residual, fractional ticks\n"
    "float64 residual_lag_s  # the lag beyond the drive's, adapted from the joint error, s (NaN: fixed)\n"
    "uint32 transport_ticks  # estimated\n"
)
PREVIEW_DTYPE, _PREVIEW_STRUCT = _fixed_layout(PREVIEW_FIELDS)
#: Size in bytes of one encoded /bowdend/preview payload, CDR header included (64).
PREVIEW_PAYLOAD_SIZE: int = _PREVIEW_STRUCT.size


class PreviewRecord(NamedTuple):
    tick: int
    t_ns: int
    preview_s: float
    switch_velocity: float
    drive_lag_s: float
    delay_ticks: float
    residual_lag_s: float
    transport_ticks: int


assert PreviewRecord._fields == tuple(name for name, _ in PREVIEW_FIELDS)


def encode_preview(rec: PreviewRecord) -> bytes:
    """CDR payload (header included); ``struct.error`` for a field out of range."""
    return _PREVIEW_STRUCT.pack(CDR_HEADER, *rec)


def decode_preview(payload: bytes | bytearray | memoryview) -> PreviewRecord:
    return _decode_fixed(_PREVIEW_STRUCT, PreviewRecord._make, "Preview", payload)


# --- /bowdend/setpoint_in: streamed setpoints as they arrived (reference.kind: stream) ------
# Only in logs of runs that take setpoints (UDP stream or Foxglove): one message per setpoint
# received, at its arrival tick, so --verify can play the stream out again and a replay can
# show the network's jitter. Same encodings as /bowdend/tick; t_ns at the same offset.

SETPOINT_TOPIC = "/bowdend/setpoint_in"
SETPOINT_SCHEMA_NAME = "bowdend/msg/SetpointIn"
SETPOINT_FIELDS: tuple[tuple[str, str], ...] = (
    ("tick", "int64"),
    ("t_ns", "int64"),
    ("seq", "int64"),
    ("position", "float64"),
    ("velocity", "float64"),
    ("sender_t", "float64"),
    ("source", "uint8"),
    ("status", "uint8"),
)
SETPOINT_SCHEMA_TEXT: str = (
    "# bowdend setpoint received (reference.kind stream, or a Foxglove client), one message each\n"
    "int64 tick  # the tick it arrived at (the /bowdend/tick message of that tick)\n"
    "int64 t_ns  # monotonic deadline of that tick, ns\n"
    "int64 seq  # the sender's sequence number\n"
    "float64 position  # rad, as received\n"
    "float64 velocity  # rad/s, NaN = not sent\n"
    "float64 sender_t  # sender time, s, NaN = not sent\n"
    "uint8 source  # 0 udp, 1 foxglove\n"
    "uint8 status  # bit0 gap (seq skipped before it), bit1 dropped (old seq: reorder or duplicate), "
    "bit2 clipped (outside the joint limits)\n"
)
SETPOINT_DTYPE, _SETPOINT_STRUCT = _fixed_layout(SETPOINT_FIELDS)
#: Size in bytes of one encoded /bowdend/setpoint_in payload, CDR header included (54).
SETPOINT_PAYLOAD_SIZE: int = _SETPOINT_STRUCT.size
SOURCE_UDP, SOURCE_FOXGLOVE = 0, 1


class SetpointStatus(enum.IntFlag):
    """Bits of :attr:`SetpointRecord.status`."""

    GAP = 1  # its seq is more than one past the previous one: setpoints were lost before it
    DROPPED = 2  # an old seq (reordered or duplicate): not used
    CLIPPED = 4  # outside safety.joint_limits: bounded before use


class SetpointRecord(NamedTuple):
    tick: int
    t_ns: int
    seq: int
    position: float
    velocity: float
    sender_t: float
    source: int
    status: int


assert SetpointRecord._fields == tuple(name for name, _ in SETPOINT_FIELDS)


def encode_setpoint(rec: SetpointRecord) -> bytes:
    """CDR payload (header included); ``struct.error`` for a field out of range."""
    return _SETPOINT_STRUCT.pack(CDR_HEADER, *rec)


def decode_setpoint(payload: bytes | bytearray | memoryview) -> SetpointRecord:
    return _decode_fixed(_SETPOINT_STRUCT, SetpointRecord._make, "SetpointIn", payload)


# --- /bowdend/event: what changed while running (bowdend set, ...), always in the log -------
# Rare, so JSON (message encoding json, schema encoding jsonschema): Foxglove shows it as it is.
# The codec (encode_event / decode_event) is in bowdend.log.events.

EVENT_TOPIC = "/bowdend/event"
EVENT_SCHEMA_NAME = "bowdend/msg/Event"
EVENT_SCHEMA_ENCODING = "jsonschema"
EVENT_MESSAGE_ENCODING = "json"


class EventRecord(NamedTuple):
    """A change at a tick boundary: ``key`` went from ``old`` to ``new`` (JSON values)."""

    tick: int
    t_ns: int
    key: str
    old: Any
    new: Any
    detail: dict | None
