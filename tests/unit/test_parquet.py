"""`bowdend replay LOG|DIR --parquet OUT` on hand-written logs: the columns and their types,
values bit for bit against the MCAP reader, the log's metadata, a log of two axes, a folder of
runs (a rotated one) as a dataset partitioned by log read back by pandas and DuckDB, and the
errors (pyarrow missing, options that do not export, a damaged log)."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from bowdend import cli
from bowdend.analysis import parquet
from bowdend.analysis.replay import analyse
from bowdend.log.load import load
from bowdend.log.metadata import AXIS_KEYS
from bowdend.log.schema import FIELD_NAMES, FIELDS, AxisChannels, Phase
from bowdend.log.writer import write_log

from tests.unit.test_replay import synthetic_run

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pds = pytest.importorskip("pyarrow.dataset")
pc = pytest.importorskip("pyarrow.compute")

ARROW = {"uint64": pa.uint64(), "int64": pa.int64(), "float64": pa.float64(), "uint32": pa.uint32(),
         "uint8": pa.uint8()}


@pytest.fixture(autouse=True)
def _keep_event_output(monkeypatch):
    """cli.main re-points structlog at the current (captured) stderr; keep the session's."""
    monkeypatch.setattr(cli.events, "configure", lambda *a, **k: None)


def one_axis(path: Path, mode: str = "adaptive", ticks: int = 600, **kw) -> Path:
    recs, meta = synthetic_run(mode, ticks=ticks, **kw)
    write_log(path, recs, metadata=meta, chunk_size=4096)
    return path


def two_axis(path: Path) -> Path:
    """hip adaptive, knee mode none (so the per-axis controller_mode column differs)."""
    hip, hip_meta = synthetic_run("adaptive", ticks=300)
    knee, knee_meta = synthetic_run("none", ticks=300, stale_every=40)
    main = {k: v for k, v in hip_meta.items() if k not in AXIS_KEYS}
    main["axes"] = json.dumps(["hip", "knee"])
    items: list = []
    for h, k in zip(hip, knee):
        items += [(0, h), (1, k)]
    write_log(path, items, metadata=main, axes=[AxisChannels("hip"), AxisChannels("knee")], multi=True,
              axis_metadata={"hip": {k: v for k, v in hip_meta.items() if k in AXIS_KEYS},
                             "knee": {k: v for k, v in knee_meta.items() if k in AXIS_KEYS}})
    return path


