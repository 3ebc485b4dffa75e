"""Logs of several axes (issue #19): per-axis channels /bowdend/<name>/..., per-axis metadata,
``writer.axis(i)`` of both writers and of write_log, read back per axis; a one-axis log as before.

Values differ per axis (command = 1000 * axis + tick, ...) so a record routed to another axis's
channel fails the comparison."""

from __future__ import annotations

import json
import os
import time
import warnings

import numpy as np
import pytest
from mcap.reader import make_reader

from bowdend import config
from bowdend.errors import UsageError
from bowdend.log import channels, load, metadata, ports, schema, sink
from bowdend.log.metadata import metadata_of
from bowdend.log.proc import ProcessLogWriter
from bowdend.log.reader import read_ticks
from bowdend.log.schema import AxisChannels
from bowdend.log.writelog import write_log
from bowdend.log.writer import TickLogWriter
from bowdend.runtime import build
from bowdend.runtime.result import log_metadata, log_metadata_axes

NAMES4 = ["hip", "knee", "ankle", "toe"]


def tick(k: int, i: int, period_ns: int = 1_000_000) -> schema.TickRecord:
    return schema.TickRecord(i, (i + 1) * period_ns, 0.01 * i, 0.0, 0.0, 0.0, 1000.0 * k + i, 0.0, 0.0, 0.0,
                             1.0 + k, 0.05, -0.05, 3, 40_000 + i, k, 2)


def tension(k: int, i: int, period_ns: int = 1_000_000) -> schema.TensionRecord:
    return schema.TensionRecord(i, (i + 1) * period_ns, 10.0 * k + 0.5 * i)


def preview(k: int, i: int, period_ns: int = 1_000_000) -> schema.PreviewRecord:
    return schema.PreviewRecord(i, (i + 1) * period_ns, 0.001 * (k + 1), 0.0, 0.0, float(k), 0.0, k)


def setpoint(k: int, i: int, period_ns: int = 1_000_000) -> schema.SetpointRecord:
    return schema.SetpointRecord(i, (i + 1) * period_ns, 100 * k + i, 0.5 * k, 0.0, 0.0, 0, 0)


def every_channel(names: list[str]) -> list[AxisChannels]:
    return [AxisChannels(n, tension=True, setpoints=True, preview=True) for n in names]


def tick_records(n_axes: int, n: int, period_ns: int = 1_000_000) -> list[tuple[int, object]]:
    """(axis, record) in the daemon's order: per tick, each axis's tick, tension, preview, and a
    setpoint every 10th tick; an event every 50th."""
    out: list[tuple[int, object]] = []
    for i in range(n):
        for k in range(n_axes):
            out += [(k, tick(k, i, period_ns)), (k, tension(k, i, period_ns)), (k, preview(k, i, period_ns))]
            if i % 10 == 0:
                out.append((k, setpoint(k, i, period_ns)))
        if i % 50 == 0:
            out.append((0, schema.EventRecord(i, (i + 1) * period_ns, "axis.knee.x", 0, i, {"axis": "knee"})))
    return out


def check_axes(paths: list[str] | str, n_axes: int, n: int, names: list[str]) -> None:
    """Every per-axis channel of every axis holds that axis's records, all of them, in order."""
    paths = [paths] if isinstance(paths, str) else paths
    assert load.axes(paths[0]) == names
    for k, name in enumerate(names):
        topic = schema.axis_topic(schema.TOPIC, name, True)
        t = np.concatenate([read_ticks(p, topic=topic)["command"] for p in paths])
        assert np.array_equal(t, 1000.0 * k + np.arange(n)), name
        ten = channels.read_tension(paths, axis=name)
        assert np.array_equal(ten["tension"], 10.0 * k + 0.5 * np.arange(n))
        pre = channels.read_preview(paths, axis=name)
        assert np.array_equal(pre["transport_ticks"], np.full(n, k)) and np.array_equal(pre["tick"], np.arange(n))
        sp = channels.read_setpoints(paths, axis=name)
        assert np.array_equal(sp["seq"], 100 * k + np.arange(0, n, 10))
    events = channels.read_events(paths)
    assert [e.new for e in events] == list(range(0, n, 50)) and events[0].detail == {"axis": "knee"}


