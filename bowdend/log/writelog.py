"""What a tick-log writer reports (:class:`WriterStats`) and the synchronous writer
:func:`write_log` (offline tools, tests, benchmarks)."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any, Iterable, Iterator, Mapping, Sequence

from bowdend.log import schema
from bowdend.log.logfiles import open_log_file
from bowdend.log.sink import _COMPRESSION, _check_metadata, _clock_metadata, routed, tick_sink


@dataclass(frozen=True)
class WriterStats:
    """What :meth:`TickLogWriter.close` reports."""

    written: int
    """Messages handed to the MCAP writer (in the file if ``error`` is None)."""
    bytes: int
    """Size of the file in bytes when closed (bytes that reached it on error)."""
    max_queue_depth: int
    """Largest number of records found waiting when the writer thread woke up."""
    error: BaseException | None
    """The exception that stopped the writer thread, if any."""
    dropped: int = 0
    """Records not logged: queue full, writer failed, or write() outside start..close."""
    rejected: int = 0
    """Records that could not be encoded (field out of range / wrong type); skipped."""
    busy_ns: int = 0
    """Wall time the writer thread spent encoding/writing (excludes its sleeps)."""


def write_log(
    path: str | os.PathLike[str],
    records: Iterable[schema.TickRecord | schema.TensionRecord | schema.PreviewRecord | schema.SetpointRecord
                      | schema.EventRecord],
    *,
    metadata: dict[str, str],
    chunk_size: int = 64 * 1024,
    compression: str = "zstd",
    offset_ns: int | None = None,
    tension: bool = False,
    setpoints: bool = False,
    preview: bool = False,
    axes: Sequence[Any] | None = None,
    multi: bool = False,
    axis_metadata: Mapping[str, Mapping[str, str]] | None = None,
) -> WriterStats:
    """Write ``records`` synchronously (offline tools, tests, benchmarks).

    Same file layout as :class:`TickLogWriter` (``records`` may hold the other channels'
    records too, in time order).  With ``axes`` (``schema.AxisChannels``; ``multi``: the
    per-axis topics) an item ``(k, record)`` is a record of axis k (what ``writer.axis(k).write``
    logs), a bare record axis 0's.  ``offset_ns`` overrides the monotonic-to-wall offset
    (default: measured now).  Raises on I/O errors and on records that cannot be encoded.
    """
    if compression not in _COMPRESSION:
        raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
    path = os.fspath(path)
    off, clock = _clock_metadata(offset_ns)
    t0 = time.perf_counter_ns()
    with open_log_file(path) as f:
        sink = tick_sink(
            f,
            metadata=_check_metadata(metadata),
            chunk_size=chunk_size,
            compression=compression,
            offset_ns=off,
            clock_metadata=clock,
            tension=tension,
            setpoints=setpoints,
            preview=preview,
            axes=axes,
            multi=multi,
            axis_metadata=axis_metadata,
        )
        sink.write_iter(records if axes is None else _routed(records))
        sink.finish()
        size = f.tell()
    if sink.first_reject is not None:
        raise ValueError(f"{sink.rejected} records could not be encoded") from sink.first_reject
    return WriterStats(
        written=sink.written,
        bytes=size,
        max_queue_depth=0,
        error=None,
        busy_ns=time.perf_counter_ns() - t0,
    )



def _routed(records: Iterable[Any]) -> Iterator[Any]:
    """``(k, record)`` items as the sink's queue items of axis k."""
    for r in records:
        if r.__class__ is tuple and len(r) == 2:
            k, rec = r
            yield rec if k == 0 else routed(k, rec)
        else:
            yield r
