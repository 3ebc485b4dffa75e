"""The per-axis writers of a log of several axes (issue #19): ``writer.axis(k)`` of the thread
writer (:class:`ThreadAxis`) and of the process writer (:class:`ProcAxis`), and the pipe's frame
tags, which carry the axis.

Each port is built once, before the loop, with what it needs precomputed (the process writer's
frame tags of its axis), so a record costs what a one-axis ``write`` costs: the same chain of
class tests, no lookup by name.

Pipe frame tag (one byte, daemon -> writer process): ``kind | axis << AXIS_SHIFT``, ``kind`` one
of :mod:`bowdend.log.sink`'s TICK 0, TENSION 1, SETPOINT 2, EVENT 3, PREVIEW 4 (3 bits), plus
DROPPED 7; events and DROPPED only with axis 0 (one channel, one counter). So an axis index
fits in the other 5 bits: at most :data:`MAX_AXES` axes through the pipe. FRAMES 5 (log.frames)
carries a bus index there instead: a batch of that bus's raw CAN frames (:mod:`bowdend.log.frames`). The tag is the
payload's kind as :meth:`~bowdend.log.sink.McapSink.write_encoded` takes it: the child routes
nothing itself.
"""

from __future__ import annotations

import struct
from typing import Any

from bowdend.log import frames as can_frames
from bowdend.log import schema
from bowdend.log.events import EventError, pack_event
from bowdend.log.sink import AXIS_SHIFT, EVENT, PREVIEW, SETPOINT, TENSION, TICK

MAX_AXES = 1 << (8 - AXIS_SHIFT)          # 32
DROPPED = 7
_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")


def tag(kind: int, axis: int = 0) -> bytes:
    """The one-byte frame tag of a payload of ``kind`` of axis ``axis``."""
    return bytes([kind | axis << AXIS_SHIFT])


_TICK_TAG, EVENT_TAG, DROPPED_TAG = tag(TICK), tag(EVENT), tag(DROPPED)
_BODY_SIZE = {TICK: schema.PAYLOAD_SIZE, TENSION: schema.TENSION_PAYLOAD_SIZE, PREVIEW: schema.PREVIEW_PAYLOAD_SIZE,
              SETPOINT: schema.SETPOINT_PAYLOAD_SIZE}
#: Frame tag -> the kind handed to write_encoded, for the fixed-size payloads of every axis.
FRAME_KIND: dict[bytes, int] = {tag(k, a): k | a << AXIS_SHIFT for a in range(MAX_AXES) for k in _BODY_SIZE}
#: Frame tag -> the kind of a batch of raw CAN frames of bus b (log.frames): ``FRAMES | b << AXIS_SHIFT``.
FRAMES_KIND: dict[bytes, int] = {tag(can_frames.FRAMES, b): can_frames.FRAMES | b << AXIS_SHIFT
                                 for b in range(can_frames.MAX_BUSES)}
#: Frame tag -> bytes that follow it (an event's and a frames batch's: its u32 length; then that many).
FRAME_SIZE: dict[bytes, int] = {**{t: _BODY_SIZE[k & 7] for t, k in FRAME_KIND.items()},
                                **{t: _U32.size for t in FRAMES_KIND}, EVENT_TAG: _U32.size, DROPPED_TAG: _U64.size}

# What packing a record raises for a field out of range or of the wrong type: counted, skipped.
UNPACKABLE = (struct.error, TypeError, ValueError, IndexError, OverflowError, AttributeError)
_Tick, _Tension, _Setpoint, _Event = schema.TickRecord, schema.TensionRecord, schema.SetpointRecord, schema.EventRecord
_Preview = schema.PreviewRecord
_encode, _encode_tension, _encode_preview, _encode_setpoint = (
    schema.encode, schema.encode_tension, schema.encode_preview, schema.encode_setpoint)


class ThreadAxis:
    """``TickLogWriter.axis(k)`` for k > 0: queues ``(tick, t_ns, record, k)`` (sink.routed), so the
    writer thread's pacing and rotation read a tick and t_ns where they read a record's."""

    __slots__ = ("_w", "_k", "_q", "_max")

    def __init__(self, w: Any, k: int) -> None:
        self._w = w
        self._k = k
        self._q = w._q            # the writer's queue and bound, fixed for its life
        self._max = w.max_queue

    def write(self, rec: Any) -> None:
        """Queue one record of this axis: ``TickLogWriter.write``'s contract."""
        q = self._q
        if self._w._accepting and len(q) < self._max:
            try:
                q.append((rec[0], rec[1], rec, self._k))
            except Exception:  # noqa: BLE001 - not a record: the sink counts it as rejected
                q.append((None, None, rec, self._k))
        else:
            self._w._dropped_loop += 1


