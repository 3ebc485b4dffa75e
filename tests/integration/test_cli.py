"""`bowdend run` and `bowdend sim` as a user runs them: subprocesses, signals, exit codes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from tests.support.net import netns_problem

from bowdend.log.reader import read_ticks
from bowdend.log.schema import Phase

from .conftest import REPO, bowdend_cmd


def test_run_embedded_default_prints_summary_and_logs(tmp_path):
    log = tmp_path / "run.mcap"
    p = subprocess.run(bowdend_cmd("run", "--duration", "1", "--log", str(log), "--set", "loop.priority=null"),
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    for word in ("ticks", "missed deadlines", "tracking RMSE", "last half", "peak error", "m=", "c_r=", "c_l=",
                 str(log)):
        assert word in p.stdout
    t = read_ticks(log)
    ticks = t["tick"][t["phase"] == Phase.RUNNING].astype(np.int64)
    # 1 s of tracking at 1 kHz by deadline index; some deadlines may be skipped on a loaded machine
    assert ticks[-1] - ticks[0] >= 999 and len(ticks) > 500
    assert not t.truncated


def test_sigint_is_a_clean_stop_with_a_complete_log(tmp_path):
    log = tmp_path / "sig.mcap"
    proc = subprocess.Popen(bowdend_cmd("run", "--log", str(log), "--json", "--set", "loop.priority=null"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    # SIGINT once the loop runs (on a loaded machine the imports alone can take seconds)
    lines: list[str] = []
    started = threading.Event()

    def follow() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if '"phase": "running"' in line:
                started.set()
    reader = threading.Thread(target=follow, daemon=True)
    reader.start()
    assert started.wait(60), "".join(lines)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    out = proc.stdout.read() if proc.stdout else ""
    proc.wait(30)
    reader.join(10)
    err = "".join(lines)
    assert proc.returncode == 0, err
    import json
    summary = json.loads(out)
    assert summary["stop_reason"] == "signal SIGINT" and summary["drive_idle"] is True
    t = read_ticks(log)
    assert not t.truncated and len(t) == summary["ticks"]
    assert t["phase"][-1] == Phase.STOPPING


def test_check_config_ok_and_bad(tmp_path):
    ok = subprocess.run(bowdend_cmd("check-config", str(REPO / "config" / "rig-odrive.yaml")),
                        capture_output=True, text=True, timeout=30)
    assert ok.returncode == 0 and "ok" in ok.stdout
    bad = tmp_path / "bad.yaml"
    bad.write_text("joint: {node_id: 0}\n")
    p = subprocess.run(bowdend_cmd("check-config", str(bad)), capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "joint.node_id" in p.stderr and str(bad) in p.stderr


_netns_ok = netns_problem


@pytest.mark.netns
def test_daemon_and_sim_in_two_processes_over_udp_multicast(tmp_path):
    """`bowdend sim` in one process, `bowdend run` in another, python-can udp_multicast,
    inside a private network namespace so no multicast leaves the machine."""
    reason = _netns_ok()
    if reason:
        pytest.skip(reason)
    cfg = tmp_path / "udp.yaml"
    cfg.write_text(textwrap.dedent("""
        can: {interface: udp_multicast, channel: 239.74.163.2, port: 43113}
        loop: {rate_hz: 500, priority: null}
        # the sim is another process on a shared 2-core machine: allow it 300 ms of lag
        safety: {feedback_timeout: 0.3}
        controller: {mode: adaptive, preview_s: 0.010}
        sim:
          enabled: false
          plant: {bend: 90}
    """))
    log = tmp_path / "udp.mcap"
    py = sys.executable
    script = textwrap.dedent(f"""
        set -e
        ip link set lo up
        ip link set lo multicast on
        ip route add 224.0.0.0/4 dev lo
        {py} -m bowdend.cli sim -c {cfg} --duration 30 > {tmp_path}/sim.out 2>&1 &
        sim=$!
        sleep 1.5
        {py} -m bowdend.cli run -c {cfg} --duration 3 --log {log} --json > {tmp_path}/run.json 2> {tmp_path}/run.err
        kill -INT $sim
        wait $sim
    """)
    p = subprocess.run(["unshare", "-n", "sh", "-c", script], capture_output=True, text=True, timeout=90)
    assert p.returncode == 0, p.stdout + p.stderr + (tmp_path / "run.err").read_text()
    import json
    summary = json.loads((tmp_path / "run.json").read_text())
    assert summary["exit_code"] == 0 and summary["drive_idle"], summary
    t = read_ticks(log)
    run = t["phase"] == Phase.RUNNING
    assert t["tick"][run][-1] - t["tick"][run][0] >= 3 * 500 - 1
    e = t["error"][run]
    # it tracked across the process boundary (uncompensated: ~4.7e-2; a loaded machine skips ticks)
    assert np.sqrt(np.mean(e[-500:] ** 2)) < 1.5e-2
    assert summary["unknown_frames"] == 0               # our own echoed frames are not "unknown"


# --- bad input is exit 2 before any CAN traffic, never a traceback (#15) ----------------------

def _bowdend(*args: str, cwd=None) -> subprocess.CompletedProcess:
    p = subprocess.run(bowdend_cmd(*args), capture_output=True, text=True, timeout=60, cwd=cwd)
    assert "Traceback" not in p.stderr, p.stderr
    return p


def test_unwritable_log_path_is_exit_2_and_creates_nothing(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    p = _bowdend("run", "--log", str(blocker / "sub" / "x.mcap"), "--duration", "1", cwd=tmp_path)
    assert p.returncode == 2 and "--log" in p.stderr and "not a directory" in p.stderr, p.stderr
    p = _bowdend("run", "--set", f"log.path={blocker}/x-{{time}}.mcap", "--duration", "1", cwd=tmp_path)
    assert p.returncode == 2 and "log.path" in p.stderr, p.stderr
    p = _bowdend("run", "--log", str(tmp_path), "--duration", "1", cwd=tmp_path)
    assert p.returncode == 2 and "is a directory" in p.stderr, p.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == ["file"]      # no log, no folder, no probe


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only-mode folder")
def test_log_folder_without_write_permission_is_exit_2(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o555)
    p = _bowdend("run", "--log", str(ro / "x.mcap"), "--duration", "1", cwd=tmp_path)
    assert p.returncode == 2 and "Permission denied" in p.stderr, p.stderr


def test_absent_can_interface_is_exit_2_with_the_sim_hint(tmp_path):
    cfg = tmp_path / "rig.yaml"
    cfg.write_text("can: {interface: socketcan, channel: nosuch0}\nsim: {enabled: false}\n")
    assert _bowdend("check-config", str(cfg)).returncode == 0     # a name python-can knows
    p = _bowdend("run", "-c", str(cfg), "--duration", "1", "--no-log", cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    assert "can.channel" in p.stderr and "no CAN interface nosuch0" in p.stderr
    assert "`bowdend run` without -c runs the simulated rig" in p.stderr
    p = _bowdend("sim", "-c", str(cfg), "--duration", "1")
    assert p.returncode == 2 and "no CAN interface nosuch0" in p.stderr, p.stderr


@pytest.mark.parametrize("value", ["-1", "0", "nan", "inf"])
def test_duration_not_positive_is_exit_2(value):
    for cmd in ("run", "sim"):
        p = _bowdend(cmd, f"--duration={value}")
        assert p.returncode == 2 and "--duration" in p.stderr, p.stderr


def _closed_stdout(*args: str, cwd=None) -> tuple[int, str]:
    """Run with a stdout pipe whose reader is gone before the first write (`| head -0`)."""
    proc = subprocess.Popen(bowdend_cmd(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=cwd)
    proc.stdout.close()
    err = proc.stderr.read()
    return proc.wait(timeout=60), err


@pytest.mark.parametrize("args", [
    ("replay", str(REPO / "tests" / "data" / "replay-fixed-200hz.mcap")),
    ("check-config", str(REPO / "config" / "rig-odrive.yaml")),
])
def test_output_only_commands_end_quietly_on_a_closed_pipe(args):
    code, err = _closed_stdout(*args)
    assert code == 0, err
    assert "Traceback" not in err and "BrokenPipe" not in err and "Exception ignored" not in err, err


def test_run_summary_survives_a_closed_stdout_and_keeps_the_runs_exit_code(tmp_path):
    code, err = _closed_stdout("run", "--duration", "0.5", "--no-log", "--set", "loop.priority=null", cwd=tmp_path)
    assert code == 0, err
    assert "Traceback" not in err and "BrokenPipe" not in err and "Exception ignored" not in err, err


# --- `bowdend sim` counts and skips datagrams that are no CAN frame ---------------------------

GARBAGE = r'''
import json, os, random, signal, socket, subprocess, sys, time
import msgpack
cfg, out, py = sys.argv[1], sys.argv[2], sys.executable
for cmd in (["ip", "link", "set", "lo", "up"], ["ip", "link", "set", "lo", "multicast", "on"],
            ["ip", "route", "add", "224.0.0.0/4", "dev", "lo"]):
    subprocess.run(cmd, check=True)
sim = subprocess.Popen([py, "-m", "bowdend.cli", "sim", "-c", cfg], stdout=subprocess.DEVNULL,
                       stderr=open(out + "/sim.err", "w"))
end = time.monotonic() + 30
while time.monotonic() < end and "sim_start" not in open(out + "/sim.err").read():
    time.sleep(0.05)
time.sleep(0.3)
rng = random.Random(15)
junk = [b"", b"\xc1", b"\xff" * 64, msgpack.packb([1, 2, 3]), msgpack.packb({"foo": 1}),
        msgpack.packb({"arbitration_id": -1, "data": b"x"}), msgpack.packb({"arbitration_id": 1, "dlc": 99}),
        msgpack.packb({"arbitration_id": 0x80, "data": "not bytes"})]
junk += [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40))) for _ in range(192)]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
for d in junk:
    s.sendto(d, ("239.74.163.4", 43115))
    time.sleep(0.001)
time.sleep(0.5)
alive = sim.poll() is None
run = subprocess.run([py, "-m", "bowdend.cli", "run", "-c", cfg, "--duration", "1", "--no-log", "--json"],
                     capture_output=True, text=True, timeout=60)
sim.send_signal(signal.SIGINT)
sim.wait(timeout=20)
print(json.dumps({"sent": len(junk), "alive": alive, "sim_rc": sim.returncode, "run_rc": run.returncode,
                  "run": run.stdout, "run_err": run.stderr[-2000:]}))
'''


@pytest.mark.netns
def test_sim_counts_and_skips_garbage_datagrams(tmp_path):
    reason = _netns_ok()
    if reason:
        pytest.skip(reason)
    cfg = tmp_path / "udp.yaml"
    cfg.write_text(textwrap.dedent("""
        can: {interface: udp_multicast, channel: 239.74.163.4, port: 43115}
        loop: {rate_hz: 200, priority: null}
        safety: {feedback_timeout: 0.3}
        sim: {enabled: false}
    """))
    script = tmp_path / "garbage.py"
    script.write_text(GARBAGE)
    p = subprocess.run(["unshare", "-n", sys.executable, str(script), str(cfg), str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    import json
    res = json.loads(p.stdout.strip().splitlines()[-1])
    sim_err = (tmp_path / "sim.err").read_text()
    assert res["alive"] and res["sim_rc"] == 0, sim_err
    assert "Traceback" not in sim_err, sim_err
    assert res["run_rc"] == 0 and json.loads(res["run"])["drive_idle"], res
    stop = next(json.loads(line) for line in sim_err.splitlines() if '"sim_stop"' in line)
    # every datagram was counted as a receive error (loopback multicast loses none here; allow a few)
    print(f"\nsim: {res['sent']} garbage datagrams sent, receive_errors {stop['receive_errors']}, "
          f"malformed {stop['malformed']}, rejected {stop['rejected']}; run after it: exit {res['run_rc']}")
    assert res["sent"] - 10 <= stop["receive_errors"] <= res["sent"], stop
