"""The writer thread's half of the log: encode records and feed ``mcap.Writer``.

Not thread safe: only the log writer thread touches it. Besides mcap's own
size-based chunking, a chunk is also finished once it spans ``max_chunk_age_ns``
of tick time, so that a crash (SIGKILL, power loss) loses at most about that much
of the log at any loop rate (``log.max_loss_s``).
"""

from __future__ import annotations

import json
import struct
import time
from typing import Any, Iterable, Mapping, Sequence

from mcap.data_stream import RecordBuilder
from mcap.records import Channel, Schema
from mcap.writer import CompressionType, Writer

from bowdend import __version__
from bowdend.log import frames as can_frames
from bowdend.log import schema
from bowdend.log.events import EVENT_SCHEMA_DATA, encode_event, unpack_event

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
    "": CompressionType.NONE,
}

#: Kinds of an encoded payload given to :meth:`McapSink.write_encoded` (FRAMES: a batch of raw
#: CAN frames of one bus, :mod:`bowdend.log.frames`; ``FRAMES | bus << AXIS_SHIFT``).
TICK, TENSION, SETPOINT, EVENT, PREVIEW = 0, 1, 2, 3, 4
FRAMES = can_frames.FRAMES
#: The kind of a payload of axis k > 0 is ``kind | k << AXIS_SHIFT`` (events: one channel, EVENT).
AXIS_SHIFT = 3
_T_NS = struct.Struct("<q")
_FrameBatch = can_frames.FrameBatch

# What an encoder raises for a record it cannot encode (out of range, wrong type): counted, skipped.
_UNENCODABLE = (struct.error, TypeError, ValueError, IndexError, OverflowError)

