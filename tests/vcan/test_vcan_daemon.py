"""The daemon over real SocketCAN (vcan0): the simulated rig in another process,
kernel filters, a candump capture of the wire, and the interface going down.

In the QEMU guest Python runs ~25x slower, so the loop runs at 100 Hz and these
tests check frames, states and logs, never timing.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time

import can
import numpy as np
import pytest

from bowdend import config, events
from bowdend.runtime.daemon import Daemon
from bowdend.drivers import odrive
from bowdend.log.reader import read_ticks
from bowdend.log.schema import Phase

from .conftest import skip_reason

_reason = skip_reason()
pytestmark = [pytest.mark.vcan, pytest.mark.skipif(_reason is not None, reason=_reason or "")]

RATE = 100
CFG = f"""
can: {{interface: socketcan, channel: vcan0}}
loop: {{rate_hz: {RATE}, priority: null, spin_us: 500}}
controller: {{mode: adaptive}}
safety: {{feedback_timeout: 0.5, startup_timeout: 30, stop_timeout: 10, max_missed: 0.9}}  # TCG guest: deadlines are not the point here
sim:
  enabled: false
  plant: {{bend: 90, drive_tau: 0.0, compliance_tau: 0.0}}
"""
# Get_Version (an RTR) and RxSdo: the drive's own watchdog configured by default (#15)
OUR_TX = {odrive.arbitration_id(1, c) for c in (odrive.Cmd.SET_CONTROLLER_MODE, odrive.Cmd.SET_INPUT_POS,
                                                odrive.Cmd.SET_AXIS_STATE, odrive.Cmd.GET_VERSION,
                                                odrive.Cmd.RX_SDO)} | {0x000, 0x080}
RIG_TX = {odrive.arbitration_id(1, c) for c in (odrive.Cmd.HEARTBEAT, odrive.Cmd.GET_ENCODER_ESTIMATES,
                                                odrive.Cmd.GET_VERSION, odrive.Cmd.TX_SDO)} | {0x185, 0x705}


@pytest.fixture
def cfg_file(tmp_path):
    p = tmp_path / "vcan.yaml"
    p.write_text(textwrap.dedent(CFG))
    return p


@pytest.fixture
def sim(cfg_file, tmp_path):
    """`bowdend sim` in its own process on vcan0."""
    out = open(tmp_path / "sim.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "bowdend.cli", "sim", "-c", str(cfg_file)],
                            stdout=out, stderr=subprocess.STDOUT)
    # wait for its boot-up heartbeat on the wire: then it listens
    with can.Bus(interface="socketcan", channel="vcan0",
                 can_filters=[{"can_id": 0x705, "can_mask": 0x7FF}]) as bus:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if bus.recv(timeout=1.0) is not None:
                break
        else:
            pytest.fail(f"bowdend sim did not come up: {(tmp_path / 'sim.log').read_text()}")
    yield proc
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
    out.close()


def run_daemon(cfg_file, duration, log_path, during=None):
    events.configure(json=True)
    cfg = config.load(cfg_file)
    bus = can.Bus(**cfg.can)
    d = Daemon(cfg, bus, duration=duration, log_path=log_path, realtime=False)
    t = None
    if during is not None:
        t = threading.Thread(target=during, args=(d,), daemon=True)
        t.start()
    try:
        return d.run()
    finally:
        bus.shutdown()


def test_daemon_tracks_the_rig_in_another_process_and_the_wire_matches_the_log(cfg_file, sim, tmp_path):
    cap = tmp_path / "candump.log"
    dump = None
    if shutil.which("candump"):
        dump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=open(cap, "w"))
        time.sleep(0.5)
    log = tmp_path / "run.mcap"
    # a stranger on the bus: node 21's frames must be filtered in the kernel
    def stranger(d):
        with can.Bus(interface="socketcan", channel="vcan0") as b:
            for _ in range(50):
                b.send(can.Message(arbitration_id=0x2A9, data=b"\x01\x02", is_extended_id=False))
                time.sleep(0.02)
    result = run_daemon(cfg_file, 4.0, log, during=stranger)
    assert result.exit_code == 0, result.fault
    assert result.drive_idle
    assert result.unknown_frames == 0           # the kernel dropped node 21's frames
    t = read_ticks(log)
    assert not t.truncated and len(t) == result.ticks
    run = t["phase"] == Phase.RUNNING
    ticks = t["tick"][run].astype(np.int64)
    assert ticks[-1] - ticks[0] >= 4 * RATE - 1 and run.sum() > 50   # 4 s tracked; the guest skips deadlines
    # The joint, moved through the other process over SocketCAN, follows the reference (the
    # emulated guest is ~25x slower and skips deadlines, so no tight error bound here)
    ref, joint = t["reference"][run], t["joint_position"][run]
    assert np.corrcoef(ref, joint)[0, 1] > 0.9 and np.ptp(joint) > 0.2
    if dump is None:
        pytest.skip("can-utils' candump not available: wire check skipped")
    time.sleep(0.5)
    dump.send_signal(signal.SIGINT)
    dump.wait(timeout=30)
    frames = list(can.LogReader(str(cap)))
    ids = {f.arbitration_id for f in frames}
    assert ids <= OUR_TX | RIG_TX | {0x2A9}, sorted(hex(i) for i in ids - OUR_TX - RIG_TX)
    sent = [odrive.decode(f).pos_rev for f in frames
            if f.arbitration_id == odrive.arbitration_id(1, odrive.Cmd.SET_INPUT_POS)]
    # every command the log holds (enabling + running + the final hold) was on the wire, in order
    cmds = t["command"][(t["phase"] == Phase.ENABLING) | run]
    assert len(sent) >= len(cmds)
    rpt = 2 * np.pi
    offset = cmds[0] - sent[0] * rpt            # the motor zero aligned at start
    wire = np.array(sent[: len(cmds)]) * rpt + offset
    np.testing.assert_allclose(wire, cmds, atol=2e-6)   # float32 turns on the wire


def test_interface_down_mid_run_is_a_fault(cfg_file, sim, tmp_path, vcan0_up):
    if os.geteuid() != 0:
        pytest.skip("needs root to take vcan0 down")
    def take_down(d):
        while d.result.running_ticks < RATE:
            time.sleep(0.05)
        subprocess.run(["ip", "link", "set", "down", "vcan0"], check=True)
    result = run_daemon(cfg_file, 30.0, tmp_path / "down.mcap", during=take_down)
    # the interface is gone: the stop request cannot reach the drive, nor its reply us (#15)
    assert result.exit_code == 3 and not result.drive_idle
    assert "consecutive CAN send failures" in result.fault or "stale" in result.fault
    t = read_ticks(tmp_path / "down.mcap")
    assert not t.truncated and len(t) == result.ticks
