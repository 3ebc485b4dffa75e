"""`bowdend replay --parquet` without pyarrow (a core install): one line naming the extra, exit
2, nothing written. Not in test_parquet.py, which is skipped where pyarrow is missing: here
pyarrow is made missing (``sys.modules[name] = None``) whether it is installed or not."""

from __future__ import annotations

import sys

import pytest

from bowdend import cli
from bowdend.log.writer import write_log

from tests.unit.test_replay import synthetic_run


@pytest.fixture(autouse=True)
def _keep_event_output(monkeypatch):
    """cli.main re-points structlog at the current (captured) stderr; keep the session's."""
    monkeypatch.setattr(cli.events, "configure", lambda *a, **k: None)


def one_axis(path, ticks=50):
    recs, meta = synthetic_run("adaptive", ticks=ticks)
    write_log(path, recs, metadata=meta)
    return path


@pytest.mark.parametrize("folder", [False, True])
def test_without_pyarrow_one_line_and_exit_2(tmp_path, capsys, monkeypatch, folder):
    log = one_axis(tmp_path / "x.mcap")
    for name in [m for m in sys.modules if m == "pyarrow" or m.startswith("pyarrow.")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    out = tmp_path / ("ds" if folder else "x.parquet")
    code = cli.main(["replay", str(tmp_path if folder else log), "--parquet", str(out)])
    assert (code, *capsys.readouterr()) == (2, "", "bowdend: --parquet needs pyarrow: pip install 'bowdend[parquet]'\n")
    assert not out.exists()
