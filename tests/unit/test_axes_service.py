"""Several axes at the service's edges (#19): `bowdend set axis.NAME.KEY` routed to one axis,
the summary and `bowdend status` with one row per axis, the systemd status line, the live
view's per-axis channels and setpoint topics, and the Foxglove layout built from the names."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path
from types import SimpleNamespace

import pytest

from bowdend import config
from bowdend.commands import print_summary
from bowdend.control.backlash import Backlash
from bowdend.control.metrics import ErrorSummary
from bowdend.errors import ConfigError
from bowdend.live import intake, layout
from bowdend.live.server import channel_frames, frames, header
from bowdend.live.sink import LiveSink
from bowdend.log import schema
from bowdend.runtime import changes
from bowdend.runtime.axis import Axis
from bowdend.runtime.gate import TickClock
from bowdend.runtime.inputs import Inputs
from bowdend.runtime.result import RunResult
from bowdend.service.commands import absolute_paths, format_status
from bowdend.service.notify import status_line

REPO = Path(__file__).resolve().parents[2]
TWO = """
can: {interface: virtual, channel: unit-axes}
controller: {mode: adaptive, gamma: 0.5}
sim: {enabled: true}
axes:
  - name: hip
    motor: {protocol: odrive, node_id: 1}
    joint: {protocol: cia406, node_id: 5}
    reference: {kind: sine, amplitude: 0.2, frequency: 0.5}
  - name: knee
    motor: {protocol: odrive, node_id: 2}
    joint: {protocol: cia406, node_id: 6}
    reference: {kind: triangle, amplitude: 0.3}
