"""`bowdend replay LOG --candump FILE`: the raw CAN frames of a log (``log.frames: true``) as a
candump ``-L`` log, so that can-utils (canplayer, log2asc, ...) and python-can's ``can.LogReader``
read what was on the bus.

One line per frame, in time order over every bus and both directions::

    (1700000000.123456) can0 123#DEADBEEF        11-bit id: 3 hex digits
    (1700000000.123789) can0 0000A001#0102       29-bit id: 8 hex digits
    (1700000000.124001) can0 701#R               remote request (R<dlc> when its dlc is not 0)
    (1700000000.124500) can0 20000004#0004000000000000   error frame: CAN_ERR_FLAG | class

The interface is the bus's name in the log (its topic ``/bowdend/can/<bus>/...``: the channel it
was opened on); the time is the frame's (the receive timestamp, or when bowdend sent it), on the
wall clock, truncated to µs as candump prints it. The file is walked chunk by chunk (no summary
needed: a log cut short by a crash is exported up to its last whole chunk); a damaged chunk
costs only its own frames, and the command then exits 4 as replay does.
"""

from __future__ import annotations

import heapq
import math
import mmap
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Iterator

from bowdend.errors import EXIT_DAMAGED, UsageError
from bowdend.log import frames as can_frames
from bowdend.log import schema
from bowdend.log.mcaprecords import (
    _REC_HEAD,
    _U16,
    MAGIC,
    OP_CHANNEL,
    OP_CHUNK,
    OP_MESSAGE,
    OP_SCHEMA,
    _chunk_records,
    _Damaged,
    _string,
)

CAN_ERR_FLAG = 0x20000000
#: Frames are emitted once they are this much older than the newest one read: within a file the
#: frames of a tick follow its records, and a received frame's timestamp may precede its drain.
REORDER_WINDOW_NS = 10_000_000_000
_MSG_HEAD = struct.Struct("<HIQQ")       # channel, sequence, log_time, publish_time
_BODY = struct.Struct("<IBBBB8s")        # a Frame after its frame_id: id, is_rtr, is_extended, is_error, dlc, data


@dataclass
class Export:
    """What an export found: frames per bus and direction, and what it could not read."""
    counts: dict[str, list[int]] = field(default_factory=dict)    # bus -> [sent, received]
    damaged_chunks: int = 0
    truncated: bool = False
    out_of_order: int = 0
    bad_frames: int = 0
    channels: int = 0               # frame channels the log has (log.frames), with or without frames

    @property
    def frames(self) -> int:
        return sum(sum(c) for c in self.counts.values())


def line(t_ns: int, bus: str, f: can_frames.Frame) -> str:
    """One candump -L line for frame ``f`` of bus ``bus`` at wall time ``t_ns``."""
    return _line(t_ns, bus, f.id, f.is_rtr, f.is_extended, f.is_error, f.dlc, f.data)