CLOCK_METADATA_NAME = "bowdend/clock"
METADATA_NAME = "bowdend"
#: The per-axis metadata record of a log of several axes: ``bowdend/axis/<name>``.
AXIS_METADATA_PREFIX = "bowdend/axis/"
#: The name of the one axis of a one-axis log.
DEFAULT_AXIS = "axis0"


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
        axes: Sequence[Any] | None = None,
        multi: bool = False,
        axis_metadata: Mapping[str, Mapping[str, str]] | None = None,
        frames: Sequence[Sequence[str]] | None = None,
    ) -> None:
        self.stream = stream
        self.encode = encode
        self.offset_ns = offset_ns
        self.written = 0
        self.rejected = 0
        self.first_reject: BaseException | None = None
        axes = axis_list(axes, multi, axis_metadata, tension=tension, setpoints=setpoints, preview=preview)
        if multi:   # the names, in order, are what every reader of the log starts from
            metadata = {**metadata, "axes": json.dumps([a.name for a in axes])}
        # Every index (MessageIndex records too): Foxglove's McapIndexedReader refuses a chunk
        # index without message indexes ("Encountered a chunk index without message indexes
        # and non-zero start and end times") and reads no message. 16 B/tick on disk.
        w = Writer(stream, chunk_size=chunk_size, compression=_COMPRESSION[compression])
        w.start(profile="", library=f"bowdend/{__version__}")
        w.add_metadata(METADATA_NAME, metadata)
        w.add_metadata(CLOCK_METADATA_NAME, clock_metadata)
        for a in axes:
            if axis_metadata and a.name in axis_metadata:
                w.add_metadata(AXIS_METADATA_PREFIX + a.name, _check_metadata(axis_metadata[a.name]))
        buses = can_frames.buses(frames)
        if buses:
            w.add_metadata(can_frames.METADATA_NAME, {b.name: b.can for b in buses})
        defs: list[Any] = []
        sids: dict[str, int] = {}

        def channel(topic_: str, sname: str, senc: str, sdata: bytes, menc: str) -> int:
            """Register the channel (its schema once per file) and keep both for the head."""
            if sname not in sids:
                sids[sname] = sid = w.register_schema(name=sname, encoding=senc, data=sdata)
                defs.append(Schema(id=sid, name=sname, encoding=senc, data=sdata))
            cid = w.register_channel(topic=topic_, message_encoding=menc, schema_id=sids[sname])
            defs.append(Channel(id=cid, topic=topic_, message_encoding=menc, schema_id=sids[sname], metadata={}))
            return cid

        # Records of another class than axis 0's tick go to their own channel: per axis
        # {class: (channel, encode)} (axis 0's is ``extra``), and so do encoded payloads of another
        # kind: {kind | axis << AXIS_SHIFT: channel}. In a one-axis log the channels are registered
        # in the order of every log before several axes: tick, tension, preview, setpoint_in, event.
        self.routes: list[dict[type, tuple[int, Any]]] = []
        self.extra_channels: dict[int, int] = {}
        self.extra_written = 0      # messages of the other channels, all files of this sink
        self.extra_here = 0
        self._seq: dict[int, int] = {}
        side = [(TENSION, schema.TensionRecord, schema.encode_tension, schema.TENSION_TOPIC,
                 schema.TENSION_SCHEMA_NAME, schema.TENSION_SCHEMA_TEXT.encode()),
                (PREVIEW, schema.PreviewRecord, schema.encode_preview, schema.PREVIEW_TOPIC,
                 schema.PREVIEW_SCHEMA_NAME, schema.PREVIEW_SCHEMA_TEXT.encode()),
                (SETPOINT, schema.SetpointRecord, schema.encode_setpoint, schema.SETPOINT_TOPIC,
                 schema.SETPOINT_SCHEMA_NAME, schema.SETPOINT_SCHEMA_TEXT.encode())]
        self.channel = 0
        for k, a in enumerate(axes):
            routes: dict[type, tuple[int, Any]] = {}
            ch = channel(schema.axis_topic(topic, a.name, multi), schema_name, schema_encoding, schema_data,
                         message_encoding)
            if k == 0:
                self.channel = ch
            else:
                routes[schema.TickRecord] = (ch, encode)
                self._add_route(TICK | k << AXIS_SHIFT, ch)
            on = {TENSION: a.tension, PREVIEW: a.preview, SETPOINT: a.setpoints}
            for kind, cls, enc, topic_, sname, sdata in side:
                if on[kind]:
                    xch = channel(schema.axis_topic(topic_, a.name, multi), sname, schema.SCHEMA_ENCODING, sdata,
                                  schema.MESSAGE_ENCODING)
                    routes[cls] = (xch, enc)
                    self._add_route(kind | k << AXIS_SHIFT, xch)
            self.routes.append(routes)
        if events:          # one channel for every axis (an event about one carries its name)
            xch = channel(schema.EVENT_TOPIC, schema.EVENT_SCHEMA_NAME, schema.EVENT_SCHEMA_ENCODING,
                          EVENT_SCHEMA_DATA, schema.EVENT_MESSAGE_ENCODING)
            for routes in self.routes:
                routes[schema.EventRecord] = (xch, encode_event)
            self._add_route(EVENT, xch)
        # log.frames: per bus a tx and an rx channel of can_msgs/msg/Frame; a batch of kind
        # FRAMES | bus << AXIS_SHIFT becomes one message per frame (_write_frames)
        self.frame_routes: dict[int, tuple[int, int, bytes]] = {}
        self.frames_written = 0
        for i, b in enumerate(buses):
            tx, rx = (channel(t, can_frames.SCHEMA_NAME, can_frames.SCHEMA_ENCODING, can_frames.SCHEMA_TEXT.encode(),
                              can_frames.MESSAGE_ENCODING) for t in can_frames.topics(b.name))
            self._seq[tx] = self._seq[rx] = 0
            self.frame_routes[FRAMES | i << AXIS_SHIFT] = (tx, rx, can_frames.frame_id_prefix(b.name))
        self.extra = self.routes[0]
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

    def _add_route(self, kind: int, chan: int) -> None:
        self.extra_channels[kind] = chan
        self._seq[chan] = 0

    def will_finish_chunk(self, k: int) -> bool:
        """Whether adding ``k`` more typical records will make mcap finish a chunk."""
        return self.chunk_fill + k * self.record_size > self.chunk_size

    def write_iter(self, records: Iterable[Any]) -> None:
        """Encode ``records`` (TickRecords; Tension-, Preview-, Setpoint-, EventRecords when the
        sink has their channel: axis 0's; another axis's as :func:`routed` items) and add them to
        the file; unencodable ones are counted and skipped."""
        encode = self.encode
        off = self.offset_ns
        extra = self.extra
        tick = self._tick
        for rec in records:
            cls = rec.__class__
            if cls is tuple:            # (tick, t_ns, record, axis): a record of another axis
                self._write_routed(rec)
                continue
            if cls is _FrameBatch:
                self._write_frames(FRAMES | rec.bus << AXIS_SHIFT, rec.payload)
                continue
            if extra and cls in extra:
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
        ``(TICK | TENSION | PREVIEW | SETPOINT, payload)`` (axis k > 0 of a log of several axes:
        ``kind | k << AXIS_SHIFT``), each a complete CDR payload (header included) of
        :mod:`bowdend.log.schema`, or ``(EVENT, events.pack_event(rec))``. Nothing is decoded:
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
            elif kind in self.frame_routes:
                self._write_frames(kind, data)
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

    def _write_routed(self, item: tuple) -> None:
        """A record of axis ``item[3]`` (:func:`routed`) to that axis's channel of its class."""
        rec: Any
        rec, k = (item[2], item[3]) if len(item) == 4 else (None, None)
        if k == 0:
            self.write_iter((rec,))
            return
        route = self.routes[k].get(rec.__class__) if isinstance(k, int) and 0 < k < len(self.routes) else None
        if route is None:
            name = rec.__class__.__name__
            self._reject(ValueError(f"no channel for a {name} of axis {k} in this log"))
            return
        chan, encode = route
        try:
            data = encode(rec)
            t = rec[1] + self.offset_ns
        except _UNENCODABLE as e:
            self._reject(e)
            return
        self._add_extra(chan, t if t > 0 else 0, data)

    def _add_extra(self, chan: int, t: int, data: bytes) -> None:
        seq = self._seq[chan]
        self.mcap.add_message(chan, t, data, t, seq & 0xFFFFFFFF)
        self._seq[chan] = seq + 1
        self.extra_written += 1
        self.extra_here += 1
        self.chunk_fill += 31 + len(data)

    def _write_frames(self, kind: int, payload: bytes) -> None:
        """A batch of one bus's raw frames: a can_msgs/msg/Frame message per frame (frames.expand)."""
        route = self.frame_routes.get(kind)
        try:
            if route is None:
                raise ValueError(f"a frames batch of bus {kind >> AXIS_SHIFT} for a log without it")
            items = can_frames.expand(payload, self.offset_ns, *route)
        except (ValueError, *_UNENCODABLE) as e:
            self._reject(e)
            return
        seq, add = self._seq, self.mcap.add_message
        for chan, t, msg in items:
            s = seq[chan]
            add(chan, t, msg, t, s & 0xFFFFFFFF)
            seq[chan] = s + 1
            self.chunk_fill += 31 + len(msg)
        self.frames_written += len(items)
        self.extra_written += 1         # one record of the queue (what the pacing and loss counts see)
        self.extra_here += 1

    def finish(self) -> None:
        self.mcap.finish()
        self.stream.flush()


