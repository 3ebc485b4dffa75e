"""Parquet export and read-back throughput vs the MCAP reader (issue #20: "throughput ≥ the MCAP
reader's").

Run:  python -m tests.bench.bench_parquet [--ticks 3600000] [--logs 10] [--runs 3] [--regen]

Two inputs, written once to /tmp and reused: one log of --ticks ticks of bench_replay's
synthetic 1 kHz run (bowdend_bench_parquet_<ticks>.mcap), and a folder of --logs runs of
--ticks/--logs ticks each (bowdend_bench_parquet_<logs>x<ticks>/). Medians of --runs runs, after one warm-up each (pyarrow's
first call costs ~0.5 s once per process; the CLI row, one fresh process, includes it):

- MCAP reader: ``bowdend.log.reader.read_ticks`` (the baseline: bowdend's numpy reader, no CRC
  checks), ``bowdend.log.load.load``, which replay and the export read a log with (every chunk's
  CRC checked), and the ``mcap`` package's own reader on one of the folder's logs;
- export: ``bowdend replay LOG --parquet`` / ``DIR --parquet`` as the command runs it (the
  reader hands over batches that a writer thread turns into zstd row groups while it reads on), ticks/s and the ratio to the reader's (each
  measurement runs back to back with the reader's, and the ratio is the median of the per-run
  ratios, so a load that comes and goes on a shared machine hits both);
- read back: the whole file with pyarrow and pandas, and the DuckDB SQL of docs/parquet.md
  (per-run RMSE over the dataset), against the same numbers from the MCAP logs with the reader
  and numpy;
- bytes per tick, MCAP vs Parquet.

Not part of run_all (the integrator decides).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np

from bowdend.analysis import parquet
from bowdend.log.load import load
from bowdend.log.reader import read_ticks
from bowdend.log.writer import write_log
from tests.bench import bench_replay

TMP = Path(tempfile.gettempdir())
OUT = Path(tempfile.gettempdir()) / "bowdend_bench_parquet_out"
SQL = """SELECT log, count(*) AS ticks, sqrt(avg(error * error) FILTER (WHERE phase = 2)) AS rmse
         FROM read_parquet('{ds}/*/*.parquet', hive_partitioning = true) GROUP BY log ORDER BY log"""


META = {**bench_replay.META, "controller_mode": "adaptive"}


def _complete(path: Path, ticks: int) -> bool:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return path.is_file() and len(read_ticks(path)) == ticks


def ensure_log(ticks: int, regen: bool) -> Path:
    path = TMP / f"bowdend_bench_parquet_{ticks}.mcap"
    if regen or not _complete(path, ticks):
        t0 = time.perf_counter()
        write_log(path, bench_replay.records(ticks), metadata=META)
        print(f"wrote {path}: {ticks:,} ticks in {time.perf_counter() - t0:.0f} s")
    return path


def ensure_folder(n_logs: int, ticks: int, regen: bool) -> tuple[Path, list[Path]]:
    """--logs runs of ``ticks`` each (run-00.mcap …), written again when one is missing or cut."""
    folder = TMP / f"bowdend_bench_parquet_{n_logs}x{ticks}"
    want = [folder / f"run-{i:02d}.mcap" for i in range(n_logs)]
    if not regen and sorted(folder.glob("*.mcap")) == want and all(_complete(p, ticks) for p in want):
        return folder, want
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    t0 = time.perf_counter()
    for i, p in enumerate(want):
        write_log(p, bench_replay.records(ticks), metadata=META)
        print(f"\rwriting {folder}: {i + 1}/{n_logs}", end="", flush=True)
    print(f" ({time.perf_counter() - t0:.0f} s)")
    return folder, want


def paired(base: Callable[[], Any], other: Callable[[], Any], runs: int) -> tuple[float, float, float]:
    """(median seconds of ``base``, of ``other``, median of the per-run ratio base/other): the two
    run back to back each time, so a load that comes and goes on a shared machine hits both."""
    base()
    other()                                 # warm-up: imports, page cache
    a, b = [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        base()
        t1 = time.perf_counter()
        other()
        t2 = time.perf_counter()
        a.append(t1 - t0)
        b.append(t2 - t1)
    return statistics.median(a), statistics.median(b), statistics.median(x / y for x, y in zip(a, b))


def size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else path.stat().st_size


def mcap_rmse(files: list[Path]) -> list[tuple[str, int, float]]:
    """The SQL's numbers from the MCAP logs: the reader and numpy."""
    rows = []
    for f in files:
        t = read_ticks(f)
        run = t["phase"] == 2
        rows.append((f.stem, len(t), float(np.sqrt(np.mean(t["error"][run] ** 2)))))
    return rows