def topics_of(path) -> list[tuple[str, str]]:
    """(topic, schema name) of every channel, in channel id order (the summary's)."""
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    assert s is not None
    return [(c.topic, s.schemas[c.schema_id].name) for _, c in sorted(s.channels.items())]


def metadata_names(path) -> list[str]:
    with open(path, "rb") as f:
        return [m.name for m in make_reader(f).iter_metadata()]


# ------------------------------------------------------------------------------ topics

def test_axis_topic_inserts_the_name_only_for_a_log_of_several_axes():
    assert schema.axis_topic("/bowdend/tick", "hip", True) == "/bowdend/hip/tick"
    assert schema.axis_topic("/bowdend/setpoint_in", "knee-2", True) == "/bowdend/knee-2/setpoint_in"
    for topic in (schema.TOPIC, schema.TENSION_TOPIC, schema.PREVIEW_TOPIC, schema.SETPOINT_TOPIC):
        assert schema.axis_topic(topic, "hip", False) == topic
    assert AxisChannels("a") == ("a", False, False, False)


ONE_AXIS_TOPICS = [("/bowdend/tick", "bowdend/msg/Tick"), ("/bowdend/tension", "bowdend/msg/Tension"),
                   ("/bowdend/preview", "bowdend/msg/Preview"), ("/bowdend/setpoint_in", "bowdend/msg/SetpointIn"),
                   ("/bowdend/event", "bowdend/msg/Event")]


def test_a_one_axis_log_keeps_its_topics_channels_and_bytes(tmp_path, monkeypatch):
    """The axes form of one axis (multi False) writes the very file of the flags form."""
    monkeypatch.setattr(sink, "_clock_offset_ns", lambda: (5, 10, 5))
    recs = [r for _, r in tick_records(1, 300)]
    a, b = tmp_path / "flags.mcap", tmp_path / "axes.mcap"
    write_log(a, recs, metadata={"config": "x"}, tension=True, setpoints=True, preview=True, chunk_size=4096)
    write_log(b, recs, metadata={"config": "x"}, axes=every_channel(["axis0"]), chunk_size=4096)
    assert a.read_bytes() == b.read_bytes()
    assert topics_of(a) == ONE_AXIS_TOPICS
    assert metadata_names(a) == ["bowdend", "bowdend/clock"]
    assert "axes" not in read_ticks(a).metadata["bowdend"]
    assert load.axes(a) == ["axis0"] and load.layout(a) == (["axis0"], False)
    table, _ = load.load(a, axis="axis0")
    assert table.axis == "axis0" and len(table) == 300 and table.topic == schema.TOPIC
    assert len(channels.read_tension(a, axis="axis0")) == 300


def test_the_thread_writer_of_one_axis_writes_the_same_channels(tmp_path):
    w = TickLogWriter(tmp_path / "t.mcap", metadata={}, axes=[AxisChannels("axis0", True, False, True)], pace=False)
    w.start()
    assert w.axis(0) is w
    for i in range(20):
        w.axis(0).write(tick(0, i))
        w.write(tension(0, i))
        w.write(preview(0, i))
    assert w.close().written == 20
    assert topics_of(tmp_path / "t.mcap") == [ONE_AXIS_TOPICS[i] for i in (0, 1, 2, 4)]


def test_a_log_of_several_axes_has_each_axis_channels_in_order(tmp_path):
    path = tmp_path / "m.mcap"
    axes = [AxisChannels("hip", True, True, True), AxisChannels("knee", False, True, False)]
    write_log(path, [], metadata={"config": "x"}, axes=axes, multi=True,
              axis_metadata={"hip": {"controller_mode": "adaptive"}, "knee": {"controller_mode": "bouc-wen"}})
    assert topics_of(path) == [
        ("/bowdend/hip/tick", "bowdend/msg/Tick"), ("/bowdend/hip/tension", "bowdend/msg/Tension"),
        ("/bowdend/hip/preview", "bowdend/msg/Preview"), ("/bowdend/hip/setpoint_in", "bowdend/msg/SetpointIn"),
        ("/bowdend/knee/tick", "bowdend/msg/Tick"), ("/bowdend/knee/setpoint_in", "bowdend/msg/SetpointIn"),
        ("/bowdend/event", "bowdend/msg/Event")]
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    assert s is not None and len(s.schemas) == 5          # one Schema record per schema, shared by the axes
    assert metadata_names(path) == ["bowdend", "bowdend/clock", "bowdend/axis/hip", "bowdend/axis/knee"]
    meta = read_ticks(path, topic="/bowdend/knee/tick").metadata
    assert json.loads(meta["bowdend"]["axes"]) == ["hip", "knee"]
    assert meta["bowdend/axis/knee"] == {"controller_mode": "bouc-wen"}


