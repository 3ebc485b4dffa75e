"""`bowdend start/status/stop` and sd_notify as an operator and systemd see them:
subprocesses against the embedded simulated rig, sockets under a temp dir.

Timing is never asserted: only presence and order (of replies, of datagrams), with
generous timeouts, so a loaded machine or a VM pause cannot break these tests.
"""

from __future__ import annotations

import configparser
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from bowdend.log.reader import read_ticks
from bowdend.log.schema import Phase
from bowdend.service.control_socket import ControlServer, request
from bowdend.service.pidfile import UnsafePath
from bowdend.service.pidfile import holder

from tests.support.inject import env_with

from .conftest import REPO, bowdend_cmd

# No SCHED_FIFO in tests; a feedback timeout and a missed-deadline share that a loaded CI
# machine cannot trip (the simulated nodes share the daemon's process and can fall behind;
# see config/default.yaml): these tests are about the service, not the loop's timing.
RT = ("--set", "loop.priority=null", "--set", "safety.feedback_timeout=0.5", "--set", "safety.max_missed=1.0")


def output(d: Path) -> str:
    """The detached daemon's output, for assertion messages."""
    f = d / "b.out"
    return "\n--- b.out ---\n" + (f.read_text()[-4000:] if f.exists() else "(none)")


@pytest.fixture
def d():
    """A short temp dir (unix socket paths are limited to 107 bytes)."""
    path = Path(tempfile.mkdtemp(prefix="bd-", dir="/tmp"))
    yield path
    try:
        pid = holder(path / "b.pid")
    except UnsafePath:                         # a test planted a symlink there
        pid = None
    if pid:                                    # a test failed half-way: do not leave a daemon behind
        os.kill(pid, signal.SIGKILL)
    shutil.rmtree(path, ignore_errors=True)


def bowdend(*args: str, timeout: float = 90, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(bowdend_cmd(*args), capture_output=True, text=True, timeout=timeout,
                          env=env, stdin=subprocess.DEVNULL)


def start(d: Path, *extra: str) -> subprocess.CompletedProcess:
    return bowdend("start", "--socket", str(d / "b.sock"), "--log", str(d / "run.mcap"), *RT, *extra)


def status_json(d: Path) -> dict:
    p = bowdend("status", "--json", "--socket", str(d / "b.sock"))
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_start_status_twice_stop_leaves_drive_idle_and_a_complete_log(d):
    p = start(d)
    assert p.returncode == 0, p.stderr + output(d)
    assert "started" in p.stdout and (d / "b.pid").exists()
    pid = int((d / "b.pid").read_text())
    first = status_json(d)
    time.sleep(0.5)
    second = status_json(d)
    assert first["pid"] == second["pid"] == pid
    a, b = first["status"], second["status"]
    assert a["state"] == b["state"] == "running"
    assert b["ticks"] > a["ticks"] and b["uptime_s"] > a["uptime_s"]
    assert b["log"] == str(d / "run.mcap") and b["fault"] is None
    for key in ("missed", "step_ns_p50", "step_ns_p99", "m", "c_r", "c_l", "rmse_10s", "realtime_refused"):
        assert key in b
    text = bowdend("status", "--socket", str(d / "b.sock"))
    assert text.returncode == 0
    for word in ("state            running", "missed deadlines", "step time        p50 ", " µs at 1000 Hz", "p99", "m=", "c_r=", "c_l=",
                 "RMSE last 10 s", "faults           none", str(d / "run.mcap")):
        assert word in text.stdout

    stop = bowdend("stop", "--socket", str(d / "b.sock"))
    assert stop.returncode == 0, stop.stderr + output(d)
    assert "drive idle       yes" in stop.stdout and "(closed)" in stop.stdout
    ticks = int(re.search(r"ticks\s+(\d+)", stop.stdout).group(1))
    # The reply came after the log was closed: it is complete right now.
    t = read_ticks(d / "run.mcap")
    assert not t.truncated and len(t) == ticks
    assert t["phase"][-1] == Phase.STOPPING and int(np.sum(t["phase"] == Phase.RUNNING)) > 0
    assert not (d / "b.sock").exists() and not (d / "b.pid").exists()
    gone = bowdend("status", "--socket", str(d / "b.sock"))
    assert gone.returncode == 1 and "not running" in gone.stderr
    # the daemon's own summary, in its output file
    deadline = time.monotonic() + 30
    while "drive idle       yes" not in (d / "b.out").read_text():
        assert time.monotonic() < deadline, (d / "b.out").read_text()
        time.sleep(0.1)
    assert "stopped          bowdend stop" in (d / "b.out").read_text()


def test_double_start_says_already_running(d):
    started = start(d)
    assert started.returncode == 0, started.stderr + output(d)
    again = start(d)
    assert again.returncode == 1 and "already running" in again.stderr
    fg = bowdend("start", "--foreground", "--socket", str(d / "b.sock"), "--no-log", *RT)
    assert fg.returncode == 1 and "already running" in fg.stderr      # the PID file's lock says so
    assert status_json(d)["status"]["state"] == "running"             # and the first one is untouched
    stop = bowdend("stop", "--socket", str(d / "b.sock"))
    assert stop.returncode == 0, stop.stderr + output(d)


def test_stop_and_status_when_none_runs(d):
    for cmd in ("stop", "status"):
        p = bowdend(cmd, "--socket", str(d / "b.sock"))
        assert p.returncode == 1 and "not running" in p.stderr, (cmd, p.stderr)


def _stale_files(d: Path) -> None:
    dead = subprocess.Popen(["true"])
    dead.wait()
    (d / "b.pid").write_text(f"{dead.pid}\n")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(d / "b.sock"))
    s.close()                 # the file stays; connecting is refused, as after a crash


