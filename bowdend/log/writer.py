"""Background MCAP writer for the per-tick log.

The real-time loop thread calls :meth:`TickLogWriter.write` once per tick.  That call
only appends the record to a ``collections.deque`` (atomic under the GIL, O(1), no
lock, no allocation besides the deque block) — encoding, compression and file I/O all
happen on a background thread that wakes every ``flush_interval`` seconds (20 ms) and
drains whatever is queued.

The writer thread's work is paced between loop ticks (``pace=True``): see
:mod:`bowdend.log.pacing`.

Failures of the background thread (disk full, I/O error) are stored in
:attr:`TickLogWriter.error` and reported by :meth:`TickLogWriter.close`; they are
never raised into the loop.  After a failure, and whenever the queue holds
``max_queue`` records, :meth:`write` drops records and counts them, so memory stays
bounded even if the disk stalls.

File layout (see :mod:`bowdend.log.schema`)::

    magic, Header, Metadata "bowdend" (caller's dict), Metadata "bowdend/clock",
    [Metadata "bowdend/axis/<name>" per axis of a log of several axes],
    Schema, Channel (outside any chunk: every chunk decodes without the first one),
    Chunk[Schema, Channel, Message...], MessageIndex, Chunk[Message...], MessageIndex, ...,
    DataEnd, summary (schemas, channels, statistics, chunk/metadata indexes), Footer, magic

The MessageIndex records (16 B per tick) are what Foxglove's ``McapIndexedReader`` needs
to read a chunk at all.

Every message's ``log_time`` and ``publish_time`` is the record's ``t_ns`` (monotonic
clock) shifted onto the wall clock with one offset measured at :meth:`start`; the
offset is stored in the ``bowdend/clock`` metadata record.
"""

from __future__ import annotations

import collections
import os
import threading
import time
from typing import Any, Mapping, Sequence

from bowdend.log import frames as can_frames
from bowdend.log import schema
from bowdend.log.logfiles import LogPathError, apply_retention, open_log_file, part_path
from bowdend.log.pacing import _PacedDrain
from bowdend.log.ports import ThreadAxis, ThreadFrames
from bowdend.log.sink import _COMPRESSION, _T_NS, EVENT, McapSink, _check_metadata, _clock_metadata, axis_list
from bowdend.log.writelog import WriterStats, write_log

__all__ = ["LogPathError", "TickLogWriter", "WriterStats", "open_log_file", "write_log"]


