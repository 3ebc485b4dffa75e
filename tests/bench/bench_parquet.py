"""Parquet export and read-back throughput vs the MCAP reader (issue #20: "throughput ≥ the MCAP
reader's").

Run:  python -m tests.bench.bench_parquet [--ticks 3600000] [--logs 10] [--runs 3] [--regen]

Two inputs, written once to /tmp and reused: one log of --ticks ticks of bench_replay's
synthetic 1 kHz run (bowdend_bench_parquet_<ticks>.mcap), and a folder of --logs runs of
--ticks/--logs ticks each (bowdend_bench_parquet_<logs>x<ticks>/). Medians of --runs runs, after one warm-up (pyarrow's
first call costs ~0.5 s once per process; the CLI row, one fresh process, includes it):

- MCAP reader: ``bowdend.log.reader.read_ticks`` (the baseline), and ``bowdend.log.load.load``,
  which replay and the export read a log with (every chunk's CRC checked);
- export: ``bowdend replay LOG --parquet`` / ``DIR --parquet`` as the command runs it (read the
  MCAP, build the Arrow table, write zstd Parquet), ticks/s and the ratio to the reader's;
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


def timed(fn: Callable[[], Any], runs: int) -> float:
    fn()                                    # warm-up: imports, page cache
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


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

    rows: list[tuple[str, int, float, float | None]] = []     # (what, ticks, seconds, ratio to the reader)
    read_one = timed(lambda: read_ticks(log), args.runs)
    rows.append(("MCAP reader, one log", n, read_one, 1.0))
    t = timed(lambda: load(log), args.runs)
    rows.append(("  the same, CRCs checked (replay's load)", n, t, read_one / t))
    t = timed(lambda: parquet.export_log(log, one), args.runs)
    rows.append(("export one log (--parquet F)", n, t, read_one / t))
    read_dir = timed(lambda: [read_ticks(f) for f in files], args.runs)
    rows.append((f"MCAP reader, {len(files)} logs", n_dir, read_dir, 1.0))
    t = timed(lambda: parquet.export_dir(folder, ds), args.runs)
    rows.append((f"export {len(files)} logs (DIR --parquet D)", n_dir, t, read_dir / t))
    t = timed(lambda: pq.read_table(one), args.runs)
    rows.append(("pyarrow read_table, one file", n, t, read_one / t))
    t = timed(lambda: pd.read_parquet(one), args.runs)
    rows.append(("pandas read_parquet, one file", n, t, read_one / t))
    t = timed(lambda: pd.read_parquet(ds), args.runs)
    rows.append((f"pandas read_parquet, dataset of {len(files)}", n_dir, t, read_dir / t))
    sql = SQL.format(ds=ds)
    mcap_sql = timed(lambda: mcap_rmse(files), args.runs)
    rows.append(("per-run RMSE: MCAP reader + numpy", n_dir, mcap_sql, 1.0))
    t = timed(lambda: duckdb.sql(sql).fetchall(), args.runs)
    rows.append(("per-run RMSE: DuckDB SQL on the dataset", n_dir, t, mcap_sql / t))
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
    print(f"{'':<44}{'ticks':>12}{'seconds':>10}{'ticks/s':>14}{'vs MCAP':>9}")
    for what, k, s, ratio in rows:
        print(f"{what:<44}{k:>12,}{s:>10.3f}{k / s:>14,.0f}{'' if ratio is None else f'{ratio:>8.2f}x':>9}")
    print(f"\nbytes/tick: MCAP {size(log) / n:.1f}, Parquet file {size(one) / n:.1f}, "
          f"folder MCAP {sum(size(f) for f in files) / n_dir:.1f} -> dataset {size(ds) / n_dir:.1f}")
    print(f"DuckDB per-run RMSE == MCAP reader + numpy (rel 1e-12): {'yes' if agree else 'NO'}; "
          f"first row {got[0] if got else None}")


if __name__ == "__main__":
    main()