def replay(capsys, *args) -> tuple[int, str, str]:
    code = cli.main(["replay", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


def same(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal bit for bit (NaN included)."""
    return a.dtype == b.dtype and a.tobytes() == b.tobytes()


# --- one log -----------------------------------------------------------------------------------

def test_one_log_is_the_tick_table_bit_for_bit_with_its_metadata(tmp_path, capsys):
    log = one_axis(tmp_path / "run-a.mcap")
    out = tmp_path / "out" / "run-a.parquet"
    code, text, _ = replay(capsys, log, "--parquet", out)
    table, _ = load(log)
    assert code == 0 and text == f"wrote {out}: {len(table)} ticks (from {log})\n"
    got = pq.read_table(out)
    assert got.column_names == ["log", "axis", *FIELD_NAMES, "log_time", "version", "controller_mode", "period_s"]
    for name, typ in FIELDS:
        assert got.schema.field(name).type == ARROW[typ], name
        assert same(got.column(name).to_numpy(), table[name]), name
    assert got.schema.field("log_time").type == pa.timestamp("us", tz="UTC")
    assert same(got.column("log_time").cast(pa.int64()).to_numpy(), table.log_time.view(np.int64) // 1000)
    offset = int(table.metadata["bowdend/clock"]["wall_minus_monotonic_ns"])     # the exact ns, as documented
    assert ((table["t_ns"] + offset) // 1000 == got.column("log_time").cast(pa.int64()).to_numpy()).all()
    meta = table.metadata["bowdend"]
    assert set(got.column("log").to_pylist()) == {"run-a"} and set(got.column("axis").to_pylist()) == {"axis0"}
    assert set(got.column("version").to_pylist()) == {meta["version"]}
    assert set(got.column("controller_mode").to_pylist()) == {"adaptive"}
    assert set(got.column("period_s").to_pylist()) == {float(meta["period_s"])}
    kv = got.schema.metadata
    assert json.loads(kv[b"bowdend.metadata"]) == table.metadata        # config text, clock: every record
    assert kv[b"bowdend.source"].decode() == str(log)
    assert not list(out.parent.glob(".*"))                              # no temporary file left


def test_pandas_reads_the_file_as_the_reader_does(tmp_path, capsys):
    pd = pytest.importorskip("pandas")
    log = one_axis(tmp_path / "p.mcap", mode="fixed", gap_at=200)
    out = tmp_path / "p.parquet"
    assert replay(capsys, log, "--parquet", out)[0] == 0
    df = pd.read_parquet(out)
    table, _ = load(log)
    assert len(df) == len(table) and list(df["tick"]) == table["tick"].tolist()
    running = df[df["phase"] == int(Phase.RUNNING)]
    rmse = math.sqrt(float((running["error"] ** 2).mean()))
    assert rmse == pytest.approx(analyse(table)["rmse"], rel=1e-12)
    assert str(df["log_time"].dtype) == "datetime64[us, UTC]"


def test_two_axes_go_into_one_file_with_an_axis_column(tmp_path, capsys):
    log = two_axis(tmp_path / "two.mcap")
    out = tmp_path / "two.parquet"
    code, text, _ = replay(capsys, log, "--parquet", out)
    hip, _ = load(log, axis="hip")
    knee, _ = load(log, axis="knee")
    assert code == 0 and text == f"wrote {out}: {len(hip) + len(knee)} ticks, axes hip, knee (from {log})\n"
    got = pq.read_table(out)
    axis = np.array(got.column("axis").to_pylist())
    mode = np.array(got.column("controller_mode").to_pylist())
    assert (axis[:len(hip)] == "hip").all() and (axis[len(hip):] == "knee").all()
    assert set(mode[axis == "hip"]) == {"adaptive"} and set(mode[axis == "knee"]) == {"none"}
    for name, t in (("hip", hip), ("knee", knee)):
        assert same(got.filter(pc.equal(got.column("axis"), name)).column("joint_position").to_numpy(),
                    t["joint_position"])
    records = json.loads(got.schema.metadata[b"bowdend.metadata"])
    assert not set(AXIS_KEYS) & set(records["bowdend"])                 # the log's own record, not hip's merged in
    assert records["bowdend/axis/knee"]["controller_mode"] == "none"
    # --axis: that one only
    assert replay(capsys, log, "--parquet", out, "--axis", "knee")[0] == 0
    assert set(pq.read_table(out).column("axis").to_pylist()) == {"knee"}


# --- a folder of runs ---------------------------------------------------------------------------

@pytest.fixture
def runs(tmp_path) -> Path:
    """A folder: a run rotated into three parts, two single runs, one of them ``-NNNN`` with no
    first file (its own run), a name that needs escaping, and a file that is no log."""
    d = tmp_path / "logs"
    d.mkdir()
    for i, name in enumerate(("rot.mcap", "rot-0001.mcap", "rot-0002.mcap")):
        one_axis(d / name, ticks=200 + 50 * i)
    one_axis(d / "alone-0003.mcap", mode="direct")
    one_axis(d / "bend 90%.mcap", mode="none", ticks=400)
    return d


def test_a_folder_is_a_dataset_partitioned_by_log(runs, tmp_path, capsys):
    out = tmp_path / "ds"
    code, text, _ = replay(capsys, runs, "--parquet", out)
    assert code == 0
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*.parquet")) == [
        "log=alone-0003/part-0000.parquet", "log=bend%2090%25/part-0000.parquet",
        "log=rot/part-0000.parquet", "log=rot/part-0001.parquet", "log=rot/part-0002.parquet"]
    lines = text.splitlines()
    assert lines[-1].startswith(f"dataset {out}: 3 log(s), 5 file(s), ")
    assert sum(1 for ln in lines if ln.startswith("wrote ")) == 5
    ds = pds.dataset(out, format="parquet", partitioning="hive")
    whole = ds.to_table()
    counts = {}
    for f in runs.glob("*.mcap"):
        run = parquet.log_name(f)
        counts[run] = counts.get(run, 0) + len(load(f)[0])
    got = whole.group_by("log").aggregate([("tick", "count")]).to_pylist()
    assert {r["log"]: r["tick_count"] for r in got} == counts == {"rot": 774, "alone-0003": 608, "bend 90%": 408}
    assert "log" not in pq.read_schema(out / "log=rot" / "part-0000.parquet").names   # the partition key says it


def test_pandas_reads_the_dataset(runs, tmp_path, capsys):
    pd = pytest.importorskip("pandas")
    out = tmp_path / "ds"
    assert replay(capsys, runs, "--parquet", out)[0] == 0
    df = pd.read_parquet(out)
    rot = df[df["log"] == "rot"]
    ticks = np.concatenate([load(runs / n)[0]["tick"] for n in ("rot.mcap", "rot-0001.mcap", "rot-0002.mcap")])
    assert rot["tick"].tolist() == ticks.tolist()           # the parts in order
    assert set(df["controller_mode"].astype(str)) == {"adaptive", "direct", "none"}


def test_duckdb_sql_over_the_dataset_is_replays_rmse_per_run(runs, tmp_path, capsys):
    duckdb = pytest.importorskip("duckdb")
    out = tmp_path / "ds"
    assert replay(capsys, runs, "--parquet", out)[0] == 0
    rows = duckdb.sql(f"""
        SELECT log, any_value(controller_mode) AS mode, count(*) AS ticks,
               sqrt(avg(error * error) FILTER (WHERE phase = 2)) AS rmse,
               max(abs(error)) FILTER (WHERE phase = 2) AS peak
        FROM read_parquet('{out}/*/*.parquet', hive_partitioning = true)
        GROUP BY log ORDER BY log""").fetchall()
    assert [r[:3] for r in rows] == [("alone-0003", "direct", 608), ("bend 90%", "none", 408), ("rot", "adaptive", 774)]
    for log, _mode, _n, rmse, peak in rows[:2]:
        report = analyse(load(runs / f"{log}.mcap")[0])
        assert rmse == pytest.approx(report["rmse"], rel=1e-12) and peak == report["peak"]


def test_exporting_again_replaces_a_runs_partition_and_keeps_the_others(runs, tmp_path, capsys):
    out = tmp_path / "ds"
    assert replay(capsys, runs, "--parquet", out)[0] == 0
    (runs / "rot-0002.mcap").unlink()
    (runs / "alone-0003.mcap").unlink()
    one_axis(runs / "new.mcap", ticks=100)
    code, text, _ = replay(capsys, runs, "--parquet", out)
    assert code == 0
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*.parquet")) == [
        "log=alone-0003/part-0000.parquet",                       # not in the folder any more: left alone
        "log=bend%2090%25/part-0000.parquet", "log=new/part-0000.parquet",
        "log=rot/part-0000.parquet", "log=rot/part-0001.parquet"]  # rot-0002 is gone from the run: so is its part


def test_a_log_that_cannot_be_read_is_reported_and_the_others_written(runs, tmp_path, capsys):
    (runs / "junk.mcap").write_bytes(b"not an mcap file at all")
    out = tmp_path / "ds"
    code, text, _ = replay(capsys, runs, "--parquet", out)
    assert code == 1
    assert any(ln.startswith("error: ") and "junk.mcap: not a bowdend log" in ln for ln in text.splitlines())
    assert not (out / "log=junk").exists() and len(list(out.rglob("*.parquet"))) == 5


# --- damage, truncation ------------------------------------------------------------------------

def test_a_cut_log_is_exported_up_to_the_cut(tmp_path, capsys):
    log = one_axis(tmp_path / "cut.mcap", ticks=1500)
    data = log.read_bytes()
    log.write_bytes(data[: len(data) * 2 // 3])
    out = tmp_path / "cut.parquet"
    code, text, _ = replay(capsys, log, "--parquet", out)
    table, _ = load(log)
    assert code == 0 and 0 < len(table) < 1500
    assert "warning: " in text and "truncated" in text
    assert pq.read_table(out).num_rows == len(table)


def _chunks(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of every MCAP Chunk record's body (record: opcode u8, length u64, body)."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        op, ln = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            out.append((pos + 9, pos + 9 + ln))
        if op == 0x0F:          # Footer
            break
        pos += 9 + ln
    return out


def test_a_damaged_log_is_exported_as_far_as_it_reads_exit_4(tmp_path, capsys):
    log = one_axis(tmp_path / "bad.mcap", ticks=1500)
    data = bytearray(log.read_bytes())
    chunks = _chunks(bytes(data))
    start, end = chunks[len(chunks) // 2]
    middle = (start + end) // 2
    data[middle:middle + 16] = bytes(16)            # inside a chunk's compressed records: its CRC fails
    log.write_bytes(bytes(data))
    out = tmp_path / "bad.parquet"
    code, text, _ = replay(capsys, log, "--parquet", out)
    table, _ = load(log)
    assert len(chunks) > 4 and table.damaged_chunks == 1 and code == 4
    assert pq.read_table(out).num_rows == len(table) < 1508
    assert "warning: " in text


# --- usage errors --------------------------------------------------------------------------------

@pytest.mark.parametrize("extra, what", [(["--plot", "f.png"], "--plot"), (["--csv", "f.csv"], "--csv"),
                                         (["--verify"], "--verify"), (["--json"], "--json"),
                                         (["--set", "controller.gamma=0.1"], "--set")])
def test_options_that_do_not_export_are_refused(tmp_path, capsys, extra, what):
    log = one_axis(tmp_path / "x.mcap", ticks=50)
    code, _, err = replay(capsys, log, "--parquet", tmp_path / "x.parquet", *extra)
    assert code == 2 and err == f"bowdend: --parquet exports only; it does not combine with {what}\n"


def test_where_it_cannot_write_is_exit_2(tmp_path, capsys, runs):
    log = one_axis(tmp_path / "x.mcap", ticks=50)
    (tmp_path / "adir").mkdir()
    (tmp_path / "afile").write_text("")
    code, _, err = replay(capsys, log, "--parquet", tmp_path / "adir")
    assert code == 2 and "a folder; one log goes to a file" in err
    code, _, err = replay(capsys, runs, "--parquet", tmp_path / "afile")
    assert code == 2 and "a file; a folder of logs goes to a folder" in err
    code, _, err = replay(capsys, tmp_path / "nope.mcap", "--parquet", tmp_path / "n.parquet")
    assert code == 2 and err == f"bowdend: {tmp_path / 'nope.mcap'}: no such file\n"
    (tmp_path / "empty").mkdir()
    code, _, err = replay(capsys, tmp_path / "empty", "--parquet", tmp_path / "ds")
    assert code == 2 and "no *.mcap files" in err


def test_run_names_and_partitions():
    assert parquet.partition(Path("/o"), "run 1/%") == Path("/o/log=run%201%2F%25")
    assert parquet.write_options(["tick", "error", "flags", "axis"]) == {
        "version": "2.6", "compression": "zstd", "use_dictionary": ["flags", "axis"],
        "column_encoding": {"error": "BYTE_STREAM_SPLIT", "tick": "DELTA_BINARY_PACKED"}, "write_statistics": True}
