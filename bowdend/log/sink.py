"""The writer thread's half of the log: encode records and feed ``mcap.Writer``.

Not thread safe: only the log writer thread touches it. Besides mcap's own
size-based chunking, a chunk is also finished once it spans ``max_chunk_age_ns``
of tick time, so that a crash (SIGKILL, power loss) loses at most about that much
of the log at any loop rate (``log.max_loss_s``).
"""

from __future__ import annotations

import struct
import time
from typing import Any, Iterable, Mapping

from mcap.data_stream import RecordBuilder
from mcap.records import Channel, Schema
from mcap.writer import CompressionType, Writer

from bowdend import __version__
from bowdend.log import schema
from bowdend.log.events import EVENT_SCHEMA_DATA, encode_event, unpack_event

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
    "": CompressionType.NONE,
}

#: Kinds of an encoded payload given to :meth:`McapSink.write_encoded`.
TICK, TENSION, SETPOINT, EVENT, PREVIEW = 0, 1, 2, 3, 4
_T_NS = struct.Struct("<q")

# What an encoder raises for a record it cannot encode (out of range, wrong type): counted, skipped.
_UNENCODABLE = (struct.error, TypeError, ValueError, IndexError, OverflowError)

CLOCK_METADATA_NAME = "bowdend/clock"
METADATA_NAME = "bowdend"


def _check_metadata(metadata: Mapping[str, str]) -> dict[str, str]:
    if not isinstance(metadata, Mapping):
        raise TypeError(f"metadata must be a dict[str, str], got {type(metadata).__name__}")
    for k, v in metadata.items():
        if not isinstance(k, str) or not isinstance(v, str):
            raise TypeError(f"metadata must be dict[str, str]; bad item {k!r}: {type(v).__name__}")
    return dict(metadata)


