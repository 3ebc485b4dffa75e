"""Reading the log's channels other than /bowdend/tick: /bowdend/tension, /bowdend/preview,
/bowdend/setpoint_in and /bowdend/event (in a log of several axes, the first three per axis:
``axis=`` a name, :mod:`bowdend.log.load`).

These are small and optional, so they go through the ``mcap`` library's own reader
rather than bowdend's chunk reader, which is built for the tick channel's speed.
A file cut short by a crash yields what was complete.

Each reader takes one file or a sequence of files (a rotated run's parts, ``run.mcap``,
``run-0001.mcap``, ... in that order): the rows of all of them, in that order. A message
that does not decode is skipped (a log is never refused for a damaged side channel).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from bowdend.errors import UsageError
from bowdend.log import load, schema
from bowdend.log.events import decode_event

# What mcap's StreamReader raises where a file ends early or is damaged is not one class: a
# record cut short (struct.error), a bad opcode or magic (McapError), EOFError, a chunk that does
# not decompress (zstandard's and lz4's own errors), ... Any of them ends the walk there.
_CUT_SHORT = Exception

Paths = str | os.PathLike[str] | Sequence[str | os.PathLike[str]]


def _files(paths: Paths) -> list[Path]:
    if isinstance(paths, (str, os.PathLike)):
        return [Path(paths)]
    return [Path(p) for p in paths]


def _messages(path: Path, topic: str, schema_name: str, decode: Callable[[bytes], Any]) -> list[Any]:
    """The decoded messages of channel ``topic`` (of schema ``schema_name``) of one file, in file order."""
    out: list[Any] = []
    channels: set[int] = set()
    schemas: dict[int, str] = {}
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    if rec.topic == topic and schemas.get(rec.schema_id) == schema_name:
                        channels.add(rec.id)
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    try:
                        out.append(decode(rec.data))
                    except ValueError:
                        pass    # one bad message: skipped
        except _CUT_SHORT:
            pass            # truncated (crash) or damaged tail: keep the complete records
    return out


def _rows(paths: Paths, topic: str, schema_name: str, decode: Callable[[bytes], Any], dtype: np.dtype) -> np.ndarray:
    rows = [tuple(r) for p in _files(paths) for r in _messages(p, topic, schema_name, decode)]
    return np.array(rows, dtype=dtype)


def _topic(paths: Paths, topic: str, axis: str | None) -> str:
    """``topic`` of ``axis`` (None: the first) in the log's layout (its first file's); a name it
    does not have is a UsageError. A one-axis log asked for no axis: the topic, unread."""
    files = _files(paths)
    if not files:
        return topic
    try:
        lay = load.layout(files[0])
    except UsageError:
        if axis is None:
            return topic        # unreadable: the reader says so as it always did
        raise
    if axis is None and not lay.multi:
        return topic
    name, multi = load.resolve(files[0], axis, lay)
    return schema.axis_topic(topic, name, multi)


def read_tension(path: Paths, axis: str | None = None) -> np.ndarray:
    """The /bowdend/tension rows of ``axis`` (None: the first; structured array of
    ``schema.TENSION_DTYPE``, in file order); empty when the axis has no tension channel."""
    return _rows(path, _topic(path, schema.TENSION_TOPIC, axis), schema.TENSION_SCHEMA_NAME, schema.decode_tension,
                 schema.TENSION_DTYPE)


def read_preview(path: Paths, axis: str | None = None) -> np.ndarray:
    """The /bowdend/preview rows of ``axis`` (None: the first), the controller's delay estimate per
    tick (structured array of ``schema.PREVIEW_DTYPE``, in file order); empty when it has none."""
    return _rows(path, _topic(path, schema.PREVIEW_TOPIC, axis), schema.PREVIEW_SCHEMA_NAME, schema.decode_preview,
                 schema.PREVIEW_DTYPE)


def read_setpoints(path: Paths, axis: str | None = None) -> np.ndarray:
    """The /bowdend/setpoint_in rows of ``axis`` (None: the first), the setpoints as they arrived
    (structured array of ``schema.SETPOINT_DTYPE``, in arrival order); empty when it took none."""
    return _rows(path, _topic(path, schema.SETPOINT_TOPIC, axis), schema.SETPOINT_SCHEMA_NAME,
                 schema.decode_setpoint, schema.SETPOINT_DTYPE)


def read_events(path: Paths) -> list[schema.EventRecord]:
    """The /bowdend/event records, in the order they happened (values as JSON gives them back:
    tuples are lists, an infinite float is ``"inf"``); empty for a log without events."""
    return [e for p in _files(path) for e in _messages(p, schema.EVENT_TOPIC, schema.EVENT_SCHEMA_NAME, decode_event)]


def has_channel(path: str | os.PathLike[str], topic: str) -> bool:
    """Whether the file defines a channel on ``topic`` (read from the start: a crashed log too)."""
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Channel) and rec.topic == topic:
                    return True
                if isinstance(rec, Message):
                    return False       # the writer defines every channel before the first message
        except _CUT_SHORT:
            pass
    return False