def mcap_library(path: Path) -> int:
    """The tick messages through the ``mcap`` package's reader, undecoded: what a script without
    bowdend starts from (decoding the CDR with mcap_ros2 halves its rate again)."""
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages(topics=["/bowdend/tick"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ticks", type=int, default=3_600_000, help="ticks in the one log, and in the folder in all")
    ap.add_argument("--logs", type=int, default=10, help="runs in the folder")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--regen", action="store_true", help="rewrite the synthetic logs")
    args = ap.parse_args()
    import duckdb
    import pandas as pd
    import pyarrow.parquet as pq

    log = ensure_log(args.ticks, args.regen)
    folder, files = ensure_folder(args.logs, args.ticks // args.logs, args.regen)
    n_dir = sum(len(read_ticks(f)) for f in files)
    one = OUT / "one.parquet"
    ds = OUT / "ds"
    shutil.rmtree(OUT, ignore_errors=True)
    OUT.mkdir(parents=True)
    n = args.ticks

    rows: list[tuple[str, int, float, float | None]] = []     # (what, ticks, seconds, reader's time / its time)

    def compare(base: str, what: str, k: int, fa: Callable[[], Any], fb: Callable[[], Any]) -> None:
        ta, tb, ratio = paired(fa, fb, args.runs)
        rows.append((base, k, ta, None))
        rows.append((what, k, tb, ratio))

    read_one, read_dir = (lambda: read_ticks(log)), (lambda: [read_ticks(f) for f in files])
    compare("MCAP reader, one log", "  export it (LOG --parquet F)", n, read_one,
            lambda: parquet.export_log(log, one))
    compare("MCAP reader, one log", "  load() (CRCs checked: replay, export)", n, read_one, lambda: load(log))
    compare(f"MCAP reader, {len(files)} logs", "  export them (DIR --parquet D)", n_dir, read_dir,
            lambda: parquet.export_dir(folder, ds))
    first = files[0]
    k_first = len(read_ticks(first))
    compare(f"MCAP reader, one log of {len(files)}", "  the mcap package's reader (undecoded)",
            k_first, lambda: read_ticks(first), lambda: mcap_library(first))
    compare("MCAP reader, one log", "  pyarrow read_table of its Parquet", n, read_one, lambda: pq.read_table(one))
    compare("MCAP reader, one log", "  pandas read_parquet of its Parquet", n, read_one, lambda: pd.read_parquet(one))
    compare(f"MCAP reader, {len(files)} logs", "  pandas read_parquet of the dataset", n_dir, read_dir,
            lambda: pd.read_parquet(ds))
    sql = SQL.format(ds=ds)
    compare("per-run RMSE: MCAP reader + numpy", "  DuckDB SQL on the dataset", n_dir, lambda: mcap_rmse(files),
            lambda: duckdb.sql(sql).fetchall())
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "bowdend.cli", "replay", str(log), "--parquet", str(OUT / "cli.parquet")],
                       capture_output=True, text=True)
    cli_s = time.perf_counter() - t0
    assert p.returncode == 0, p.stderr
    rows.append(("CLI replay LOG --parquet (fresh process)", n, cli_s, None))

    got = duckdb.sql(sql).fetchall()
    want = mcap_rmse(files)
    agree = all(g[0] == w[0] and g[1] == w[1] and abs(g[2] - w[2]) <= 1e-12 * w[2] for g, w in zip(got, want))
    loadavg = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\nParquet vs the MCAP reader: {n:,} ticks ({n / 3.6e6:.2f} h at 1 kHz) in one log and in {len(files)} logs, "
          f"median of {args.runs}, {os.cpu_count()} CPUs, load average {loadavg:.2f} (the machine may be shared)")
    print("(each indented row ran back to back with the row above it; 'rate vs above' = the median per-run ratio\n"
          " of their times: >1 is faster than the MCAP reader)")
    print(f"{'':<56}{'ticks':>12}{'seconds':>10}{'ticks/s':>14}{'rate vs above':>15}")
    for what, k, sec, ratio in rows:
        print(f"{what:<56}{k:>12,}{sec:>10.3f}{k / sec:>14,.0f}{'' if ratio is None else f'{ratio:.2f}x':>15}")
    print(f"\nbytes/tick: MCAP {size(log) / n:.1f}, Parquet file {size(one) / n:.1f}, "
          f"folder MCAP {sum(size(f) for f in files) / n_dir:.1f} -> dataset {size(ds) / n_dir:.1f}")
    print(f"DuckDB per-run RMSE == MCAP reader + numpy (rel 1e-12): {'yes' if agree else 'NO'}; "
          f"first row {got[0] if got else None}")


if __name__ == "__main__":
    main()
