"""Fast reader for bowdend tick logs: MCAP chunks -> numpy columns.

The file is walked record by record (MCAP spec: ``<opcode u8><length u64><body>``)
over an ``mmap``; the summary section is not needed (so cut files work the same way).
Each Chunk is decompressed (zstd / lz4 / none; on a small thread pool, since the
decompressors release the GIL) and, because every tick Message record has the same
size::

    0x05 | u64 length | u16 channel | u32 sequence | u64 log_time | u64 publish_time
         | 00 01 00 00 (CDR header) | payload (schema.DTYPE)

the message part of a chunk is viewed with ``np.frombuffer`` using a structured dtype
and copied column-wise.  Chunks that hold anything else (other channels, odd sizes)
fall back to per-record parsing.

A log cut short (writer killed: no summary/footer, partial last chunk) is read up to
its last complete chunk; ``truncated`` is set and a :class:`TruncatedLogWarning` says
how many ticks were recovered.  No exception is raised for a cut file.  A file that
does not start with the MCAP magic, or whose tick channel has a different schema,
raises ``ValueError``.

Damage (a chunk that fails its CRC or does not decompress, a record header that makes no
sense, a chunk the summary lists but the data section lacks) costs only the chunk it hits:
the walk resynchronises on the next valid Chunk record, and the tick channel is known from
the Schema/Channel records before the first chunk or from the summary
(:mod:`bowdend.log.integrity`).  ``TickTable.damage`` lists what was lost.

This module walks the file (:func:`read_ticks`); the record layout and chunk decoding are in
:mod:`bowdend.log.mcaprecords`, records -> columns in :mod:`bowdend.log.tickdecode`, and the
result type and warnings in :mod:`bowdend.log.ticktable` (all re-exported here).
"""

from __future__ import annotations

import collections
import mmap
import os
import struct
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from bowdend.log import integrity, schema
from bowdend.log.integrity import Damage
from bowdend.log.mcaprecords import (
    _REC_HEAD,
    _U16,
    MAGIC,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_FOOTER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_SCHEMA,
    _chunk_records,
    _Damaged,
    _footer_ok,
)
from bowdend.log.tickdecode import _State
from bowdend.log.ticktable import Batches, DamagedLogWarning, TickTable, TruncatedLogWarning

__all__ = ["Damage", "DamagedLogWarning", "TickTable", "TruncatedLogWarning", "read_ticks"]


def read_ticks(
    path: str | os.PathLike[str], *, validate_crc: bool = False, threads: int | None = None,
    topic: str = schema.TOPIC, batches: Batches | None = None, batch_ticks: int = 1 << 18,
) -> TickTable:
    """Read every tick of a bowdend MCAP log into numpy columns.

    ``batches``: the ticks are handed to ``batches(columns, log_time, metadata)`` as they are read, in file
    order, about ``batch_ticks`` at a time (each batch its own arrays, the consumer's to keep), and
    the table returned holds the log's facts (``len``, metadata, damage, truncation) and no
    columns: a consumer that writes the ticks elsewhere (the Parquet export) overlaps its work with
    the reading and needs one batch of memory. Damage rows count from the start of the log. The
    log's metadata records are all read before the first batch.

    ``topic``: the tick channel to read (a log of several axes has ``/bowdend/<axis>/tick``,
    ``schema.axis_topic``); only a channel of the tick schema on it counts (``has_tick_channel``).

    Never raises for a truncated file (see module doc).  ``validate_crc`` also checks
    each chunk's CRC32; a damaged chunk is skipped with a :class:`DamagedLogWarning`.
    ``threads`` decompression threads (zstd/lz4 release the GIL); default
    ``min(4, os.cpu_count())``, 0 or 1 = decompress on the calling thread.
    """
    path = os.fspath(path)
    if threads is None:
        threads = min(4, os.cpu_count() or 1)
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        buf: Any = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
    try:
        return _read(buf, size, path, validate_crc, threads, topic, batches, batch_ticks)
    finally:
        if isinstance(buf, mmap.mmap):
            try:
                buf.close()
            except BufferError:  # a view escaped; the GC will unmap it
                pass


_TASK_CHUNK = 0
_TASK_RECORDS = 1
_TASK_DAMAGE = 2