def test_stale_socket_and_pid_file_are_detected_and_cleaned(d):
    _stale_files(d)
    p = bowdend("status", "--socket", str(d / "b.sock"))
    assert p.returncode == 1 and "not running" in p.stderr and "removed stale" in p.stderr
    assert not (d / "b.sock").exists() and not (d / "b.pid").exists()
    _stale_files(d)
    p = start(d)
    assert p.returncode == 0, p.stderr + output(d)
    assert "removed stale" in p.stderr
    assert status_json(d)["status"]["state"] == "running"
    stop = bowdend("stop", "--socket", str(d / "b.sock"))
    assert stop.returncode == 0, stop.stderr + output(d)


def test_killed_daemon_is_recognised_as_gone_and_a_new_one_starts(d):
    started = start(d)
    assert started.returncode == 0, started.stderr + output(d)
    pid = int((d / "b.pid").read_text())
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 30
    while holder(d / "b.pid") is not None:       # the kernel drops the lock when the process dies
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert (d / "b.sock").exists() and (d / "b.pid").exists()        # what a crash leaves
    p = bowdend("stop", "--socket", str(d / "b.sock"))
    assert p.returncode == 1 and "not running" in p.stderr and "removed stale" in p.stderr
    started = start(d)
    assert started.returncode == 0, started.stderr + output(d)
    stop = bowdend("stop", "--socket", str(d / "b.sock"))
    assert stop.returncode == 0, stop.stderr + output(d)


def test_start_failure_gives_the_reason_and_exit_code(d):
    bad = bowdend("start", "--socket", str(d / "b.sock"), "--set", "joint.node_id=0")
    assert bad.returncode == 2 and "joint.node_id" in bad.stderr      # config: nothing spawned
    assert not (d / "b.out").exists()
    bus = bowdend("start", "--socket", str(d / "b.sock"), "--no-log", *RT, "--set", "can.interface=nosuchbus")
    assert bus.returncode == 2 and "not a python-can interface" in bus.stderr   # check-config knows it
    assert not (d / "b.out").exists()
    # the child's own failures: a CAN interface that does not exist (config, 2), no feedback (fault, 1)
    p = bowdend("start", "--socket", str(d / "b.sock"), "--no-log", *RT, "--set", "can.interface=socketcan",
                "--set", "can.channel=nosuchcan0")
    assert p.returncode == 2 and "start failed (exit 2)" in p.stderr and "nosuchcan0" in p.stderr, p.stderr
    assert not (d / "b.sock").exists() and not (d / "b.pid").exists()
    p = bowdend("start", "--socket", str(d / "b.sock"), "--no-log", *RT, "--set", "sim.enabled=false",
                "--set", "safety.startup_timeout=0.5")
    assert p.returncode == 1 and "start failed (exit 1)" in p.stderr and "no feedback" in p.stderr, p.stderr
    assert not (d / "b.sock").exists() and not (d / "b.pid").exists()


