"""``axes:`` in a config (issue 19): each axis a complete one-axis config, the shared sections
inherited, the two forms never mixed, every mistake exit 2 naming the key."""

from __future__ import annotations

import subprocess
import sys

import pytest

from bowdend import config
from bowdend.errors import ConfigError
from bowdend.runtime import bustopo

TWO = """
can: {interface: socketcan, channel: can0}
controller: {mode: adaptive, gamma_m: 2.0}
safety: {max_error: 0.5}
axes:
  - name: hip
    motor: {protocol: odrive, node_id: 1, rad_per_turn: -0.314}
    joint: {protocol: cia406, node_id: 5}
    reference: {kind: sine, amplitude: 0.2}
  - name: knee
    can: {interface: socketcan, channel: can2}
    motor: {protocol: cia402, node_id: 12, counts_per_rev: 16384}
    joint: {protocol: cia406, node_id: 6, can: {interface: socketcan, channel: can1}}
    controller: {mode: none}
    safety: {max_error: 0.9}
    reference: {kind: triangle, amplitude: 0.4}
"""


def test_each_axis_is_a_complete_one_axis_config_with_the_shared_sections_inherited():
    cfg = config.parse(TWO, "two.yaml")
    assert cfg.multi and [a.name for a in cfg.axes] == ["hip", "knee"]
    hip, knee = (a.cfg for a in cfg.axes)
    assert (hip.motor.protocol, hip.motor.rad_per_turn, knee.motor.protocol) == ("odrive", -0.314, "cia402")
    assert hip.controller.mode == "adaptive" and knee.controller.mode == "none"
    assert hip.controller.gamma_m == knee.controller.gamma_m == 2.0     # inherited, key by key
    assert (hip.safety.max_error, knee.safety.max_error) == (0.5, 0.9)
    assert (hip.reference.kind, knee.reference.amplitude) == ("sine", 0.4)
    assert hip.can["channel"] == "can0" and knee.can["channel"] == "can2"
    assert knee.joint.can == {"interface": "socketcan", "channel": "can1"}
    assert not hip.multi and hip.axes == ()
    # a one-axis config is the shorthand for one axis named axis0
    one = config.load(None)
    assert not one.multi and [a.name for a in one.axes] == ["axis0"] and one.axes[0].cfg.motor == one.motor


@pytest.mark.parametrize("text,key,words", [
    ("motor: {node_id: 3}\naxes: [{name: a}]", "motor", "cannot be given next to axes"),
    ("reference: {kind: sine}\naxes: [{name: a}]", "reference", "cannot be given next to axes"),
    ("axes: []", "axes", "expected a list"),
    ("axes: {name: a}", "axes", "expected a list"),
    ("axes: [{name: a}, {name: a, motor: {node_id: 2}}]", "axes[1].name", "names two axes"),
    ("axes: [{name: 1a}]", "axes[0].name", "not an axis name"),
    ("axes: [{name: a/b}]", "axes[0].name", "not an axis name"),
    ("axes: [{motor: {node_id: 2}}]", "axes[0].name", "not an axis name"),
    ("axes: [{name: a, moter: {}}]", "axes[0].moter", "did you mean 'motor'"),
    ("axes: [{name: a, loop: {rate_hz: 10}}]", "axes[0].loop", "unknown key"),
    ("axes: [{name: a, safety: {max_missed: 0.5}}]", "axes[0].safety.max_missed", "belongs to the loop"),
    ("axes: [{name: a, sim: {schedule: thread}}]", "axes[0].sim.schedule", "belongs to the loop"),
    ("axes: [{name: a, motor: {node_id: 300}}]", "axes[0].motor.node_id", "must be <="),
    ("axes: [{name: a, controller: {gamma: 5}}]", "axes[0].controller.gamma", "must be <="),
    ("controller: {gamma: 5}\naxes: [{name: a}]", "controller.gamma", "(axis a)"),
    ("axes: [{name: a, axes: []}]", "axes[0].axes", "unknown key"),
    ("axes: [{name: a, reference: {kind: stream, port: 47001}}, {name: b, motor: {node_id: 2}, joint: {node_id: 6},"
     " reference: {kind: stream, port: 47001}}]", "axes[1].reference.port", "needs its own port"),
])
def test_every_mistake_names_its_key(text, key, words):
    with pytest.raises(ConfigError) as e:
        config.parse(text, "f.yaml")
    assert e.value.key == key and words in str(e.value), str(e.value)