def test_a_multi_config_of_one_axis_is_a_log_of_several_axes(tmp_path):
    """multi True with one axis: its topics carry its name (the config said axes:)."""
    path = tmp_path / "one.mcap"
    write_log(path, [tick(0, i) for i in range(5)], metadata={}, axes=[AxisChannels("axis0")], multi=True)
    assert topics_of(path)[0] == ("/bowdend/axis0/tick", "bowdend/msg/Tick")
    assert load.layout(path) == (["axis0"], True)
    table, _ = load.load(path)
    assert table.topic == "/bowdend/axis0/tick" and len(table) == 5


# ------------------------------------------------------------------------------ writers

@pytest.mark.parametrize("n_axes", [2, 4])
def test_write_log_routes_axis_records_to_their_channels(tmp_path, n_axes):
    path = tmp_path / "w.mcap"
    names = NAMES4[:n_axes]
    st = write_log(path, tick_records(n_axes, 400), metadata={}, axes=every_channel(names), multi=True,
                   chunk_size=8192)
    assert st.written == 400                  # the ticks (of the first axis: one per tick)
    check_axes(str(path), n_axes, 400, names)


@pytest.mark.parametrize("n_axes", [2, 4])
def test_the_thread_writer_routes_axis_records_to_their_channels(tmp_path, n_axes):
    path = tmp_path / "t.mcap"
    names = NAMES4[:n_axes]
    w = TickLogWriter(path, metadata={}, axes=every_channel(names), multi=True, flush_interval=0.002)
    w.start()
    ports_ = [w.axis(k) for k in range(n_axes)]
    for k, r in tick_records(n_axes, 600):
        ports_[k].write(r)
    st = w.close()
    assert st.error is None and st.dropped == 0 and st.rejected == 0 and st.written == 600
    check_axes(str(path), n_axes, 600, names)


def test_a_record_of_a_channel_the_axis_does_not_log_is_rejected_never_raised(tmp_path):
    path = tmp_path / "r.mcap"
    w = TickLogWriter(path, metadata={}, axes=[AxisChannels("a", True), AxisChannels("b")], multi=True, pace=False)
    w.start()
    w.axis(1).write(tick(1, 0))
    w.axis(1).write(tension(1, 0))      # b has no tension channel
    w.axis(1).write(object())           # not a record at all
    w.axis(0).write(tension(0, 0))
    st = w.close()
    assert st.rejected == 2 and st.error is None
    assert len(channels.read_tension(path, axis="a")) == 1 and len(channels.read_tension(path, axis="b")) == 0
    assert read_ticks(path, topic="/bowdend/b/tick")["command"].tolist() == [1000.0]
    with pytest.raises(IndexError, match="2 axes"):
        w.axis(2)


def test_the_axes_of_a_log_must_make_sense():
    with pytest.raises(ValueError, match="unique"):
        TickLogWriter("/nonexistent/x.mcap", metadata={}, axes=[AxisChannels("a"), AxisChannels("a")], multi=True)
    with pytest.raises(ValueError, match="one axis"):
        TickLogWriter("/nonexistent/x.mcap", metadata={}, axes=[AxisChannels("a"), AxisChannels("b")])
    with pytest.raises(ValueError, match="does not have"):
        ProcessLogWriter("/nonexistent/x.mcap", metadata={}, axes=[AxisChannels("a")], multi=True,
                         axis_metadata={"z": {}})
    with pytest.raises(ValueError, match="in axes"):
        TickLogWriter("/nonexistent/x.mcap", metadata={}, axes=[AxisChannels("a")], tension=True)
    with pytest.raises(ValueError, match="at most 32"):
        ProcessLogWriter("/nonexistent/x.mcap", metadata={}, axes=[AxisChannels(f"a{i}") for i in range(33)],
                         multi=True)


