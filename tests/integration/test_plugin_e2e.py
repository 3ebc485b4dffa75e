"""The example driver plugin (tests/plugin: the LabDrive protocol) installed for real and run.

pip builds and installs the plugin's own package (its pyproject.toml, its entry points) into a
target folder; bowdend then finds it through importlib.metadata alone, with that folder on
PYTHONPATH: ``check-config`` and ``run`` in subprocesses, the plugin's simulated node on the
virtual bus. The codec is checked against the wire table of tests/plugin/README.md, byte by byte.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import can
import pytest

from bowdend import config
from bowdend.drivers.errors import MalformedFrame
from bowdend.log.metadata import metadata_of
from bowdend.log.reader import read_ticks
from bowdend.log.schema import Phase

from .conftest import REPO, bowdend_cmd, run_with_rig
from .test_plugin_registry import main, run_lockstep

PLUGIN = REPO / "tests" / "plugin"
RIG = PLUGIN / "rig-labdrive.yaml"
TRACKED = 1.2e-2        # as tests/integration/test_protocols.py: 4x below the uncompensated gap


@pytest.fixture(scope="module")
def target(tmp_path_factory) -> Path:
    """The plugin installed by pip into a folder of its own (built from a copy, so the source
    tree gets no build/ or egg-info), without dependencies: bowdend is the test venv's."""
    if importlib.util.find_spec("wheel") is None:
        pytest.fail("building tests/plugin without build isolation needs the 'wheel' package (the test extra has it)")
    root = tmp_path_factory.mktemp("plugin")
    src = root / "src"
    shutil.copytree(PLUGIN, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    site = root / "site"
    p = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                        "--no-index", "--target", str(site), str(src)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert (site / "bowdend_labdrive" / "adapter.py").is_file()
    return site


def env_with(site: Path | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if site is not None:
        env["PYTHONPATH"] = str(site)
    return env


def test_installed_plugin_declares_its_entry_points(target):
    (info,) = target.glob("bowdend_labdrive-*.dist-info")
    text = (info / "entry_points.txt").read_text()
    assert "[bowdend.motors]\nlabdrive = bowdend_labdrive.adapter:LabDrive" in text
    assert "[bowdend.sim_motors]\nlabdrive = bowdend_labdrive.sim:SimLabDrive" in text


def test_check_config_finds_the_installed_plugin(target, tmp_path):
    p = subprocess.run(bowdend_cmd("check-config", str(RIG)), capture_output=True, text=True, timeout=60,
                       cwd=tmp_path, env=env_with(target))
    assert p.returncode == 0 and "motor labdrive node 3" in p.stdout, p.stderr


def test_without_the_plugin_the_protocol_is_unknown(tmp_path):
    p = subprocess.run(bowdend_cmd("check-config", str(RIG)), capture_output=True, text=True, timeout=60,
                       cwd=tmp_path, env=env_with(None))
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert "motor.protocol: 'labdrive' is not one of odrive, cia402, mit, dbc" in p.stderr


def test_bowdend_run_with_the_installed_plugin_end_to_end(target, tmp_path):
    log = tmp_path / "labdrive.mcap"
    p = subprocess.run(bowdend_cmd("run", "-c", str(RIG), "--duration", "2", "--json", "--set", "loop.priority=null",
                                   "--set", "safety.max_missed=1.0",   # a loaded test machine may skip deadlines
                                   "--set", f"log.path={log}"),
                       capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env_with(target))
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads(p.stdout)
    assert s["fault"] is None and s["drive_idle"] is True and s["exit_code"] == 0
    assert s["malformed"] == {} and s["unknown_frames"] == 0
    assert s["running_ticks"] > 1000
    assert s["errors"]["rmse_last_half"] < TRACKED
    table = read_ticks(log)         # the log holds every RUNNING tick, tracking, and the plugin's config
    running = table.phase == int(Phase.RUNNING)
    assert int(running.sum()) == s["running_ticks"] and not table.truncated
    err = table.error[running]
    assert float(abs(err[len(err) // 2:]).max()) < 5 * TRACKED
    meta = metadata_of(table)
    assert "protocol: labdrive" in meta["config"]
    plugins = json.loads(meta["plugins"])        # which package and version drove it
    assert set(plugins) == {"axis0.motor", "axis0.sim_motor"}     # the drive and its simulated node
    assert all(v.startswith("plugin 'labdrive' (bowdend-labdrive ") for v in plugins.values())


# --- in this process: the plugin's classes, found through the installed metadata ------------------

@pytest.fixture
def labdrive(target, monkeypatch):
    monkeypatch.syspath_prepend(str(target))     # importlib.metadata now sees the installed plugin
    yield __import__("bowdend_labdrive.codec").codec
    for name in [m for m in sys.modules if m.split(".")[0] == "bowdend_labdrive"]:
        del sys.modules[name]       # the next test imports it afresh (or not at all)


def test_the_codec_matches_the_wire_table_byte_by_byte(labdrive):
    # command: 1.25 turn at 10000 counts/turn = 12500 = 0x000030D4, 0.5 turn/s = 50 = 0x0032, enable
    msg = labdrive.encode_command(0x303, 12500, 0.5, labdrive.ENABLE)
    assert msg.arbitration_id == 0x303 and not msg.is_extended_id
    assert bytes(msg.data) == bytes([0xD4, 0x30, 0x00, 0x00, 0x32, 0x00, 0x01, 0x00])
    # -0.5 turn = -5000 = 0xFFFFEC78, -1.0 turn/s = -100 = 0xFF9C, disable
    msg = labdrive.encode_command(0x303, -5000, -1.0, labdrive.DISABLE)
    assert bytes(msg.data) == bytes([0x78, 0xEC, 0xFF, 0xFF, 0x9C, 0xFF, 0x00, 0x00])
    # status: 0x00010000 counts = 65536, 0x0100 = 2.56 turn/s, fault, error 2 (following error)
    st = labdrive.decode_status(can.Message(arbitration_id=0x383, is_extended_id=False,
                                            data=bytes([0x00, 0x00, 0x01, 0x00, 0x00, 0x01, 0x02, 0x02])))
    assert (st.counts, st.state, st.error) == (65536, labdrive.FAULT, 2) and st.velocity == pytest.approx(2.56)
    with pytest.raises(MalformedFrame):
        labdrive.decode_status(can.Message(arbitration_id=0x383, is_extended_id=False, data=bytes(6)))


def test_a_drive_fault_of_the_plugin_stops_the_run_safely(labdrive):
    cfg = config.override(config.load(RIG), [f"can.channel=plugin-{os.getpid()}", "loop.priority=null",
                                             "safety.max_missed=1.0"])     # a loaded machine: only the drive's fault
    result, rig = run_with_rig(cfg, 5.0, during=lambda d, r: r.motor.inject_fault(1))
    assert type(rig.motor).__module__ == "bowdend_labdrive.sim"
    assert result.exit_code == 1 and "labdrive node 3: error 1 (over-current)" in result.fault
    assert result.drive_idle
    assert rig.motor.controls[:2] == [labdrive.DISABLE, labdrive.ENABLE]   # disabled at start, then enabled


def test_the_plugin_run_enables_tracks_and_disables(labdrive):
    cfg = config.override(config.load(RIG), [f"can.channel=plugin-{os.getpid()}-b", "loop.priority=null",
                                             "sim.plant.bend=90"])
    result, rig = run_lockstep(cfg, 1.5)
    assert result.exit_code == 0 and result.drive_idle, result.fault
    assert rig.motor.controls == [labdrive.DISABLE, labdrive.ENABLE, labdrive.DISABLE]
    assert rig.motor.state == labdrive.DISABLED and result.errors.rmse_last_half < TRACKED


def test_the_plugins_own_keys_are_checked_by_its_settings(labdrive):
    # the field metadata (lo/hi) and __post_init__ of LabDriveSettings, each named by its key
    for setting, words in (("motor.counts_per_turn=0", "motor.counts_per_turn: 0 must be >= 1"),
                           ("motor.status_base=0x320", "motor: labdrive: command_base 0x300 and status_base 0x320 "
                                                       "must be 0x80 apart"),
                           ("motor.node_id=0", "motor.node_id: 0 is outside the labdrive node ids 1..127"),
                           ("motor.count_per_turn=5", "unknown key for protocol 'labdrive' (did you mean "
                                                      "'counts_per_turn'?)")):
        code, _out, err = main("check-config", str(RIG), "--set", setting)
        assert code == 2 and words in err and "Traceback" not in err, err
    s = config.load(RIG).motor.settings
    assert type(s).__name__ == "LabDriveSettings" and (s.counts_per_turn, s.command_base, s.status_base) == (
        10000, 0x300, 0x380)