def _clock_offset_ns() -> tuple[int, int, int]:
    """(wall - monotonic offset, wall ns, monotonic ns) from a tight bracket of reads."""
    best = None
    for _ in range(5):
        m0 = time.monotonic_ns()
        w = time.time_ns()
        m1 = time.monotonic_ns()
        if best is None or m1 - m0 < best[0]:
            best = (m1 - m0, w, (m0 + m1) // 2)
    _, w, m = best  # type: ignore[misc]
    return w - m, w, m


def _clock_metadata(offset_override: int | None = None) -> tuple[int, dict[str, str]]:
    offset, wall, mono = _clock_offset_ns()
    if offset_override is not None:
        offset = offset_override
    return offset, {
        "log_time": "t_ns + wall_minus_monotonic_ns (CLOCK_MONOTONIC -> CLOCK_REALTIME)",
        "wall_minus_monotonic_ns": str(offset),
        "time_ns_at_start": str(wall),
        "monotonic_ns_at_start": str(mono),
    }


class McapSink:
    """The part that runs on the writer thread: encode + mcap.Writer.  Not thread safe."""

    def __init__(
        self,
        stream: Any,
        *,
        metadata: dict[str, str],
        chunk_size: int,
        compression: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
        message_encoding: str,
        topic: str,
        encode: Any,
        offset_ns: int,
        clock_metadata: dict[str, str],
        max_chunk_age_ns: int = 0,
        tension: bool = False,
        setpoints: bool = False,
        events: bool = True,
        preview: bool = False,
    ) -> None:
        self.stream = stream
        self.encode = encode
        self.offset_ns = offset_ns
        self.written = 0
        self.rejected = 0
        self.first_reject: BaseException | None = None
        # Every index (MessageIndex records too): Foxglove's McapIndexedReader refuses a chunk
        # index without message indexes ("Encountered a chunk index without message indexes
        # and non-zero start and end times") and reads no message. 16 B/tick on disk.
        w = Writer(stream, chunk_size=chunk_size, compression=_COMPRESSION[compression])
        w.start(profile="", library=f"bowdend/{__version__}")
        w.add_metadata(METADATA_NAME, metadata)
        w.add_metadata(CLOCK_METADATA_NAME, clock_metadata)
        sid = w.register_schema(name=schema_name, encoding=schema_encoding, data=schema_data)
        self.channel = w.register_channel(topic=topic, message_encoding=message_encoding, schema_id=sid)
        defs = [Schema(id=sid, name=schema_name, encoding=schema_encoding, data=schema_data),
                Channel(id=self.channel, topic=topic, message_encoding=message_encoding, schema_id=sid,
                        metadata={})]
        # Records of another class than the tick's go to their own channel: {class: (channel, encode)},
        # and so do encoded payloads of another kind: {kind: channel}.
        self.extra: dict[type, tuple[int, Any]] = {}
        self.extra_channels: dict[int, int] = {}
        self.extra_written = 0      # messages of the other channels, all files of this sink
        self.extra_here = 0
        self._seq: dict[int, int] = {}
        wanted = [(tension, TENSION, schema.TensionRecord, schema.encode_tension, schema.TENSION_TOPIC,
                   schema.TENSION_SCHEMA_NAME, schema.SCHEMA_ENCODING, schema.TENSION_SCHEMA_TEXT.encode(),
                   schema.MESSAGE_ENCODING),
                  (preview, PREVIEW, schema.PreviewRecord, schema.encode_preview, schema.PREVIEW_TOPIC,
                   schema.PREVIEW_SCHEMA_NAME, schema.SCHEMA_ENCODING, schema.PREVIEW_SCHEMA_TEXT.encode(),
                   schema.MESSAGE_ENCODING),
                  (setpoints, SETPOINT, schema.SetpointRecord, schema.encode_setpoint, schema.SETPOINT_TOPIC,
                   schema.SETPOINT_SCHEMA_NAME, schema.SCHEMA_ENCODING, schema.SETPOINT_SCHEMA_TEXT.encode(),
                   schema.MESSAGE_ENCODING),
                  (events, EVENT, schema.EventRecord, encode_event, schema.EVENT_TOPIC, schema.EVENT_SCHEMA_NAME,
                   schema.EVENT_SCHEMA_ENCODING, EVENT_SCHEMA_DATA, schema.EVENT_MESSAGE_ENCODING)]
        for on, kind, cls, enc, topic_, sname, senc, sdata, menc in wanted:
            if not on:
                continue
            xsid = w.register_schema(name=sname, encoding=senc, data=sdata)
            xch = w.register_channel(topic=topic_, message_encoding=menc, schema_id=xsid)
            defs += [Schema(id=xsid, name=sname, encoding=senc, data=sdata),
                     Channel(id=xch, topic=topic_, message_encoding=menc, schema_id=xsid, metadata={})]
            self.extra[cls] = (xch, enc)
            self.extra_channels[kind] = xch
            self._seq[xch] = 0
        self.tension_channel: int | None = self.extra_channels.get(TENSION)
        # mcap's Writer puts Schema and Channel records into the first chunk only: damage to that
        # chunk would cost every tick of a file without a summary (a crash). The same records,
        # before the first chunk in the data section (repeats of identical records are valid
        # MCAP), make every chunk decodable on its own. Nothing is buffered in the Writer here
        # (the chunk builder holds the registrations), so this lands right after the metadata.
        rb = RecordBuilder()
        for rec in defs:
            rec.write(rb)
        head = rb.end()
        stream.write(head)
        self.mcap = w
        # Mirror of the mcap ChunkBuilder fill level, to predict which add_message will
        # finish (compress + index + write) a chunk: the pacing gives those more room.
        # The first chunk starts with the same Schema and Channel records.
        self.chunk_size = chunk_size
        self.chunk_fill = len(head)
        self.chunks = 0  # chunks finished so far (by the mirror)
        self.max_chunk_age_ns = max_chunk_age_ns   # 0: size-based chunking only
        self.chunk_first_t: int | None = None      # t_ns of the first record of the open chunk
        self.first_t = 0                           # t_ns of the first and last record in this file
        self.last_t = 0
        self.written_here = 0
        self.record_size = 9 + 22 + schema.PAYLOAD_SIZE

    def will_finish_chunk(self, k: int) -> bool:
        """Whether adding ``k`` more typical records will make mcap finish a chunk."""
        return self.chunk_fill + k * self.record_size > self.chunk_size

    def write_iter(self, records: Iterable[Any]) -> None:
        """Encode ``records`` (TickRecords; Tension-, Preview-, Setpoint-, EventRecords when the
        sink has their channel) and add them to the file; unencodable ones are counted and skipped."""
        encode = self.encode
        off = self.offset_ns
        extra = self.extra
        tick = self._tick
        for rec in records:
            if extra and rec.__class__ in extra:
                self._write_extra(rec)
                continue
            try:
                data = encode(rec)
                t_ns = rec[1]
                t = t_ns + off
            except _UNENCODABLE as e:
                self._reject(e)
                continue
            tick(data, t_ns, t if t > 0 else 0)

    def write_encoded(self, items: Iterable[tuple[int, bytes]]) -> None:
        """Add payloads that arrive encoded (the log writer process gets them so from the pipe):
        ``(TICK | TENSION | PREVIEW | SETPOINT, payload)``, each a complete CDR payload (header included)
        of :mod:`bowdend.log.schema`, or ``(EVENT, events.pack_event(rec))``. Nothing is decoded:
        a message's time is the ``t_ns`` at its fixed offset (an event's: its first 8 bytes).
        A payload of a channel this log does not have is rejected."""
        off = self.offset_ns
        unpack_t = _T_NS.unpack_from
        tick = self._tick
        chans = self.extra_channels
        for kind, data in items:
            if kind == EVENT:
                if len(data) < 8:
                    self._reject(ValueError("an event payload shorter than its t_ns"))
                    continue
                t_ns, data = unpack_event(data)
            else:
                t_ns = unpack_t(data, schema.T_NS_OFFSET)[0]
            t = t_ns + off
            if t < 0:
                t = 0
            if kind == TICK:
                tick(data, t_ns, t)
            elif kind in chans:
                self._add_extra(chans[kind], t, data)
            else:
                self._reject(ValueError(f"a payload of kind {kind} for a log without that channel"))

    def _tick(self, data: bytes, t_ns: int, t: int) -> None:
        """Add one encoded tick at log time ``t`` and keep the chunk mirror and counters."""
        self.mcap.add_message(self.channel, t, data, t, self.written & 0xFFFFFFFF)
        self.written += 1
        first = self.chunk_first_t
        if first is None:
            self.chunk_first_t = first = t_ns
        if not self.written_here:
            self.first_t = t_ns
        self.last_t = t_ns
        self.written_here += 1
        self.chunk_fill += 31 + len(data)
        if self.chunk_fill > self.chunk_size:
            self.chunk_fill = 0
            self.chunks += 1
            self.chunk_first_t = None
        elif self.max_chunk_age_ns and t_ns - first >= self.max_chunk_age_ns:
            self.mcap.flush()          # finish this chunk now: bounds the loss on a crash
            self.chunk_fill = 0
            self.chunks += 1
            self.chunk_first_t = None

    def _reject(self, e: BaseException) -> None:
        self.rejected += 1
        if self.first_reject is None:
            self.first_reject = e

    def _write_extra(self, rec: Any) -> None:
        chan, encode = self.extra[rec.__class__]
        try:
            data = encode(rec)
        except _UNENCODABLE as e:
            self._reject(e)
            return
        self._add_extra(chan, max(0, rec[1] + self.offset_ns), data)

    def _add_extra(self, chan: int, t: int, data: bytes) -> None:
        seq = self._seq[chan]
        self.mcap.add_message(chan, t, data, t, seq & 0xFFFFFFFF)
        self._seq[chan] = seq + 1
        self.extra_written += 1
        self.extra_here += 1
        self.chunk_fill += 31 + len(data)

    def finish(self) -> None:
        self.mcap.finish()
        self.stream.flush()


def tick_sink(stream: Any, **kwargs: Any) -> McapSink:
    """A :class:`McapSink` of bowdend's own log: the /bowdend/tick channel and schema, the other
    channels as ``kwargs`` ask (what ``write_log`` writes; the writer thread's class may encode
    the tick otherwise and names its own)."""
    return McapSink(stream, schema_name=schema.SCHEMA_NAME, schema_encoding=schema.SCHEMA_ENCODING,
                    schema_data=schema.SCHEMA_TEXT.encode(), message_encoding=schema.MESSAGE_ENCODING,
                    topic=schema.TOPIC, encode=schema.encode, **kwargs)
