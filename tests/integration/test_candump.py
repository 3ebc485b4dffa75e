"""`bowdend replay LOG --candump FILE` (#20) on logs of the daemon against the simulated rig with
log.frames: true: python-can's ``can.LogReader`` reads every frame back, every command the tick
records say was sent is there in order and at the time it went out, two buses keep their own
frames, can-utils' log2asc reads it (where installed); a log without frames, a cut and a
damaged log each get their answer."""

from __future__ import annotations

import os
import shutil
import struct
import subprocess
from itertools import count

import can
import numpy as np
import pytest
from mcap.reader import make_reader

from bowdend import cli, config
from bowdend.log.load import load
from bowdend.log.schema import Phase

_ids = count()
RAD_PER_TURN = 6.283185307          # config/default.yaml motor.rad_per_turn
SET_INPUT_POS = 1 << 5 | 0x0C       # ODrive CANSimple: node 1, Set_Input_Pos (float32 turns, int16, int16)

TWO = """
can: {{interface: virtual, channel: {ch}-a}}
loop: {{priority: null, rate_hz: 250}}
safety: {{max_missed: 0.9}}
sim: {{enabled: true}}
log: {{frames: true}}
axes:
  - name: hip
    motor: {{protocol: odrive, node_id: 1}}
    joint: {{protocol: cia406, node_id: 5}}
  - name: knee
    motor: {{protocol: odrive, node_id: 2}}
    joint: {{protocol: cia406, node_id: 6, can: {{interface: virtual, channel: {ch}-b}}}}
"""


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """(one-axis log with frames, two-axis log on two buses with frames, one-axis log without)."""
    from bowdend.runtime import runner
    d = tmp_path_factory.mktemp("candump")
    ch = f"t20f-{os.getpid()}-{next(_ids)}"
    base = [f"can.channel={ch}", "loop.priority=null", "loop.rate_hz=250", "safety.max_missed=0.9"]
    one = config.override(config.load(None), [*base, "log.frames=true"])
    assert runner.run(one, duration=1.5, log_path=d / "one.mcap").exit_code == 0
    two = config.parse(TWO.format(ch=ch), "two.yaml")
    assert runner.run(two, duration=1.5, log_path=d / "two.mcap").exit_code == 0
    off = config.override(config.load(None), [f"can.channel={ch}-off", *base[1:]])
    assert runner.run(off, duration=0.3, log_path=d / "off.mcap").exit_code == 0
    rot = config.override(config.load(None), [f"can.channel={ch}-rot", *base[1:], "log.frames=true", "log.rotate_s=0.5",
                                              "log.writer=thread"])
    (d / "rot").mkdir()
    assert runner.run(rot, duration=1.5, log_path=d / "rot" / "run.mcap").exit_code == 0
    return d, ch


