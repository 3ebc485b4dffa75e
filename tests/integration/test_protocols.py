"""Every drive protocol end to end, and CiA 402 against an independent CANopen
implementation.

The CiA 402 peer is the ``canopen`` library's LocalNode, loaded with the public
EDS of a real drive (ZeroErr eDriver, tests/data/ZeroErr_Driver_V1.5.eds; source
in tests/data/golden_sources.md), on its own python-can virtual bus. Its SDO
server, NMT slave, heartbeat producer, PDO encoding and EMCY producer are the
library's; the small shim below adds the drive behaviour a CANopen stack does
not have: the CiA 402 power state machine stepped by the controlword, the
position following the target in CSP, and the TPDO sent on SYNC - all through
the object dictionary and the PDO mapping our daemon wrote over SDO. The joint
encoder and the cable plant are the simulated rig's; its motor is a proxy that
follows what the peer reports.
"""

from __future__ import annotations

import math
import struct
import subprocess
import threading
import time

import canopen
import numpy as np
import pytest

from bowdend.runtime import build
from bowdend.runtime.daemon import Daemon
from bowdend.drivers import cia301
from bowdend.drivers.base import SimTiming
from bowdend.drivers.sim import plant as plant_mod
from bowdend.drivers.sim.nodes import SimCia406
from bowdend.drivers.sim.rig import SimRig
from bowdend.log.reader import read_ticks
from bowdend.log.schema import Phase

from .conftest import REPO, bowdend_cmd, run_with_rig
from .conftest import make_cfg as _make_cfg

def make_cfg(*overrides: str):
    # The in-process rig shares two loaded cores and the GIL with the loop (and here with
    # canopen's notifier thread): allow it to fall behind longer than a real drive may.
    return _make_cfg("safety.feedback_timeout=0.25", *overrides)


DATA = REPO / "tests" / "data"
EDS = str(DATA / "ZeroErr_Driver_V1.5.eds")
RIG_DBC = str(DATA / "bowden_rig.dbc")
NODE = 1
COUNTS = 16384
# Uncompensated, the simulated 0.1 rad gap gives ~4.7e-2 rad RMSE; tracked, ~2e-3 on an idle
# machine. 4x below uncompensated leaves room for the deadlines a loaded machine skips.
TRACKED = 1.2e-2

# --- the independent peer ----------------------------------------------------------------------

SW = {"SOD": 0x0250, "RTSO": 0x0231, "SO": 0x0233, "OE": 0x1237, "QSA": 0x0217, "FRA": 0x021F, "FAULT": 0x0218}


