"""`bowdend replay LOG|DIR --parquet OUT`: tick logs as Parquet, for the engines a lab takes a
fleet of runs into once they outgrow one machine (pandas, Polars, DuckDB, Spark; recipes in
docs/parquet.md). MCAP stays the format the daemon writes (append-only, crash-safe, Foxglove);
Parquet is the columnar copy those engines read and filter without bowdend.

    LOG.mcap --parquet OUT.parquet   one file: every axis of the log (``--axis`` one), a ``log``
                                     column naming the run
    DIR --parquet OUT/               a dataset partitioned by log, hive style:
                                     ``OUT/log=<run>/part-NNNN.parquet``, one file per MCAP part
                                     (a rotated run's ``run.mcap``, ``run-0001.mcap``, … all go into
                                     ``log=run``); the ``log`` column is the partition key

Columns, in this order: ``log`` (one file only), ``axis``, the tick schema
(``bowdend.log.schema.FIELDS``, same names and types: uint64 ``tick`` … uint8 ``phase``),
``log_time`` (the MCAP log time, wall clock, as timestamp[us, UTC]: Spark reads µs timestamps
and not ns ones without a legacy flag; the exact ns is ``t_ns`` + ``wall_minus_monotonic_ns`` of
the ``bowdend/clock`` record), then the log's metadata as columns: ``version``,
``controller_mode`` (the axis's; older logs: the mode in their ``controller`` JSON) and
``period_s`` (s). The text columns are dictionary-encoded (a constant column costs a few bytes
a row group). Every metadata record of
the log (the config text, the controller's parameters, the clock offsets) is in the file's
key-value metadata under ``bowdend.metadata`` (JSON: record name -> {key: value}), the source
file under ``bowdend.source``.

Exit codes: 0 written; 1 a log in the folder could not be read (the others are written);
2 usage error (pyarrow missing, no such log, an option that does not export); 4 a log is damaged
(what could be read is written, as replay reports it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import urllib.parse
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from bowdend.errors import EXIT_DAMAGED, UsageError
from bowdend.log.reader import TickTable
from bowdend.log.schema import FIELDS
from bowdend.log.sink import AXIS_METADATA_PREFIX, METADATA_NAME

#: File key-value metadata keys.
META_KEY = "bowdend.metadata"
SOURCE_KEY = "bowdend.source"
COMPRESSION = "zstd"
#: Ticks per row group: a batch the writer thread writes while the reader reads the next one.
ROW_GROUP = 1 << 17
#: Options that analyse or plot: --parquet exports and does nothing else.
_NOT_WITH = (("compare", "--compare"), ("plot", "--plot"), ("csv", "--csv"), ("verify", "--verify"),
             ("set", "--set"), ("plant", "--plant"), ("json", "--json"), ("window", "--window"),
             ("candump", "--candump"))
_PART = re.compile(r"^(?P<root>.*)-(?P<n>\d{4})$")


def require_pyarrow() -> tuple[Any, Any]:
    """(pyarrow, pyarrow.parquet), or the one-line install hint as a UsageError (exit 2)."""
    from bowdend.extras import require
    return require("pyarrow", "parquet", "--parquet"), require("pyarrow.parquet", "parquet", "--parquet")


@dataclass
class Written:
    """What one export wrote (one line of the command's output)."""

    path: Path
    source: list[str]
    ticks: int = 0
    axes: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    damaged: bool = False


# --- one log -> one arrow table ---------------------------------------------------------------

def _const(pa: Any, value: str | None, n: int) -> Any:
    """A dictionary-encoded column holding ``value`` (None: null) on every row."""
    typ = pa.dictionary(pa.int32(), pa.string())
    if value is None:
        return pa.nulls(n, type=typ)
    return pa.DictionaryArray.from_arrays(pa.array(np.zeros(n, dtype=np.int32)), pa.array([value], pa.string()))


def _period(meta: dict[str, str], columns: list[dict[str, np.ndarray]]) -> float | None:
    """The loop period (:func:`bowdend.log.metadata.period_from`, the ticks' ends taken from the
    batches ``columns``); None if it is no period (a logged "0" or "nan")."""
    from bowdend.log.metadata import period_from
    ticks = [c for c in columns if len(c["tick"])]
    ends = None
    if ticks and (len(ticks) > 1 or len(ticks[0]["tick"]) > 1):
        first, last = ticks[0], ticks[-1]
        ends = (int(first["t_ns"][0]), int(last["t_ns"][-1]), int(first["tick"][0]), int(last["tick"][-1]))
    p = period_from(meta, ends)
    return p if math.isfinite(p) and p > 0 else None


def _mode(meta: dict[str, str]) -> str | None:
    from bowdend.log.metadata import mode_of
    mode = mode_of(meta)
    return mode if isinstance(mode, str) else None


def schema(pa: Any, with_log: bool) -> Any:
    """The Arrow schema of an export (``with_log``: the one-file form with its ``log`` column)."""
    text = pa.dictionary(pa.int32(), pa.string())
    cols = [("log", text)] if with_log else []
    cols += [("axis", text)] + [(name, getattr(pa, typ)()) for name, typ in FIELDS]
    cols += [("log_time", pa.timestamp("us", tz="UTC")), ("version", text), ("controller_mode", text),
             ("period_s", pa.float64())]
    return pa.schema(cols)


def arrow_batch(pa: Any, columns: dict[str, np.ndarray], log_time: np.ndarray, log: str | None, axis: str,
                meta: dict[str, str], period: float | None) -> Any:
    """Ticks of one axis as an Arrow table of :func:`schema` (numeric columns not copied)."""
    n = len(log_time)
    arrays = [_const(pa, log, n)] if log is not None else []
    arrays.append(_const(pa, axis, n))
    for name, typ in FIELDS:
        arrays.append(pa.array(columns[name], type=getattr(pa, typ)()))
    arrays.append(pa.array(log_time.view(np.int64) // 1000, type=pa.timestamp("us", tz="UTC")))
    arrays.append(_const(pa, meta.get("version"), n))
    arrays.append(_const(pa, _mode(meta), n))
    arrays.append(pa.nulls(n, pa.float64()) if period is None else pa.array(np.full(n, period)))
    return pa.Table.from_arrays(arrays, schema=schema(pa, log is not None))


def file_metadata(metadata: dict[str, dict[str, str]], source: str) -> dict[str, str]:
    """The log's metadata records as the file's key-value metadata. A log of several axes has
    each axis's controller keys in its ``bowdend/axis/<name>`` record; a table ``load`` returns has
    the first axis's merged into ``bowdend``, which is undone here so the record is the log's own."""
    from bowdend.log.metadata import AXIS_KEYS
    records = {k: dict(v) for k, v in metadata.items()}
    if any(k.startswith(AXIS_METADATA_PREFIX) for k in records) and METADATA_NAME in records:
        records[METADATA_NAME] = {k: v for k, v in records[METADATA_NAME].items() if k not in AXIS_KEYS}
    return {META_KEY: json.dumps(records, sort_keys=True), SOURCE_KEY: source}


def write_options(names: list[str]) -> dict[str, Any]:
    """Parquet writer options: zstd; dictionary (RLE) encoding for the text columns and the
    few-valued ``flags``/``phase``, byte-stream-split for the floats and delta encoding for the
    monotonic integers. On a 1 M-tick log that writes ~3x faster than zstd's defaults and ~20 %
    smaller (tests/bench/bench_parquet.py); pandas, Polars, DuckDB and Spark read all three."""
    kinds = dict(FIELDS)
    encoding = {n: "BYTE_STREAM_SPLIT" for n in names if kinds.get(n) == "float64"}
    encoding |= {n: "DELTA_BINARY_PACKED" for n in ("tick", "t_ns", "log_time") if n in names}
    dictionary = [n for n in names if n in ("log", "axis", "version", "controller_mode", "flags", "phase")]
    return {"version": "2.6", "compression": COMPRESSION, "use_dictionary": dictionary,
            "column_encoding": encoding, "write_statistics": True}


class _Stream:
    """One Parquet file written while its log is read. Each batch of ticks the reader hands over
    becomes a row group, written on the writer thread (pyarrow releases the GIL) while the next
    batch is read, so an export takes about as long as the read alone and holds two batches of
    memory, whatever the log's length. A log without ``period_s`` metadata (older logs) keeps an
    axis's batches until its last tick is read: that column is the whole axis's period. The file is
    a hidden temporary one (the engines' globs and pyarrow's dataset discovery skip it) renamed
    into place when complete; on any failure it is removed."""

    def __init__(self, pa: Any, pq: Any, pool: ThreadPoolExecutor, dest: Path, log: str | None) -> None:
        self.pa, self.pq, self.pool, self.dest, self.log = pa, pq, pool, dest, log
        self.tmp = dest.with_name(f".{dest.name}.tmp")
        self.writer: Any = None
        self.pending: Future[None] | None = None
        self.axis = ""
        self.held: list[tuple[dict[str, np.ndarray], np.ndarray]] = []
        self.meta: dict[str, str] = {}               # the axis's ``bowdend`` metadata
        self.raw: dict[str, dict[str, str]] = {}     # every metadata record, as the log has them
        self.source = ""

    def read(self, path: Path, axis: str | None) -> tuple[list[TickTable], list[str]]:
        """Every axis of ``path`` (or the one ``axis`` names) into the file, in the log's order."""
        from bowdend.analysis.axes import names
        from bowdend.log.load import load
        tables, notes = [], []
        self.source = str(path)
        for name in names(path, axis):
            self.axis, self.held = name, []
            table, n = load(path, axis=name, batches=self.batch, batch_ticks=ROW_GROUP)
            if self.held:
                period = _period(self.meta, [c for c, _ in self.held])
                for columns, log_time in self.held:
                    self._put(arrow_batch(self.pa, columns, log_time, self.log, name, self.meta, period))
                self.held = []
            tables.append(table)
            notes += [w for w in n if w not in notes]
        return tables, notes

    def batch(self, columns: dict[str, np.ndarray], log_time: np.ndarray, metadata: dict[str, dict[str, str]]) -> None:
        from bowdend.log.load import axis_metadata
        from bowdend.log.metadata import logged_period
        self.raw, self.meta = metadata, axis_metadata(metadata, self.axis)
        if logged_period(self.meta) is None or self.held:      # the period is the ticks': wait for the last
            self.held.append((columns, log_time))
            return
        self._put(arrow_batch(self.pa, columns, log_time, self.log, self.axis, self.meta,
                              _period(self.meta, [columns])))

    def _open(self, metadata: dict[str, dict[str, str]], source: str) -> None:
        """The writer, its schema carrying the log's metadata (pyarrow reads it back from there)."""
        sch = schema(self.pa, self.log is not None).with_metadata(file_metadata(metadata, source))
        self.writer = self.pq.ParquetWriter(self.tmp, sch, **write_options(sch.names))

    def _put(self, table: Any) -> None:
        # Called from inside the reader: a write error must not pass for a read error there.
        try:
            if self.writer is None:
                self._open(self.raw, self.source)
            if self.pending is not None:
                self.pending.result()
        except Exception as exc:        # noqa: BLE001 - pyarrow raises OSError, ArrowInvalid (a ValueError), ...
            raise _cannot_write(self.dest, exc) from None
        self.pending = self.pool.submit(self.writer.write_table, table)

    def finish(self, tables: list[TickTable], source: str) -> None:
        """Queue the file's end on the writer thread, after its last row group: the footer with
        the log's metadata, the rename into place. :meth:`settle` waits for it."""
        if self.writer is None:         # no tick at all: an empty file of the schema
            self._open(tables[0].metadata if tables else {}, source)
        self.pending = self.pool.submit(self._close, self.pending)

    def _close(self, last: Future[None] | None) -> None:
        if last is not None:
            last.result()               # the last row group's failure is the file's (done: one thread, in order)
        self.writer.close()
        os.replace(self.tmp, self.dest)

    def settle(self) -> None:
        """The file in place; a write that failed is a UsageError and leaves no file."""
        try:
            if self.pending is not None:
                self.pending.result()
        except Exception as exc:        # noqa: BLE001 - as in _put
            self.abort()
            raise _cannot_write(self.dest, exc) from None
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        try:
            if self.pending is not None:
                self.pending.exception()
            if self.writer is not None:
                self.writer.close()
        except Exception:        # noqa: BLE001 - the file is being thrown away
            pass
        self.tmp.unlink(missing_ok=True)


def _cannot_write(dest: Path, exc: Exception) -> UsageError:
    """What a failed write says: an OSError its strerror, anything else (pyarrow's) its type too."""
    why = str(exc.strerror or exc) if isinstance(exc, OSError) else f"{type(exc).__name__}: {exc}"
    return UsageError(f"{dest}: cannot write: {why}")


def _export(pa: Any, pq: Any, pool: ThreadPoolExecutor, path: Path, dest: Path, log: str | None,
            axis: str | None) -> tuple[_Stream, list[TickTable], list[str]]:
    """One log read into a Parquet file whose end is still queued (``settle()`` it): the stream,
    the log's tables and notes. A failure leaves no file."""
    stream = _Stream(pa, pq, pool, dest, log)
    try:
        tables, notes = stream.read(path, axis)
        stream.finish(tables, str(path))
    except OSError as exc:
        stream.abort()
        raise _cannot_write(dest, exc) from None
    except BaseException:
        stream.abort()
        raise
    return stream, tables, notes


def _damaged(tables: Iterable[TickTable]) -> bool:
    return any(t.damaged_chunks or t.data_crc_ok is False for t in tables)


def export_log(path: Path, out: Path, axis: str | None = None) -> Written:
    """One log (every axis, or ``axis``) as one Parquet file at ``out``."""
    pa, pq = require_pyarrow()
    if not path.is_file():
        raise UsageError(f"{path}: no such file")
    if out.is_dir():
        raise UsageError(f"--parquet {out}: a folder; one log goes to a file (OUT.parquet), a folder of logs to a "
                         "folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(1, thread_name_prefix="parquet-write") as pool:
        stream, tables, notes = _export(pa, pq, pool, path, out, log_name(path), axis)
        stream.settle()
    return Written(out, [str(path)], sum(len(t) for t in tables), [t.axis for t in tables], notes, _damaged(tables))


# --- a folder of logs -> a dataset partitioned by log ----------------------------------------

def log_name(path: Path) -> str:
    """The run a log file belongs to: its stem, less a rotated part's ``-NNNN`` when the run's
    first file is beside it (``run-0002.mcap`` -> ``run`` if ``run.mcap`` exists)."""
    m = _PART.match(path.stem)
    if m and path.with_name(m["root"] + path.suffix).is_file():
        return m["root"]
    return path.stem


def runs(folder: Path) -> dict[str, list[tuple[int, Path]]]:
    """The ``*.mcap`` files of a folder by run, each run's parts in order (part 0 the first file)."""
    out: dict[str, list[tuple[int, Path]]] = {}
    for p in sorted(folder.glob("*.mcap")):
        if not p.is_file():
            continue
        run = log_name(p)
        index = int(p.stem[len(run) + 1:]) if run != p.stem else 0
        out.setdefault(run, []).append((index, p))
    return {run: sorted(parts) for run, parts in sorted(out.items())}


def partition(out: Path, run: str) -> Path:
    """``OUT/log=<run>``, the run's name URI-escaped as hive partitioning reads it back."""
    return out / f"log={urllib.parse.quote(run, safe='')}"


def export_dir(folder: Path, out: Path, axis: str | None = None) -> tuple[list[Written], list[str], int]:
    """Every run of a folder into the dataset at ``out``: (what was written, the errors, the exit
    code). A run's partition is replaced whole; other partitions in ``out`` are left as they are,
    so a folder exported again adds its new runs. Each log streams as :class:`_Stream` says, on one
    writer thread: a few batches of ticks in memory at most."""
    pa, pq = require_pyarrow()
    if out.exists() and not out.is_dir():
        raise UsageError(f"--parquet {out}: a file; a folder of logs goes to a folder (a dataset partitioned by log)")
    found = runs(folder)
    if not found:
        raise UsageError(f"{folder}: no *.mcap files in this folder")
    written: list[Written] = []
    errors: list[str] = []
    code = 0
    kept: list[tuple[Path, set[str]]] = []
    last: tuple[_Stream, Written] | None = None

    def settle() -> None:        # the file before this one: in place, or its failure reported
        nonlocal code
        if last is None:
            return
        stream, w = last
        try:
            stream.settle()
        except UsageError as exc:       # not written: an earlier export's part of that name stays
            written.remove(w)
            errors.append(str(exc))
            code = max(code, 1)
            return
        if w.damaged:
            code = max(code, EXIT_DAMAGED)

    with ThreadPoolExecutor(1, thread_name_prefix="parquet-write") as pool:
        for run, parts in found.items():
            dest = partition(out, run)
            keep: set[str] = set()
            kept.append((dest, keep))
            for index, path in parts:
                target = dest / f"part-{index:04d}.parquet"
                dest.mkdir(parents=True, exist_ok=True)
                try:
                    stream, tables, notes = _export(pa, pq, pool, path, target, None, axis)
                except UsageError as exc:
                    errors.append(str(exc))
                    code = max(code, 1)
                    continue
                finally:
                    settle()         # while this log was read, the last one's end was written
                    last = None
                keep.add(target.name)
                w = Written(target, [str(path)], sum(len(t) for t in tables), [t.axis for t in tables], notes,
                            _damaged(tables))
                written.append(w)
                last = stream, w
        settle()
    for dest, keep in kept:      # every new file is in place: the parts of an earlier export not written now go
        for old in dest.glob("part-*.parquet"):
            if old.name not in keep:
                old.unlink()
        if dest.is_dir() and not any(dest.iterdir()):
            dest.rmdir()
    return written, errors, code


# --- the command ------------------------------------------------------------------------------

def _line(w: Written) -> str:
    axes = "" if w.axes == ["axis0"] else f", axes {', '.join(w.axes)}"
    return f"wrote {w.path}: {w.ticks} ticks{axes} (from {', '.join(w.source)})"


def cmd(args: argparse.Namespace) -> int:
    """``bowdend replay LOG|DIR --parquet OUT``: export, say where, and nothing else."""
    given = [flag for attr, flag in _NOT_WITH if getattr(args, attr, None) not in (None, False, [], ())]
    if given:
        raise UsageError(f"--parquet exports only; it does not combine with {', '.join(given)}")
    if not args.path:
        raise UsageError("--parquet needs a log FILE or DIR: bowdend replay LOG|DIR --parquet OUT")
    require_pyarrow()
    target, out = Path(args.path), Path(args.parquet)
    axis = getattr(args, "axis", None)
    if target.is_dir():
        written, errors, code = export_dir(target, out, axis)
        for w in written:
            print(_line(w))
            for note in w.notes:
                print(f"warning: {note}")
        for e in errors:
            print(f"error: {e}")
        runs_done = len({w.path.parent for w in written})
        print(f"dataset {out}: {runs_done} log(s), {len(written)} file(s), {sum(w.ticks for w in written)} ticks"
              + (f"; {len(errors)} file(s) could not be read" if errors else ""))
        return code
    w = export_log(target, out, axis)
    print(_line(w))
    for note in w.notes:
        print(f"warning: {note}")
    return EXIT_DAMAGED if w.damaged else 0