# --- sd_notify ------------------------------------------------------------------------------
def run_notified(d: Path, *extra: str, inject: str | None = None, timeout: float = 90,
                 stop_when_faulted: bool = False) -> tuple[int, list[str], str]:
    """`start --foreground` as systemd runs it, with our own NOTIFY_SOCKET; returns the exit
    code and every datagram in arrival order. ``stop_when_faulted``: once the service
    reports ``STATUS=faulted`` (and has pinged the watchdog in that state), `bowdend stop`."""
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(d / "notify"))
    rx.settimeout(0.2)
    env = dict(os.environ, NOTIFY_SOCKET=str(d / "notify"), WATCHDOG_USEC="200000")
    env.pop("WATCHDOG_PID", None)
    if inject:
        env = env_with(inject, env)
    proc = subprocess.Popen(bowdend_cmd("start", "--foreground", "--socket", str(d / "b.sock"),
                                        "--log", str(d / "n.mcap"), *RT, *extra),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    msgs: list[str] = []
    deadline = time.monotonic() + timeout
    stopper = None
    while True:
        try:
            msgs.append(rx.recv(65536).decode())
            if (stop_when_faulted and stopper is None and any(m.startswith("STATUS=faulted") for m in msgs)
                    and msgs[-1] == "WATCHDOG=1"):
                stopper = subprocess.Popen(bowdend_cmd("stop", "--socket", str(d / "b.sock")),
                                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            continue
        except socket.timeout:
            pass
        if proc.poll() is not None:
            break
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"daemon did not end within {timeout} s")
    rx.setblocking(False)
    try:
        while True:
            msgs.append(rx.recv(65536).decode())
    except BlockingIOError:
        pass
    rx.close()
    if stopper is not None:
        stopper.wait(timeout=60)
    return proc.returncode, msgs, proc.stdout.read()


def first(msgs: list[str], prefix: str) -> int:
    return next(i for i, m in enumerate(msgs) if m.startswith(prefix))


def test_notify_ready_watchdog_status_stopping_in_order(d):
    rc, msgs, out = run_notified(d, "--duration", "2")
    assert rc == 0, out
    assert sum(m.startswith("READY=1") for m in msgs) == 1
    ready, stopping = first(msgs, "READY=1"), first(msgs, "STOPPING=1")
    pings = [i for i, m in enumerate(msgs) if m == "WATCHDOG=1"]
    assert len(pings) >= 3 and ready < pings[0] and pings[-1] < stopping
    assert sum(m.startswith("STATUS=running") for m in msgs[ready + 1:stopping]) >= 1
    assert "duration elapsed" in msgs[stopping]
    assert not any(m == "WATCHDOG=1" for m in msgs[stopping:])
    # READY=1 came only once the log shows the drive enabled and tracking
    t = read_ticks(d / "n.mcap")
    assert not t.truncated and t["phase"][-1] == Phase.STOPPING
    assert "drive idle       yes" in out


def test_watchdog_pings_stop_while_the_loop_stalls(d):
    rc, msgs, out = run_notified(d, "--duration", "4", inject="stall:1.0:2.0")
    assert rc == 0, out
    begin, end = msgs.index("STATUS=test: stall begin"), msgs.index("STATUS=test: stall end")
    stopping = first(msgs, "STOPPING=1")
    assert first(msgs, "READY=1") < begin < end < stopping
    assert msgs[:begin].count("WATCHDOG=1") >= 2
    # 2 s of stall at a 100 ms ping interval: a watchdog fed regardless would send ~20.
    # At most one ping decided just before the stall began may land after the marker.
    assert msgs[begin:end].count("WATCHDOG=1") <= 1
    assert any(m.startswith("STATUS=") for m in msgs[begin + 1:end])    # the thread was alive, just not pinging
    assert msgs[end:stopping].count("WATCHDOG=1") >= 1                   # healthy again: pings resume


def test_watchdog_pings_stop_when_feedback_stops_then_it_holds_faulted_until_stopped(d):
    # A long feedback timeout: the daemon tolerates 1.5 s of silence before it faults,
    # ~15 ping intervals in which the pings must already have stopped.
    rc, msgs, out = run_notified(d, "--duration", "30", "--set", "safety.feedback_timeout=1.5",
                                 inject="silence-joint:1.0", stop_when_faulted=True)
    assert rc == 1, out
    silenced = msgs.index("STATUS=test: joint silenced")
    faulted = first(msgs, "STATUS=faulted")
    stopping = first(msgs, "STOPPING=1")
    assert first(msgs, "READY=1") < silenced < faulted < stopping
    assert msgs[:silenced].count("WATCHDOG=1") >= 2
    assert sum(m.startswith("STATUS=running") for m in msgs[silenced:faulted]) >= 1   # still tracking
    # ~15 ping intervals of silence: at most the pings decided on samples that were already
    # queued when the encoder fell silent (two, on a heavily loaded machine) get through
    assert msgs[silenced:faulted].count("WATCHDOG=1") <= 2
    assert "joint feedback stale" in msgs[faulted] and "bowdend reconnect" in msgs[faulted]
    # held, not ending: no STOPPING=1 at the fault (systemd would kill it), the service pings as alive
    assert msgs[faulted:stopping].count("WATCHDOG=1") >= 1
    assert "WATCHDOG=1" not in msgs[stopping:] and "bowdend stop" in msgs[stopping]
    assert "FAULT" in out and "drive idle       yes" in out


def test_a_fault_holds_the_service_faulted_and_reconnect_runs_a_new_session(d):
    """Over the CLI: the loop faults (a silent encoder), the service stays up in `faulted`
    with the reason; `start` refuses; `reconnect` runs session 2 with a fresh rig; `stop`."""
    env = env_with("silence-joint:0.5")
    p = bowdend("start", "--socket", str(d / "b.sock"), "--log", str(d / "run.mcap"), *RT,
                "--set", "safety.feedback_timeout=0.05", env=env)
    assert p.returncode in (0, 1), p.stderr + output(d)      # 1: it faulted before start saw it running
    deadline = time.monotonic() + 60
    while (st := status_json(d)["status"])["state"] != "faulted":
        assert time.monotonic() < deadline, st
        time.sleep(0.1)
    assert "joint feedback stale" in st["fault"] and st["drive_idle"] and st["session"] == 1
    text = bowdend("status", "--socket", str(d / "b.sock")).stdout
    assert "state            faulted" in text and "bowdend reconnect" in text
    again = start(d)
    assert again.returncode == 1 and "state faulted" in again.stderr and "bowdend reconnect" in again.stderr
    r = bowdend("reconnect", "--socket", str(d / "b.sock"), env=env)
    assert r.returncode == 0, r.stdout + r.stderr + output(d)
    assert "session 2" in r.stdout
    t1 = read_ticks(d / "run.mcap")                  # session 1's log is closed, complete and kept
    assert not t1.truncated and int(np.sum(t1["phase"] == Phase.RUNNING)) > 0
    stop = bowdend("stop", "--socket", str(d / "b.sock"))
    assert stop.returncode == 0, stop.stderr + output(d)
    assert "drive idle       yes" in stop.stdout
    assert (d / "run-s2.mcap").exists()              # session 2 did not write over session 1's log
    busy = bowdend("reconnect", "--socket", str(d / "b.sock"))
    assert busy.returncode == 1 and "not running" in busy.stderr


# --- systemd unit files -------------------------------------------------------------------------
UNITS = ("bowdend.service", "bowdend-can0.service")


def test_systemd_analyze_verify_passes_on_the_units(tmp_path):
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze not installed (apt-get install -y --no-install-recommends systemd)")
    # the units plus the UDP drop-in, laid out as under /etc/systemd/system
    for u in UNITS:
        shutil.copy(REPO / "systemd" / u, tmp_path / u)
    (tmp_path / "bowdend.service.d").mkdir()
    shutil.copy(REPO / "systemd" / "drop-ins" / "udp.conf", tmp_path / "bowdend.service.d" / "udp.conf")
    p = subprocess.run([tool, "verify", "--man=no", *(str(tmp_path / u) for u in UNITS)],
                       capture_output=True, text=True, timeout=120)
    # verify exits 0 on unknown keys and unparsable values: any warning about our files fails too
    ours = [line for line in p.stderr.splitlines() if str(tmp_path) in line or any(u in line for u in UNITS)]
    assert p.returncode == 0 and not ours, p.stderr


def test_units_carry_the_required_settings():
    svc = configparser.ConfigParser(strict=False, interpolation=None)
    svc.optionxform = str
    svc.read(REPO / "systemd" / "bowdend.service")
    s = svc["Service"]
    for key, value in {"Type": "notify", "NotifyAccess": "main", "Restart": "no",
                       "RuntimeDirectory": "bowdend", "CPUSchedulingPolicy": "fifo",
                       "LimitMEMLOCK": "infinity", "LimitNOFILE": "1024", "ProtectSystem": "strict", "ProtectHome": "yes",
                       "NoNewPrivileges": "yes", "PrivateTmp": "yes", "ReadWritePaths": "/var/lib/bowdend",
                       "RestrictAddressFamilies": "AF_CAN AF_UNIX AF_NETLINK"}.items():
        assert s[key] == value, key
    assert "start --foreground" in s["ExecStart"] and s["WatchdogSec"] and s["LimitRTPRIO"]
    net = configparser.ConfigParser()
    net.optionxform = str
    net.read(REPO / "systemd" / "80-can0.network")
    assert net["Match"]["Name"] == "can0" and net["CAN"]["BitRate"] == "1M"


# --- the faulted hold, in-process, with a bus that fails and recovers ---------------------------

class _Switch:
    down = False


class FlakyBus(can.BusABC):
    """The daemon's bus; while ``switch.down`` every send fails like an interface that is down."""

    def __init__(self, inner: can.BusABC, switch: _Switch) -> None:
        self.inner, self.switch = inner, switch
        super().__init__(channel="flaky")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.switch.down:
            raise can.CanOperationError("[Errno 100] Network is down")
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None):
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


