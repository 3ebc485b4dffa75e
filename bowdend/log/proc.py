"""The MCAP writer in a process of its own (``log.writer: process``, the default).

Why: a writer *thread* runs ~10-14 µs of Python per tick (encode, ``mcap`` chunk
building) under the daemon's GIL, and a loop thread that wakes meanwhile waits for
it; at 5 kHz that doubled the missed deadlines. Here the loop thread only packs each
record (one ``struct.pack``) into a batch and writes a batch to a pipe every
``BATCH`` records with a non-blocking ``os.write`` (≤ PIPE_BUF, so all or nothing).
The child runs the very same :class:`~bowdend.log.writer.TickLogWriter` (rotation,
retention, chunk age, error policy) on its own interpreter, fed the CDR payloads as they
came through the pipe (``encoded=True``): nothing is decoded and encoded again.

It also outlives a crash of the daemon: when the daemon dies (even SIGKILL) the child
reads what is in the pipe up to EOF and finishes the file with its summary, so a
killed daemon loses at most the batch it had not yet written (< ``BATCH`` ticks). The
child ignores SIGINT/SIGTERM (a terminal's Ctrl-C or systemd's stop reach the whole
group): it stops at EOF, after the daemon's safe stop.

Pipe, daemon → child: first one JSON line (the TickLogWriter arguments), then frames of
a 1-byte tag + payload (tag = kind | axis << 3, :mod:`bowdend.log.ports`): 0 + a /bowdend/tick
CDR payload, 1 + a /bowdend/tension payload, 4 + a /bowdend/preview payload, 2 + a
/bowdend/setpoint_in payload (each with axis k's index in the upper 5 bits for axis k's channel
of a log of several axes), 3 + u32 length + that many bytes (an event: int64 t_ns + its JSON,
:func:`bowdend.log.events.pack_event`; the batch holding it is handed over at once),
5 + u32 length + that many bytes (a batch of raw CAN frames of one bus, log.frames: the bus index in
the upper 5 bits, :func:`bowdend.log.frames.pack`), 7 + u64 count of records the daemon dropped
(sent before closing). A batch larger than
PIPE_BUF (one with a large event) may go in several writes: the rest of a partly written
batch goes first next time.
Child → daemon, JSON lines: ``{"started": path}`` or ``{"error": ...}`` first, then
``{"paths": [...]}`` on rotation, ``{"error": ...}`` on a write error, and
``{"stats": {...}}`` last.
"""

from __future__ import annotations

import collections
import fcntl
import json
import os
import signal
import struct
import subprocess
import sys
import threading
from typing import IO, Any

from bowdend import child
from bowdend.log.events import MAX_EVENT_BYTES
from bowdend.log.jsonsafe import jsonable
from bowdend.log.frames import MAX_BATCH_BYTES, buses
from bowdend.log.ports import DROPPED_TAG, EVENT_TAG, FRAME_KIND, FRAME_SIZE, FRAMES_KIND, ProcAxis, ProcFrames
from bowdend.log.sink import EVENT, axis_list
from bowdend.log.writer import TickLogWriter, WriterStats

BATCH = 16                       # records per pipe write: 16 x 130 B (tag + tick payload) < PIPE_BUF (4096)
PIPE_SIZE = 1 << 20              # ask for a 1 MiB pipe where permitted: 256 slots of one batch (~4 s at 1 kHz)
START_TIMEOUT_S = 20.0
_F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)
_EVENT, _DROPPED = EVENT_TAG, DROPPED_TAG     # the frame tags (bowdend.log.ports)
_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")


class WriterError(OSError):
    """What the child reported (its exception's text): disk full, unwritable path, ..."""


