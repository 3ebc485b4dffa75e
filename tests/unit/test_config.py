"""Config parsing: every error names the file and the dotted key; exit 2 before any CAN traffic."""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import can
import pytest

from bowdend import cli, config
from bowdend.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "rig.yaml"
    p.write_text(textwrap.dedent(text))
    return p


def test_embedded_default_is_the_simulated_rig():
    cfg = config.load(None)
    assert cfg.source == config.EMBEDDED
    assert cfg.sim.enabled and cfg.can == {"interface": "virtual", "channel": "bowden"}
    assert cfg.loop.rate_hz == 1000 and cfg.motor.protocol == "odrive" and cfg.joint.protocol == "cia406"
    assert cfg.text == (REPO / "config" / "default.yaml").read_text()


@pytest.mark.parametrize("name", ["default.yaml", "rig-odrive.yaml"])
def test_shipped_configs_parse(name):
    cfg = config.load(REPO / "config" / name)
    assert cfg.motor.rad_per_turn != 0


def test_issue_contract_keys(tmp_path):
    p = write(tmp_path, """
        can: {interface: virtual, channel: bowden}
        loop: {rate_hz: 1000}
        motor: {protocol: odrive, node_id: 1, rad_per_turn: 6.283185307}
        joint: {protocol: cia406, node_id: 5, counts_per_rev: 16384}
        controller: {mode: adaptive}
        reference: {kind: sine, amplitude: 0.2, frequency: 0.5}
        sim: {enabled: true}
        log: {path: "logs/bowdend-{time}.mcap"}
    """)
    cfg = config.load(p)
    assert cfg.motor.rad_per_turn == pytest.approx(2 * math.pi)
    assert cfg.log.path == "logs/bowdend-{time}.mcap"


@pytest.mark.parametrize("text, key, words", [
    ("controller: {gama: 0.2}", "controller.gama", "did you mean 'gamma'"),
    ("loop: {rate_hz: fast}", "loop.rate_hz", "expected a number"),
    ("joint: {node_id: 200}", "joint.node_id", "<= 127"),
    ("controller: {mode: smart}", "controller.mode", "not one of"),
    ("motor: {protocol: canopen-magic}", "motor.protocol", "not one of"),
    ("can: {channel: can0}", "can.interface", "required"),
    ("sim: {enabled: yes please}", "sim.enabled", "true or false"),
    ("sim: {plant: {drive_tua: 0.01}}", "sim.plant", "drive_tua"),
    ("controller: {initial: {c_r: -0.1}}", "controller.initial.c_r", ">= 0"),
    ("logg: {path: x}", "logg", "did you mean 'log'"),
])
def test_errors_name_file_key_and_problem(tmp_path, text, key, words):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        config.load(p)
    assert e.value.file == str(p) and e.value.key == key
    assert words in str(e.value) and str(p) in str(e.value)


def test_not_yaml_and_not_a_mapping(tmp_path):
    with pytest.raises(ConfigError, match="not valid YAML"):
        config.load(write(tmp_path, "loop: {rate_hz: [1000"))
    with pytest.raises(ConfigError, match="mapping"):
        config.load(write(tmp_path, "- a\n- b\n"))
    with pytest.raises(ConfigError, match="cannot read"):
        config.load(tmp_path / "missing.yaml")


def test_override_revalidates():
    cfg = config.override(config.load(None), ["controller.mode=none", "loop.rate_hz=500"])
    assert cfg.controller.mode == "none" and cfg.loop.rate_hz == 500.0
    with pytest.raises(ConfigError, match="controller.gamma"):
        config.override(cfg, ["controller.gamma=2"])


def test_config_objects_are_frozen():
    cfg = config.load(None)
    with pytest.raises(Exception):
        cfg.loop.rate_hz = 5  # type: ignore[misc]


def test_bad_config_exits_2_before_any_can_traffic(tmp_path, capsys):
    p = write(tmp_path, """
        can: {interface: virtual, channel: cfg-test}
        sim: {enabled: true}
        controller: {gama: 0.2}
    """)
    observer = can.Bus(interface="virtual", channel="cfg-test")
    try:
        assert cli.main(["run", "-c", str(p), "--duration", "0.2", "--no-log"]) == 2
        assert observer.recv(timeout=0.3) is None
    finally:
        observer.shutdown()
    err = capsys.readouterr().err
    assert str(p) in err and "controller.gama" in err and "gamma" in err
    assert cli.main(["check-config", str(p)]) == 2


def test_protocol_keys_are_checked_against_the_protocols_settings(tmp_path):
    cfg = config.load(write(tmp_path, "motor: {protocol: odrive, feedback: rtr}"))
    assert cfg.motor.settings.feedback == "rtr"
    with pytest.raises(ConfigError) as e:
        config.load(write(tmp_path, "motor: {protocol: odrive, feedbak: rtr}"))
    assert e.value.key == "motor.feedbak" and "did you mean 'feedback'" in str(e.value)
    with pytest.raises(ConfigError) as e:
        config.load(write(tmp_path, "motor: {protocol: odrive, feedback: sometimes}"))
    assert e.value.key == "motor.feedback" and "not one of" in str(e.value)
    with pytest.raises(ConfigError) as e:
        config.load(write(tmp_path, "joint: {protocol: cia406, count_per_rev: 4096}"))
    assert "did you mean 'counts_per_rev'" in str(e.value)


def test_bus_load_is_computed_and_a_too_busy_config_refused(tmp_path):
    from bowdend.runtime import bustopo
    cfg = config.load(None)
    share, fps = bustopo.load(bustopo.plan(cfg)[0], cfg)
    # ODrive Set_Input_Pos (8) + estimates (8) + SYNC (0) + TPDO1 (4) per tick at 1 kHz:
    # (47+64+24) + (47+64+24) + (47+0+8) + (47+32+16) = 420 bits/tick -> 42 % of 1 Mbit/s
    assert fps == 4000 and share == pytest.approx(0.42)
    bustopo.check(config.override(cfg, ["loop.rate_hz=5000"]))   # a virtual bus has no bitrate
    busy = config.override(cfg, ["can.interface=socketcan", "can.channel=can0", "loop.rate_hz=2000"])
    with pytest.raises(ConfigError) as e:
        bustopo.check(busy)
    assert e.value.key == "loop.rate_hz" and "84%" in str(e.value)
    bustopo.check(config.override(busy, ["can.bitrate=5000000"]))   # CAN FD-class bitrate: fits
    assert cli.main(["run", "--set", "can.interface=socketcan", "--set", "loop.rate_hz=2000",
                     "--duration", "0.1", "--no-log"]) == 2


def test_protocol_settings_errors_exit_2_and_paths_are_relative_to_the_config(tmp_path):
    (tmp_path / "sub").mkdir()
    dbc_src = REPO / "tests" / "data" / "bowden_rig.dbc"
    (tmp_path / "sub" / "rig.dbc").write_text(dbc_src.read_text())
    good = (REPO / "config" / "rig-dbc.yaml").read_text().replace("dbc: bowden_rig.dbc", "dbc: sub/rig.dbc")
    p = tmp_path / "rig.yaml"
    p.write_text(good)
    cfg = config.load(p)
    assert cfg.motor.settings.dbc == str(tmp_path / "sub" / "rig.dbc")
    p.write_text(good.replace("sub/rig.dbc", "sub/missing.dbc"))
    with pytest.raises(ConfigError) as e:
        config.load(p)
    assert e.value.key == "motor" and "not found" in str(e.value)
    assert cli.main(["check-config", str(p)]) == 2