def _wait_status(sock: Path, cond, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        st = request(sock, {"cmd": "status"}, timeout=5.0)["status"]
        if cond(st):
            return st
        assert time.monotonic() < deadline, st
        time.sleep(0.05)


def test_bus_fault_holds_faulted_then_reconnect_over_the_socket_once_the_bus_is_back(d, monkeypatch):
    from bowdend.runtime import build, runner
    from bowdend.service.sessions import Sessions
    from .conftest import make_cfg
    cfg = make_cfg("safety.feedback_timeout=0.5", "log.path=null")
    switch = _Switch()
    original = build.open_bus
    opened = [0]

    def open_bus(cfg_, can_args=None, **kw):
        bus = original(cfg_, can_args, **kw)
        opened[0] += 1
        return FlakyBus(bus, switch) if opened[0] == 1 else bus     # the first of a session: the daemon's
    monkeypatch.setattr(build, "open_bus", open_bus)

    def run_session(n, attach):
        opened[0] = 0
        return runner.run(cfg, attach=attach)

    sock = d / "b.sock"
    sessions = Sessions(run_session)
    server = ControlServer(sock, sessions.stop, on_reconnect=sessions.reconnect)
    sessions.on_attach = lambda dm, n: server.attach(dm, n)
    sessions.on_faulted = server.set_faulted
    server.bind()
    server.start()
    box = {}

    def serve():
        box["result"] = sessions.run()
        server.close_listener()
        server.finish(box["result"])
    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        _wait_status(sock, lambda st: st.get("state") == "running")
        refused = request(sock, {"cmd": "reconnect"})
        assert not refused["ok"] and "not faulted (state running)" in refused["error"]
        switch.down = True                                          # the interface goes away
        st = _wait_status(sock, lambda st: st.get("state") == "faulted")
        assert "consecutive CAN send failures" in st["fault"] and st["session"] == 1
        time.sleep(0.3)
        assert request(sock, {"cmd": "status"})["status"]["state"] == "faulted"   # it waits: nothing on its own
        ok = request(sock, {"cmd": "reconnect"})                     # while it is still down
        assert ok["ok"] and ok["session"] == 2
        st = _wait_status(sock, lambda st: st.get("session") == 2 and st.get("state") == "faulted")
        assert "consecutive CAN send failures" in st["fault"]
        switch.down = False                                         # back
        assert request(sock, {"cmd": "reconnect"})["session"] == 3
        st = _wait_status(sock, lambda st: st.get("session") == 3 and st.get("state") == "running")
        assert st["fault"] is None
        reply = request(sock, {"cmd": "stop", "reason": "test"}, timeout=60)
        assert reply["ok"] and reply["result"]["drive_idle"] and reply["result"]["fault"] is None
        t.join(timeout=60)
        assert box["result"].exit_code == 0
        r1, r2, r3 = sessions.results
        assert r1.running_ticks > 0 and r1.fault and r2.running_ticks == 0 and r2.fault and r3.running_ticks > 0
    finally:
        sessions.stop("test cleanup")
        t.join(timeout=30)


def test_a_first_session_that_never_ran_ends_the_service_as_before():
    from bowdend.service.sessions import Sessions
    from bowdend.runtime.daemon import RunResult

    def never_runs(n, attach):
        return RunResult(fault="no feedback from motor within 3.0 s")
    s = Sessions(never_runs)
    assert s.run().fault and s.session == 1 and s.state == "stopping"      # no hold: exit 1, as before


def test_session_log_paths_never_repeat(tmp_path):
    from bowdend.service.sessions import session_log_path
    used: set[str] = set()
    p = tmp_path / "run.mcap"
    assert session_log_path(p, 1, used) == p
    p.write_bytes(b"x")
    assert session_log_path(p, 2, used) == tmp_path / "run-s2.mcap"
    assert session_log_path(tmp_path / "run-20261212-101010.mcap", 3, used) == tmp_path / "run-20261212-101010.mcap"
    assert session_log_path(None, 2, used) is None