class ProcessLogWriter:
    """TickLogWriter's interface (start, write, error, dropped, paths, close), the work in a
    child process. ``write`` is for the loop thread only."""

    def __init__(self, path: str | os.PathLike[str], *, metadata: dict[str, str], max_queue: int = 32768,
                 sched: str = "normal", **writer_kwargs: Any) -> None:
        self.path = os.fspath(path)
        self.paths: list[str] = [self.path]
        self.removed: list[str] = []
        # The axes (issue #19): given, or the one axis of tension/setpoints/preview; the child gets
        # them as JSON lists (axis_list reads those back).
        multi = bool(writer_kwargs.pop("multi", False))
        axis_meta = writer_kwargs.pop("axis_metadata", None)
        axes = axis_list(writer_kwargs.pop("axes", None), multi, axis_meta,
                         tension=writer_kwargs.pop("tension", False), setpoints=writer_kwargs.pop("setpoints", False),
                         preview=writer_kwargs.pop("preview", False))
        self.axes = axes
        self.tension, self.setpoints, self.preview = axes[0][1:]
        self.max_queue = max_queue
        self.batch = BATCH
        self._ports = [ProcAxis(self, k, a) for k, a in enumerate(axes)]
        self.write = self._ports[0].write    # type: ignore[method-assign]
        self.frames = buses(writer_kwargs.pop("frames", None))      # log.frames: the buses recorded
        self._frame_ports = [ProcFrames(self, b) for b in range(len(self.frames))]
        # sched: the child's scheduling (log.writer_sched, bowdend.child.lower_priority)
        self._args = {"path": self.path, "metadata": metadata, "max_queue": max_queue, "sched": sched,
                      "axes": [list(a) for a in axes], "multi": multi, "axis_metadata": axis_meta,
                      "frames": [list(b) for b in self.frames], **writer_kwargs}
        self._proc: subprocess.Popen | None = None
        self._fd: int | None = None
        self._pending = bytearray()
        self._n_pending = 0
        self._pending_t: Any = None    # t_ns of the last record packed (a tick's records share it)
        self._urgent = False           # an event is pending: hand the batch over at the next tick
        self._backlog: collections.deque[tuple[bytes, int]] = collections.deque()   # (batch, records)
        self._n_backlog = 0
        self._dropped_here = 0
        self._rejected_here = 0          # records that could not be packed (loop side)
        self._head_sent = 0              # bytes of the backlog's first batch already in the pipe
        self._error: BaseException | None = None
        self._stats: WriterStats | None = None
        self._reader: threading.Thread | None = None
        self._child_stats: dict | None = None
        self.pipe_full = 0               # batches that found the pipe full (kept, retried)

    # --------------------------------------------------------------- control side
    def start(self) -> None:
        """Start the child and let it open the file; raises OSError if it cannot."""
        self._proc = proc = child.spawn("bowdend.log.proc")
        stdin = proc.stdin
        assert stdin is not None           # spawn pipes it
        try:
            fcntl.fcntl(stdin.fileno(), _F_SETPIPE_SZ, PIPE_SIZE)
        except OSError:
            pass                      # the default 64 KiB pipe: the backlog absorbs the rest
        # Plain json, not jsonsafe: Python to Python, where json's Infinity keeps e.g. an inf setting.
        stdin.write(json.dumps(self._args).encode() + b"\n")
        stdin.flush()
        first = _status(child.first_line(proc, START_TIMEOUT_S))
        if "started" not in first:
            child.reap(proc, 0)
            raise WriterError(first.get("error") or "the log writer process did not start")
        self._fd = stdin.fileno()
        os.set_blocking(self._fd, False)
        self._reader = threading.Thread(target=self._follow_status, name="bowdend-log-status", daemon=True)
        self._reader.start()

    @property
    def error(self) -> BaseException | None:
        return self._error

    @property
    def dropped(self) -> int:
        st = self._child_stats
        return self._dropped_here + (st["dropped"] - st["upstream"] if st else 0)

    @property
    def queue_depth(self) -> int:
        return self._n_pending + self._n_backlog

    # --------------------------------------------------------------- loop side
    @property
    def rejected(self) -> int:
        """Records refused: on the loop side (a field out of range, an event that is not JSON, a
        record of a channel this log does not have), and by the child once it has finished."""
        st = self._child_stats
        return self._rejected_here + (st["rejected"] if st else 0)

    def write(self, rec: Any) -> None:
        """Pack one record of axis 0 (:meth:`ProcAxis.write`; the instance's ``write`` is that
        axis's bound method itself, so a one-axis log's record costs what it did before axes)."""
        self._ports[0].write(rec)

    def axis(self, i: int) -> ProcAxis:
        """The writer of axis ``i``'s records (``write`` as this one's: O(1), never blocks, never
        raises). IndexError for an axis the log does not have."""
        if not 0 <= i < len(self._ports):
            raise IndexError(f"axis {i}: the log has {len(self._ports)} axes")
        return self._ports[i]

    def frame_port(self, b: int) -> ProcFrames:
        """The writer of bus ``b``'s raw frames (log.frames; TickLogWriter.frame_port's contract)."""
        if not 0 <= b < len(self._frame_ports):
            raise IndexError(f"bus {b}: the log records the frames of {len(self._frame_ports)} buses")
        return self._frame_ports[b]

    def _flush(self) -> None:
        self._urgent = False
        if self._n_pending:
            self._backlog.append((bytes(self._pending), self._n_pending))
            self._n_backlog += self._n_pending
            self._pending.clear()
            self._n_pending = 0
        fd = self._fd
        while self._backlog and fd is not None:
            data, n = self._backlog[0]
            sent = self._head_sent
            try:
                k = os.write(fd, data[sent:] if sent else data)
            except BlockingIOError:
                self.pipe_full += 1
                break
            except OSError as exc:          # the child is gone: nothing more can be logged
                self._error = self._error or exc
                self._fd = None
                self._dropped_here += self._n_backlog
                self._backlog.clear()
                self._n_backlog = 0
                return
            if sent + k < len(data):        # only a batch above PIPE_BUF: the rest now or next time
                self._head_sent = sent + k
                continue
            self._head_sent = 0
            self._backlog.popleft()
            self._n_backlog -= n
        while self._n_backlog > self.max_queue:     # the disk is stalled for long: drop the oldest
            if self._head_sent:             # ... but never the rest of a batch partly in the pipe
                if len(self._backlog) < 2:
                    break
                _, n = self._backlog[1]
                del self._backlog[1]
            else:
                _, n = self._backlog.popleft()
            self._n_backlog -= n
            self._dropped_here += n

    def close(self, timeout: float | None = 30.0) -> WriterStats:
        """Hand over what is left, end the pipe, let the child finish the file."""
        if self._stats is not None:
            return self._stats
        proc = self._proc
        if proc is not None and self._fd is not None:
            try:
                os.set_blocking(self._fd, True)
                self._flush()
                if self._fd is not None:
                    os.write(self._fd, _DROPPED + _U64.pack(self._dropped_here))
            except OSError as exc:
                self._error = self._error or exc
        if proc is not None and not child.reap(proc, timeout):
            self._error = self._error or TimeoutError(f"log writer process still busy after {timeout} s")
        if self._reader is not None:
            self._reader.join(5.0)
        st = self._child_stats or {}
        self._stats = WriterStats(written=st.get("written", 0), bytes=st.get("bytes", 0),
                                  max_queue_depth=st.get("max_queue_depth", 0), error=self._error,
                                  dropped=self.dropped, rejected=self.rejected,
                                  busy_ns=st.get("busy_ns", 0))
        return self._stats

    def _follow_status(self) -> None:
        proc = self._proc
        assert proc is not None and proc.stdout is not None
        for line in proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if "paths" in msg:
                self.paths = list(msg["paths"])
                self.removed = list(msg.get("removed", self.removed))
            if msg.get("error") and self._error is None:
                self._error = WriterError(msg["error"])
            if "stats" in msg:
                self._child_stats = msg["stats"]

    def __enter__(self) -> ProcessLogWriter:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _status(line: str | None) -> dict:
    """The child's first status line as a dict (an error when it said nothing usable)."""
    if line is None:
        return {"error": f"no answer from the log writer process within {START_TIMEOUT_S} s, or it exited"}
    try:
        return json.loads(line)
    except ValueError:
        return {"error": f"the log writer process said {line[:200]!r}"}


