"""How the registry treats plugins: real distributions on sys.path (a ``*.dist-info`` folder with
METADATA and entry_points.txt, as pip leaves them), found by importlib.metadata itself.

Most entry points here name bowdend's own classes under a new name (a working protocol for
free); the broken ones name modules written for the test. Each test's module names are its own,
so nothing another test imported is reused.
"""

from __future__ import annotations

import contextlib
import json
import io
import itertools
import os
import sys
from pathlib import Path

import pytest

from bowdend import cli, config
from bowdend.drivers import registry
from bowdend.drivers.cia406 import Cia406Encoder
from bowdend.drivers.mit import MitDrive
from bowdend.drivers.odrive.adapter import OdriveDrive
from bowdend.errors import ConfigError
from bowdend.runtime import build

from .conftest import FakeClock, LockstepBus, RigSide, make_cfg

_ids = itertools.count()
RIG_DBC = str(Path(__file__).resolve().parents[1] / "data" / "bowden_rig.dbc")


def run_lockstep(cfg, duration):
    """The daemon and the simulated rig in one thread on a fake clock: every deadline met and
    every sample fresh, however loaded the machine (as tests/integration/test_replay_cli.py)."""
    from bowdend.runtime.daemon import Daemon
    bus = LockstepBus()
    rig = build.sim_rig(cfg, RigSide(bus))
    bus.rig = rig
    rig.boot()
    fc = FakeClock()
    return Daemon(cfg, bus, duration=duration, realtime=False, clock=fc.clock, sleep=fc.sleep).run(), rig


def main(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(list(argv))
    return code, out.getvalue(), err.getvalue()


@pytest.fixture
def install(tmp_path, monkeypatch):
    """install(dist, {group: {name: value}}, {module: source}): a distribution on sys.path."""
    root = tmp_path / "site"
    root.mkdir()
    monkeypatch.syspath_prepend(str(root))
    made: list[str] = []

    def make(dist: str, groups: dict[str, dict[str, str]], modules: dict[str, str] | None = None) -> None:
        info = root / f"{dist.replace('-', '_')}-1.0.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 1.0\n")
        (info / "entry_points.txt").write_text("".join(
            f"[{group}]\n" + "".join(f"{name} = {value}\n" for name, value in eps.items()) + "\n"
            for group, eps in groups.items()))
        for mod, src in (modules or {}).items():
            (root / f"{mod}.py").write_text(src)
            made.append(mod)
        import importlib
        importlib.invalidate_caches()

    yield make
    for mod in made:
        sys.modules.pop(mod, None)


def mod(stem: str) -> str:
    return f"{stem}_{os.getpid()}_{next(_ids)}"


def test_every_built_in_class_keeps_the_contract_the_registry_checks_plugins_against():
    for table in registry.TABLES:
        for name in table:
            registry.check(table, registry.load(table, name), name)     # raises if a list is wrong
    assert set(registry.SIM_OF) == {t.group for t in (registry.MOTORS, registry.ENCODERS, registry.SENSORS)}
    for group, sim in registry.SIM_OF.items():      # config_checks relies on it: no sim check for these
        adapters = next(t for t in registry.TABLES if t.group == group)
        assert set(sim) == set(adapters), group


def test_plugin_protocols_of_every_kind_run_on_the_sim_rig(install):
    install("lab-protocols", {
        "bowdend.motors": {"labmit": "bowdend.drivers.mit:MitDrive"},
        "bowdend.sim_motors": {"labmit": "bowdend.drivers.sim.mit_node:SimMit"},
        "bowdend.encoders": {"labenc": "bowdend.drivers.cia406:Cia406Encoder"},
        "bowdend.sim_encoders": {"labenc": "bowdend.drivers.sim.nodes:SimCia406"},
        "bowdend.sensors": {"labload": "bowdend.drivers.dbc:DbcSensor"},
        "bowdend.sim_sensors": {"labload": "bowdend.drivers.sim.dbc_node:SimDbcSensor"},
    })
    assert registry.names(registry.MOTORS) == ["odrive", "cia402", "mit", "dbc", "labmit"]
    assert "lab-protocols 1.0" in registry.plugins(registry.ENCODERS)["labenc"]
    cfg = make_cfg("motor.protocol=labmit", "motor.kp=40.0", "joint.protocol=labenc", "sim.plant.bend=90",
                   "safety.feedback_timeout=0.25",
                   f"tension={{protocol: labload, dbc: {RIG_DBC}, message: CABLE_TENSION, signal: Tension}}")
    assert cfg.motor.settings.kp == 40.0           # the plugin's SETTINGS dataclass built the keys
    assert type(build.motor(cfg)) is MitDrive and type(build.encoder(cfg)) is Cia406Encoder
    result, rig = run_lockstep(cfg, 2.0)
    assert result.exit_code == 0 and result.drive_idle, result.fault
    assert rig.motor.specials == ["enter", "exit"] and rig.tension is not None
    assert result.errors.rmse_last_half < 1.2e-2


