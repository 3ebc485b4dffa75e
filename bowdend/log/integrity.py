"""What the tick reader needs to tell a damaged log from a cut one, and to read past damage.

* :class:`Damage`: one damaged record (a chunk whose CRC or compression is wrong, a record
  header that makes no sense, a chunk the summary lists but the data section lacks), with
  what is known of what it held: the message count from its MessageIndex records, its
  log-time range, and where its ticks would sit in the table.
* :func:`next_chunk`: the next offset that starts a structurally valid Chunk record, so a
  damaged length field costs one chunk, not the rest of the file.
* :func:`read_summary`: the summary section of a file with an intact Footer (its Schema and
  Channel records, chunk offsets, message count), so the ticks of every chunk decode even
  when the records that defined the tick channel in the data section are lost.
* :func:`data_crc_ok`: the DataEnd record's data-section CRC, when the writer stored one.

Offsets and layouts follow the MCAP spec (``<opcode u8><length u64><body>``).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from typing import Any

OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_STATISTICS = 0x0B
OP_LAST_KNOWN = 0x10            # highest opcode the MCAP spec defines (DataEnd 0x0f, 0x10 reserved)

_REC_HEAD = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQII")      # message start, end, uncompressed size, crc, compression len
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_FOOTER_LEN = 1 + 8 + 8 + 8 + 4
_COMPRESSIONS = (b"zstd", b"lz4", b"")
_MAX_USIZE = 1 << 32            # a chunk that claims to inflate beyond 4 GiB is not one of ours


@dataclass
class Damage:
    """One damaged stretch of the data section."""

    offset: int                  # file offset of the record
    reason: str
    row: int = 0                 # rows of the table read before it: its ticks belong between row-1 and row
    messages: int | None = None  # messages it held (its MessageIndex records), if known
    start_ns: int | None = None  # log_time range of its messages (chunk header / chunk index), if known
    end_ns: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"offset": self.offset, "reason": self.reason, "messages": self.messages,
                "start_ns": self.start_ns, "end_ns": self.end_ns}


@dataclass
class Summary:
    """The parts of an intact summary section the reader uses."""

    defs: list[tuple[int, int, int]] = field(default_factory=list)   # (opcode, body start, end): schemas/channels
    chunks: dict[int, tuple[int, int, int]] = field(default_factory=dict)   # offset -> (start_ns, end_ns, index offset)
    message_count: int | None = None


def chunk_header(buf: Any, pos: int, end: int) -> tuple[int, int] | None:
    """(message_start_time, message_end_time) if ``buf[pos:end]`` is a Chunk record whose
    inner lengths add up to its record length and whose compression is one MCAP names."""
    body = pos + 9
    if end - body < _CHUNK_HEAD.size + 8:
        return None
    start, stop, usize, _crc, clen = _CHUNK_HEAD.unpack_from(buf, body)
    p = body + _CHUNK_HEAD.size
    if clen > 8 or p + clen + 8 > end or usize > _MAX_USIZE or stop < start:
        return None
    if bytes(buf[p:p + clen]) not in _COMPRESSIONS:
        return None
    (rlen,) = _U64.unpack_from(buf, p + clen)
    if p + clen + 8 + rlen != end:
        return None
    return start, stop


def next_chunk(buf: Any, pos: int, size: int) -> int | None:
    """The first offset after ``pos`` where a whole, structurally valid Chunk record starts."""
    p = pos
    while True:
        p = buf.find(b"\x06", p + 1)
        if p < 0 or p + 9 > size:
            return None
        (ln,) = _U64.unpack_from(buf, p + 1)
        if ln <= size - p - 9 and chunk_header(buf, p, p + 9 + ln) is not None:
            return p


def message_count(buf: Any, pos: int, end: int) -> int | None:
    """Entries of the MessageIndex record ``buf[pos:end]`` (one per message of its chunk)."""
    body = pos + 9
    if end - body < 6:
        return None
    (n,) = _U32.unpack_from(buf, body + 2)
    return n // 16 if body + 6 + n <= end and n % 16 == 0 else None


def read_summary(buf: Any, size: int) -> Summary | None:
    """The summary of a file that ends with a valid Footer and magic (else None).
    A summary whose records do not parse is ignored rather than trusted."""
    if size < 8 + _FOOTER_LEN + 8 or bytes(buf[size - 8:size]) != b"\x89MCAP0\r\n":
        return None
    fpos = size - 8 - _FOOTER_LEN
    op, ln = _REC_HEAD.unpack_from(buf, fpos)
    if op != OP_FOOTER or ln != 20:
        return None
    start, _offsets, crc = struct.unpack_from("<QQI", buf, fpos + 9)
    if not 8 < start < fpos:
        return None
    if crc and zlib.crc32(buf[start:fpos + 9 + 16]) != crc:
        return None             # the summary's CRC (it covers the footer's fields before it too)
    out = Summary()
    p = start
    while p + 9 <= fpos:
        op, ln = _REC_HEAD.unpack_from(buf, p)
        end = p + 9 + ln
        if end > fpos:
            return None
        if op in (OP_SCHEMA, OP_CHANNEL):
            out.defs.append((op, p + 9, end))
        elif op == OP_CHUNK_INDEX and ln >= 40:
            t0, t1, offset, _length = struct.unpack_from("<QQQQ", buf, p + 9)
            (mlen,) = _U32.unpack_from(buf, p + 9 + 32)
            first_index = _U64.unpack_from(buf, p + 9 + 36 + 2)[0] if mlen >= 10 and ln >= 36 + 10 else 0
            out.chunks[offset] = (t0, t1, first_index)
        elif op == OP_STATISTICS and ln >= 8:
            (out.message_count,) = _U64.unpack_from(buf, p + 9)
        p = end
    return out


def data_crc_ok(buf: Any, data_end_pos: int, data_end_end: int) -> bool | None:
    """Whether the data section matches the CRC in its DataEnd record at ``data_end_pos``
    (None: the writer stored none, as mcap's Python Writer does by default)."""
    if data_end_end - data_end_pos < 9 + 4:
        return None
    (crc,) = _U32.unpack_from(buf, data_end_pos + 9)
    if not crc:
        return None
    with memoryview(buf) as whole, whole[:data_end_pos] as data:     # a view: no copy of the section
        return zlib.crc32(data) == crc
