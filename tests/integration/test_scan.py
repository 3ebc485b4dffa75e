"""`bowdend scan` against the simulated rig's nodes on a python-can virtual bus (in this process:
a virtual bus is heard only inside one), through the CLI entry as an operator runs it."""

from __future__ import annotations

import json
import os
import random
import threading
import time
from itertools import count

import can
import pytest

from bowdend import cli, config
from bowdend.drivers import cia301, scan as scanlib
from bowdend.drivers.odrive import codec as odrive
from bowdend.drivers.sim.nodes import SIM_FIRMWARE
from bowdend.runtime import build

from .conftest import REPO

_ch = count()


def test_scan_is_a_command_of_the_cli():
    assert "bowdend.service.scan" in cli.COMMAND_MODULES and "scan" in cli.OUTPUT_ONLY


def channel() -> str:
    return f"scan-{os.getpid()}-{next(_ch)}"


class Rig:
    """The simulated rig of a config, served on its own thread, plus a host sending SYNC at 100 Hz
    (sim time, and so the encoder's heartbeat, advances on SYNC)."""

    def __init__(self, ch: str, path: str | None = None, *overrides: str) -> None:
        cfg = config.override(config.load(path), ["can.interface=virtual", f"can.channel={ch}", *overrides])
        self.cfg = cfg
        self.rig_bus = can.Bus(interface="virtual", channel=ch)
        self.rig = build.sim_rig(cfg, self.rig_bus)
        self.host = can.Bus(interface="virtual", channel=ch)
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.threads = [threading.Thread(target=self._sync, daemon=True)]

    def _sync(self) -> None:
        while not self.stop.is_set():
            self.send(cia301.encode_sync())
            time.sleep(0.01)

    def send(self, msg: can.Message) -> None:
        with self.lock:
            self.host.send(msg)

    def __enter__(self) -> Rig:
        self.rig.start()
        for t in self.threads:
            t.start()
        time.sleep(0.05)
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(timeout=2)
        self.rig.stop()
        self.rig_bus.shutdown()
        self.host.shutdown()