class Cia402Peer:
    """canopen.LocalNode + the CiA 402 drive behaviour, on the object dictionary."""

    def __init__(self, channel: str, *, start_in_fault: bool = False) -> None:
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel)
        self.node = canopen.LocalNode(NODE, EDS)
        self.network.add_node(self.node)
        self.lock = threading.Lock()
        self.state = "FAULT" if start_in_fault else "SOD"
        self.history: list[str] = [self.state]
        self.controlwords: list[int] = []
        self.last_cw = 0
        self.actual = 0              # counts, what the proxy motor reports from the plant
        self.target: int | None = None
        self.syncs_operational = 0
        self.tpdos_sent = 0
        self._inject: int | None = None
        self._mapped = False
        self._rx = self._tx = None
        self._set(0x6041, 0, SW[self.state], "<H")
        self.network.subscribe(cia301.SYNC_ID, self.on_sync)
        self.network.subscribe(cia301.NMT_ID, self.on_nmt)      # after the LocalNode's own NMT slave
        self.network.send_message(0x700 + NODE, [0])             # boot-up
        self.node.nmt.state = "PRE-OPERATIONAL"

    def close(self) -> None:
        self.node.nmt.stop_heartbeat()
        self.network.disconnect()

    # object dictionary access, as the drive firmware would do it
    def _get(self, index: int, sub: int, fmt: str) -> int:
        return struct.unpack(fmt, self.node.get_data(index, sub))[0]

    def _set(self, index: int, sub: int, value: int, fmt: str) -> None:
        self.node.set_data(index, sub, struct.pack(fmt, value))

    def inject_fault(self, code: int = 0x8611) -> None:
        with self.lock:
            self._inject = code

    def on_nmt(self, can_id, data, timestamp) -> None:
        if self.node.nmt.state == "OPERATIONAL" and not self._mapped:
            # The mapping as the master wrote it over SDO, read back by the library from the OD.
            self.node.rpdo.read()
            self.node.tpdo.read()
            self._rx = next(m for m in self.node.rpdo.map.values() if m.enabled and len(m.map))
            self._tx = next(m for m in self.node.tpdo.map.values() if m.enabled and len(m.map))
            self._mapped = True
        elif self.node.nmt.state != "OPERATIONAL":
            self._mapped = False

    def _go(self, state: str) -> None:
        if state != self.state:
            self.state = state
            self.history.append(state)
        self._set(0x6041, 0, SW[state], "<H")

    def _step(self, cw: int) -> None:
        rising = cw & 0x80 and not self.last_cw & 0x80
        self.last_cw = cw
        s = self.state
        shutdown, switch_on, enable = (cw & 0x87) == 0x06, (cw & 0x8F) == 0x07, (cw & 0x8F) == 0x0F
        dis_v, qs = (cw & 0x82) == 0, (cw & 0x86) == 0x02
        nxt = {
            "SOD": "RTSO" if shutdown else s,
            "RTSO": "SO" if (switch_on or enable) else "SOD" if (dis_v or qs) else s,
            "SO": "OE" if enable else "RTSO" if shutdown else "SOD" if (dis_v or qs) else s,
            "OE": "SO" if switch_on else "RTSO" if shutdown else "SOD" if dis_v else "QSA" if qs else s,
            "QSA": "SOD",
            "FRA": "FAULT",
            "FAULT": "SOD" if rising else s,
        }[s]
        if s == "FAULT" and nxt == "SOD":
            self.node.emcy.reset()
        self._go(nxt)

    def on_sync(self, can_id, data, timestamp) -> None:
        if not self._mapped:
            return
        self.syncs_operational += 1
        values = {(v.index, v.subindex): v.raw for v in self._rx.map} if self._rx.data else {}
        for (index, sub), value in values.items():
            self.node.set_data(index, sub, self.node.object_dictionary[index].encode_raw(value)
                               if not hasattr(self.node.object_dictionary[index], "subindices")
                               else self.node.object_dictionary[index][sub].encode_raw(value))
        cw = values.get((0x6040, 0), self.last_cw)
        self.controlwords.append(cw)
        with self.lock:
            inject, self._inject = self._inject, None
        self._step(cw)
        if inject is not None and self.state not in ("FAULT", "FRA"):
            self._go("FRA")
            self.node.emcy.send(inject, 0x21)
        if self.state == "OE" and self._get(0x6060, 0, "<b") == 8:
            self.target = self._get(0x607A, 0, "<i")
        self._set(0x6064, 0, self.actual, "<i")
        self._set(0x6061, 0, self._get(0x6060, 0, "<b"), "<b")
        if 1 <= self._tx.trans_type <= 240:          # synchronous TPDO, as configured by the master
            for v in self._tx.map:
                v.raw = self._get(v.index, v.subindex, "<H" if v.index == 0x6041 else "<i")
            self._tx.transmit()
            self.tpdos_sent += 1


class ProxyMotor:
    """The rig's motor node: the plant's drive follows the peer's target while it is enabled."""

    def __init__(self, peer: Cia402Peer, rad_per_turn: float) -> None:
        self.peer, self.k = peer, rad_per_turn / COUNTS

    def boot_frames(self):
        return []

    def handle(self, msg, motor_rad):
        return []

    def command_rad(self, hold: float) -> float:
        if self.peer.state == "OE" and self.peer.target is not None:
            return self.peer.target * self.k
        return hold

    def sample(self, t, motor_rad, motor_vel):
        self.peer.actual = round(motor_rad / self.k)
        return []


def run_against_peer(cfg, peer: Cia402Peer, duration: float, during=None, log_path=None):
    bus, rig_bus = build.open_bus(cfg), build.open_bus(cfg)
    timing = SimTiming(COUNTS, 1e-3, 0.1)
    rig = SimRig(rig_bus, cfg.period_s, plant_mod.params_from_mapping(cfg.sim.plant),
                 ProxyMotor(peer, cfg.motor.rad_per_turn),
                 SimCia406(cfg.joint.node_id, cfg.joint.counts_per_rev, cfg.joint.sign, cfg.joint.settings, timing))
    rig.start()
    d = Daemon(cfg, bus, duration=duration, log_path=log_path)
    if during is not None:
        def wait_then_inject():
            while d.result.running_ticks < 300 and d.phase.name != "DONE":
                time.sleep(0.01)
            during(d)
        threading.Thread(target=wait_then_inject, daemon=True).start()
    try:
        return d.run(), d
    finally:
        rig.stop()
        bus.shutdown()
        rig_bus.shutdown()


