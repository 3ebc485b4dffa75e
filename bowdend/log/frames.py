"""Raw CAN frames in the log (``log.frames: true``): the loop's packing, the log's schema.

Why two formats: the loop must stay cheap, so per tick and bus it packs the frames it sent
and received into one fixed-layout batch (:func:`pack`, ~0.3 µs a frame, after the tick's
commands are out); the writer (thread or process) expands a batch into one MCAP message per
frame (:func:`encode`), in a schema the ROS 2 and Foxglove tools know: ros2msg
``can_msgs/msg/Frame`` (ros-industrial/ros_canopen), CDR encoded, on ``/bowdend/can/<bus>/tx``
and ``/bowdend/can/<bus>/rx`` with ``header.frame_id`` = the bus name. The ``bowdend/can``
metadata record maps each bus name to the python-can arguments it was opened with.

Batch (the pipe payload, kind :data:`FRAMES`): ``u32 count | u64 tick | i64 t_ns`` (the tick's
deadline at byte 12, where every other payload of the pipe has its t_ns: the writer groups
it with its tick, :data:`bowdend.log.schema.T_NS_OFFSET`), then ``count`` frames of
``time | u32 id | u8 flags | u8 dlc | u8[8] data`` (22 bytes, little-endian). A frame's time
is, for rx, the receive timestamp as the interface gives it (python-can's float s on the wall
clock, packed as it is: f64), for tx ``time.monotonic_ns()`` right after ``bus.send`` returned
(i64, flag :data:`MONO`: the writer shifts it onto the wall clock by the log's
``wall_minus_monotonic_ns``); a received frame without a timestamp gets its tick's, as MONO.

Frame message (CDR, XCDR1 little-endian)::

    00 01 00 00 | i32 stamp.sec | u32 stamp.nanosec | u32 len(frame_id)+1 | frame_id | 00
    | pad to 4 | u32 id | u8 is_rtr | u8 is_extended | u8 is_error | u8 dlc | u8[8] data

For an error frame ``id`` is the error class (linux/can/error.h, without CAN_ERR_FLAG).
CAN FD is not recorded beyond its first 8 bytes: bowdend's protocols are classic CAN.
"""

from __future__ import annotations

import math
import struct
from typing import Any, NamedTuple, Sequence

from bowdend.log import schema

TOPIC_PREFIX = "/bowdend/can/"
SCHEMA_NAME = "can_msgs/msg/Frame"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
METADATA_NAME = "bowdend/can"

_SEP = "=" * 80 + "\n"
#: The ros2msg text: can_msgs/msg/Frame with the definitions it depends on (ROS 2 concatenated form).
SCHEMA_TEXT = (
    "# a raw CAN frame bowdend sent (.../tx) or received (.../rx); header.frame_id: the bus\n"
    "std_msgs/Header header\n"
    "uint32 id\n"
    "bool is_rtr\n"
    "bool is_extended\n"
    "bool is_error\n"
    "uint8 dlc\n"
    "uint8[8] data\n"
    + _SEP + "MSG: std_msgs/Header\n"
    "builtin_interfaces/Time stamp\n"
    "string frame_id\n"
    + _SEP + "MSG: builtin_interfaces/Time\n"
    "int32 sec\n"
    "uint32 nanosec\n"
)

#: Pipe payload kind (bowdend.log.sink kinds are 0..4, 7 is DROPPED); the bus index rides in
#: the upper bits as an axis does (``FRAMES | bus << AXIS_SHIFT``).
FRAMES = 5

#: Buses a log can record: the bus index fits the 5 upper bits of a pipe tag.
MAX_BUSES = 32

# flags of a packed frame
EXTENDED, RTR, ERROR, TX, MONO = 1, 2, 4, 8, 16

HEAD = struct.Struct("<IQq")             # count, tick, t_ns
FRAME = struct.Struct("<qIBB8s")         # time_ns (MONO set: tx, or rx without a timestamp), id, flags, dlc, data
RX_FRAME = struct.Struct("<dIBB8s")      # a received frame's timestamp as the interface gave it (float s)
assert RX_FRAME.size == FRAME.size
assert HEAD.size == schema.T_NS_OFFSET + 8       # t_ns where the writer reads every payload's
_pack_frame, _pack_rx = FRAME.pack, RX_FRAME.pack
_pack_head = HEAD.pack