def test_set_addresses_one_axis_or_the_inherited_defaults():
    cfg = config.parse(TWO, "two.yaml")
    c2 = config.override(cfg, ["axis.knee.controller.mode=adaptive", "controller.gamma=0.3",
                               "axis.hip.reference.amplitude=0.1"])
    hip, knee = (a.cfg for a in c2.axes)
    assert knee.controller.mode == "adaptive" and hip.controller.gamma == knee.controller.gamma == 0.3
    assert hip.reference.amplitude == 0.1 and knee.reference.amplitude == 0.4
    for bad, words in ((["motor.node_id=3"], "each axis has its own motor"),
                       (["axis.elbow.motor.node_id=3"], "NAME one of hip, knee"),
                       (["axis.hip=3"], "axis.NAME.SECTION.KEY"),
                       (["axes[0].name=x"], "say axis.NAME.SECTION.KEY=VALUE"),
                       (["axes=[]"], "say axis.NAME.SECTION.KEY=VALUE")):
        with pytest.raises(ConfigError, match=words):
            config.override(cfg, bad)
    one = config.load(None)
    assert config.override(one, ["axis.axis0.controller.gamma=0.2"]).controller.gamma == 0.2


def test_buses_are_shared_by_what_they_say_and_checked_before_opening():
    cfg = config.parse(TWO, "two.yaml")
    specs = bustopo.plan(cfg)
    assert [s.args["channel"] for s in specs] == ["can0", "can2", "can1"]
    assert [[(a, r) for a, r, _ in s.devices] for s in specs] == [
        [("hip", "motor"), ("hip", "joint")], [("knee", "motor")], [("knee", "joint")]]
    bustopo.check(cfg)
    # both cables on one 1 Mbit/s bus at 1 kHz: each pair is ~42 % of it, together too much
    same = TWO.replace("channel: can2", "channel: can0").replace("channel: can1", "channel: can0")
    with pytest.raises(ConfigError, match=r"hip, knee on can.*above safety.max_bus_load"):
        bustopo.check(config.parse(same, "two.yaml"))
    bustopo.check(config.parse(same.replace("loop", "loop").replace("controller: {mode: adaptive",
                                                                      "loop: {rate_hz: 400}\ncontroller: {mode: adaptive"),
                               "two.yaml"))
    # two encoders answering on one id: refused, naming both axes
    clash = TWO.replace("node_id: 6, can: {interface: socketcan, channel: can1}", "node_id: 5")
    clash = clash.replace("channel: can2", "channel: can0")
    with pytest.raises(ConfigError, match=r"axis hip joint and axis knee joint both answer on CAN id 0x[0-9A-F]+ of this bus"):
        bustopo.check(config.parse(clash, "two.yaml"))


def test_check_config_lists_the_axes_and_refuses_a_mixed_file(tmp_path):
    good = tmp_path / "two.yaml"
    good.write_text(TWO)
    out = subprocess.run([sys.executable, "-m", "bowdend.cli", "check-config", str(good)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "2 axes on 3 buses" in out.stdout and "  hip: motor odrive node 1" in out.stdout
    assert "  knee: motor cia402 node 12" in out.stdout and "mode none" in out.stdout
    bad = tmp_path / "mixed.yaml"
    bad.write_text("motor: {node_id: 2}\n" + TWO)
    out = subprocess.run([sys.executable, "-m", "bowdend.cli", "check-config", str(bad)], capture_output=True, text=True)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "motor: cannot be given next to axes" in out.stderr


def test_the_shipped_multi_axis_examples_check():
    from pathlib import Path
    root = Path(__file__).resolve().parents[2] / "config"
    for name in ("rig-two-axes.yaml", "sim-two-axes.yaml"):
        cfg = config.load(root / name)
        assert cfg.multi and [a.name for a in cfg.axes] == ["hip", "knee"]
        assert len(bustopo.check(cfg)) == 2