def _scan(buf: Any, size: int, st: _State) -> tuple[list[tuple[int, int, int]], bool, str, int | None]:
    """Walk the data section: (tasks, truncated, reason, end of DataEnd or Footer start).

    Metadata records are parsed here; chunks and top-level message-bearing records
    become tasks, processed in file order afterwards.  A record that cannot be what it
    claims (a chunk whose inner lengths do not add up, an opcode MCAP does not define,
    a length running past the end) is damage if a valid chunk follows it somewhere:
    the walk goes on from there.  Otherwise the file is cut (a crash) at that point.
    """
    tasks: list[tuple[int, int, int]] = []
    pos = 8
    rec_head = _REC_HEAD.unpack_from
    last_chunk = -1         # offset of the chunk the MessageIndex records being walked belong to
    while True:
        if pos == size:
            return tasks, True, "no DataEnd/summary/footer", None
        bad = ""
        if pos + 9 > size:
            bad = "file ends inside a record header"
        else:
            op, ln = rec_head(buf, pos)
            end = pos + 9 + ln
            if end > size:
                bad = f"file ends inside a record (opcode 0x{op:02x})"
            elif op == 0:
                bad = "zero bytes where a record was expected"
            elif op > integrity.OP_LAST_KNOWN:
                bad = f"no MCAP record has opcode 0x{op:02x}"
            elif op == OP_CHUNK:
                times = integrity.chunk_header(buf, pos, end)
                if times is None:
                    bad = "chunk record header is inconsistent"
                else:
                    st.chunk_times[pos] = times
        if bad:
            nxt = integrity.next_chunk(buf, pos, size)
            if nxt is None:
                return tasks, True, bad, None
            tasks.append((_TASK_DAMAGE, pos, nxt))        # reported in file order by _process
            st.scan_damage[pos] = f"{bad}; resumed at the next chunk, offset {nxt}"
            pos, last_chunk = nxt, -1
            continue
        if op == OP_CHUNK:
            tasks.append((_TASK_CHUNK, pos, end))
            last_chunk = pos
            st.index_counts[pos] = {}
            pos = end
            continue
        if op == OP_MESSAGE_INDEX:
            if last_chunk >= 0 and pos + 11 <= end:
                n = integrity.message_count(buf, pos, end)
                if n is not None:
                    cid = _U16.unpack_from(buf, pos + 9)[0]
                    st.index_counts[last_chunk][cid] = n
            pos = end
            continue
        last_chunk = -1
        if op == OP_MESSAGE or op == OP_SCHEMA or op == OP_CHANNEL:
            tasks.append((_TASK_RECORDS, pos, end))  # unchunked file / definitions before the first chunk
        elif op == OP_METADATA:
            try:
                st.on_metadata(buf, pos + 9, end)
            except (_Damaged, struct.error) as e:
                st.damage(pos, e)
        elif op == OP_DATA_END:
            st.data_end_at = pos
            return tasks, False, "", end
        elif op == OP_FOOTER:
            return tasks, False, "", pos
        pos = end