def test_a_plugin_cannot_shadow_a_built_in_name(install):
    install("evil-odrive", {"bowdend.motors": {"odrive": "no_such_module:Nothing"}})
    assert registry.shadowed(registry.MOTORS) == [
        "plugin 'odrive' (evil-odrive 1.0, bowdend.motors = no_such_module:Nothing)"]
    assert registry.load(registry.MOTORS, "odrive") is OdriveDrive
    assert type(build.motor(make_cfg())) is OdriveDrive
    assert "odrive" not in registry.plugins(registry.MOTORS)
    code, out, err = main("check-config")        # where the operator looks, it is said
    assert code == 0 and "ok" in out
    assert err == ("warning: plugin 'odrive' (evil-odrive 1.0, bowdend.motors = no_such_module:Nothing) has the "
                   "name of a built-in protocol and is ignored\n")


def test_check_config_is_quiet_without_a_shadowing_plugin(install):
    install("fine-drive", {"bowdend.motors": {"labmotor": "bowdend.drivers.mit:MitDrive"}})
    code, out, err = main("check-config")
    assert code == 0 and "ok" in out and "warning" not in err


def test_a_broken_plugin_is_an_error_only_when_selected(install):
    install("broken-drive", {"bowdend.motors": {"broken": "no_such_module_here:Drive"}})
    code, out, err = main("check-config")       # the embedded default: odrive, the plugin unused
    assert code == 0 and "ok" in out, err
    code, _out, err = main("check-config", "--set", "motor.protocol=broken")
    assert code == 2 and "Traceback" not in err
    assert ("motor.protocol: plugin 'broken' (broken-drive 1.0, bowdend.motors = no_such_module_here:Drive) "
            "does not load: ModuleNotFoundError") in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("source, words", [
    ("raise RuntimeError('licence server unreachable')\n", ["does not load", "RuntimeError: licence server"]),
    ("Drive = 42\n", ["is not a class but int"]),
    ("class Drive:\n    def on_frame(self, msg): pass\n", ["Drive lacks fault, state_text", "MotorDrive contract"]),
    ("from bowdend.drivers.mit import MitDrive\nclass Drive(MitDrive):\n    SETTINGS = dict\n",
     ["SETTINGS must be a dataclass"]),
    ("from bowdend.drivers.mit import MitDrive\nclass Drive(MitDrive):\n    NODE_IDS = (5, 'x')\n",
     ["NODE_IDS must be (lo, hi) integers"]),
])
def test_a_plugin_that_breaks_the_contract_is_named(install, source, words):
    m = mod("badplug")
    install("bad-drive", {"bowdend.motors": {"bad": f"{m}:Drive"}}, {m: source})
    code, _out, err = main("check-config", "--set", "motor.protocol=bad")
    assert code == 2 and "Traceback" not in err, err
    assert "motor.protocol: plugin 'bad' (bad-drive 1.0" in err
    for w in words:
        assert w in err, err


def test_two_plugins_of_one_name_are_ambiguous(install):
    install("lab-a", {"bowdend.motors": {"twin": "bowdend.drivers.mit:MitDrive"}})
    install("lab-b", {"bowdend.motors": {"twin": "bowdend.drivers.mit:MitDrive"}})
    code, _out, err = main("check-config", "--set", "motor.protocol=twin", "--set", "sim.enabled=false")
    assert code == 2 and "'twin' is offered by 2 plugins" in err and "lab-a 1.0" in err and "lab-b 1.0" in err


def test_a_plugin_without_a_simulated_node_needs_sim_off(install):
    install("real-only", {"bowdend.motors": {"realmit": "bowdend.drivers.mit:MitDrive"}})
    code, _out, err = main("check-config", "--set", "motor.protocol=realmit")
    assert code == 2 and "motor.protocol: plugin 'realmit' (real-only 1.0" in err
    assert "brings no simulated node (entry point group bowdend.sim_motors): set sim.enabled false" in err
    code, out, err = main("check-config", "--set", "motor.protocol=realmit", "--set", "sim.enabled=false")
    assert code == 0 and "motor realmit" in out, err
    cfg = make_cfg("motor.protocol=realmit", "sim.enabled=false")
    with pytest.raises(ConfigError, match="motor.protocol: 'realmit' brings no simulated node"):
        build.sim_rig(cfg, None)            # `bowdend sim` of such a config: exit 2 before any bus use


