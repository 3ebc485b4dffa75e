"""Loading a log for the commands that read one (replay, compare, verify, identify): the
reader's warnings returned as notes, a file that is not a bowdend log refused, one axis of a
log of several (issue #19) picked by name.

A one-axis log (every log before #19) has the one axis ``axis0`` on the topics of
:mod:`bowdend.log.schema`; a log of several has the ``axes`` key (JSON list of names) in its
``bowdend`` metadata, each axis's channels on ``/bowdend/<name>/...`` and its controller keys in
a ``bowdend/axis/<name>`` record, which :func:`load` merges into the table's ``bowdend``
metadata so every one-axis reader of it works unchanged.
"""

from __future__ import annotations

import json
import mmap
import os
import struct
import warnings
from pathlib import Path
from typing import Any, NamedTuple

from bowdend.errors import UsageError
from bowdend.log import schema
from bowdend.log.mcaprecords import _REC_HEAD, MAGIC, OP_CHANNEL, OP_HEADER, OP_METADATA, OP_SCHEMA, _Damaged
from bowdend.log.reader import DamagedLogWarning, TickTable, TruncatedLogWarning, read_ticks
from bowdend.log.ticktable import Batches
from bowdend.log.schema import SCHEMA_NAME, TOPIC
from bowdend.log.sink import AXIS_METADATA_PREFIX, DEFAULT_AXIS, METADATA_NAME
from bowdend.log.tickdecode import _State

__all__ = ["Layout", "axes", "axis_metadata", "layout", "resolve", "load"]


class Layout(NamedTuple):
    """A log's axes: their names in order, and whether it has the per-axis topics."""

    names: list[str]
    multi: bool


def layout(path: str | os.PathLike[str]) -> Layout:
    """The axes of a log, from its head (the metadata and channel records before the first chunk:
    a cut log too). The ``axes`` metadata says; without it (a one-axis log, or that record lost)
    the ``/bowdend/<name>/tick`` channels do; else the one axis ``axis0``. UsageError for a
    crafted ``axes`` that is not a list of names, or a file that cannot be read."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size <= len(MAGIC):
                return Layout([DEFAULT_AXIS], False)
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
                st = _head(buf, size, str(p))
    except OSError as exc:
        raise UsageError(f"{p}: cannot read: {exc.strerror or exc}") from None
    main = st.metadata.get(METADATA_NAME, {})
    if "axes" in main:
        try:
            names = json.loads(main["axes"])
        except ValueError:
            names = None
        if (not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names)
                or len(set(names)) != len(names)):
            raise UsageError(f"{p}: the log's 'axes' metadata is not a list of axis names: {main['axes'][:200]!r}")
        return Layout(names, True)
    ticks = [t for t, s in st.topics.items() if s == SCHEMA_NAME]
    per_axis = [t.split("/")[2] for t in ticks
                if t.count("/") == 3 and t.startswith("/bowdend/") and t.endswith("/tick")]
    if per_axis and TOPIC not in ticks:
        return Layout(per_axis, True)
    return Layout([DEFAULT_AXIS], False)


def _head(buf: Any, size: int, path: str) -> _State:
    """Metadata, Schema and Channel records up to the first other record (the writer puts them there)."""
    st = _State(path, size, topic="")       # no tick channel: the schemas' fields are the reader's to check
    if buf[:8] != MAGIC:
        return st
    pos = 8
    handlers = {OP_METADATA: st.on_metadata, OP_SCHEMA: st.on_schema, OP_CHANNEL: st.on_channel}
    while pos + 9 <= size:
        op, ln = _REC_HEAD.unpack_from(buf, pos)
        end = pos + 9 + ln
        if end > size or (op not in handlers and op != OP_HEADER):
            break
        if op in handlers:
            try:
                handlers[op](buf, pos + 9, end)
            except (_Damaged, struct.error, ValueError, UnicodeDecodeError):
                break
        pos = end
    return st


def axes(path: str | os.PathLike[str]) -> list[str]:
    """The names of a log's axes in order; ``["axis0"]`` for a one-axis log."""
    return layout(path).names


def resolve(path: str | os.PathLike[str], axis: str | None, lay: Layout | None = None) -> tuple[str, bool]:
    """(the axis's name, multi): ``axis`` None is the first; a name the log does not have is a
    UsageError naming the ones it has."""
    lay = lay or layout(path)
    if axis is None:
        return lay.names[0], lay.multi
    if axis not in lay.names:
        raise UsageError(f"{Path(path)}: no axis {axis!r} in this log (its axes: {', '.join(lay.names)})")
    return axis, lay.multi


def axis_metadata(metadata: dict[str, dict[str, str]], name: str) -> dict[str, str]:
    """The ``bowdend`` metadata of one axis: the log's, merged with the axis's own record."""
    return {**metadata.get(METADATA_NAME, {}), **metadata.get(AXIS_METADATA_PREFIX + name, {})}


def load(path: str | Path, axis: str | None = None, batches: Batches | None = None,
         batch_ticks: int = 1 << 18) -> tuple[TickTable, list[str]]:
    """Read the ticks of one axis of a log (``axis`` None: the first); its ``bowdend`` metadata is
    the log's merged with that axis's ``bowdend/axis/<name>`` record. Reader warnings (truncation,
    damage) are returned, not raised. A missing file, a file that is not a bowdend MCAP log or an
    axis it does not have is a UsageError. ``batches``: the ticks go there as they are read and the
    table has none (:func:`~bowdend.log.reader.read_ticks`)."""
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{p}: no such file")
    name, multi = resolve(p, axis)
    topic = schema.axis_topic(TOPIC, name, multi)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            table = read_ticks(p, validate_crc=True, topic=topic, batches=batches, batch_ticks=batch_ticks)
        except (ValueError, OSError) as exc:
            reason = str(exc).removeprefix(f"{p}: ")
            raise UsageError(f"{p}: not a bowdend log ({reason})") from None
    if not table.has_tick_channel and METADATA_NAME not in table.metadata:
        found = ", ".join(f"{t} ({s or 'no schema'})" for t, s in sorted(table.topics.items())) or "none"
        raise UsageError(f"{p}: not a bowdend log: no {topic} channel of schema {SCHEMA_NAME} and no "
                         f"'{METADATA_NAME}' metadata (its channels: {found})")
    if AXIS_METADATA_PREFIX + name in table.metadata:
        table.metadata[METADATA_NAME] = axis_metadata(table.metadata, name)
    table.axis = name
    # Truncation and damage warnings first: they say how much of the log was recovered.
    first = (TruncatedLogWarning, DamagedLogWarning)
    notes = [str(w.message) for w in caught if issubclass(w.category, first)]
    notes += [str(w.message) for w in caught if not issubclass(w.category, first)]
    return table, notes
