"""`bowdend replay DIR --parquet OUT` on a folder of fresh daemon runs (one of them rotated into
parts), as a lab takes its runs into DuckDB and pandas: the SQL per run agrees with
`bowdend replay DIR --json`, file by file."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from .conftest import bowdend_cmd

duckdb = pytest.importorskip("duckdb")
pytest.importorskip("pyarrow")


def run(logs: Path, name: str, *sets: str, duration: float) -> None:
    cmd = bowdend_cmd("run", "--duration", str(duration), "--log", str(logs / f"{name}.mcap"),
                      "--set", f"can.channel=pq-{os.getpid()}-{name}", *(a for s in sets for a in ("--set", s)))
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr


@pytest.mark.slow
def test_duckdb_over_the_parquet_of_a_folder_of_runs(tmp_path):
    logs = tmp_path / "logs"
    run(logs, "rotated", "log.rotate_s=0.5", duration=1.6)
    run(logs, "fixed", "controller.mode=fixed", duration=1.0)
    parts = ["rotated.mcap"] + sorted(p.name for p in logs.glob("rotated-*.mcap"))
    assert len(parts) >= 3 and (logs / parts[0]).is_file(), parts
    out = tmp_path / "ds"
    p = subprocess.run(bowdend_cmd("replay", str(logs), "--parquet", str(out)), capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    assert p.stdout.splitlines()[-1].startswith(f"dataset {out}: 2 log(s), {len(parts) + 1} file(s), ")
    report = subprocess.run(bowdend_cmd("replay", str(logs), "--json"), capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stderr
    rows = {Path(r["file"]).name: r for r in json.loads(report.stdout)["logs"]}
    got = duckdb.sql(f"""
        SELECT log, count(*) AS ticks, count(*) FILTER (WHERE phase = 2) AS running,
               sqrt(avg(error * error) FILTER (WHERE phase = 2)) AS rmse, any_value(controller_mode) AS mode,
               min(tick) AS first, max(tick) AS last
        FROM read_parquet('{out}/*/*.parquet', hive_partitioning = true)
        GROUP BY log ORDER BY log""").fetchall()
    (fixed, rotated) = got
    assert fixed[0] == "fixed" and fixed[4] == "fixed"
    assert fixed[1] == rows["fixed.mcap"]["ticks"] and fixed[2] == rows["fixed.mcap"]["running_ticks"]
    assert fixed[3] == pytest.approx(rows["fixed.mcap"]["rmse"], rel=1e-12)
    assert rotated[0] == "rotated" and rotated[4] == "adaptive"
    assert rotated[1] == sum(rows[n]["ticks"] for n in parts)          # every part in the run's partition
    per_file = duckdb.sql(f"""
        SELECT filename, count(*) FROM read_parquet('{out}/log=rotated/*.parquet', filename = true)
        GROUP BY filename ORDER BY filename""").fetchall()
    assert [n for _, n in per_file] == [rows[n]["ticks"] for n in parts]