class ProcAxis:
    """``ProcessLogWriter.axis(k)`` (axis 0's is its ``write``): packs a record behind its axis's
    tag into the writer's batch. A channel the axis does not log has no tag (None): refused."""

    __slots__ = ("_w", "tick", "tension", "preview", "setpoint")

    def __init__(self, w: Any, k: int, channels: schema.AxisChannels) -> None:
        if not 0 <= k < MAX_AXES:
            raise ValueError(f"the log writer process takes at most {MAX_AXES} axes, got axis {k}")
        self._w = w
        self.tick = tag(TICK, k)
        self.tension = tag(TENSION, k) if channels.tension else None
        self.preview = tag(PREVIEW, k) if channels.preview else None
        self.setpoint = tag(SETPOINT, k) if channels.setpoints else None

    def write(self, rec: Any) -> None:
        """Pack one record; at the first record of a new tick (another t_ns) the batch goes to the
        pipe once it holds BATCH records or an event: a pipe write holds whole ticks, so the child
        never starts a new part in the middle of one. Never blocks, never raises: a record that
        cannot be packed is counted as rejected."""
        w = self._w
        if w._fd is None:
            w._dropped_here += 1
            return
        cls = rec.__class__
        t_ns = rec[1] if isinstance(rec, tuple) and len(rec) > 1 else None
        if w._n_pending and t_ns != w._pending_t and (w._n_pending >= w.batch or w._urgent):
            w._flush()
        w._pending_t = t_ns
        try:
            if cls is _Tick:
                data = self.tick + _encode(rec)
            elif cls is _Setpoint and self.setpoint is not None:
                data = self.setpoint + _encode_setpoint(rec)
            elif cls is _Event:
                body = pack_event(rec)
                data = EVENT_TAG + _U32.pack(len(body)) + body
            elif cls is _Preview and self.preview is not None:
                data = self.preview + _encode_preview(rec)
            elif cls is _Tension and self.tension is not None:
                data = self.tension + _encode_tension(rec)
            else:
                raise TypeError(f"no channel for a {cls.__name__} in this log")
        except (EventError, *UNPACKABLE):
            w._rejected_here += 1
            return
        w._pending += data
        w._n_pending += 1
        if cls is _Event:
            w._urgent = True        # on its way at the next tick's first record


class ThreadFrames:
    """``TickLogWriter.frame_port(b)``: queues bus b's frames of a tick as one FrameBatch."""

    __slots__ = ("_w", "_b", "_q", "_max")

    def __init__(self, w: Any, b: int) -> None:
        self._w, self._b, self._q, self._max = w, b, w._q, w.max_queue

    def write(self, tick: int, t_ns: int, rx: list, tx: list) -> None:
        """Pack what bus b received (``rx``) and sent (``tx``: (monotonic ns, frame)) since the
        last call; never blocks, never raises (what cannot be packed is counted as rejected)."""
        w = self._w
        if not (w._accepting and len(self._q) < self._max):
            w._dropped_loop += 1
            return
        try:
            self._q.append(can_frames.FrameBatch(tick, t_ns, self._b, can_frames.pack(tick, t_ns, rx, tx)))
        except UNPACKABLE:
            w._rejected_loop += 1


class ProcFrames:
    """``ProcessLogWriter.frame_port(b)``: packs bus b's frames of a tick behind its tag and
    length into the writer's batch, as :meth:`ProcAxis.write` packs a record."""

    __slots__ = ("_w", "_tag")

    def __init__(self, w: Any, b: int) -> None:
        if not 0 <= b < can_frames.MAX_BUSES:
            raise ValueError(f"the log writer process records at most {can_frames.MAX_BUSES} buses, got bus {b}")
        self._w = w
        self._tag = tag(can_frames.FRAMES, b)

    def write(self, tick: int, t_ns: int, rx: list, tx: list) -> None:
        """ThreadFrames.write's contract; a batch counts as one record of the pipe's batch."""
        w = self._w
        if w._fd is None:
            w._dropped_here += 1
            return
        if w._n_pending and t_ns != w._pending_t and (w._n_pending >= w.batch or w._urgent):
            w._flush()
        w._pending_t = t_ns
        try:
            body = can_frames.pack(tick, t_ns, rx, tx)
        except UNPACKABLE:
            w._rejected_here += 1
            return
        w._pending += self._tag + _U32.pack(len(body)) + body
        w._n_pending += 1
