"""The reader handing a log over in batches (``read_ticks(batches=...)``), and the Parquet export
that writes one row group per batch while the next is read: the same ticks bit for bit as the
whole-table reader, in order, in batches of the size asked; the log's metadata complete at the
first batch; damage rows counted from the start of the log; an older log without ``period_s``
gets the whole log's period in every row group; a failed write leaves no file."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from bowdend.analysis import parquet
from bowdend.errors import UsageError
from bowdend.log.load import load
from bowdend.log.reader import DamagedLogWarning, read_ticks
from bowdend.log.schema import FIELD_NAMES
from bowdend.log.writer import write_log

from tests.unit.test_parquet import _chunks, one_axis, same, two_axis
from tests.unit.test_replay import synthetic_run

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")


def batches_of(path: Path, size: int, **kw):
    got: list[tuple[dict, np.ndarray, dict]] = []
    table = read_ticks(path, batches=lambda c, t, m: got.append((c, t, json.loads(json.dumps(m)))), batch_ticks=size,
                       **kw)
    return table, got


@pytest.mark.parametrize("size", [1, 97, 1000, 10_000])
def test_batches_are_the_whole_table_in_order(tmp_path, size):
    log = one_axis(tmp_path / "a.mcap", ticks=1500)
    whole = read_ticks(log)
    table, got = batches_of(log, size)
    assert len(table) == len(whole) == 1508 and all(len(table[n]) == 0 for n in FIELD_NAMES)
    for name in FIELD_NAMES:
        assert same(np.concatenate([c[name] for c, _, _ in got]), whole[name]), name
    assert same(np.concatenate([t for _, t, _ in got]), whole.log_time)
    chunk = max(len(c["tick"]) for c, _, _ in got[:-1]) if len(got) > 1 else 0
    per_chunk = 4096 // 160 + 1                      # the test log's chunks: 4 KiB of 160-byte records
    assert all(size <= len(c["tick"]) < size + per_chunk for c, _, _ in got[:-1]) and chunk < size + per_chunk
    assert 1508 // (size + per_chunk) <= len(got) <= 1508 // size + 1 and 0 < len(got[-1][0]["tick"])
    assert all(m == whole.metadata for _, _, m in got)           # every metadata record, from the first batch on
    assert table.metadata == whole.metadata and table.truncated is False


def test_damage_rows_count_from_the_start_of_the_log(tmp_path):
    log = one_axis(tmp_path / "bad.mcap", ticks=1500)
    data = bytearray(log.read_bytes())
    start, end = _chunks(bytes(data))[len(_chunks(bytes(data))) // 2]
    data[(start + end) // 2:(start + end) // 2 + 16] = bytes(16)
    log.write_bytes(bytes(data))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DamagedLogWarning)
        whole = read_ticks(log, validate_crc=True)
        table, got = batches_of(log, 100, validate_crc=True)
    assert whole.damaged_chunks == table.damaged_chunks == 1
    assert [d.row for d in table.damage] == [d.row for d in whole.damage] and whole.damage[0].row > 100
    assert same(np.concatenate([c["tick"] for c, _, _ in got]), whole["tick"])


def test_export_writes_a_row_group_per_batch_the_same_ticks(tmp_path, monkeypatch):
    monkeypatch.setattr(parquet, "ROW_GROUP", 256)
    log = one_axis(tmp_path / "run.mcap", ticks=1500)
    out = tmp_path / "run.parquet"
    w = parquet.export_log(log, out)
    table, _ = load(log)
    f = pq.ParquetFile(out)
    assert w.ticks == len(table) == f.metadata.num_rows and f.metadata.num_row_groups >= 5
    got = f.read()
    for name in FIELD_NAMES:
        assert same(got.column(name).to_numpy(), table[name]), name
    assert set(got.column("period_s").to_pylist()) == {float(table.metadata["bowdend"]["period_s"])}
    assert json.loads(got.schema.metadata[b"bowdend.metadata"]) == table.metadata


def test_two_axes_stream_one_after_the_other(tmp_path, monkeypatch):
    monkeypatch.setattr(parquet, "ROW_GROUP", 64)
    log = two_axis(tmp_path / "two.mcap")
    got = pq.read_table(parquet.export_log(log, tmp_path / "two.parquet").path)
    axes = got.column("axis").to_pylist()
    assert axes == ["hip"] * (len(axes) // 2) + ["knee"] * (len(axes) // 2)
    for name in ("hip", "knee"):
        table, _ = load(log, axis=name)
        rows = got.filter(pa.compute.equal(got.column("axis"), name))
        assert same(rows.column("tick").to_numpy(), table["tick"])
        assert same(rows.column("error").to_numpy(), table["error"])


def test_an_older_log_without_period_s_gets_the_whole_logs_period(tmp_path, monkeypatch):
    monkeypatch.setattr(parquet, "ROW_GROUP", 128)
    recs, meta = synthetic_run("adaptive", ticks=900)
    meta = {k: v for k, v in meta.items() if k != "period_s"}
    log = tmp_path / "old.mcap"
    write_log(log, recs, metadata=meta, chunk_size=4096)
    table, _ = load(log)
    t, k = table["t_ns"].astype(np.int64), table["tick"].astype(np.int64)
    want = float(t[-1] - t[0]) / float(k[-1] - k[0]) / 1e9
    f = pq.ParquetFile(parquet.export_log(log, tmp_path / "old.parquet").path)
    assert f.metadata.num_row_groups >= 5
    periods = set(f.read().column("period_s").to_pylist())
    assert len(periods) == 1 and periods.pop() == pytest.approx(want, rel=1e-12)


class _Writer:
    """pq.ParquetWriter that fails as told: ``fail_at`` (the n-th write_table raises ``exc``),
    ``close_exc`` (close raises); ``calls`` counts the writes."""

    def __init__(self, real, plan: dict):
        self.real, self.plan = real, plan

    def __call__(self, *a, **k):
        outer = self

        class W:
            def __init__(self):
                self.inner = outer.real(*a, **k)

            def write_table(self, table):
                outer.plan["calls"] = outer.plan.get("calls", 0) + 1
                if outer.plan["calls"] == outer.plan.get("fail_at"):
                    raise outer.plan["exc"]
                self.inner.write_table(table)

            def close(self):
                if outer.plan.get("close_exc") is not None:
                    raise outer.plan["close_exc"]
                self.inner.close()
        return W()


def test_the_last_row_group_failing_fails_the_file(tmp_path, monkeypatch):
    """The last write is the one nothing waits for but the file's end: its failure must not put a
    short file in place as a success."""
    monkeypatch.setattr(parquet, "ROW_GROUP", 128)
    log = one_axis(tmp_path / "run.mcap", ticks=1500)
    plan: dict = {}
    monkeypatch.setattr(pq, "ParquetWriter", _Writer(pq.ParquetWriter, plan))
    parquet.export_log(log, tmp_path / "count.parquet")          # how many writes this log takes
    plan.update(fail_at=plan.pop("calls"), exc=OSError(28, "No space left on device"))
    out = tmp_path / "out" / "run.parquet"
    with pytest.raises(UsageError, match="cannot write: No space left on device"):
        parquet.export_log(log, out)
    assert plan["calls"] == plan["fail_at"] and not any(out.parent.iterdir())


def test_an_arrow_error_while_writing_is_a_write_error_not_a_bad_log(tmp_path, monkeypatch):
    monkeypatch.setattr(parquet, "ROW_GROUP", 128)
    log = one_axis(tmp_path / "run.mcap", ticks=1500)
    monkeypatch.setattr(pq, "ParquetWriter", _Writer(pq.ParquetWriter, {"fail_at": 3, "exc": pa.ArrowInvalid("boom")}))
    with pytest.raises(UsageError, match="cannot write: ArrowInvalid: boom"):
        parquet.export_log(log, tmp_path / "run.parquet")
    assert not list(tmp_path.glob("*.parquet")) and not list(tmp_path.glob(".*"))


def test_a_failed_re_export_keeps_the_earlier_part(tmp_path, monkeypatch):
    logs = tmp_path / "logs"
    logs.mkdir()
    one_axis(logs / "r.mcap", ticks=600)
    one_axis(logs / "s.mcap", ticks=300)
    ds = tmp_path / "ds"
    assert parquet.export_dir(logs, ds)[2] == 0
    before = {p.relative_to(ds): p.read_bytes() for p in ds.rglob("*.parquet")}
    monkeypatch.setattr(pq, "ParquetWriter", _Writer(pq.ParquetWriter, {"close_exc": OSError(28, "No space left")}))
    written, errors, code = parquet.export_dir(logs, ds)
    assert code == 1 and len(errors) == 2 and written == []
    assert all("cannot write: No space left" in e for e in errors)
    assert {p.relative_to(ds): p.read_bytes() for p in ds.rglob("*.parquet")} == before     # nothing lost
    assert not list(ds.rglob(".*.tmp"))


def test_a_write_that_fails_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(parquet, "ROW_GROUP", 128)
    log = one_axis(tmp_path / "run.mcap", ticks=1500)
    out = tmp_path / "out" / "run.parquet"
    calls = []
    real = pq.ParquetWriter

    class Failing:
        def __init__(self, *a, **k):
            self.inner = real(*a, **k)

        def write_table(self, table):
            calls.append(len(table))
            if len(calls) == 3:
                raise OSError(28, "No space left on device")
            self.inner.write_table(table)

        def close(self):
            self.inner.close()

    monkeypatch.setattr(pq, "ParquetWriter", Failing)
    with pytest.raises(UsageError, match="cannot write: No space left on device"):
        parquet.export_log(log, out)
    assert len(calls) >= 3 and not any(out.parent.iterdir())


@pytest.mark.parametrize("logged", ["0", "nan", "-0.001", "1e999"])
def test_a_logged_period_that_is_no_period_is_a_null_column(tmp_path, monkeypatch, logged):
    """Crafted or broken metadata: a number that is no period gives nulls (not a computed period,
    and the batches are not held back for one)."""
    monkeypatch.setattr(parquet, "ROW_GROUP", 128)
    recs, meta = synthetic_run("adaptive", ticks=600)
    log = tmp_path / "odd.mcap"
    write_log(log, recs, metadata={**meta, "period_s": logged}, chunk_size=4096)
    f = pq.ParquetFile(parquet.export_log(log, tmp_path / "odd.parquet").path)
    assert f.metadata.num_row_groups >= 4 and f.read().column("period_s").null_count == f.metadata.num_rows


def test_ctrl_c_mid_export_is_one_line_exit_130_and_no_file(tmp_path):
    """SIGINT while row groups are being written (the third write sends it): no traceback, the
    hidden temporary file removed, nothing put in place."""
    import os
    import subprocess
    import sys
    log = one_axis(tmp_path / "run.mcap", ticks=1500)
    out = tmp_path / "out" / "run.parquet"
    code = (
        "import os, signal, sys\n"
        "import pyarrow.parquet as pq\n"
        "from bowdend import cli\n"
        "from bowdend.analysis import parquet\n"
        "parquet.ROW_GROUP = 128\n"
        "real, n = pq.ParquetWriter.write_table, [0]\n"
        "def write_table(self, table, *a, **k):\n"
        "    n[0] += 1\n"
        "    if n[0] == 3:\n"
        "        os.kill(os.getpid(), signal.SIGINT)\n"
        "    return real(self, table, *a, **k)\n"
        "pq.ParquetWriter.write_table = write_table\n"
        "sys.exit(cli.main(['replay', sys.argv[1], '--parquet', sys.argv[2]]))\n")
    p = subprocess.run([sys.executable, "-c", code, str(log), str(out)], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert p.returncode == 130, p.stderr
    assert p.stderr.strip().splitlines()[-1] == "bowdend: interrupted" and "Traceback" not in p.stderr
    assert not out.exists() and not list(out.parent.glob(".*"))