"""


def two(tmp_path: Path) -> config.Config:
    p = tmp_path / "two.yaml"
    p.write_text(TWO)
    return config.load(str(p))


# --- set axis.NAME.KEY ---------------------------------------------------------------------

def test_route_sends_each_key_to_its_axis_and_refuses_what_names_none():
    names = ["hip", "knee"]
    assert changes.route(["axis.knee.reference.amplitude=0.1"], names, True) == {1: ["reference.amplitude=0.1"]}
    # an inherited section without a name: every axis; in the order given
    assert changes.route(["controller.gamma=2", "axis.hip.controller.gamma=3"], names, True) == {
        0: ["controller.gamma=2", "controller.gamma=3"], 1: ["controller.gamma=2"]}
    with pytest.raises(ConfigError, match=r"own reference: say axis\.NAME\.reference\.amplitude.*hip, knee"):
        changes.route(["reference.amplitude=0.1"], names, True)
    with pytest.raises(ConfigError, match="NAME one of hip, knee"):
        changes.route(["axis.ankle.reference.amplitude=0.1"], names, True)
    with pytest.raises(ConfigError, match="cannot change while running"):
        changes.route(["axis.hip.loop.rate_hz=500"], names, True)
    with pytest.raises(ConfigError, match="cannot change while running"):
        changes.route(["safety.max_error=1"], names, True)
    # one axis: as before, and its own name works too
    assert changes.route(["reference.amplitude=0.1"], ["axis0"], False) == {0: ["reference.amplitude=0.1"]}
    assert changes.route(["axis.axis0.reference.amplitude=0.1"], ["axis0"], False) == {
        0: ["reference.amplitude=0.1"]}


class Events:
    def __init__(self) -> None:
        self.records: list = []

    def write(self, rec) -> None:
        self.records.append(rec)


def test_a_change_for_one_axis_changes_that_axis_only_and_its_event_names_it(tmp_path):
    cfg = two(tmp_path)
    axes = [Axis(a.cfg, a.name, TickClock(), 1_000_000) for a in cfg.axes]
    log = SimpleNamespace(info=lambda *a, **k: None)
    inputs = Inputs(cfg, axes, [], log)
    p = inputs.submit(["axis.knee.reference.amplitude=0.1"], stopping=False)
    assert [(c.key, c.old, c.new) for c in p.changes] == [("axis.knee.reference.amplitude", 0.3, 0.1)]
    out = Events()
    inputs.apply_changes(42, 7, 1.0, False, out)
    assert p.wait(0) == 42 and p.error is None
    assert axes[1].live_cfg.reference.amplitude == 0.1 and axes[0].live_cfg.reference.amplitude == 0.2
    (ev,) = out.records
    assert (ev.tick, ev.key, ev.old, ev.new, ev.detail) == (42, "reference.amplitude", 0.3, 0.1, {"axis": "knee"})
    assert inputs.events == [{"tick": 42, "axis": "knee", "key": "reference.amplitude", "old": 0.3, "new": 0.1}]

    # a controller key without a name: every axis, one event each, with the controller's keys
    inputs.submit(["controller.gamma=0.8"], stopping=False)
    inputs.apply_changes(43, 8, 1.0, False, out)
    assert [ax.live_cfg.controller.gamma for ax in axes] == [0.8, 0.8]
    evs = out.records[1:]
    assert [e.detail["axis"] for e in evs] == ["hip", "knee"]
    assert all(e.key == "controller.gamma" and e.detail["controller_mode"] == "adaptive" for e in evs)
    assert all(json.loads(e.detail["controller"])["gamma"] == 0.8 for e in evs)

    # refused whole: nothing of either axis changed, nothing queued
    with pytest.raises(ConfigError, match="hip, knee"):
        inputs.submit(["axis.hip.reference.amplitude=0.05", "reference.frequency=2"], stopping=False)
    assert not inputs.changes


def test_two_axes_change_at_one_tick_or_not_at_all(tmp_path):
    cfg = two(tmp_path)
    axes = [Axis(a.cfg, a.name, TickClock(), 1_000_000) for a in cfg.axes]
    inputs = Inputs(cfg, axes, [], SimpleNamespace(info=lambda *a, **k: None))
    p = inputs.submit(["axis.hip.reference.amplitude=0.05", "axis.knee.reference.amplitude=0.06"], stopping=False)
    axes[1].refusal = lambda prepared: "would leave safety.joint_limits"      # the loop refuses knee's part
    inputs.apply_changes(5, 5, 0.0, False, None)
    assert p.wait(0) is None and p.error == "axis knee: would leave safety.joint_limits"
    assert [ax.live_cfg.reference.amplitude for ax in axes] == [0.2, 0.3]       # hip's part not applied either


def test_a_relative_path_of_one_axis_is_made_absolute_before_sending(tmp_path):
    out = absolute_paths(["axis.hip.reference.path=gait.csv", "axis.hip.reference.amplitude=0.1"], cwd=tmp_path)
    assert out == [f'axis.hip.reference.path="{tmp_path / "gait.csv"}"', "axis.hip.reference.amplitude=0.1"]


# --- the summary and status -----------------------------------------------------------------

def _axis(name, rmse, fault=None, sp=None):
    return {"name": name, "errors": ErrorSummary(100, rmse, 2 * rmse, rmse / 2, rmse).as_dict(),
            "estimates": Backlash(1.0, 0.05, -0.04)._asdict(), "delay": {"preview_s": 0.0125, "estimated": True},
            "reference": "sine", "setpoints": sp or {}, "fault": fault}


def test_summary_of_two_axes_has_a_row_each_and_names_the_faulting_one():
    r = RunResult(ticks=3000, running_ticks=2900, missed=2, rate_hz=1000.0, step_ns_p50=40000, step_ns_p99=90000,
                  drive_idle=True, fault="axis knee: joint position 0.5000 rad outside safety.joint_limits",
                  fault_axis="knee", commanded=True)
    r.axes = [_axis("hip", 1e-3), _axis("knee", 2e-2, fault=r.fault, sp={"received": 5})]
    r.changes = [{"tick": 7, "axis": "knee", "key": "reference.amplitude", "old": 0.3, "new": 0.1}]
    out = io.StringIO()
    print_summary(r, out=out)
    assert out.getvalue().splitlines() == [
        "ticks            3000 (2900 tracking), missed deadlines 2",
        "axes             2 (errors and peak in rad, estimates in rad)",
        "  axis  RMSE       last half  peak       m       c_r      c_l      preview       reference",
        "  hip   1.000e-03  5.000e-04  2.000e-03  1.0000  +0.0500  -0.0400  12.5 ms auto  sine",
        "  knee  2.000e-02  1.000e-02  4.000e-02  1.0000  +0.0500  -0.0400  12.5 ms auto  sine       FAULT",
        "step time        p50 40.0 µs, p99 90.0 µs at 1000 Hz (0 of 5800 axis steps prepared in the spin)",
        "drive idle       yes",
        "log              (none)",
        "setpoints        knee: received 5",
        "changed          tick 7: axis.knee.reference.amplitude 0.3 -> 0.1",
        "FAULT            axis knee: joint position 0.5000 rad outside safety.joint_limits (every axis stopped)",
    ]
    d = r.as_dict()
    assert [a["name"] for a in d["axes"]] == ["hip", "knee"] and d["fault_axis"] == "knee"
    assert "axes" not in RunResult().as_dict()            # a one-axis run's JSON as before


def test_status_of_two_axes_has_a_row_each():
    st = {"state": "running", "uptime_s": 3.0, "ticks": 3000, "running_ticks": 2900, "missed": 0,
          "step_ns_p50": 40000.0, "step_ns_p99": 90000.0, "m": 1.0, "c_r": 0.05, "c_l": -0.04, "rmse_10s": 1e-3,
          "fault": None, "fault_axis": None, "log": None, "reference": "sine", "setpoints": {}, "changes": [],
          "axes": [{"name": "hip", "rmse_10s": 1e-3, "m": 1.0, "c_r": 0.05, "c_l": -0.04, "fault": None,
                    "delay": {"preview_s": 0.002, "estimated": False}, "reference": "sine", "setpoints": {}},
                   {"name": "knee", "rmse_10s": None, "m": 1.0, "c_r": 0.0, "c_l": 0.0, "fault": None,
                    "delay": {"preview_s": 0.002, "estimated": False}, "reference": "stream",
                    "setpoints": {"received": 3, "port": 47001}}]}
    lines = format_status({"pid": 9, "status": st}).splitlines()
    assert lines[3:8] == [
        "axes             2 (RMSE of the last 10 s and estimates in rad)",
        "  axis  RMSE 10 s  m       c_r      c_l      preview  reference",
        "  hip   1.000e-03  1.0000  +0.0500  -0.0400  2.0 ms   sine",
        "  knee  n/a        1.0000  +0.0000  +0.0000  2.0 ms   stream",
        "faults           none",
    ]
    assert "setpoints        knee: received 3, port 47001" in lines
    assert not any(x.startswith(("estimates", "RMSE last", "reference ")) for x in lines)
    assert status_line(st) == ("running 3 s, ticks 3000, missed 0, 2 axes, worst rmse(10 s) 1.00e-03 rad (hip)")
    faulted = format_status({"pid": 9, "status": {"state": "faulted", "fault": "axis knee: x", "fault_axis": "knee"}})
    assert "faulted axis     knee (every axis stopped)" in faulted.splitlines()


# --- the live view --------------------------------------------------------------------------

def test_frame_header_golden_bytes_carry_the_channel_in_the_length_words_top_byte():
    # <I q>: length word (channel << 24 | size) little-endian, then log_time i64 little-endian
    assert header(140, 1, 0) == bytes.fromhex("8c000000" "0100000000000000")
    assert header(140, 1, 2) == bytes.fromhex("8c000002" "0100000000000000")
    buf = header(3, 10, 0) + b"abc" + header(2, 11, 1) + b"de"
    assert list(channel_frames(io.BytesIO(buf))) == [(0, 10, b"abc"), (1, 11, b"de")]
    assert list(frames(io.BytesIO(buf))) == [(10, b"abc"), (11, b"de")]


def _rec(tick, t_ns):
    return schema.TickRecord(tick, t_ns, *([0.0] * 11), 0, 0, 0, 2)


def test_the_sink_decimates_each_axis_on_its_own_grid_onto_its_channel():
    sink = LiveSink(rate_hz=100.0, axes=["hip", "knee"])
    assert sink.topics == ["/bowdend/hip/tick", "/bowdend/knee/tick"]
    assert sink.setpoint_topics == ["/bowdend/hip/setpoint", "/bowdend/knee/setpoint"]
    assert LiveSink().topics == [schema.TOPIC] and LiveSink().setpoint_topics == [intake.TOPIC]
    sent = []
    sink._publish = lambda rec, channel=0: sent.append((channel, rec.tick))
    for k in range(25):                      # 1 kHz for 25 ms
        sink.write(_rec(k, k * 1_000_000))
        sink.write_axis(1, _rec(k, k * 1_000_000))
    sink.write_axis(5, _rec(0, 0))           # no such axis: dropped, no error
    assert sent == [(0, 0), (1, 0), (0, 10), (1, 10), (0, 20), (1, 20)]


def test_setpoints_of_each_axis_topic_reach_that_axis_only():
    out = io.StringIO()
    lis = intake.SetpointIntake(out, 1000.0, ["/bowdend/hip/setpoint", "/bowdend/knee/setpoint"])
    a = SimpleNamespace(id=1)
    lis.on_client_advertise(a, SimpleNamespace(id=1, topic="/bowdend/knee/setpoint", encoding="json"))
    lis.on_client_advertise(a, SimpleNamespace(id=2, topic="/bowdend/hip/setpoint", encoding="json"))
    lis.on_client_advertise(a, SimpleNamespace(id=3, topic="/bowdend/setpoint", encoding="json"))
    lis.on_message_data(a, 1, b"{}")
    lis.on_message_data(a, 2, b"{}")
    lis.on_message_data(a, 3, b"{}")
    assert out.getvalue().splitlines() == ["spa 1 e30=", "sp e30="]      # '{}' is e30= in base64
    assert intake.parse_line("spa 1 e30=\n") == ("spa", (1, b"{}"))
    assert intake.parse_line("spa 0 e30=\n")[0] == "?" and intake.parse_line("spa x e30=\n")[0] == "?"

    from bowdend.stream import wire
    sink = LiveSink(accept_setpoints=True, axes=["hip", "knee"])
    sink._wire = wire
    sink._read_setpoints(io.BytesIO(b"".join(intake.setpoint_line(b'{"position": %d}' % i, i % 2).encode()
                                             for i in range(4)) + b"spa 7 e30=\n" + b"sp bad*\n"))
    assert [s.position for s in sink.poll_setpoints(10, axis=1)] == [1.0, 3.0]
    assert [(s.seq, s.position) for s in sink.poll_setpoints(10, axis=0)] == [(0, 0.0), (1, 2.0)]
    assert sink.poll_setpoints(10, axis=2) == [] and sink.setpoints_received == 4
    assert sink.setpoints_malformed == 2 and sink.malformed_for(0) == 2 and sink.malformed_for(1) == 0


# --- the Foxglove layout --------------------------------------------------------------------

def _leaves(node):
    if isinstance(node, str):
        yield node
    else:
        yield from _leaves(node["first"])
        yield from _leaves(node["second"])


def test_the_one_axis_layout_is_the_committed_file():
    assert layout.text(layout.build()) == (REPO / "config" / "foxglove-layout.json").read_text(encoding="utf-8")


@pytest.mark.parametrize("names", [["hip", "knee"], ["a", "b", "c", "d"]])
def test_a_layout_of_several_axes_plots_every_axis_channel(names):
    doc = layout.build(names)
    panels = doc["configById"]
    assert sorted(_leaves(doc["layout"])) == sorted(panels)
    seen: dict[str, set] = {n: set() for n in names}
    for panel in panels.values():
        for p in [s["value"] for s in panel["paths"]] + ([panel["xAxisPath"]["value"]] if "xAxisPath" in panel else []):
            topic, _, field = p.rpartition(".")
            head, bowdend, name, tick = topic.split("/")
            assert (head, bowdend, tick) == ("", "bowdend", "tick") and name in seen, p
            assert field in schema.FIELD_NAMES, p
            seen[name].add(field)
    for n in names:
        assert {"reference", "joint_position", "error", "m", "c_r", "c_l", "motor_position"} <= seen[n]
    assert not math.isnan(doc["layout"]["splitPercentage"])
    with pytest.raises(ValueError):
        layout.build(["hip", "hip"])


def test_the_committed_layout_of_the_issues_example_is_the_built_one():
    assert layout.text(layout.build(["hip", "knee"])) == \
        (REPO / "config" / "foxglove-layout-hip-knee.json").read_text(encoding="utf-8")


def test_bowdend_layout_writes_the_layout_of_a_configs_axes(tmp_path, capsys):
    from bowdend import cli
    out = tmp_path / "layout.json"
    assert cli.main(["layout", "-c", str(REPO / "config" / "sim-two-axes.yaml"), "-o", str(out)]) == 0
    assert out.read_text(encoding="utf-8") == layout.text(layout.build(["hip", "knee"]))
    assert f"wrote {out} (Foxglove layout, 2 axes)" in capsys.readouterr().err
    assert cli.main(["layout"]) == 0                                   # the embedded default: one axis
    assert capsys.readouterr().out == (REPO / "config" / "foxglove-layout.json").read_text(encoding="utf-8")
    assert cli.main(["layout", "-o", str(tmp_path / "no" / "dir" / "x.json")]) == 2
    assert "cannot write the layout" in capsys.readouterr().err
    assert cli.main(["layout", "-c", str(tmp_path / "missing.yaml")]) == 2


class FoxSink:
    """A live sink accepting setpoints: per axis, what a Foxglove client published on its topic."""
    accept_setpoints = True

    def __init__(self, per_axis: dict[int, list]) -> None:
        self.per_axis = per_axis

    def poll_setpoints(self, n, axis=0):
        q = self.per_axis.get(axis, [])
        out, self.per_axis[axis] = q[:n], q[n:]
        return out

    def malformed_for(self, axis):
        return 10 + axis


def test_foxglove_setpoints_of_each_axis_go_to_that_axis_pending(tmp_path):
    cfg = two(tmp_path)
    axes = [SimpleNamespace(live_cfg=a.cfg, peak_velocity=0.5, pending=[], source=None) for a in cfg.axes]
    inputs = Inputs(cfg, axes, [FoxSink({0: ["h1"], 1: ["k1", "k2"]})], None)
    inputs.take_setpoints(False, 1, spin=True)         # before RUNNING: counted, not played
    assert inputs.before_running == [1, 2] and axes[0].pending == axes[1].pending == []
    inputs.setpoint_sinks[0].per_axis = {1: ["k3"]}
    inputs.take_setpoints(True, 2, spin=True)
    assert axes[0].pending == [] and axes[1].pending == [("k3", 1)]      # source 1: the live view
    assert inputs.counts(1) == {"foxglove_malformed": 11, "before_running": 2}


def test_an_axis_made_a_stream_at_run_time_gets_its_own_socket(tmp_path):
    import socket

    from tests.support.net import free_udp_port
    port = free_udp_port()
    cfg = config.override(two(tmp_path), [f"axis.knee.reference.port={port}"])     # its port, from the start
    axes = [Axis(a.cfg, a.name, TickClock(), 1_000_000) for a in cfg.axes]
    inputs = Inputs(cfg, axes, [], SimpleNamespace(info=lambda *a, **k: None))
    try:
        inputs.submit(["axis.knee.reference.kind=stream"], stopping=False)
        inputs.apply_changes(3, 3, 0.0, False, None)
        assert inputs.receivers[0] is None and inputs.receivers[1].port == port
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.sendto(b'{"seq": 0, "position": 0.01}', ("127.0.0.1", port))
        tx.close()
        for tick in range(4, 200):
            inputs.take_setpoints(True, tick, spin=True)
            if axes[1].pending:
                break
        assert axes[0].pending == [] and [(sp.position, src) for sp, src in axes[1].pending] == [(0.01, 0)]
        assert inputs.counts(1)["received"] == 1 and inputs.counts(0) == {}
    finally:
        inputs.close()
