"""`bowdend scan` in its own process against `bowdend sim` in another, over python-can's
udp_multicast inside a private network namespace (no multicast leaves the machine): the bus
taken from a config, as on a new rig. Without SYNC the simulated encoder sends no heartbeat after
its boot-up, so only --active (its SDO answer) finds it."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from tests.support.net import netns_problem


_netns_problem = netns_problem


@pytest.mark.netns
def test_scan_a_sim_in_another_process(tmp_path):
    problem = _netns_problem()
    if problem:
        pytest.skip(problem)
    cfg = tmp_path / "udp.yaml"
    cfg.write_text(textwrap.dedent("""
        can: {interface: udp_multicast, channel: 239.74.163.9, port: 43120}
        sim: {enabled: false}
    """))
    py = sys.executable
    script = textwrap.dedent(f"""
        set -e
        ip link set lo up
        ip link set lo multicast on
        ip route add 224.0.0.0/4 dev lo
        {py} -m bowdend.cli sim -c {cfg} --duration 60 > {tmp_path}/sim.out 2>&1 &
        sim=$!
        for i in $(seq 100); do grep -q sim_start {tmp_path}/sim.out && break; sleep 0.1; done
        sleep 0.5                   # its boot-up frame is gone by then
        set +e
        {py} -m bowdend scan --config {cfg} --duration 1 --json > {tmp_path}/passive.json; echo $? > {tmp_path}/rc
        {py} -m bowdend scan --config {cfg} --duration 1 --active --json > {tmp_path}/active.json; echo $? >> {tmp_path}/rc
        {py} -m bowdend scan --config {cfg} --duration 1 > {tmp_path}/text.out; echo $? >> {tmp_path}/rc
        kill -INT $sim
        wait $sim
    """)
    p = subprocess.run(["unshare", "-n", "sh", "-c", script], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr + (tmp_path / "sim.out").read_text()
    assert (tmp_path / "rc").read_text().split() == ["0", "0", "0"]
    passive = json.loads((tmp_path / "passive.json").read_text())
    active = json.loads((tmp_path / "active.json").read_text())
    assert [b["bus"] for b in passive] == ["can"]

    def nodes(r: dict) -> dict:
        return {(n["protocol"], n["node_id"]): n for n in r["nodes"]}

    drive = nodes(passive[0])[("odrive", 1)]
    assert drive["axis_state"] == "IDLE" and drive["errors"] == [] and drive["heartbeat_hz"] > 2
    assert ("canopen", 5) not in nodes(passive[0])         # no SYNC: no encoder heartbeat
    found = nodes(active[0])
    assert found[("canopen", 5)]["sdo_abort"].startswith("0x06010000")
    assert found[("odrive", 1)]["version"]["fw"].startswith("0.6.")
    assert set(found) == {("canopen", 5), ("odrive", 1)}
    text = (tmp_path / "text.out").read_text()
    assert text.startswith("bus can: ") and "ODrive    1     IDLE" in text


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/PID/status")
def test_ctrl_c_ends_the_scan_early_with_what_was_heard():
    import signal
    import time
    p = subprocess.Popen([sys.executable, "-m", "bowdend", "scan", "-i", "virtual", "-c", "scan-sigint", "--duration", "60"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    status = f"/proc/{p.pid}/status"
    deadline = time.monotonic() + 30
    # listening once scan's handlers are in: SIGTERM (15) among the caught signals (Python itself
    # catches SIGINT from the start, never SIGTERM)
    while time.monotonic() < deadline and p.poll() is None:
        caught = next(int(line.split()[1], 16) for line in open(status) if line.startswith("SigCgt:"))
        if caught >> (signal.SIGTERM - 1) & 1:
            break
        time.sleep(0.05)
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=20)
    assert time.monotonic() - t0 < 5
    assert p.returncode == 1 and "Traceback" not in err, err      # nothing heard on a virtual bus of its own
    assert out.startswith("bus virtual:scan-sigint: 0 frames in ") and "(stopped early by SIGINT)" in out
