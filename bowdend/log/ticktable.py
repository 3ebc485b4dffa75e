"""The result of reading a tick log (:class:`TickTable`), the warnings the reader gives, and the
growable column store the reader fills while it walks the file."""

from __future__ import annotations

from typing import Callable, Iterator

import numpy as np

from bowdend.log import schema
from bowdend.log.integrity import Damage


class TruncatedLogWarning(UserWarning):
    """The log has no footer (writer killed / disk full); ticks up to the cut were read."""


class DamagedLogWarning(UserWarning):
    """A chunk could not be decoded (bad compression / CRC) and was skipped."""


class TickTable:
    """Columns of a tick log.

    ``table["joint_position"]`` (or ``table.joint_position``) is a 1-D numpy array;
    ``len(table)`` is the number of ticks; ``table.keys()`` are the field names in
    :data:`~bowdend.log.schema.FIELDS` order.  ``log_time`` holds the MCAP log_time
    (wall-clock ns) of each tick.
    """

    def __init__(
        self,
        columns: dict[str, np.ndarray],
        log_time: np.ndarray,
        *,
        metadata: dict[str, dict[str, str]],
        truncated: bool,
        recovered_ticks: int,
        damaged_chunks: int = 0,
        path: str = "",
        damage: list[Damage] | None = None,
        topics: dict[str, str] | None = None,
        has_tick_channel: bool = True,
        data_crc_ok: bool | None = None,
        topic: str = schema.TOPIC,
        axis: str = "axis0",
    ) -> None:
        self.columns = columns
        self.log_time = log_time
        self.metadata = metadata
        self.truncated = truncated
        self.recovered_ticks = recovered_ticks
        self.damaged_chunks = damaged_chunks
        self.path = path
        self.damage: list[Damage] = list(damage or [])       # what was lost, in file order
        self.topics: dict[str, str] = dict(topics or {})     # every channel's topic -> schema name
        self.has_tick_channel = has_tick_channel             # a channel on ``topic`` of the tick schema was defined
        self.topic = topic                                   # the tick channel read (/bowdend/<axis>/tick: issue #19)
        self.axis = axis                                     # its axis's name (bowdend.log.load sets it)
        self.data_crc_ok = data_crc_ok                       # DataEnd's CRC checked (None: none stored / not asked)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __getattr__(self, name: str) -> np.ndarray:
        columns = self.__dict__.get("columns")
        if columns is not None and name in columns:
            return columns[name]
        raise AttributeError(name)

    def __contains__(self, name: object) -> bool:
        return name in self.columns

    def __iter__(self) -> Iterator[str]:
        return iter(self.columns)

    def __len__(self) -> int:
        return self.recovered_ticks

    def keys(self) -> list[str]:
        return list(self.columns)

    def items(self) -> list[tuple[str, np.ndarray]]:
        return list(self.columns.items())

    def row(self, i: int) -> schema.TickRecord:
        """Tick ``i`` as a :class:`~bowdend.log.schema.TickRecord` (Python scalars)."""
        return schema.TickRecord._make(self.columns[n][i].item() for n in schema.FIELD_NAMES)

    def to_structured(self) -> np.ndarray:
        """All ticks as one packed structured array of :data:`~bowdend.log.schema.DTYPE`."""
        out = np.empty(self.recovered_ticks, dtype=schema.DTYPE)
        for name in schema.FIELD_NAMES:
            out[name] = self.columns[name]
        return out

    def __repr__(self) -> str:
        return (
            f"TickTable({self.recovered_ticks} ticks, truncated={self.truncated}, "
            f"metadata={list(self.metadata)}, path={self.path!r})"
        )


#: ``batches(columns, log_time, metadata)``: the reader hands a consumer ticks as it reads them
#: (with the log's metadata records, all read by then).
Batches = Callable[[dict[str, np.ndarray], np.ndarray, dict[str, dict[str, str]]], None]
#: What the column store calls: a batch's columns and log times.
_Hand = Callable[[dict[str, np.ndarray], np.ndarray], None]


class _Columns:
    """Growable column store; capacity grows from an estimate of the final count."""

    _NAMES = ("_log_time",) + schema.FIELD_NAMES

    def __init__(self) -> None:
        self.n = 0
        self.cap = 0
        self.cols: dict[str, np.ndarray] = {}

    @property
    def total(self) -> int:
        return self.n

    def reserve(self, need: int, estimate: int) -> None:
        if need <= self.cap:
            return
        cap = max(need, estimate, int(self.cap * 1.5), 4096)
        for name in self._NAMES:
            dt = np.dtype("<u8") if name == "_log_time" else schema.field_dtype(schema.DTYPE, name)
            new = np.empty(cap, dtype=dt.newbyteorder("="))
            if self.n:
                new[: self.n] = self.cols[name][: self.n]
            self.cols[name] = new
        self.cap = cap

    def append(self, arr: np.ndarray, log_time: np.ndarray, estimate: int) -> None:
        k = len(arr)
        if not k:
            return
        self.reserve(self.n + k, estimate)
        a, b = self.n, self.n + k
        cols = self.cols
        cols["_log_time"][a:b] = log_time
        for name in schema.FIELD_NAMES:
            cols[name][a:b] = arr[name]
        self.n = b

    def hand_over(self) -> None:
        """Nothing: this store keeps every row (see :class:`_Batches`)."""

    def finish(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        if not self.cols:
            self.reserve(1, 1)
        n = self.n
        out = {}
        for name, c in self.cols.items():
            # Trim; copy only when the over-allocation is significant.
            out[name] = c[:n].copy() if len(c) - n > max(n // 16, 1 << 16) else c[:n]
        log_time = out.pop("_log_time")
        return out, log_time


class _Batches(_Columns):
    """The store of a reader that hands its ticks over (``batches``): every ``batch`` rows (or a
    chunk more) go to the consumer in file order and the store starts again empty, so a consumer
    (the Parquet export) works on one part of a log while the next is read and a log of any
    length costs a batch of memory. ``n``: rows held; ``total``: every row appended."""

    def __init__(self, hand: _Hand, batch: int) -> None:
        super().__init__()
        self.handed = 0
        self.hand, self.batch = hand, max(1, batch)

    @property
    def total(self) -> int:
        return self.handed + self.n

    def reserve(self, need: int, estimate: int) -> None:
        # A batch and a chunk's slack: no growth copy, and none to trim it.
        super().reserve(need, self.batch + (1 << 16))

    def append(self, arr: np.ndarray, log_time: np.ndarray, estimate: int) -> None:
        super().append(arr, log_time, estimate)
        if self.n >= self.batch:
            self.hand_over()

    def hand_over(self) -> None:
        """Give the rows held to the consumer (none: nothing); the next rows go to new arrays,
        since the consumer keeps these."""
        if not self.n:
            return
        columns, log_time = self.finish()
        self.handed += self.n
        self.n, self.cap, self.cols = 0, 0, {}
        self.hand(columns, log_time)
