"""Tick-log decoding state: Schema/Channel/Metadata record bodies and Message records -> columns.

:class:`_State` is what the reader's file walk feeds: it learns the tick channel from the
Schema/Channel records, copies a chunk's tick messages column-wise with one
``np.frombuffer`` when every record has the fixed tick size (else record by record), and
records the damage the walk finds (:class:`~bowdend.log.integrity.Damage`).
"""

from __future__ import annotations

import struct
import warnings
from typing import Any

import numpy as np

from bowdend.log import schema
from bowdend.log.integrity import Damage
from bowdend.log.mcaprecords import (
    _CDR_HEADER_U32,
    _MSG_HEAD,
    _MSG_HEAD_SIZE,
    _REC_HEAD,
    _RECORD_LENGTH,
    _U16,
    _U32,
    OP_CHANNEL,
    OP_MESSAGE,
    OP_SCHEMA,
    RECORD_DTYPE,
    RECORD_SIZE,
    _Damaged,
    _string,
    _string_map,
)
from bowdend.log.ticktable import Batches, DamagedLogWarning, _Batches, _Columns


class _State:
    def __init__(self, path: str, size: int, topic: str = schema.TOPIC, batches: Batches | None = None,
                 batch: int = 1 << 18) -> None:
        self.path = path
        self.size = size
        self.topic = topic    # the one tick channel read (a log of several axes has one per axis)
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.tick_channels: set[int] = set()
        self.tick_channel: int | None = None  # the one channel, if exactly one
        self.other_channels: set[int] = set()
        self.metadata: dict[str, dict[str, str]] = {}
        self.cols: _Columns | _Batches = (
            _Columns() if batches is None
            else _Batches(lambda c, t: batches(c, t, self.metadata), batch))
        self.messages = 0  # all Message records seen (any channel)
        self.skipped_ticks = 0  # tick-channel messages with unexpected payloads
        self.complete_chunks = 0
        self.damaged: list[Damage] = []
        self.topics: dict[str, str] = {}
        self.index_counts: dict[int, dict[int, int]] = {}   # chunk offset -> {channel: messages} (MessageIndex)
        self.chunk_times: dict[int, tuple[int, int]] = {}   # chunk offset -> log_time range (its header)
        self.scan_damage: dict[int, str] = {}                # offset -> what the walk found there
        self.data_end_at: int | None = None                  # offset of the DataEnd record
        self.pos = 0  # file offset of the record being processed (for estimates)

    @property
    def damaged_chunks(self) -> int:
        return len(self.damaged)

    def damage(self, pos: int, e: Exception | str, start_end: tuple[int, int] | None = None) -> None:
        t = start_end or self.chunk_times.get(pos)
        counts = self.index_counts.get(pos)
        ticks = (None if counts is None or not self.tick_channels
                 else sum(n for c, n in counts.items() if c in self.tick_channels))
        self.damaged.append(Damage(pos, str(e), self.cols.total, ticks, *(t if t else (None, None))))
        warnings.warn(
            f"{self.path}: skipped damaged record at offset {pos}: {e}",
            DamagedLogWarning,
            stacklevel=4,
        )

    def estimate(self) -> int:
        n = self.cols.total
        if n == 0 or self.pos <= 0:
            return 0
        return int(n * (self.size / self.pos) * 1.02) + 1024

    # -- record bodies ----------------------------------------------------------
    def on_schema(self, buf: Any, p: int, end: int) -> None:
        (sid,) = _U16.unpack_from(buf, p)
        p += 2
        name, p = _string(buf, p, end)
        enc, p = _string(buf, p, end)
        (ln,) = _U32.unpack_from(buf, p)
        p += 4
        if p + ln > end:
            raise _Damaged("schema data overruns record")
        self.schemas[sid] = (name, enc, bytes(buf[p : p + ln]))

    def on_channel(self, buf: Any, p: int, end: int) -> None:
        cid, sid = struct.unpack_from("<HH", buf, p)
        p += 4
        topic, p = _string(buf, p, end)
        msg_enc, p = _string(buf, p, end)
        if cid in self.tick_channels or cid in self.other_channels:
            return  # repeated channel record
        sch = self.schemas.get(sid)
        self.topics[topic] = sch[0] if sch is not None else ""
        is_tick = sch is not None and sch[0] == schema.SCHEMA_NAME and topic == self.topic
        if not is_tick:
            self.other_channels.add(cid)
            return
        name, enc, data = sch  # type: ignore[misc]
        fields = schema.parse_schema_fields(data.decode("utf-8", "replace"))
        if enc != schema.SCHEMA_ENCODING or msg_enc != schema.MESSAGE_ENCODING or fields != schema.FIELDS:
            raise ValueError(
                f"{self.path}: channel {topic!r} uses schema {name!r} ({enc}/{msg_enc}) with "
                f"fields {fields}, which this reader does not know (expected {schema.FIELDS}); "
                "read it with mcap_ros2.decoder.DecoderFactory instead"
            )
        self.tick_channels.add(cid)
        self.tick_channel = cid if len(self.tick_channels) == 1 else None

    def on_metadata(self, buf: Any, p: int, end: int) -> None:
        name, p = _string(buf, p, end)
        self.metadata[name] = _string_map(buf, p, end)

    # -- messages ---------------------------------------------------------------
    def on_records(self, data: Any) -> None:
        """Records of an uncompressed chunk body (or of the data section)."""
        n = len(data)
        p = 0
        rec_head = _REC_HEAD.unpack_from
        # Leading non-message records (Schema and Channel in the first chunk).
        while p < n:
            if p + 9 > n:
                raise _Damaged("chunk ends inside a record header")
            op, ln = rec_head(data, p)
            if op == OP_MESSAGE:
                break
            end = p + 9 + ln
            if end > n:
                raise _Damaged("record overruns chunk")
            if op == OP_SCHEMA:
                self.on_schema(data, p + 9, end)
            elif op == OP_CHANNEL:
                self.on_channel(data, p + 9, end)
            p = end
        if p >= n:
            return
        rest = n - p
        cid = self.tick_channel
        if cid is not None and rest % RECORD_SIZE == 0:
            arr = np.frombuffer(data, dtype=RECORD_DTYPE, offset=p)
            if (
                (arr["_opcode"] == OP_MESSAGE).all()
                and (arr["_length"] == _RECORD_LENGTH).all()
                and (arr["_cdr"] == _CDR_HEADER_U32).all()
            ):
                self.messages += len(arr)
                mine = arr["_channel"] == cid
                if not mine.all():     # the ticks of several axes interleaved: this one's
                    arr = arr[mine]
                self.cols.append(arr, arr["_log_time"], self.estimate())
                return
        self._on_records_slow(data, p)

    def _on_records_slow(self, data: Any, p: int) -> None:
        n = len(data)
        rec_head = _REC_HEAD.unpack_from
        msg_head = _MSG_HEAD.unpack_from
        payloads: list[bytes | memoryview] = []
        times: list[int] = []
        tick_channels = self.tick_channels
        mv = memoryview(data)
        while p < n:
            if p + 9 > n:
                raise _Damaged("chunk ends inside a record header")
            op, ln = rec_head(data, p)
            end = p + 9 + ln
            if end > n:
                raise _Damaged("record overruns chunk")
            body = p + 9
            if op == OP_MESSAGE:
                if ln < _MSG_HEAD_SIZE:
                    raise _Damaged("message record too short")
                self.messages += 1
                cid, _seq, log_time, _pub = msg_head(data, body)
                if cid in tick_channels:
                    pl = mv[body + _MSG_HEAD_SIZE : end]
                    if len(pl) == schema.PAYLOAD_SIZE and pl[:4] == schema.CDR_HEADER:
                        payloads.append(pl[4:])
                        times.append(log_time)
                    else:
                        self.skipped_ticks += 1
            elif op == OP_SCHEMA:
                self.on_schema(data, body, end)
            elif op == OP_CHANNEL:
                self.on_channel(data, body, end)
            p = end
        if payloads:
            arr = np.frombuffer(b"".join(payloads), dtype=schema.DTYPE)
            self.cols.append(arr, np.array(times, dtype=np.uint64), self.estimate())