def _line(t_ns: int, bus: str, cid: int, rtr: Any, ext: Any, err: Any, dlc: int, data: bytes) -> str:
    sec, usec = divmod(t_ns // 1000, 1_000_000)
    if err:
        ident = f"{(cid & 0x1FFFFFFF) | CAN_ERR_FLAG:08X}"
    elif ext:
        ident = f"{cid & 0x1FFFFFFF:08X}"
    else:
        ident = f"{cid & 0x7FF:03X}"
    if rtr:
        body = "R" + (str(dlc) if 0 < dlc <= 8 else "")
    else:
        body = data[:min(dlc, 8)].hex().upper()
    return f"({sec}.{usec:06d}) {bus} {ident}#{body}\n"


class _Channel:
    """A frame channel: its bus, direction, and the fixed layout of bowdend's own messages on
    it (frame_id = the bus name), so most payloads are read at a fixed offset."""

    __slots__ = ("bus", "rx", "size", "prefix", "off")

    def __init__(self, topic: str) -> None:
        self.bus, _, direction = topic[len(can_frames.TOPIC_PREFIX):].rpartition("/")
        self.rx = direction != "tx"
        self.prefix = can_frames.frame_id_prefix(self.bus)
        self.off = 12 + len(self.prefix)
        self.size = self.off + _BODY.size

    def decode(self, payload: bytes) -> tuple:
        """(id, is_rtr, is_extended, is_error, dlc, data); ValueError if it is not a frame."""
        if len(payload) == self.size and payload[:4] == schema.CDR_HEADER and payload[12:self.off] == self.prefix:
            return _BODY.unpack_from(payload, self.off)
        f = can_frames.decode(payload)                  # another writer: another frame_id
        return f.id, f.is_rtr, f.is_extended, f.is_error, f.dlc, f.data


def _messages(buf: Any, size: int, ex: Export) -> Iterator[tuple[_Channel, int, bytes]]:
    """``(channel, log_time, payload)`` of every message of a frame channel, in file order."""
    schemas: dict[int, str] = {}
    channels: dict[int, _Channel | None] = {}

    def walk(mv: Any, p: int, end: int, top: bool) -> Iterator[tuple[_Channel, int, bytes]]:
        while p + 9 <= end:
            op, ln = _REC_HEAD.unpack_from(mv, p)
            body, nxt = p + 9, p + 9 + ln
            if nxt > end:
                if top:
                    ex.truncated = True
                return
            if op == OP_MESSAGE and nxt - body >= _MSG_HEAD.size:
                cid, _seq, t, _pub = _MSG_HEAD.unpack_from(mv, body)
                ch = channels.get(cid)
                if ch is not None:
                    yield ch, t, mv[body + _MSG_HEAD.size:nxt]
            elif op == OP_SCHEMA:
                try:
                    (sid,) = _U16.unpack_from(mv, body)
                    schemas[sid], _ = _string(mv, body + 2, nxt)
                except (_Damaged, struct.error):
                    pass
            elif op == OP_CHANNEL:
                try:
                    cid, sid = struct.unpack_from("<HH", mv, body)
                    topic, _ = _string(mv, body + 4, nxt)
                except (_Damaged, struct.error):
                    pass
                else:
                    if cid not in channels:
                        frame = topic.startswith(can_frames.TOPIC_PREFIX) and schemas.get(sid) == can_frames.SCHEMA_NAME
                        channels[cid] = _Channel(topic) if frame else None
                        ex.channels += frame
            elif op == OP_CHUNK and top:
                try:
                    data = _chunk_records(mv, body, nxt, True)
                except _Damaged:
                    ex.damaged_chunks += 1
                else:
                    yield from walk(data, 0, len(data), False)
            p = nxt

    yield from walk(buf, len(MAGIC), size, True)


def frames_of(path: Path, ex: Export) -> Iterator[tuple]:
    """``(log_time ns, n, bus, id, is_rtr, is_extended, is_error, dlc, data)`` of every raw frame
    of the log at ``path`` (``n``: its place in the file), in time order (ties: in the order
    they were logged). UsageError for what is not a bowdend log."""
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise UsageError(f"{path}: {exc.strerror or exc}") from None
    with f:
        size = path.stat().st_size
        if size < len(MAGIC) or f.read(len(MAGIC)) != MAGIC:
            raise UsageError(f"{path}: not an MCAP log")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            heap: list[tuple] = []
            push, pop = heapq.heappush, heapq.heappop
            n = newest = 0
            last = -1
            counts = ex.counts

            def settled(before: float) -> Iterator[tuple]:
                """The frames older than ``before`` (all: inf), oldest first; one that comes
                after a later one already written (beyond the reorder window) is counted."""
                nonlocal last
                while heap and heap[0][0] < before:
                    item = pop(heap)
                    if item[0] < last:
                        ex.out_of_order += 1
                    else:
                        last = item[0]
                    yield item
            for ch, t, payload in _messages(buf, size, ex):
                try:
                    fields = ch.decode(payload)
                except (ValueError, struct.error):
                    ex.bad_frames += 1
                    continue
                c = counts.get(ch.bus)
                if c is None:
                    c = counts[ch.bus] = [0, 0]
                c[ch.rx] += 1
                push(heap, (t, n, ch.bus, *fields))
                n += 1
                if t > newest:
                    newest = t
                yield from settled(newest - REORDER_WINDOW_NS)
            yield from settled(math.inf)


def export(path: Path, target: str) -> Export:
    """Write the log's raw frames to ``target`` ('-': standard output) as candump -L lines; the
    file is created at the first frame. UsageError for a log without frames or a file that
    cannot be written."""
    ex = Export()
    frames = frames_of(path, ex)
    first = next(frames, None)
    if first is None:
        if ex.channels:
            raise UsageError(f"{path}: the log records raw CAN frames (log.frames) but holds none")
        raise UsageError(f"{path}: no raw CAN frames in this log (record them with log.frames: true)")
    try:
        out: IO[str] = sys.stdout if target == "-" else open(target, "w", encoding="ascii", newline="\n")
    except OSError as exc:
        raise UsageError(f"--candump {target}: cannot write it: {exc.strerror or exc}") from None
    try:
        write = out.write
        write(_line(first[0], *first[2:]))
        for t, _n, *rest in frames:
            write(_line(t, *rest))
    finally:
        if out is not sys.stdout:
            out.close()
        else:
            out.flush()
    return ex


def cmd(path: Path, target: str) -> int:
    """The --candump export of ``path`` to ``target`` ('-': standard output): 0, or 4 if the
    log is damaged (what could be read is written). UsageError (exit 2) for a log without
    frames, a missing log or an output that cannot be written."""
    if not path.is_file():
        raise UsageError(f"{path}: no such log file")
    if target != "-" and Path(target).resolve() == path.resolve():
        raise UsageError(f"--candump {target}: that is the log itself")
    ex = export(path, target)
    buses = ", ".join(f"{b} ({tx} sent, {rx} received)" for b, (tx, rx) in ex.counts.items())
    note = sys.stderr if target == "-" else sys.stdout
    print(f"candump: {ex.frames} frames of {buses} written to {'standard output' if target == '-' else target}",
          file=note)
    if ex.truncated:
        print(f"note: {path.name} ends in a cut record (the writer was stopped hard): frames up to its last "
              "whole chunk", file=note)
    if ex.out_of_order:
        print(f"warning: {ex.out_of_order} frames came more than {REORDER_WINDOW_NS / 1e9:g} s after later ones "
              "and are out of time order", file=note)
    if ex.bad_frames:
        print(f"warning: {ex.bad_frames} frame messages could not be decoded and are left out", file=note)
    if ex.damaged_chunks:
        print(f"warning: {ex.damaged_chunks} damaged chunk{'s' * (ex.damaged_chunks != 1)}: their frames are "
              "missing", file=note)
        return EXIT_DAMAGED
    return 0