def _process(mv: memoryview, tasks: list[tuple[int, int, int]], st: _State, validate_crc: bool, threads: int) -> None:
    n_chunks = sum(1 for t in tasks if t[0] == _TASK_CHUNK)
    pool = ThreadPoolExecutor(threads, thread_name_prefix="mcap-read") if threads > 1 and n_chunks > 8 else None
    try:
        chunk_iter = (t for t in tasks if t[0] == _TASK_CHUNK)
        ahead: collections.deque[Any] = collections.deque()
        window = 2 * threads

        def fill() -> None:
            while len(ahead) < window:
                t = next(chunk_iter, None)
                if t is None:
                    return
                ahead.append(pool.submit(_chunk_records, mv, t[1] + 9, t[2], validate_crc))  # type: ignore[union-attr]

        for kind, pos, end in tasks:
            st.pos = pos
            try:
                if kind == _TASK_CHUNK:
                    if pool is not None:
                        fill()
                        data = ahead.popleft().result()
                    else:
                        data = _chunk_records(mv, pos + 9, end, validate_crc)
                    st.on_records(data)
                    st.complete_chunks += 1
                elif kind == _TASK_DAMAGE:
                    st.damage(pos, st.scan_damage[pos])
                else:
                    st.on_records(mv[pos:end])
            except (_Damaged, struct.error) as e:
                st.damage(pos, e)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def _read(buf: Any, size: int, path: str, validate_crc: bool, threads: int, topic: str,
          batches: Batches | None = None, batch_ticks: int = 1 << 18) -> TickTable:
    st = _State(path, size, topic, batches, batch_ticks)
    truncated = False
    reason = ""
    data_crc: bool | None = None
    if size < 8:
        if buf[:size] != MAGIC[:size]:
            raise ValueError(f"{path}: not an MCAP file")
        truncated, reason = True, "file ends inside the magic"
    elif buf[:8] != MAGIC:
        raise ValueError(f"{path}: not an MCAP file (bad magic {bytes(buf[:8])!r})")
    else:
        summary = integrity.read_summary(buf, size)
        if summary is not None:
            # The channels of an intact summary first: the data section's definitions may be lost.
            for op, p, end in summary.defs:
                try:
                    (st.on_schema if op == OP_SCHEMA else st.on_channel)(buf, p, end)
                except (_Damaged, struct.error):
                    pass
        tasks, truncated, reason, data_end_pos = _scan(buf, size, st)
        if summary is not None:
            _missing_chunks(buf, size, tasks, summary, st)
        # The data section's CRC on its own thread (zlib releases the GIL) while the chunks are read.
        crc_check, crc = None, None
        if validate_crc and st.data_end_at is not None and data_end_pos is not None:
            crc_check = ThreadPoolExecutor(1, thread_name_prefix="mcap-crc")
            crc = crc_check.submit(integrity.data_crc_ok, buf, st.data_end_at, data_end_pos)
        mv = memoryview(buf)
        try:
            _process(mv, tasks, st, validate_crc, threads)
        finally:
            try:
                mv.release()
            except BufferError:  # pragma: no cover - a view escaped; the GC frees it
                pass
            if crc_check is not None:
                crc_check.shutdown(wait=True)
        if data_end_pos is not None:
            ok, count = _footer_ok(buf, size, data_end_pos)
            if crc is not None:
                data_crc = crc.result()
                if data_crc is False:
                    warnings.warn(f"{path}: the data section does not match the CRC in its DataEnd record",
                                  DamagedLogWarning, stacklevel=3)
            if not ok:
                truncated, reason = True, "summary/footer missing or cut"
            elif count is not None and count != st.messages and not st.damaged_chunks:
                warnings.warn(
                    f"{path}: summary says {count} messages, data section holds {st.messages}",
                    DamagedLogWarning,
                    stacklevel=3,
                )

    st.cols.hand_over()
    columns, log_time = st.cols.finish()
    n = st.cols.total
    if st.skipped_ticks:
        warnings.warn(
            f"{path}: skipped {st.skipped_ticks} tick messages with an unexpected payload",
            DamagedLogWarning,
            stacklevel=3,
        )
    if truncated:
        warnings.warn(
            f"{path}: log is truncated ({reason}; writer killed or disk full?): "
            f"recovered {n} ticks from {st.complete_chunks} complete chunks",
            TruncatedLogWarning,
            stacklevel=3,
        )
    return TickTable(
        columns,
        log_time,
        metadata=st.metadata,
        truncated=truncated,
        recovered_ticks=n,
        damaged_chunks=st.damaged_chunks,
        path=path,
        damage=st.damaged,
        topics=st.topics,
        has_tick_channel=bool(st.tick_channels),
        data_crc_ok=data_crc,
        topic=topic,
    )


def _missing_chunks(buf: Any, size: int, tasks: list[tuple[int, int, int]], summary: integrity.Summary,
                    st: _State) -> None:
    """Chunks the summary indexes that the walk did not find as chunks become damage tasks
    (in file order); these and the chunks the walk found damaged get their time range and
    message counts from the chunk index and the MessageIndex records it points at."""
    found = {pos for kind, pos, _end in tasks if kind == _TASK_CHUNK}
    added = False
    for off, (t0, t1, index_at) in summary.chunks.items():
        if off in found or not 8 <= off < size:
            continue
        st.chunk_times[off] = (t0, t1)
        counts: dict[int, int] = {}
        p = index_at
        while index_at and p + 9 <= size:
            op, ln = _REC_HEAD.unpack_from(buf, p)
            if op != OP_MESSAGE_INDEX or p + 9 + ln > size:
                break
            n = integrity.message_count(buf, p, p + 9 + ln)
            if n is not None:
                counts[_U16.unpack_from(buf, p + 9)[0]] = n
            p += 9 + ln
        st.index_counts[off] = counts
        if off not in st.scan_damage:
            st.scan_damage[off] = "a chunk the summary indexes is not in the data section (its header is damaged)"
            tasks.append((_TASK_DAMAGE, off, off))
            added = True
    if added:
        tasks.sort(key=lambda t: t[1])