def test_the_pipe_frame_tag_carries_the_axis_in_its_upper_bits(tmp_path):
    """Golden bytes from the table in bowdend.log.ports: tag = kind | axis << 3 (TICK 0, TENSION 1,
    SETPOINT 2, EVENT 3, PREVIEW 4; DROPPED 7), then the CDR payload."""
    w = ProcessLogWriter(tmp_path / "x.mcap", metadata={}, multi=True,
                         axes=[AxisChannels("a"), AxisChannels("b", True, True, True), AxisChannels("c", preview=True)])
    r, wfd = os.pipe()
    try:
        w._fd = wfd                        # the pipe a started writer writes to (no child here)
        w.write(tick(0, 0))
        w.axis(1).write(tick(1, 0))
        w.axis(1).write(tension(1, 0))
        w.axis(1).write(setpoint(1, 0))
        w.axis(2).write(preview(2, 0))
        w.axis(2).write(schema.EventRecord(0, 1_000_000, "k", 1, 2, None))
        w.axis(2).write(tension(2, 0))     # c has no tension channel: refused on this side
        w._flush()
        got = os.read(r, 1 << 16)
    finally:
        os.close(r)
        os.close(wfd)
    body = (b"\x00" + schema.encode(tick(0, 0)) + b"\x08" + schema.encode(tick(1, 0))
            + b"\x09" + schema.encode_tension(tension(1, 0)) + b"\x0a" + schema.encode_setpoint(setpoint(1, 0))
            + b"\x14" + schema.encode_preview(preview(2, 0)))
    assert got[:len(body)] == body
    assert got[len(body):len(body) + 1] == b"\x03"          # the event: one channel, axis bits 0
    assert w._rejected_here == 1
    assert ports.FRAME_KIND[b"\x1c"] == sink.PREVIEW | 3 << sink.AXIS_SHIFT
    assert ports.FRAME_SIZE[b"\x08"] == schema.PAYLOAD_SIZE and ports.FRAME_SIZE[b"\x07"] == 8
    assert b"\x0b" not in ports.FRAME_SIZE                    # an event of axis 1: not a frame


# ------------------------------------------------------------------------------ rotation

def test_rotation_with_two_axes_cuts_between_ticks_and_every_part_has_every_axis(tmp_path):
    path = tmp_path / "r.mcap"
    names = ["hip", "knee"]
    meta = {"hip": {"controller_mode": "adaptive"}, "knee": {"controller_mode": "bouc-wen"}}
    w = TickLogWriter(path, metadata={"config": "x"}, axes=every_channel(names), multi=True, axis_metadata=meta,
                      rotate_s=0.5, pace=False, flush_interval=0.001)
    w.start()
    recs = tick_records(2, 2200)
    ports_ = [w.axis(0), w.axis(1)]
    for j in range(0, 2200, 37):                  # 37 ticks at a time, as a loop at 1 kHz would
        for k, r in recs:
            if j <= r.tick < j + 37:
                ports_[k].write(r)
        w.wake()
        time.sleep(0.004)
    st = w.close()
    assert st.error is None and st.dropped == 0 and st.written == 2200
    assert len(w.paths) >= 4
    check_axes(w.paths, 2, 2200, names)
    for p in w.paths:
        assert metadata_names(p)[:4] == ["bowdend", "bowdend/clock", "bowdend/axis/hip", "bowdend/axis/knee"]
        hip = read_ticks(p, topic="/bowdend/hip/tick")["tick"]
        knee = read_ticks(p, topic="/bowdend/knee/tick")["tick"]
        assert np.array_equal(hip, knee) and len(hip)        # each part holds whole ticks of both axes
        for name in names:
            for rows in (channels.read_tension(p, name), channels.read_preview(p, name)):
                assert np.array_equal(rows["tick"], hip)
        table, _ = load.load(p, axis="knee")
        assert metadata_of(table)["controller_mode"] == "bouc-wen"


# ------------------------------------------------------------------------------ metadata and reading

def _two_controllers():
    hip = config.load(None)
    knee = config.override(config.load(None), ["controller.mode=bouc-wen", "controller.preview_s=0.01"])
    return hip, build.controller(hip), build.controller(knee)