def run_scan(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main(["scan", *argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def nodes_of(report: dict) -> dict[tuple[str, int], dict]:
    return {(n["protocol"], n["node_id"]): n for n in report["nodes"]}


def test_passive_scan_lists_the_default_rigs_nodes_and_ids(capsys):
    ch = channel()
    with Rig(ch):
        code, out, _ = run_scan(capsys, "-i", "virtual", "-c", ch, "--duration", "1", "--json")
    assert code == 0
    r = json.loads(out)
    assert r["bus"] == f"virtual:{ch}" and r["frames"] > 100
    nodes = nodes_of(r)
    assert set(nodes) == {("canopen", 5), ("odrive", 1)}
    enc, drive = nodes[("canopen", 5)], nodes[("odrive", 1)]
    assert enc["state"] == "PRE_OPERATIONAL" and 5 <= enc["heartbeat_hz"] <= 15     # sim heartbeat 100 ms
    assert drive["axis_state"] == "IDLE" and drive["axis_error"] == 0 and drive["errors"] == []
    ids = {i["id"]: i for i in r["ids"]}
    assert ids["0x029"]["owner"] == "odrive 1 Get_Encoder_Estimates" and ids["0x029"]["hz"] > 30
    assert ids["0x080"]["owner"] == "SYNC"
    assert "probes" not in r


def test_axis_state_and_error_follow_the_drive(capsys):
    ch = channel()
    with Rig(ch) as rig:
        rig.send(odrive.encode_set_controller_mode(1, odrive.ControlMode.POSITION, odrive.InputMode.PASSTHROUGH))
        rig.send(odrive.encode_set_axis_state(1, odrive.AxisState.CLOSED_LOOP_CONTROL))
        time.sleep(0.05)
        code, out, _ = run_scan(capsys, "-i", "virtual", "-c", ch, "--duration", "0.5", "--json")
        assert nodes_of(json.loads(out))[("odrive", 1)]["axis_state"] == "CLOSED_LOOP_CONTROL"
        rig.send(odrive.encode_estop(1))
        time.sleep(0.05)
        code, out, _ = run_scan(capsys, "-i", "virtual", "-c", ch, "--duration", "0.5")
    assert code == 0
    row = next(line for line in out.splitlines() if line.strip().startswith("ODrive"))
    assert "IDLE" in row and "ESTOP_REQUESTED" in row
    assert "canopen 5 heartbeat" in out and "odrive 1 Heartbeat" in out


def test_active_scan_reads_versions_and_sdo_answers(capsys):
    ch = channel()
    with Rig(ch):
        code, out, _ = run_scan(capsys, "-i", "virtual", "-c", ch, "--duration", "1", "--active", "--json")
    assert code == 0
    r = json.loads(out)
    nodes = nodes_of(r)
    v = nodes[("odrive", 1)]["version"]
    assert v["fw"] == ".".join(map(str, SIM_FIRMWARE.fw_version)) and v["hw"] == ".".join(map(str, SIM_FIRMWARE.hw_version))
    # the simulated CiA 406 encoder answers every upload with an abort: still an answer
    assert nodes[("canopen", 5)]["sdo_abort"].startswith("0x06010000")
    assert r["probes"]["failed"] == 0 and r["probes"]["sent"] == 127 + 61
    assert set(nodes) == {("canopen", 5), ("odrive", 1)}        # nobody else answered


def test_active_scan_reads_a_cia402_drives_device_type(capsys):
    ch = channel()
    with Rig(ch, str(REPO / "config" / "rig-cia402.yaml"), "sim.enabled=true"):
        code, out, _ = run_scan(capsys, "-i", "virtual", "-c", ch, "--duration", "0.6", "--active", "--json")
    r = json.loads(out)
    drive = nodes_of(r)[("canopen", 1)]
    assert drive["device_type"] == "0x00020192" and drive["profile"] == 402


def test_a_flood_of_random_frames_does_not_break_the_scan(capsys):
    ch = channel()
    rng = random.Random(7)
    with Rig(ch):
        flood_bus = can.Bus(interface="virtual", channel=ch)
        stop = threading.Event()
        sent = [0]

        def flood() -> None:
            while not stop.is_set():
                ext = rng.random() < 0.5
                n = rng.randrange(9)
                flood_bus.send(can.Message(arbitration_id=rng.randrange(1 << 29 if ext else 1 << 11),
                                           is_extended_id=ext, data=bytes(rng.randrange(256) for _ in range(n))))
                sent[0] += 1
                if sent[0] % 50 == 0:
                    time.sleep(0.001)

        t = threading.Thread(target=flood, daemon=True)
        t.start()
        try:
            code, out, _ = run_scan(capsys, "-i", "virtual", "-c", ch, "--duration", "1", "--json")
        finally:
            stop.set()
            t.join(timeout=2)
            flood_bus.shutdown()
    assert code == 0
    r = json.loads(out)
    assert sent[0] > 1000
    nodes = nodes_of(r)
    assert nodes[("odrive", 1)]["axis_state"] == "IDLE"
    assert ("canopen", 5) in nodes
    assert len([i for i in r["ids"] if i["extended"]]) <= scanlib.MAX_EXTENDED
    assert r["untracked_frames"] > 0


def test_scan_takes_the_buses_of_a_config(capsys, tmp_path):
    ch, ch2 = channel(), channel()
    cfg = tmp_path / "rig.yaml"
    cfg.write_text(f"can: {{interface: virtual, channel: {ch}}}\n"
                   "motor: {protocol: odrive, node_id: 1, rad_per_turn: 6.283185307}\n"
                   f"joint: {{protocol: cia406, node_id: 5, counts_per_rev: 16384, can: {{interface: virtual, channel: {ch2}}}}}\n")
    with Rig(ch):
        code, out, _ = run_scan(capsys, "--config", str(cfg), "--duration", "0.5", "--json")
    assert code == 0
    r = json.loads(out)
    assert [b["bus"] for b in r] == ["can", "joint.can"]
    assert ("odrive", 1) in nodes_of(r[0]) and r[1]["frames"] == 0


def test_nothing_heard_is_exit_1_with_a_hint(capsys):
    code, out, _ = run_scan(capsys, "-i", "virtual", "-c", channel(), "--duration", "0.2")
    assert code == 1
    assert "nothing heard (a virtual bus is heard only inside one process)" in out


@pytest.mark.parametrize("argv, message", [
    ([], "scan needs -i/--interface"),
    (["--config", "x.yaml", "-i", "virtual"], "either --config or -i/--interface"),
    (["-i", "no-such-interface", "-c", "x"], "python-can cannot use interface 'no-such-interface'"),
    (["-i", "virtual", "--duration", "0"], "--duration must be a positive number"),
    (["-i", "virtual", "--bitrate", "-5"], "--bitrate must be positive"),
])
def test_usage_errors_are_one_line_exit_2(capsys, argv, message):
    code, out, err = run_scan(capsys, *argv)
    assert code == 2
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_a_missing_socketcan_interface_is_exit_2(capsys):
    code, _, err = run_scan(capsys, "-i", "socketcan", "-c", "nosuchcan9", "--duration", "0.1")
    assert code == 2
    assert "nosuchcan9" in err and err.count("\n") == 1