class TickLogWriter(_PacedDrain):
    """Log one :class:`~bowdend.log.schema.TickRecord` per tick to an MCAP file.

    Usage::

        w = TickLogWriter(path, metadata={"config": yaml_text, "version": __version__})
        w.start()                 # opens the file (raises here if it cannot)
        ... w.write(rec) ...      # from the loop thread, once per tick
        stats = w.close()         # drains, writes the summary; never raises for I/O errors

    ``write()`` is safe to call from one producer thread (the loop); ``start``/``close``
    from a controlling thread.

    ``max_queue`` bounds the records waiting for the writer thread (32768 ≈ 33 s at
    1 kHz, ~20 MB); beyond it ``write()`` drops and counts.  ``flush_interval`` is how
    often the writer thread wakes.  ``pace`` places the writer's work between loop
    ticks (see the module doc).
    """

    # The codec; a subclass may override these (the benchmark compares encodings).
    SCHEMA_NAME: str = schema.SCHEMA_NAME
    SCHEMA_ENCODING: str = schema.SCHEMA_ENCODING
    SCHEMA_DATA: bytes = schema.SCHEMA_TEXT.encode()
    MESSAGE_ENCODING: str = schema.MESSAGE_ENCODING
    TOPIC: str = schema.TOPIC
    encode = staticmethod(schema.encode)

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: dict[str, str],
        chunk_size: int = 64 * 1024,
        compression: str = "zstd",
        max_queue: int = 32768,
        flush_interval: float = 0.02,
        pace: bool = True,
        max_chunk_age_s: float = 0.5,
        rotate_bytes: int = 0,
        rotate_s: float = 0.0,
        keep_bytes: int = 0,
        retention_glob: str | None = None,
        tension: bool = False,
        setpoints: bool = False,
        encoded: bool = False,
        preview: bool = False,
        axes: Sequence[Any] | None = None,
        multi: bool = False,
        axis_metadata: Mapping[str, Mapping[str, str]] | None = None,
        frames: Sequence[Sequence[str]] | None = None,
    ) -> None:
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        if chunk_size <= 0 or max_queue <= 0 or flush_interval <= 0:
            raise ValueError("chunk_size, max_queue and flush_interval must be positive")
        self.path = os.fspath(path)
        self.metadata = _check_metadata(metadata)
        self.chunk_size = int(chunk_size)
        self.compression = compression
        self.max_queue = int(max_queue)
        self.flush_interval = float(flush_interval)
        # encoded: the records come as CDR payloads (write_encoded; the log writer process),
        # handed to the file as they are; pacing reads the few fields it needs from the payload.
        self.encoded = bool(encoded)
        self.pace = bool(pace)
        # Crash loss bound, rotation (a new file between two records: no tick is lost) and
        # retention (the oldest files matching retention_glob go once they exceed keep_bytes).
        self.max_chunk_age_ns = int(max_chunk_age_s * 1e9)
        self.rotate_bytes = int(rotate_bytes)
        self.rotate_ns = int(rotate_s * 1e9)
        self.keep_bytes = int(keep_bytes)
        self.retention_glob = retention_glob
        # The axes and their channels (axis 0's: what ``write`` logs; a one-axis log without axes:
        # also a /bowdend/tension, /bowdend/setpoint_in, /bowdend/preview channel as asked);
        # /bowdend/event always. multi: the per-axis topics /bowdend/<name>/... (issue #19).
        self.axes = axis_list(axes, multi, axis_metadata, tension=tension, setpoints=setpoints, preview=preview)
        self.multi = bool(multi)
        self.axis_metadata = {k: _check_metadata(v) for k, v in (axis_metadata or {}).items()}
        self.tension, self.setpoints, self.preview = self.axes[0][1:]
        # log.frames: the buses whose raw frames this log records (writer.frame_port(i) logs bus i's)
        self.frames = can_frames.buses(frames)
        self.paths: list[str] = [self.path]
        self.removed: list[str] = []
        self._period_ns = 1_000_000  # re-estimated from the records' tick and t_ns
        self._rec_cost_ns = 15_000  # learnt: writer-thread time per record
        self._chunk_cost_ns = 600_000  # learnt: extra time of a batch that finishes a chunk

        self._q: collections.deque[Any] = collections.deque()   # records, or (kind, payload) when encoded
        self._accepting = False  # read by write(); set by start(), cleared on error/close
        self._dropped_loop = 0  # only the producer thread increments this
        self._dropped_thread = 0  # only the writer thread (or close() after join) increments
        self.upstream_dropped = 0  # dropped before reaching us (log.proc: the daemon's side)
        self._max_depth = 0
        self._busy_ns = 0
        self._error: BaseException | None = None
        self._wake = threading.Event()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._file: Any = None
        self._sink: McapSink | None = None
        self._stats: WriterStats | None = None
        self.offset_ns = 0
        self._clock: dict[str, str] = {}
        self._last_t: int | None = None   # t_ns of the tick the last batch ended in (rotation)
        self._written_before = 0   # records in files already rotated out
        self._rejected_before = 0  # records rejected by the sinks of those files
        self._rejected_loop = 0    # frame batches the loop thread could not pack (log.frames)
        # writer.axis(k): axis 0 is this writer, the others queue their records tagged (bowdend.log.ports)
        self._ports: list[Any] = [self] + [ThreadAxis(self, k) for k in range(1, len(self.axes))]
        self._frame_ports = [ThreadFrames(self, i) for i in range(len(self.frames))]

    # ------------------------------------------------------------------ loop side
    def write(self, rec: schema.TickRecord | schema.TensionRecord | schema.PreviewRecord | schema.SetpointRecord
              | schema.EventRecord) -> None:
        """Queue one record.  O(1), never blocks, never raises for logging problems.

        The record is encoded later on the writer thread: an EventRecord's values must not be
        changed after this call (a Change's values are immutable JSON values)."""
        if self._accepting and len(self._q) < self.max_queue:
            self._q.append(rec)
        else:
            self._dropped_loop += 1

    def axis(self, i: int) -> Any:
        """The writer of axis ``i``'s records (its ``write`` as this one's: O(1), never blocks, never
        raises); axis 0's is this writer. IndexError for an axis the log does not have."""
        if not 0 <= i < len(self._ports):
            raise IndexError(f"axis {i}: the log has {len(self._ports)} axes")
        return self._ports[i]

    def frame_port(self, i: int) -> ThreadFrames:
        """The writer of bus ``i``'s raw frames (``write(tick, t_ns, rx, tx)``: O(frames), never
        blocks, never raises). IndexError for a bus the log does not record."""
        if not 0 <= i < len(self._frame_ports):
            raise IndexError(f"bus {i}: the log records the frames of {len(self._frame_ports)} buses")
        return self._frame_ports[i]

    def write_encoded(self, kind: int, payload: bytes) -> None:
        """Queue one encoded payload (``kind``: :data:`bowdend.log.sink.TICK`, ``TENSION``,
        ``PREVIEW``, ``SETPOINT`` or ``EVENT``, or ``kind | k << AXIS_SHIFT`` for axis k) of a writer
        made with ``encoded=True``; it reaches the file as it is. Same contract as :meth:`write`."""
        if self._accepting and len(self._q) < self.max_queue:
            self._q.append((kind, payload))
        else:
            self._dropped_loop += 1

    # ------------------------------------------------------------ control side
    @property
    def error(self) -> BaseException | None:
        """The exception the writer thread hit (e.g. ``OSError`` ENOSPC), else None."""
        return self._error

    @property
    def queue_depth(self) -> int:
        return len(self._q)

    @property
    def rejected(self) -> int:
        """Records that could not be encoded (a field out of range, an event that is not JSON,
        a record of a channel this log does not have), all files so far."""
        return self._rejected_before + self._rejected_loop + (self._sink.rejected if self._sink else 0)

    @property
    def dropped(self) -> int:
        return self._dropped_loop + self._dropped_thread + self.upstream_dropped

    def start(self) -> None:
        """Create parent directories, open the file, write header + metadata, start the thread.

        Raises (``OSError`` etc.) if the file cannot be created: this runs before the loop.
        """
        if self._thread is not None or self._stats is not None:
            raise RuntimeError("TickLogWriter.start() called twice")
        offset, clock = _clock_metadata()
        self.offset_ns = offset
        self._clock = clock
        self._file, self._sink = self._open(self.path)
        self._apply_retention()
        self._thread = threading.Thread(target=self._run, name="bowdend-log", daemon=True)
        self._accepting = True
        self._thread.start()

    def _open(self, path: str) -> tuple[Any, McapSink]:
        f = open_log_file(path)
        try:
            sink = McapSink(
                f,
                metadata=self.metadata,
                chunk_size=self.chunk_size,
                compression=self.compression,
                schema_name=self.SCHEMA_NAME,
                schema_encoding=self.SCHEMA_ENCODING,
                schema_data=self.SCHEMA_DATA,
                message_encoding=self.MESSAGE_ENCODING,
                topic=self.TOPIC,
                encode=type(self).encode,
                offset_ns=self.offset_ns,
                clock_metadata=self._clock,
                max_chunk_age_ns=self.max_chunk_age_ns,
                axes=self.axes,
                multi=self.multi,
                axis_metadata=self.axis_metadata,
                frames=self.frames,
            )
            f.flush()  # header + metadata reach the OS now: fail here, not in the thread
        except BaseException:
            f.close()
            raise
        return f, sink

    def _next_path(self) -> str:
        return part_path(self.path, len(self.paths))

    def _rotation_due(self) -> bool:
        sink = self._sink
        if sink is None or not sink.written_here:   # a part starts with a tick
            return False
        return bool((self.rotate_bytes and self._file_size() >= self.rotate_bytes)
                    or (self.rotate_ns and sink.last_t - sink.first_t >= self.rotate_ns))

    def _finish_tick(self) -> None:
        """Write what is queued of the tick last written: every record of a tick carries its
        deadline (t_ns), the TickRecord and what the loop logs with it, a change event before it."""
        q = self._q
        while q and self._t_ns(q[0]) == self._last_t:
            self._drain(1, pace=False)

    def _maybe_rotate(self) -> None:
        if not self._rotation_due():
            return
        sink = self._sink
        assert sink is not None
        written = self._written_before + sink.written
        rejected = self._rejected_before + sink.rejected
        sink.finish()
        self._file.close()
        path = self._next_path()
        self._file, self._sink = self._open(path)
        self._sink.written = 0
        self._written_before = written
        self._rejected_before = rejected
        self.paths.append(path)
        self._apply_retention()

    def _apply_retention(self) -> None:
        if not (self.keep_bytes and self.retention_glob):
            return
        apply_retention(self.retention_glob, self.keep_bytes, self.paths[-1], self._file_size, self.removed)

    def wake(self) -> None:
        """Ask the writer thread to drain now instead of at its next 20 ms wake-up."""
        self._wake.set()

    def close(self, timeout: float | None = None) -> WriterStats:
        """Stop accepting records, drain the queue, finish the MCAP file (summary, footer).

        Never raises for I/O errors: they are in ``WriterStats.error``.  Calling it again
        returns the same stats.  ``timeout`` bounds the wait for the drain; if the thread
        is still busy after it (e.g. a hung disk), the stats say so via ``error``.
        """
        if self._stats is not None:
            return self._stats
        self._accepting = False
        thread = self._thread
        if thread is not None:
            self._stop = True
            self._wake.set()
            thread.join(timeout)
            if thread.is_alive():
                err = TimeoutError(f"log writer thread still busy after {timeout} s; file left unfinished")
                self._error = self._error or err
                self._stats = WriterStats(
                    written=self._written_before + (self._sink.written if self._sink else 0),
                    bytes=self._file_size(),
                    max_queue_depth=self._max_depth,
                    error=self._error,
                    dropped=self.dropped + len(self._q),
                    rejected=self.rejected,
                    busy_ns=self._busy_ns,
                )
                return self._stats
        # Thread gone: anything still queued (a write() racing with close) is dropped.
        self._dropped_thread += len(self._q)
        self._q.clear()
        if self._file is not None:
            if self._error is None and self._sink is not None:
                try:
                    # Lost records are not skipped deadlines: say how many, so replay can tell.
                    self._sink.mcap.add_metadata("bowdend/writer", {
                        "dropped": str(self.dropped), "rejected": str(self.rejected),
                        "files": str(len(self.paths))})
                    self._sink.finish()
                except BaseException as e:  # disk full while writing the summary
                    self._error = e
            size = self._file_size()
            if self._error is None and len(self.paths) > 1 and self._sink is not None \
                    and not (self._sink.written_here or self._sink.extra_here):
                # A rotation just before close left an empty part: remove it.
                self._file.close()
                os.remove(self.paths.pop())
            try:
                self._file.close()
            except BaseException as e:  # buffered bytes that could not be flushed
                self._error = self._error or e
        else:
            size = 0
        sink = self._sink
        self._stats = WriterStats(
            written=self._written_before + (sink.written if sink else 0),
            bytes=size,
            max_queue_depth=self._max_depth,
            error=self._error,
            dropped=self.dropped,
            rejected=self.rejected,
            busy_ns=self._busy_ns,
        )
        return self._stats

    def __enter__(self) -> TickLogWriter:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ writer thread
    def _file_size(self) -> int:
        try:
            return os.fstat(self._file.fileno()).st_size
        except (OSError, ValueError, AttributeError):
            return 0

    def _run(self) -> None:
        q = self._q
        pop = q.popleft
        while True:
            self._wake.wait(self.flush_interval)
            self._wake.clear()
            stopping = self._stop
            n = len(q)
            if n > self._max_depth:
                self._max_depth = n
            if self._error is not None:
                # Failed earlier: discard so memory stays bounded until close().
                for _ in range(n):
                    pop()
                self._dropped_thread += n
            elif n:
                try:
                    self._last_t = self._t_ns(q[n - 1])      # the tick the batch ends in
                    self._drain(n, pace=self.pace and not stopping)
                    # A tick's other records (tension, preview, events) follow its TickRecord:
                    # a new part starts only where the queue holds the next tick's first record,
                    # so a part never holds half a tick (verify re-runs a part from its own
                    # channels); with the queue empty the rotation waits for the next round.
                    self._finish_tick()
                    # Push completed chunks to the OS each batch so a SIGKILL loses
                    # at most the chunk in progress plus the queue.
                    self._file.flush()
                    if not q and self._rotation_due():
                        # the tick's last records may be on their way (they follow its first
                        # within microseconds): a record of the next tick proves it complete;
                        # wait for one, at most a few loop periods
                        until = time.monotonic_ns() + min(4 * self._period_ns, 20_000_000)
                        while not q and time.monotonic_ns() < until:
                            time.sleep(0.0002)
                            self._finish_tick()
                    self._maybe_rotate()
                except BaseException as e:
                    self._fail(e)  # records still queued are discarded next round
            if stopping and not q:
                return

    def _t_ns(self, item: Any) -> int | None:
        """The t_ns of a queued record or encoded payload (None: unreadable; the sink rejects it)."""
        try:
            if not self.encoded:
                return int(item[1])
            kind, data = item
            return _T_NS.unpack_from(data, 0 if kind == EVENT else schema.T_NS_OFFSET)[0]
        except Exception:  # noqa: BLE001 - a malformed record is the sink's to count
            return None

    def _fail(self, e: BaseException) -> None:
        self._error = e
        self._accepting = False