#: Most frames a bus keeps between two batches (a flood or a long safe stop: the rest are counted).
MAX_PENDING = 4096
#: Largest batch the writer process accepts from the pipe (a bound against garbage).
MAX_BATCH_BYTES = HEAD.size + MAX_PENDING * 2 * FRAME.size


class FrameBus(NamedTuple):
    """A bus whose frames a log records: its name (topic segment and frame_id) and the
    python-can arguments it was opened with (JSON text)."""
    name: str
    can: str


class FrameBatch(NamedTuple):
    """The thread writer's queue item of one bus's frames of a tick (tick and t_ns first,
    where the pacing and rotation read a record's; ``payload``: :func:`pack`)."""
    tick: int
    t_ns: int
    bus: int
    payload: bytes


def buses(frames: Sequence[Sequence[str]] | None) -> list[FrameBus]:
    """The buses a log records the frames of (JSON lists too: the writer process's arguments);
    ValueError for names that cannot be a topic segment, or repeat, or too many buses."""
    out = [FrameBus(*b) for b in frames or ()]
    names = [b.name for b in out]
    if not all(isinstance(n, str) and n and "/" not in n and not any(c.isspace() for c in n) for n in names) \
            or len(set(names)) != len(names) or not all(isinstance(b.can, str) for b in out):
        raise ValueError(f"the buses of log.frames need unique names without '/' or spaces, got {names}")
    if len(out) > MAX_BUSES:
        raise ValueError(f"log.frames records at most {MAX_BUSES} buses, got {len(out)}")
    return out


def topics(name: str) -> tuple[str, str]:
    """(tx, rx) topics of bus ``name``."""
    return TOPIC_PREFIX + name + "/tx", TOPIC_PREFIX + name + "/rx"


def pack(tick: int, t_ns: int, rx: Sequence[Any], tx: Sequence[tuple[int, Any]]) -> bytes:
    """One batch: the frames received (``can.Message``, their own timestamps) and sent
    (``(monotonic ns, can.Message)``) on one bus since the last batch, tick ``tick`` at ``t_ns``.
    Raises (struct.error, TypeError, ...) for what is not a frame: the caller counts it."""
    parts = [_pack_head(len(rx) + len(tx), tick, t_ns)]
    add = parts.append
    for m in rx:
        ts = m.timestamp
        fl = (m.is_extended_id and EXTENDED) | (m.is_remote_frame and RTR) | (m.is_error_frame and ERROR)
        if ts > 0:
            add(_pack_rx(ts, m.arbitration_id, fl, m.dlc, m.data))
        else:                   # an interface without timestamps: the tick's
            add(_pack_frame(t_ns, m.arbitration_id, fl | MONO, m.dlc, m.data))
    for t, m in tx:
        fl = (m.is_extended_id and EXTENDED) | (m.is_remote_frame and RTR) | (m.is_error_frame and ERROR)
        add(_pack_frame(t, m.arbitration_id, fl | TX | MONO, m.dlc, m.data))
    return b"".join(parts)