# ------------------------------------------------------------------- the child

def _say(out: IO[str], **msg: Any) -> None:
    out.write(json.dumps(jsonable(msg)) + "\n")
    out.flush()


def _child(stdin: IO[bytes], out: IO[str]) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    args = json.loads(stdin.readline())
    child.lower_priority(args.pop("sched", "normal"))
    try:
        w = TickLogWriter(**args, pace=True, encoded=True)
        w.start()
    except Exception as exc:  # noqa: BLE001 - reported to the daemon, which decides
        _say(out, error=f"cannot write the log {args.get('path')}: {exc}")
        return 2
    _say(out, started=w.path)
    paths, reported_error = 1, False
    sizes, kinds = FRAME_SIZE, FRAME_KIND          # tag -> body size, tag -> kind (of its axis)
    frames = FRAMES_KIND                           # tag -> kind of a raw frames batch (of its bus)
    read, put = stdin.read, w.write_encoded
    while True:
        tag = read(1)
        if not tag or tag not in sizes:
            break                                  # EOF (or garbage: the daemon is gone)
        body = read(sizes[tag])
        if len(body) < sizes[tag]:
            break                                  # torn last frame of a killed daemon
        if tag == _EVENT:
            (n,) = _U32.unpack(body)
            if not 8 <= n <= MAX_EVENT_BYTES + 8:
                break                              # not a frame the daemon writes: garbage
            body = read(n)
            if len(body) < n:
                break
            put(EVENT, body)
        elif tag in kinds:
            put(kinds[tag], body)
        elif tag in frames:
            (n,) = _U32.unpack(body)
            if not n <= MAX_BATCH_BYTES:
                break                              # not a frame the daemon writes: garbage
            body = read(n)
            if len(body) < n:
                break
            put(frames[tag], body)
        else:
            w.upstream_dropped += _U64.unpack(body)[0]
        if len(w.paths) != paths:
            paths = len(w.paths)
            _say(out, paths=w.paths, removed=w.removed)
        if w.error is not None and not reported_error:
            reported_error = True
            _say(out, error=repr(w.error))
    st = w.close()
    _say(out, paths=w.paths, removed=w.removed)
    if st.error is not None and not reported_error:
        _say(out, error=repr(st.error))
    _say(out, stats={"written": st.written, "bytes": st.bytes, "max_queue_depth": st.max_queue_depth,
                     "dropped": st.dropped, "upstream": w.upstream_dropped, "rejected": st.rejected,
                     "busy_ns": st.busy_ns})
    return 0


if __name__ == "__main__":
    raise SystemExit(_child(sys.stdin.buffer, sys.stdout))