def peer_cfg(*extra: str):
    cfg = make_cfg("motor.protocol=cia402", "sim.plant.bend=90", *extra)
    return cfg


@pytest.fixture
def peer_and_cfg(request):
    extra = getattr(request, "param", ())
    cfg = peer_cfg(*extra)
    peer = Cia402Peer(cfg.can["channel"])
    yield peer, cfg
    peer.close()


@pytest.mark.parametrize("peer_and_cfg", [(f"motor.eds={EDS}",), ()], indirect=True, ids=["with-eds", "no-eds"])
def test_cia402_peer_enable_track_disable(peer_and_cfg, tmp_path):
    peer, cfg = peer_and_cfg
    log = tmp_path / "cia402.mcap"
    result, d = run_against_peer(cfg, peer, 2.5, log_path=log)
    assert result.exit_code == 0, result.fault
    assert result.stop_reason == "duration elapsed" and result.drive_idle
    # the configuration landed in the independent object dictionary, with the EDS's data types
    sdo = peer.node.sdo
    assert sdo[0x6060].raw == 8 and sdo[0x1006].raw == 1000 and sdo[0x1017].raw == 100
    assert sdo[0x1600][1].raw == 0x60400010 and sdo[0x1600][2].raw == 0x607A0020 and sdo[0x1600][0].raw == 2
    assert sdo[0x1A00][1].raw == 0x60410010 and sdo[0x1A00][2].raw == 0x60640020
    assert sdo[0x1400][2].raw == 1 and sdo[0x1800][2].raw == 1 and sdo[0x1400][5].raw == 50
    skipped = {(s.index, s.subindex) for s in d.axis.motor.sdo.skipped}
    assert (0x6007, 0) not in {(s.index, s.subindex) for s in d.axis.motor.sdo.steps} or skipped == {(0x6007, 0)}
    # Switch on disabled → ... → Operation enabled, then back to Switch on disabled, and pre-operational
    h = peer.history
    assert h[:4] == ["SOD", "RTSO", "SO", "OE"] and h[-1] == "SOD" and "FAULT" not in h
    assert peer.node.nmt.state == "PRE-OPERATIONAL"
    assert peer.tpdos_sent >= result.ticks - 100          # one TPDO per SYNC once operational
    # it tracked in CSP: the drive followed the targets, the joint followed the reference
    t = read_ticks(log)
    run = t["phase"] == Phase.RUNNING
    e = t["error"][run]
    assert np.sqrt(np.mean(e[len(e) // 2:] ** 2)) < TRACKED
    m, c = t["motor_position"][run], t["command"][run]
    assert np.corrcoef(m, c)[0, 1] > 0.95 and np.sqrt(np.mean((m - c) ** 2)) < 0.03   # the drive lags, follows


def test_cia402_peer_fault_mid_run_stops_safely_and_is_reset(tmp_path):
    cfg = peer_cfg(f"motor.eds={EDS}")
    peer = Cia402Peer(cfg.can["channel"])
    try:
        result, _ = run_against_peer(cfg, peer, 5.0, during=lambda d: peer.inject_fault(0x8611))
        # policy: a drive fault ends the run (exit 1) with the decoded EMCY; no re-enable mid-run
        assert result.exit_code == 1
        assert "EMCY 0x8611 following error" in result.fault, result.fault
        assert result.running_ticks < 4000
        h = peer.history
        i = h.index("FAULT")
        assert h[i - 1] == "FRA" and "OE" not in h[i:], h        # never enabled again after the fault
        assert h[-1] == "SOD" and result.drive_idle              # fault reset on the way out: Switch on disabled
        assert any(cw & 0x80 for cw in peer.controlwords)        # ... by a fault reset (bit 7)
        assert peer.node.nmt.state == "PRE-OPERATIONAL"
        # recovery: the next run on the same drive starts clean, enables and tracks
        n = len(h)
        result2, _ = run_against_peer(cfg, peer, 1.0)
        assert result2.exit_code == 0, result2.fault
        assert peer.history[n:][:3] == ["RTSO", "SO", "OE"] and peer.history[-1] == "SOD"
    finally:
        peer.close()


def test_cia402_peer_found_in_fault_is_reset_then_enabled():
    cfg = peer_cfg()
    peer = Cia402Peer(cfg.can["channel"], start_in_fault=True)
    try:
        result, _ = run_against_peer(cfg, peer, 1.0)
        assert result.exit_code == 0, result.fault
        assert peer.history[:5] == ["FAULT", "SOD", "RTSO", "SO", "OE"]
    finally:
        peer.close()


def test_cia402_peer_silent_drive_is_a_heartbeat_fault():
    cfg = peer_cfg("motor.heartbeat_ms=20", "motor.heartbeat_timeout_ms=60")
    peer = Cia402Peer(cfg.can["channel"])
    try:
        def silence(d):
            peer.node.nmt.stop_heartbeat()
            peer.node.remove_network()      # the drive drops off the bus
        result, _ = run_against_peer(cfg, peer, 5.0, during=silence)
        assert result.exit_code == 3 and not result.drive_idle   # gone: its stop cannot be confirmed
        assert "heartbeat" in result.fault or "stale" in result.fault, result.fault
    finally:
        peer.network.disconnect()


# --- every motor protocol on the simulated rig ---------------------------------------------------

DBC_MOTOR = [
    "motor.protocol=dbc", f"motor.dbc={RIG_DBC}", "motor.feedback_message=DRIVE_FB",
    "motor.feedback_signal=ActualPosition", "motor.command_message=DRIVE_CMD",
    "motor.command_signal=TargetPosition", f"motor.rad_per_unit={math.pi / 180!r}", "motor.enable_message=DRIVE_CTRL",
    "motor.enable_values={Enable: 1}", "motor.disable_message=DRIVE_CTRL", "motor.disable_values={Enable: 0}",
    "motor.status_signal=State", "motor.fault_signal=Fault"]
DBC_JOINT = ["joint.protocol=dbc", f"joint.dbc={RIG_DBC}", "joint.position_message=JOINT_ENC",
             "joint.position_signal=JointAngle", "joint.counts_per_rev=360", "joint.fault_signal=EncoderError",
             "joint.sync=true"]
MOTORS = {"odrive": ["motor.protocol=odrive"], "cia402": ["motor.protocol=cia402"],
          "mit": ["motor.protocol=mit"], "dbc": DBC_MOTOR}


@pytest.mark.parametrize("name", list(MOTORS))
def test_each_motor_protocol_tracks_on_the_sim_rig(name):
    cfg = make_cfg("sim.plant.bend=90", *MOTORS[name])
    result, rig = run_with_rig(cfg, 2.5)
    assert result.exit_code == 0, result.fault
    assert result.drive_idle and result.malformed == {} and result.unknown_frames == 0
    assert result.errors.rmse_last_half < TRACKED


def test_mit_sim_rig_exits_motor_mode_at_stop():
    result, rig = run_with_rig(make_cfg("motor.protocol=mit"), 0.5)
    assert result.exit_code == 0 and result.drive_idle
    assert rig.motor.specials == ["enter", "exit"] and not rig.motor.motor_mode


def test_mit_error_reply_is_a_fault():
    result, rig = run_with_rig(make_cfg("motor.protocol=mit"), 5.0, during=lambda d, r: r.motor.inject_error(1))
    assert result.exit_code == 1 and "over temperature" in result.fault
    assert not rig.motor.motor_mode                    # exited motor mode anyway


def test_cia402_sim_fault_is_named_and_reset():
    result, rig = run_with_rig(make_cfg("motor.protocol=cia402"), 5.0,
                               during=lambda d, r: r.motor.inject_fault(0x2310))
    assert result.exit_code == 1 and "continuous over-current" in result.fault
    assert rig.motor.state.name == "SWITCH_ON_DISABLED" and result.drive_idle


def test_dbc_drive_fault_signal_is_named():
    result, rig = run_with_rig(make_cfg(*DBC_MOTOR), 5.0, during=lambda d, r: r.motor.inject_fault(3))
    assert result.exit_code == 1 and "Fault = FollowingError" in result.fault


@pytest.mark.parametrize("joint", [["joint.mode=cyclic", "joint.event_timer_ms=2"], DBC_JOINT],
                         ids=["cia406-cyclic", "dbc-encoder"])
def test_other_encoders_with_cia402(joint):
    result, rig = run_with_rig(make_cfg("motor.protocol=cia402", "sim.plant.bend=90", *joint), 2.0)
    assert result.exit_code == 0, result.fault
    assert result.errors.rmse_last_half < TRACKED
    if "joint.mode=cyclic" in joint:
        assert rig.joint.transmission_type == 254 and rig.joint.event_timer_ms == 2
        # on its event timer: at most one TPDO per 2 ms of the rig's time, not one per SYNC
        assert 0 < rig.joint.sent <= rig.state.t / 0.002 + 1


def test_no_sync_combination_needs_the_daemon_to_send_one():
    """MIT + CiA 406 cyclic: no adapter asks for SYNC, and the rig's time advances only on
    SYNC: with sim.enabled the daemon sends one every tick, so the combination runs."""
    cfg = make_cfg("motor.protocol=mit", "joint.mode=cyclic", "safety.startup_timeout=0.5")
    bus, rig_bus = build.open_bus(cfg), build.open_bus(cfg)
    rig = build.sim_rig(cfg, rig_bus)
    rig.start()
    try:
        d = Daemon(cfg, bus, duration=1.0)
        assert not (d.axis.motor.needs_sync or d.axis.encoder.needs_sync)
        assert [f.arbitration_id for f in d.buses.syncs[0]] == [cia301.encode_sync().arbitration_id]   # sim.enabled
        result = d.run()
    finally:
        rig.stop()
        bus.shutdown()
        rig_bus.shutdown()
    assert result.exit_code == 0, result.fault


# --- `bowdend run` end to end with each motor protocol ------------------------------------------

@pytest.mark.parametrize("name", list(MOTORS))
def test_bowdend_run_with_each_motor_protocol(name, tmp_path):
    sets = []
    for s in MOTORS[name]:
        sets += ["--set", s]
    p = subprocess.run(bowdend_cmd("run", "--duration", "1", "--no-log", "--json", "--set", "loop.priority=null",
                                   *sets), capture_output=True, text=True, timeout=90, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    import json
    summary = json.loads(p.stdout)
    assert summary["drive_idle"] is True and summary["fault"] is None and summary["running_ticks"] > 100


@pytest.mark.parametrize("name", ["rig-cia402.yaml", "rig-mit.yaml", "rig-dbc.yaml"])
def test_rig_examples_pass_check_config(name):
    p = subprocess.run(bowdend_cmd("check-config", str(REPO / "config" / name)), capture_output=True, text=True,
                       timeout=60, cwd=REPO)
    assert p.returncode == 0 and "ok" in p.stdout, p.stderr


def test_bad_protocol_key_is_refused_before_any_traffic(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("motor: {protocol: cia402, heartbeat_msec: 100}\n")
    p = subprocess.run(bowdend_cmd("check-config", str(bad)), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "motor.heartbeat_msec" in p.stderr and "heartbeat_ms" in p.stderr


def test_dbc_encoder_on_an_extended_id_tracks(tmp_path):
    """A joint sensor on a 29-bit id (J1939-style) is routed by the loop like any other."""
    from pathlib import Path

    from bowdend.runtime import runner
    from bowdend.log.reader import read_ticks
    from bowdend.log.schema import Phase
    rig_dbc = Path(__file__).resolve().parents[1] / "data" / "bowden_rig.dbc"
    from .conftest import make_cfg
    cfg = make_cfg("sim.plant.bend=90", f"joint={{protocol: dbc, dbc: {rig_dbc}, position_message: JOINT_ENC_X, "
                   "position_signal: JointAngleX, counts_per_rev: 360}")
    result = runner.run(cfg, duration=1.5, log_path=tmp_path / "x.mcap")
    assert result.exit_code == 0, result.fault
    t = read_ticks(tmp_path / "x.mcap")
    e = t["error"][t["phase"] == Phase.RUNNING]
    import numpy as np
    assert np.sqrt(np.mean(e[-500:] ** 2)) < 1.5e-2      # uncompensated: ~4.7e-2