def wall_ns(seconds: float) -> int:
    """A float timestamp in s as ns, to the ns the float holds (``int(s * 1e9)`` would round to 256 ns)."""
    whole = int(seconds // 1)
    return whole * 1_000_000_000 + round((seconds - whole) * 1e9)


def unpack(payload: bytes | memoryview) -> tuple[int, int, list[tuple[int, int, int, int, bytes]]]:
    """(tick, t_ns, frames) of a batch, each frame ``(time_ns, id, flags, dlc, data8)`` (a
    received frame's float seconds made ns). ValueError for a payload that is not a whole batch."""
    if len(payload) < HEAD.size:
        raise ValueError("a frames batch shorter than its head")
    n, tick, t_ns = HEAD.unpack_from(payload, 0)
    if len(payload) != HEAD.size + n * FRAME.size:
        raise ValueError(f"a frames batch of {len(payload)} bytes does not hold its {n} frames")
    out = []
    for off in range(HEAD.size, len(payload), FRAME.size):
        fl = payload[off + 12]
        if fl & MONO:
            out.append(FRAME.unpack_from(payload, off))
        else:
            ts, cid, fl, dlc, data = RX_FRAME.unpack_from(payload, off)
            if not math.isfinite(ts) or not 0 < ts < 9e9:
                raise ValueError(f"a received frame with timestamp {ts!r}")
            out.append((wall_ns(ts), cid, fl, dlc, data))
    return tick, t_ns, out


def frame_id_prefix(name: str) -> bytes:
    """The CDR bytes between the stamp and ``id`` for frame_id ``name`` (fixed per bus)."""
    raw = name.encode() + b"\x00"
    head = struct.pack("<I", len(raw)) + raw
    pad = -(8 + len(head)) % 4           # offsets count from after the encapsulation header
    return head + b"\x00" * pad


_STAMP = struct.Struct("<iI")
_BODY = struct.Struct("<IBBBB8s")
_pack_stamp, _pack_body = _STAMP.pack, _BODY.pack


def encode(time_ns: int, prefix: bytes, can_id: int, flags: int, dlc: int, data: bytes) -> bytes:
    """The CDR payload of one can_msgs/msg/Frame: stamp ``time_ns`` (wall clock), frame_id as
    :func:`frame_id_prefix` gives it."""
    sec, nsec = divmod(time_ns, 1_000_000_000)
    return b"".join((schema.CDR_HEADER, _pack_stamp(sec, nsec), prefix,
                     _pack_body(can_id, flags >> 1 & 1, flags & 1, flags >> 2 & 1, dlc, data)))


def expand(payload: bytes, offset_ns: int, tx: int, rx: int, prefix: bytes) -> list[tuple[int, int, bytes]]:
    """A batch as MCAP messages ``(channel, log_time, CDR payload)``: sent frames on channel
    ``tx``, received on ``rx``, a monotonic time moved onto the wall clock by ``offset_ns``."""
    _, _, items = unpack(payload)
    out: list[tuple[int, int, bytes]] = []
    for t, cid, fl, dlc, data in items:
        if fl & MONO:
            t += offset_ns
        if t < 0:
            t = 0
        out.append((tx if fl & TX else rx, t, encode(t, prefix, cid, fl, dlc, data)))
    return out


class Frame(NamedTuple):
    """A decoded can_msgs/msg/Frame."""
    stamp_ns: int
    frame_id: str
    id: int
    is_rtr: bool
    is_extended: bool
    is_error: bool
    dlc: int
    data: bytes

    @property
    def payload(self) -> bytes:
        """The data bytes the frame carries (none for a remote request)."""
        return b"" if self.is_rtr else self.data[:min(self.dlc, 8)]


def decode(payload: bytes | memoryview) -> Frame:
    """A can_msgs/msg/Frame from its CDR payload; ValueError if it is not one."""
    buf = bytes(payload)
    try:
        if buf[:4] != schema.CDR_HEADER:
            raise ValueError("not a little-endian CDR payload")
        sec, nsec = _STAMP.unpack_from(buf, 4)
        (n,) = struct.unpack_from("<I", buf, 12)
        raw = buf[16:16 + n]
        if n < 1 or len(raw) != n or raw[-1:] != b"\x00":
            raise ValueError("a frame_id string without its terminator")
        off = 16 + n
        off += -(off - 4) % 4
        cid, rtr, ext, err, dlc, data = _BODY.unpack_from(buf, off)
        if off + _BODY.size != len(buf):
            raise ValueError(f"a can_msgs/msg/Frame of {len(buf)} bytes, expected {off + _BODY.size}")
    except struct.error as exc:
        raise ValueError(f"a truncated can_msgs/msg/Frame: {exc}") from None
    return Frame(sec * 1_000_000_000 + nsec, raw[:-1].decode(errors="replace"), cid, bool(rtr), bool(ext), bool(err),
                 dlc, data)