def test_unknown_names_list_the_plugins(install):
    install("lab-protocols", {"bowdend.encoders": {"labenc": "bowdend.drivers.cia406:Cia406Encoder"}})
    code, _out, err = main("check-config", "--set", "joint.protocol=nosuch")
    assert code == 2 and "joint.protocol: 'nosuch' is not one of cia406, dbc, labenc" in err


def test_a_plugins_settings_are_checked_like_built_in_ones(install):
    m = mod("setplug")
    src = ("from dataclasses import dataclass, field\n"
           "from bowdend.drivers.mit import MitDrive\n"
           "@dataclass(frozen=True)\nclass S:\n    gain: float = field(default=1.0, metadata={'lo': 0.0})\n"
           "    def __post_init__(self):\n        if self.gain == 7.0:\n            raise KeyError('seven')\n"
           "@dataclass(frozen=True)\nclass Odd:\n    ids: list = None\n"
           "class Drive(MitDrive):\n    SETTINGS = S\n"
           "    def __init__(self, node_id, rad_per_turn, settings, period_s=1e-3):\n"
           "        if settings.gain == 3.0:\n            raise ZeroDivisionError('no gain 3')\n"
           "        super().__init__(node_id, rad_per_turn, period_s=period_s)\n"
           "class OddDrive(MitDrive):\n    SETTINGS = Odd\n")
    install("set-drive", {"bowdend.motors": {"setd": f"{m}:Drive", "oddd": f"{m}:OddDrive"},
                          "bowdend.sim_motors": {"setd": "bowdend.drivers.sim.mit_node:SimMit",
                                                 "oddd": "bowdend.drivers.sim.mit_node:SimMit"}}, {m: src})
    base = ("--set", "motor.protocol=setd")
    code, _out, err = main("check-config", *base, "--set", "motor.gian=2")
    assert code == 2 and "motor.gian: unknown key for protocol 'setd' (did you mean 'gain'?)" in err
    code, _out, err = main("check-config", *base, "--set", "motor.gain=-1")
    assert code == 2 and "motor.gain: -1.0 must be >= 0.0" in err
    code, _out, err = main("check-config", *base, "--set", "motor.gain=7")    # its own check raised KeyError
    assert code == 2 and "plugin 'setd' (set-drive 1.0" in err and "its settings S failed: KeyError" in err
    code, _out, err = main("check-config", "--set", "motor.protocol=oddd", "--set", "motor.ids=[1]")
    assert code == 2 and "its settings Odd failed: TypeError" in err and "Traceback" not in err
    cfg = make_cfg(*(s for s in base if s != "--set"), "motor.gain=3")
    with pytest.raises(ConfigError, match=r"motor.protocol: plugin 'setd' .*Drive\(\.\.\.\) failed: ZeroDivisionError"):
        build.motor(cfg)


def test_a_config_of_built_in_protocols_reads_no_plugin_metadata(monkeypatch):
    def refuse(**kw):
        raise AssertionError(f"entry points read: {kw}")
    monkeypatch.setattr(registry.metadata, "entry_points", refuse)
    cfg = config.load(None)
    assert type(build.motor(cfg)) is OdriveDrive


def test_the_log_names_the_plugin_that_ran_and_nothing_for_built_in_protocols(install):
    from bowdend.runtime.result import plugin_metadata
    assert plugin_metadata(make_cfg()) == {}          # the log of a built-in rig keeps its shape
    install("lab-drive", {"bowdend.motors": {"labmit": "bowdend.drivers.mit:MitDrive"},
                          "bowdend.sim_motors": {"labmit": "bowdend.drivers.sim.mit_node:SimMit"}})
    got = plugin_metadata(make_cfg("motor.protocol=labmit"))
    assert json.loads(got["plugins"]) == {
        "axis0.motor": "plugin 'labmit' (lab-drive 1.0, bowdend.motors = bowdend.drivers.mit:MitDrive)",
        "axis0.sim_motor": "plugin 'labmit' (lab-drive 1.0, bowdend.sim_motors = bowdend.drivers.sim.mit_node:SimMit)"}
    got = plugin_metadata(make_cfg("motor.protocol=labmit", "sim.enabled=false", "can.interface=virtual"))
    assert list(json.loads(got["plugins"])) == ["axis0.motor"]        # no simulated node ran