def _main(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _frame_messages(path) -> int:
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    return sum(n for cid, n in s.statistics.channel_message_counts.items()
               if s.channels[cid].topic.startswith("/bowdend/can/"))


def _wall_offset(path) -> int:
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    return int(meta["bowdend/clock"]["wall_minus_monotonic_ns"])


def test_python_can_reads_every_frame_back_in_time_order(logs, capsys):
    d, ch = logs
    code, out, _ = _main(capsys, "replay", d / "one.mcap", "--candump", d / "one.log")
    assert code == 0
    n = _frame_messages(d / "one.mcap")
    assert n > 1000 and out.startswith(f"candump: {n} frames of {ch} (") and out.rstrip().endswith(str(d / "one.log"))
    msgs = list(can.LogReader(str(d / "one.log")))
    assert len(msgs) == n
    stamps = [m.timestamp for m in msgs]
    assert stamps == sorted(stamps)
    assert {m.channel for m in msgs} == {ch}
    ids = {m.arbitration_id for m in msgs}
    assert {SET_INPUT_POS, 0x080, 1 << 5 | 0x01, 0x185} <= ids        # commands, SYNC, heartbeats, encoder PDO


def test_every_command_the_ticks_say_was_sent_is_there_in_order_and_on_time(logs, capsys):
    d, _ = logs
    assert _main(capsys, "replay", d / "one.mcap", "--candump", d / "one.log")[0] == 0
    sent = [(m.timestamp, struct.unpack_from("<f", m.data)[0]) for m in can.LogReader(str(d / "one.log"))
            if m.arbitration_id == SET_INPUT_POS]
    table, _ = load(d / "one.mcap")
    run = np.flatnonzero(table["phase"] == Phase.RUNNING)
    assert len(run) > 250
    want = table["command"][run]
    rad = np.array([p for _, p in sent], dtype=np.float64) * RAD_PER_TURN
    # the drive's turns are (command - the adapter's offset, a constant of the run) / rad_per_turn,
    # rounded to float32: find the run of frames that is the commands plus one constant
    n = len(want)
    spread = [np.ptp(rad[k:k + n] - want) for k in range(len(rad) - n + 1)]
    k = int(np.argmin(spread))
    assert spread[k] < 1e-6, "the RUNNING commands are not in the candump, in order"
    assert sorted(spread)[1] > 1e-4                                 # and nowhere else: no shift fits
    # each went out in its tick: after its deadline, before the loop woke for the next tick
    # (candump keeps µs: a time is at most 1 µs early)
    offset = _wall_offset(d / "one.mcap")
    t_sent = np.array([t for t, _ in sent[k:k + n]], dtype=np.float64)
    t_sent = np.round(t_sent * 1e6).astype(np.int64) * 1000 - offset
    t_ns = table["t_ns"][run]
    woke_next = table["t_ns"][run + 1] + table["wake_late_ns"][run + 1]
    assert np.all(t_sent >= t_ns - 1000) and np.all(t_sent <= woke_next)
    assert np.all(np.diff(t_sent) > 0)


def test_two_buses_each_with_their_own_frames(logs, capsys):
    d, ch = logs
    code, out, _ = _main(capsys, "replay", d / "two.mcap", "--candump", d / "two.log")
    assert code == 0 and f"{ch}-a (" in out and f"{ch}-b (" in out
    msgs = list(can.LogReader(str(d / "two.log")))
    assert len(msgs) == _frame_messages(d / "two.mcap")
    by_bus = {b: {m.arbitration_id for m in msgs if m.channel == b} for b in (f"{ch}-a", f"{ch}-b")}
    assert {1 << 5 | 0x0C, 2 << 5 | 0x0C, 0x185} <= by_bus[f"{ch}-a"]          # both motors, hip's encoder
    assert 0x186 in by_bus[f"{ch}-b"] and not by_bus[f"{ch}-b"] & {1 << 5 | 0x0C, 2 << 5 | 0x0C, 0x185}
    assert [m.timestamp for m in msgs] == sorted(m.timestamp for m in msgs)


@pytest.mark.skipif(shutil.which("log2asc") is None, reason="can-utils' log2asc is not installed")
def test_log2asc_reads_it(logs, capsys):
    d, ch = logs
    assert _main(capsys, "replay", d / "two.mcap", "--candump", d / "two.log")[0] == 0
    asc = subprocess.run(["log2asc", "-I", str(d / "two.log"), f"{ch}-a", f"{ch}-b"], capture_output=True,
                         text=True, timeout=60, check=True).stdout
    rows = [r.split() for r in asc.splitlines() if r[:1] == " " and r.split()[1] in ("1", "2")]
    assert len(rows) == _frame_messages(d / "two.mcap")
    assert {r[1] for r in rows} == {"1", "2"}                       # channel numbers of the two interfaces
    cmd = [r for r in rows if r[2] == "2C"]                          # hip's Set_Input_Pos
    assert cmd and all(r[1] == "1" and r[4:6] == ["d", "8"] for r in cmd)


def test_standard_output(logs, capfd):
    d, ch = logs
    assert cli.main(["replay", str(d / "one.mcap"), "--candump", "-"]) == 0
    out, err = capfd.readouterr()
    lines = out.splitlines()
    assert len(lines) == _frame_messages(d / "one.mcap") and lines[0].split()[1] == ch
    assert "written to standard output" in err


def test_a_log_without_frames_is_a_usage_error(logs, capsys):
    d, _ = logs
    code, _, err = _main(capsys, "replay", d / "off.mcap", "--candump", d / "off.log")
    assert code == 2 and "no raw CAN frames in this log (record them with log.frames: true)" in err
    assert not (d / "off.log").exists() and "Traceback" not in err


@pytest.mark.parametrize("args, msg", [(["{d}"], "takes one log FILE"), (["{d}/nope.mcap"], "no such log file"),
                                       (["{d}/one.mcap", "--candump", "{d}/one.mcap"], "that is the log itself"),
                                       (["{d}/one.mcap", "--candump", "{d}/no/dir/x.log"], "cannot write it")])
def test_bad_arguments_are_usage_errors(logs, capsys, args, msg):
    d, _ = logs
    argv = [a.format(d=d) for a in args]
    if "--candump" not in argv:
        argv += ["--candump", str(d / "x.log")]
    code, _, err = _main(capsys, "replay", *argv)
    assert code == 2 and msg in err and "Traceback" not in err


def test_not_an_mcap_file(tmp_path, capsys):
    (tmp_path / "x.mcap").write_bytes(b"candump? no" * 10)
    code, _, err = _main(capsys, "replay", tmp_path / "x.mcap", "--candump", tmp_path / "x.log")
    assert code == 2 and "not an MCAP log" in err


def test_a_log_cut_short_is_exported_up_to_its_last_whole_chunk(logs, tmp_path, capsys):
    d, _ = logs
    data = (d / "one.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[:len(data) // 2])
    code, out, _ = _main(capsys, "replay", tmp_path / "cut.mcap", "--candump", tmp_path / "cut.log")
    assert code == 0 and "ends in a cut record" in out
    n = len(list(can.LogReader(str(tmp_path / "cut.log"))))
    assert 0 < n < _frame_messages(d / "one.mcap")


def test_a_damaged_chunk_costs_its_frames_and_exits_4(logs, tmp_path, capsys):
    d, _ = logs
    data = bytearray((d / "one.mcap").read_bytes())
    with open(d / "one.mcap", "rb") as f:
        chunks = sorted(c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes)
    mid = chunks[len(chunks) // 2]
    data[mid + 9 + 40 + 30] ^= 0xFF                                     # inside its compressed records
    (tmp_path / "bad.mcap").write_bytes(bytes(data))
    code, out, _ = _main(capsys, "replay", tmp_path / "bad.mcap", "--candump", tmp_path / "bad.log")
    assert code == 4 and "1 damaged chunk: their frames are missing" in out
    n = len(list(can.LogReader(str(tmp_path / "bad.log"))))
    assert 0 < n < _frame_messages(d / "one.mcap")


def test_a_log_that_records_frames_but_holds_none(tmp_path, capsys):
    from bowdend.log.frames import FrameBus
    from bowdend.log.writer import TickLogWriter
    w = TickLogWriter(tmp_path / "e.mcap", metadata={}, frames=[FrameBus("can0", "{}")])
    w.start()
    w.close()
    code, _, err = _main(capsys, "replay", tmp_path / "e.mcap", "--candump", tmp_path / "e.log")
    assert code == 2 and "records raw CAN frames (log.frames) but holds none" in err


def test_a_rotated_run_of_the_thread_writer_keeps_each_ticks_frames_in_its_part(logs, capsys):
    d, ch = logs
    parts = sorted((d / "rot").glob("run*.mcap"))
    assert len(parts) >= 3
    period = 4_000_000                                              # 250 Hz
    stopping = False
    for p in parts:
        assert _main(capsys, "replay", p, "--candump", p.with_suffix(".log"))[0] == 0
        table, _ = load(p)
        offset = _wall_offset(p)
        sent = [round(m.timestamp * 1e6) * 1000 - offset for m in can.LogReader(str(p.with_suffix(".log")))
                if m.arbitration_id == SET_INPUT_POS]
        # a Set_Input_Pos each ENABLING and RUNNING tick and the first STOPPING one (the hold)
        phase = table["phase"]
        first_stop = int(not stopping and bool(np.any(phase == Phase.STOPPING)))
        stopping = stopping or bool(first_stop)
        assert sent and len(sent) == int(np.sum((phase == Phase.ENABLING) | (phase == Phase.RUNNING))) + first_stop
        # a command frame is sent in its tick: within the part's first and last tick
        assert table["t_ns"][0] - 1000 <= min(sent) and max(sent) <= table["t_ns"][-1] + period


def test_a_killed_daemon_leaves_its_frames_readable(tmp_path, capsys):
    """SIGKILL: the writer process reads the pipe to its end and finishes the file, frames too."""
    import signal
    import sys
    import time
    log = tmp_path / "k.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "bowdend.cli", "run", "--log", str(log), "--set", "loop.priority=null",
                             "--set", "loop.rate_hz=250", "--set", "safety.max_missed=0.9", "--set", "log.frames=true",
                             "--set", f"can.channel=t20f-kill-{os.getpid()}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (log.exists() and log.stat().st_size > 20_000):
            time.sleep(0.05)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    for _ in range(100):                          # the writer process finishes the file after EOF
        with open(log, "rb") as f:
            if f.seek(-8, 2) and f.read() == b"\x89MCAP0\r\n":
                break
        time.sleep(0.1)
    code, out, _ = _main(capsys, "replay", log, "--candump", tmp_path / "k.log")
    assert code == 0 and "cut record" not in out
    msgs = list(can.LogReader(str(tmp_path / "k.log")))
    assert len(msgs) == _frame_messages(log) > 100
