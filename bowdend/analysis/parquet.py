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


def _period(table: TickTable) -> float | None:
    """The loop period: the log's ``period_s``, else from ``t_ns`` and ``tick`` (older logs)."""
    from bowdend.log.metadata import period_s
    try:
        p = float(period_s(table))
    except (TypeError, ValueError, OverflowError):
        return None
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


def axis_table(pa: Any, table: TickTable, log: str | None) -> Any:
    """The ticks of one axis as an Arrow table of :func:`schema` (numeric columns not copied)."""
    n = len(table)
    meta = table.metadata.get(METADATA_NAME, {})
    arrays = [_const(pa, log, n)] if log is not None else []
    arrays.append(_const(pa, table.axis, n))
    for name, typ in FIELDS:
        arrays.append(pa.array(table[name], type=getattr(pa, typ)()))
    arrays.append(pa.array(table.log_time.view(np.int64) // 1000, type=pa.timestamp("us", tz="UTC")))
    arrays.append(_const(pa, meta.get("version"), n))
    arrays.append(_const(pa, _mode(meta), n))
    period = _period(table)
    arrays.append(pa.nulls(n, pa.float64()) if period is None else pa.array(np.full(n, period)))
    return pa.Table.from_arrays(arrays, schema=schema(pa, log is not None))


def file_metadata(tables: list[TickTable], source: str) -> dict[str, str]:
    """The log's metadata records as the file's key-value metadata. A log of several axes has
    each axis's controller keys in its ``bowdend/axis/<name>`` record; ``load`` merged the
    first axis's into ``bowdend``, which is undone here so the record is the log's own."""
    from bowdend.log.metadata import AXIS_KEYS
    records = {k: dict(v) for k, v in tables[0].metadata.items()} if tables else {}
    if any(k.startswith(AXIS_METADATA_PREFIX) for k in records) and METADATA_NAME in records:
        records[METADATA_NAME] = {k: v for k, v in records[METADATA_NAME].items() if k not in AXIS_KEYS}
    return {META_KEY: json.dumps(records, sort_keys=True), SOURCE_KEY: source}


def read_log(path: Path, axis: str | None) -> tuple[list[TickTable], list[str]]:
    """Every axis of a log (or the one ``axis`` names), in the log's order, and the reader's notes."""
    from bowdend.analysis.axes import names
    from bowdend.log.load import load
    tables, notes = [], []
    for name in names(path, axis):
        table, n = load(path, axis=name)
        tables.append(table)
        notes += [w for w in n if w not in notes]
    return tables, notes


def write_options(names: list[str]) -> dict[str, Any]:
    """``pq.write_table`` options: zstd; dictionary (RLE) encoding for the text columns and the
    few-valued ``flags``/``phase``, byte-stream-split for the floats and delta encoding for the
    monotonic integers. On a 1 M-tick log that writes ~3x faster than zstd's defaults and ~20 %
    smaller (tests/bench/bench_parquet.py); pandas, Polars, DuckDB and Spark read all three."""
    kinds = dict(FIELDS)
    encoding = {n: "BYTE_STREAM_SPLIT" for n in names if kinds.get(n) == "float64"}
    encoding |= {n: "DELTA_BINARY_PACKED" for n in ("tick", "t_ns", "log_time") if n in names}
    dictionary = [n for n in names if n in ("log", "axis", "version", "controller_mode", "flags", "phase")]
    return {"version": "2.6", "compression": COMPRESSION, "use_dictionary": dictionary,
            "column_encoding": encoding, "write_statistics": True}


def _table(pa: Any, tables: list[TickTable], log: str | None, source: str) -> Any:
    """The axes' tables as one Arrow table with the log's metadata."""
    parts = [axis_table(pa, t, log) for t in tables]
    whole = pa.concat_tables(parts) if parts else schema(pa, log is not None).empty_table()
    return whole.replace_schema_metadata(file_metadata(tables, source))


def _write(pq: Any, whole: Any, dest: Path) -> None:
    """Write one Parquet file atomically: a hidden temporary file (the engines' globs and
    pyarrow's dataset discovery skip it) renamed into place."""
    tmp = dest.with_name(f".{dest.name}.tmp")
    try:
        pq.write_table(whole, tmp, **write_options(whole.column_names))
        os.replace(tmp, dest)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise UsageError(f"{dest}: cannot write: {exc.strerror or exc}") from None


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
    tables, notes = read_log(path, axis)
    out.parent.mkdir(parents=True, exist_ok=True)
    _write(pq, _table(pa, tables, log_name(path), str(path)), out)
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
    so a folder exported again adds its new runs. The next log is read while the last one is
    written (pyarrow's writer releases the GIL): two logs in memory at most."""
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
    with ThreadPoolExecutor(1, thread_name_prefix="parquet-write") as pool:
        pending: Future[None] | None = None
        for run, parts in found.items():
            dest = partition(out, run)
            keep: set[str] = set()
            kept.append((dest, keep))
            for index, path in parts:
                try:
                    tables, notes = read_log(path, axis)
                except UsageError as exc:
                    errors.append(str(exc))
                    code = max(code, 1)
                    continue
                target = dest / f"part-{index:04d}.parquet"
                dest.mkdir(parents=True, exist_ok=True)
                whole = _table(pa, tables, None, str(path))
                if pending is not None:
                    pending.result()
                pending = pool.submit(_write, pq, whole, target)
                keep.add(target.name)
                w = Written(target, [str(path)], len(whole), [t.axis for t in tables], notes, _damaged(tables))
                del tables, whole
                written.append(w)
                if w.damaged:
                    code = max(code, EXIT_DAMAGED)
        if pending is not None:
            pending.result()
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