def test_per_axis_metadata_is_merged_into_each_axis_table(tmp_path):
    cfg, c_hip, c_knee = _two_controllers()
    main, per_axis = log_metadata_axes(cfg, [("hip", c_hip), ("knee", c_knee)], multi=True)
    assert json.loads(main["axes"]) == ["hip", "knee"]
    assert not set(main) & set(metadata.AXIS_KEYS) and main["config"] == cfg.text
    assert set(per_axis) == {"hip", "knee"} and per_axis["knee"]["controller_mode"] == "bouc-wen"
    path = tmp_path / "m.mcap"
    write_log(path, tick_records(2, 50), metadata=main, axes=every_channel(["hip", "knee"]), multi=True,
              axis_metadata=per_axis)
    for name, c, mode in (("hip", c_hip, "adaptive"), ("knee", c_knee, "bouc-wen")):
        table, notes = load.load(path, axis=name)
        assert notes == [] and table.axis == name and len(table) == 50
        meta = metadata_of(table)
        assert meta["controller_mode"] == mode and meta["version"] == main["version"]
        assert meta == {**main, **per_axis[name]}
        assert metadata.controller_from_metadata(meta).mode == c.mode
    first, _ = load.load(path)                          # no axis: the first
    assert first.axis == "hip" and first["command"][1] == 1.0
    # one axis of a one-axis config: the record of before, no per-axis ones
    one, none = log_metadata_axes(cfg, [("axis0", c_hip)], multi=False)
    assert one == log_metadata(cfg, c_hip) and none == {}


def test_an_unknown_axis_is_refused_naming_the_ones_the_log_has(tmp_path):
    path = tmp_path / "m.mcap"
    write_log(path, tick_records(2, 5), metadata={}, axes=every_channel(["hip", "knee"]), multi=True)
    with pytest.raises(UsageError, match=r"no axis 'elbow' in this log \(its axes: hip, knee\)"):
        load.load(path, axis="elbow")
    for read in (channels.read_tension, channels.read_preview, channels.read_setpoints):
        with pytest.raises(UsageError, match="its axes: hip, knee"):
            read(path, axis="elbow")
    one = tmp_path / "one.mcap"
    write_log(one, [tick(0, 0)], metadata={})
    with pytest.raises(UsageError, match=r"its axes: axis0\)"):
        load.load(one, axis="hip")


def test_the_tick_reader_reads_the_topic_asked_of_the_tick_schema_only(tmp_path):
    path = tmp_path / "m.mcap"
    write_log(path, tick_records(2, 30), metadata={}, axes=every_channel(["hip", "knee"]), multi=True)
    default = read_ticks(path)                           # /bowdend/tick: not in a log of several axes
    assert not default.has_tick_channel and len(default) == 0
    knee = read_ticks(path, topic="/bowdend/knee/tick")
    assert knee.has_tick_channel and np.array_equal(knee["command"], 1000.0 + np.arange(30))
    assert not read_ticks(path, topic="/bowdend/knee/tension").has_tick_channel   # another schema
    # the ticks of both axes interleaved, nothing else in the chunks: still read in one piece
    only = tmp_path / "only.mcap"
    write_log(only, [(k, tick(k, i)) for i in range(3000) for k in (0, 1)], metadata={},
              axes=[AxisChannels("a"), AxisChannels("b")], multi=True)
    b = read_ticks(only, topic="/bowdend/b/tick")
    assert np.array_equal(b["command"], 1000.0 + np.arange(3000)) and np.array_equal(b["tick"], np.arange(3000))


def test_the_axes_of_a_log_whose_axes_metadata_is_lost_come_from_its_channels(tmp_path):
    path = tmp_path / "m.mcap"
    write_log(path, tick_records(2, 5), metadata={}, axes=every_channel(["hip", "knee"]), multi=True)
    data = path.read_bytes().replace(b"\x04\x00\x00\x00axes", b"\x04\x00\x00\x00axez")   # the key renamed
    lost = tmp_path / "lost.mcap"
    lost.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert load.layout(lost) == (["hip", "knee"], True)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(path.read_bytes().replace(b'["hip", "knee"]', b'{"hip": "knee"}'))
    with pytest.raises(UsageError, match="not a list of axis names"):
        load.axes(bad)
