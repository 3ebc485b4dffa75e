"""The driver contract (drivers/base.py): every registered adapter has every member the loop
uses, the shared members are the one copy in base.py, the old import paths still work, and
the bus-load check runs for every shipped rig config (it called a member three adapters lacked).
"""

from __future__ import annotations

import importlib
import inspect
import math
from pathlib import Path

import can
import pytest

from bowdend import config
from bowdend.runtime import bustopo
from bowdend.drivers import base, cia301, cia402, mit, odrive, registry

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "tests" / "data"


def _members(proto: type) -> set[str]:
    """The members a Protocol declares: annotated attributes, properties and methods."""
    names = set(getattr(proto, "__annotations__", {}))
    names |= {n for n, v in vars(proto).items() if not n.startswith("_") and (callable(v) or isinstance(v, property))}
    return names


def _motor(name: str):
    cls = registry.load(registry.MOTORS, name)
    if name == "dbc":
        from bowdend.drivers import dbc
        s = dbc.DbcDriveSettings(dbc=str(DATA / "bowden_rig.dbc"), feedback_message="DRIVE_FB",
                                 feedback_signal="ActualPosition", command_message="DRIVE_CMD",
                                 command_signal="TargetPosition", rad_per_unit=math.pi / 180,
                                 status_signal="State", enabled_value=1)
        return cls(1, 2 * math.pi, s, period_s=1e-3)
    return cls(1, 2 * math.pi, base.settings_of(cls)(), period_s=1e-3)


MOTOR_MEMBERS = _members(base.MotorDrive)


def test_the_protocols_name_what_the_loop_uses():
    want = {"rx_ids", "needs_sync", "position", "samples", "warnings", "cleared_fault", "on_frame", "fault",
            "state_text", "align", "start_frames", "enable_frames", "is_enabled", "command_frames",
            "prepare_command", "prepared_frames", "poll_frames", "disable_frames", "is_idle", "bus_frames_per_tick"}
    assert want <= MOTOR_MEMBERS, want - MOTOR_MEMBERS
    assert {"rx_ids", "needs_sync", "position", "samples", "on_frame", "fault", "start_frames", "poll_frames",
            "bus_frames_per_tick"} <= _members(base.JointEncoder)


@pytest.mark.parametrize("name", sorted(registry.MOTORS))
def test_every_motor_adapter_has_every_member_and_shares_align(name):
    d = _motor(name)
    missing = [m for m in MOTOR_MEMBERS if not hasattr(d, m)]
    assert missing == []
    assert isinstance(d, base.DriveBase)
    assert type(d).align is base.Aligned.align                  # one copy, not four
    assert d.position is None and d.samples == 0
    assert d.cleared_fault is None and list(d.warnings) == []
    assert d.state_text() == "None"                            # what "(axis state X)" printed before any frame
    assert base.node_ids_of(type(d)) == getattr(type(d), "NODE_IDS")
    dlcs = d.bus_frames_per_tick()
    assert dlcs and all(isinstance(n, int) and 0 <= n <= 8 for n in dlcs)


def test_align_moves_the_zero_only_once_there_is_a_sample():
    d = _motor("mit")
    d.align(1.0)
    assert d.position is None and d.offset == 0.0               # nothing to align to yet
    d.position, d.offset = 0.25, 0.5
    d.align(1.0)
    assert d.position == 1.0 and d.offset == pytest.approx(1.25)


def test_state_text_is_the_drive_state_the_daemon_printed():
    d = _motor("odrive")
    d.on_frame(odrive.encode_heartbeat(1, 0, odrive.AxisState.CLOSED_LOOP_CONTROL))
    assert d.state_text() == f"{d.axis_state}" == "8"
    c = _motor("cia402")
    c.on_frame(cia402.encode_tpdo(c.tpdo_id, 0x0627, 0))       # Operation enabled
    assert c.state_text() == f"{c.axis_state}" == "OPERATION_ENABLED"


def test_prepare_defaults_build_nothing():
    class Bare(base.DriveBase):
        pass
    b = Bare()
    assert b.prepare_command(0.1) is None and b.state_text() == "?" and b.NODE_IDS is None
    with pytest.raises(NotImplementedError):
        b.prepared_frames(object())
    frames = [can.Message(arbitration_id=1)]
    assert base.FramesAhead().prepared_frames(frames) is frames


@pytest.mark.parametrize("module, names", [
    ("bowdend.drivers.odrive", ["OdriveDrive", "OdriveSettings", "EndpointSequence", "decode", "flat_endpoints",
                                "AxisState", "_INPUT_POS", "WATCHDOG_TIMEOUT_PATH", "PROBE_TRIES"]),
    ("bowdend.drivers.cia402", ["Cia402Drive", "Cia402Settings", "configuration", "State", "Cw", "Want", "Phase",
                                "ENABLE_TABLE", "encode_rpdo", "EMCY_CODES", "emcy_name", "eds_objects"]),
])
def test_the_old_module_paths_still_export_every_name(module, names):
    m = importlib.import_module(module)
    assert all(hasattr(m, n) for n in names) and all(hasattr(m, n) for n in m.__all__)
    assert inspect.ismodule(m) and hasattr(m, "__path__")       # a package now


def test_the_emcy_table_is_cia301s():
    assert cia402.EMCY_CODES is cia301.EMCY_CODES and cia402.emcy_name is cia301.emcy_name
    assert cia301.emcy_name(0x8130) == "life guard or heartbeat error" and cia301.emcy_name(0x2399) == "current"


def test_the_registry_names_the_adapter_modules():
    assert registry.load(registry.MOTORS, "odrive") is odrive.OdriveDrive
    assert registry.load(registry.MOTORS, "cia402") is cia402.Cia402Drive
    assert registry.load(registry.MOTORS, "mit") is mit.MitDrive


@pytest.mark.parametrize("rig", ["rig-odrive", "rig-cia402", "rig-mit", "rig-dbc"])
def test_the_bus_load_check_runs_for_every_shipped_rig_config(rig):
    # cia402, mit and dbc drives had no bus_frames_per_tick: check_bus_load raised AttributeError
    cfg = config.load(str(REPO / "config" / f"{rig}.yaml"))
    assert cfg.can.get("interface") == "socketcan"
    share, fps = bustopo.load(bustopo.plan(cfg)[0], cfg)
    assert 0.0 < share < cfg.safety.max_bus_load and fps >= 2 * cfg.loop.rate_hz
    bustopo.check(cfg)