def routed(axis: int, rec: Any) -> tuple:
    """The queue item of a record of axis ``axis``: its tick and t_ns first (where the writer
    thread's pacing and rotation read a record's), then the record and the axis. A plain tuple:
    the cheapest thing to build on the loop thread (the records themselves are NamedTuples)."""
    return (rec[0], rec[1], rec, axis)


def axis_list(axes: Sequence[Any] | None, multi: bool, axis_metadata: Mapping[str, Any] | None = None, *,
              tension: bool = False, setpoints: bool = False, preview: bool = False) -> list[schema.AxisChannels]:
    """The axes of a log as AxisChannels (from JSON lists too: the writer process's arguments);
    without ``axes`` the one axis of the other arguments. ValueError for what cannot be a log's axes."""
    if axes is None:
        out = [schema.AxisChannels(DEFAULT_AXIS, bool(tension), bool(setpoints), bool(preview))]
    else:
        if tension or setpoints or preview:
            raise ValueError("give the channels of each axis in axes, not as tension/setpoints/preview")
        out = [schema.AxisChannels(*a) for a in axes]
    names = [a.name for a in out]
    if not out or not all(isinstance(n, str) and n and "/" not in n for n in names) or len(set(names)) != len(names):
        raise ValueError(f"the axes of a log need unique non-empty names without '/', got {names}")
    if not multi and len(out) != 1:
        raise ValueError(f"a one-axis log (multi False) has one axis, got {names}")
    unknown = sorted(set(axis_metadata or ()) - set(names))
    if unknown:
        raise ValueError(f"metadata for axes {unknown} that the log does not have ({names})")
    return out


def tick_sink(stream: Any, **kwargs: Any) -> McapSink:
    """A :class:`McapSink` of bowdend's own log: the /bowdend/tick channel and schema, the other
    channels as ``kwargs`` ask (what ``write_log`` writes; the writer thread's class may encode
    the tick otherwise and names its own)."""
    return McapSink(stream, schema_name=schema.SCHEMA_NAME, schema_encoding=schema.SCHEMA_ENCODING,
                    schema_data=schema.SCHEMA_TEXT.encode(), message_encoding=schema.MESSAGE_ENCODING,
                    topic=schema.TOPIC, encode=schema.encode, **kwargs)
