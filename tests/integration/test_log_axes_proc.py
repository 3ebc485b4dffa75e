"""Logs of several axes through the log writer process (issue #19) and through open_writer, as
the daemon opens its log: every per-axis channel read back with that axis's records, rotation
with two axes, the per-axis metadata in every part."""

from __future__ import annotations

import time

import numpy as np
import pytest

from bowdend import config
from bowdend.log import load
from bowdend.log.metadata import metadata_of
from bowdend.log.proc import ProcessLogWriter
from bowdend.log.reader import read_ticks
from bowdend.log.schema import AxisChannels
from bowdend.runtime import build
from bowdend.runtime.logfile import open_writer
from bowdend.runtime.result import log_metadata_axes
from tests.unit.test_log_axes import NAMES4, check_axes, every_channel, metadata_names, tick_records, topics_of


def _write_paced(w, recs, n: int, every: int = 40) -> None:
    """The records tick by tick, a pause every ``every`` ticks (the child rotates between batches)."""
    ports = {}
    by_tick: list[list] = [[] for _ in range(n)]
    for k, r in recs:
        by_tick[r.tick].append((k, r))
    for i, group in enumerate(by_tick):
        for k, r in group:
            port = ports.get(k) or ports.setdefault(k, w.axis(k))
            port.write(r)
        if i % every == every - 1:
            time.sleep(0.01)


@pytest.mark.parametrize("n_axes", [2, 4])
def test_the_writer_process_routes_axis_records_to_their_channels(tmp_path, n_axes):
    path = tmp_path / "p.mcap"
    names = NAMES4[:n_axes]
    w = ProcessLogWriter(path, metadata={"config": "x"}, axes=every_channel(names), multi=True,
                         axis_metadata={n: {"controller_mode": f"mode-{n}"} for n in names})
    w.start()
    _write_paced(w, tick_records(n_axes, 700), 700, every=100)
    st = w.close()
    assert st.error is None and st.dropped == 0 and st.rejected == 0 and st.written == 700
    check_axes(str(path), n_axes, 700, names)
    for n in names:
        table, notes = load.load(path, axis=n)
        assert notes == [] and metadata_of(table)["controller_mode"] == f"mode-{n}"
        assert metadata_of(table)["config"] == "x"


def test_the_writer_process_of_one_axis_keeps_the_topics_of_before(tmp_path):
    path = tmp_path / "one.mcap"
    w = ProcessLogWriter(path, metadata={}, tension=True, preview=True, setpoints=True)
    w.start()
    assert w.axis(0).write == w.write
    _write_paced(w, tick_records(1, 120), 120)
    assert w.close().written == 120
    assert [t for t, _ in topics_of(path)] == ["/bowdend/tick", "/bowdend/tension", "/bowdend/preview",
                                               "/bowdend/setpoint_in", "/bowdend/event"]
    assert metadata_names(path)[:2] == ["bowdend", "bowdend/clock"] and load.axes(path) == ["axis0"]


def test_rotation_in_the_writer_process_with_two_axes(tmp_path):
    path = tmp_path / "r.mcap"
    names = ["hip", "knee"]
    meta = {"hip": {"controller_mode": "adaptive"}, "knee": {"controller_mode": "bouc-wen"}}
    w = ProcessLogWriter(path, metadata={}, axes=every_channel(names), multi=True, axis_metadata=meta, rotate_s=0.5)
    w.start()
    _write_paced(w, tick_records(2, 1800), 1800)
    st = w.close()
    assert st.error is None and st.dropped == 0 and st.written == 1800
    assert len(w.paths) >= 3
    check_axes(w.paths, 2, 1800, names)
    for p in w.paths:
        assert metadata_names(p)[:4] == ["bowdend", "bowdend/clock", "bowdend/axis/hip", "bowdend/axis/knee"]
        hip = read_ticks(p, topic="/bowdend/hip/tick")["tick"]
        assert len(hip) and np.array_equal(hip, read_ticks(p, topic="/bowdend/knee/tick")["tick"])
        assert metadata_of(load.load(p, axis="knee")[0])["controller_mode"] == "bouc-wen"


@pytest.mark.parametrize("writer", ["process", "thread"])
def test_open_writer_writes_what_the_daemon_asks_for_several_axes(tmp_path, writer):
    """The daemon's call: log_metadata_axes for the records, open_writer with the axes' channels."""
    cfg = config.override(config.load(None), [f"log.writer={writer}"])
    knee_cfg = config.override(config.load(None), ["controller.mode=bouc-wen", "controller.preview_s=0.01"])
    main, per_axis = log_metadata_axes(cfg, [("hip", build.controller(cfg)), ("knee", build.controller(knee_cfg))],
                                       multi=True)
    path = tmp_path / "d.mcap"
    w = open_writer(cfg, path, main, None, axes=[AxisChannels("hip", True, True, True),
                                                 AxisChannels("knee", True, True, True)],
                    multi=True, axis_metadata=per_axis)
    _write_paced(w, tick_records(2, 200), 200)
    st = w.close()
    assert st.error is None and st.written == 200
    check_axes(str(path), 2, 200, ["hip", "knee"])
    assert metadata_of(load.load(path, axis="knee")[0])["controller_mode"] == "bouc-wen"
    assert metadata_of(load.load(path, axis="hip")[0])["controller_mode"] == "adaptive"
