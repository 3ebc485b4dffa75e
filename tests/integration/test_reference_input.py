"""The reference as an input (#17), on the simulated rig: a trajectory file, setpoints
streamed over UDP by another program, and changes while it runs; each log verified."""

from __future__ import annotations

import math
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from bowdend.analysis.verify import verify
from bowdend.control.setpoints import REF_CLIPPED, REF_STALE
from bowdend.errors import ConfigError
from bowdend.log.channels import read_events, read_setpoints
from bowdend.log.load import load
from bowdend.log.schema import Flag, Phase
from bowdend.stream.sender import SetpointSender

from tests.support.net import free_udp_port as free_port

from .conftest import REPO, bowdend_cmd, make_cfg, run_with_rig

GAIT = REPO / "tests" / "data" / "gait.csv"


def running(table):
    rows = np.flatnonzero(table["phase"] == Phase.RUNNING)
    return {k: table[k][rows] for k in ("tick", "reference", "target", "target_velocity", "joint_position",
                                        "error", "flags")}


def verified(path: Path):
    table, _ = load(path)
    res = verify(table)
    assert res.ok, res.describe()
    return table, res


# --- a trajectory file --------------------------------------------------------------------
@pytest.fixture(scope="module")
def gait_runs(tmp_path_factory):
    out = {}
    for mode in ("adaptive", "none"):
        path = tmp_path_factory.mktemp(mode) / "gait.mcap"
        cfg = make_cfg("reference.kind=file", f"reference.path={GAIT}", "reference.time_scale=0.5",
                       "reference.hold_s=0.2", f"controller.mode={mode}")
        result, _ = run_with_rig(cfg, duration=None, log_path=path)
        out[mode] = (result, path)
    return out


def test_a_file_is_tracked_and_the_run_ends_after_its_last_point(gait_runs):
    result, path = gait_runs["adaptive"]
    assert result.exit_code == 0 and "reference ended" in result.stop_reason
    table, _ = verified(path)
    r = running(table)
    # 4 s of gait at time_scale 0.5 = 2 s, then 0.2 s held: the run's length, on the tick grid
    assert 2.15 <= (r["tick"][-1] - r["tick"][0]) / 1000 <= 2.3
    # the reference starts where the joint was, and the held end is at rest
    assert abs(r["reference"][0] - r["joint_position"][0]) < 1e-12
    assert r["target_velocity"][-1] == 0.0


def test_the_adaptive_inverse_beats_no_compensation_on_the_gait(gait_runs):
    rmse = {m: gait_runs[m][0].errors.rmse for m in gait_runs}
    assert rmse["adaptive"] < 0.7 * rmse["none"], rmse


def test_a_bad_file_is_exit_2_naming_its_line(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,position\n0,0\n0.01,0.001\n0.005,0.002\n")
    p = subprocess.run(bowdend_cmd("check-config", "--set", "reference.kind=file", "--set",
                                   f"reference.path={bad}"), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert "line 4" in p.stderr and "Traceback" not in p.stderr


# --- a stream from another program ----------------------------------------------------------
@pytest.fixture(scope="module")
def streamed(tmp_path_factory):
    port = free_port()
    path = tmp_path_factory.mktemp("stream") / "stream.mcap"
    cfg = make_cfg("reference.kind=stream", f"reference.port={port}", "reference.offset=0.0",
                   "safety.joint_limits=[-0.25, 0.25]")
    sent = {"junk": 0, "high": 0}

    def during(d, rig):
        with SetpointSender("127.0.0.1", port) as tx:
            raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            t0 = time.monotonic()

            def play(seconds, with_t):
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    t = time.monotonic() - t0
                    tx.send(0.15 * math.sin(2 * math.pi * 0.8 * t), t=t if with_t else None)
                    time.sleep(0.001)
            play(0.8, False)                          # by arrival
            sent["first_part"] = tx.seq
            time.sleep(0.5)                           # silence beyond timeout_s: hold
            for junk in (b"{", b'{"seq": 1, "position": NaN}', b"\x00" * 7, b'{"seq": -1, "position": 0}'):
                raw.sendto(junk, ("127.0.0.1", port))
                sent["junk"] += 1
            for _ in range(3):                        # beyond the joint limits: clipped
                tx.send(0.4)
                sent["high"] += 1
                time.sleep(0.001)
            play(0.8, True)                           # with the sender's clock (jitter removed)
            raw.close()
        time.sleep(0.3)
        d.request_stop("test done")
    result, _ = run_with_rig(cfg, duration=None, log_path=path, during=during)
    return result, path, sent, cfg


def test_a_stream_is_played_and_verified_from_its_logged_setpoints(streamed):
    result, path, sent, _ = streamed
    assert result.exit_code == 0, result.fault
    table, res = verified(path)
    assert res.stream is not None and res.stream.checked > 1000 and res.stream.differing == 0
    sp = read_setpoints(path)
    assert result.setpoints["malformed"] == sent["junk"]
    assert result.setpoints["clipped"] == sent["high"] == int(np.sum((sp["status"] & 4) != 0))
    assert len(sp) == result.setpoints["received"]


def test_a_setpoint_is_in_the_command_of_the_tick_it_arrived(streamed):
    """delay_s null = the preview horizon: the target (what the command is computed for) of
    the arrival tick is the setpoint itself; the reference D ticks later. (Setpoints with the
    sender's time are played at their even times instead: the first part sends none.)"""
    result, path, _, cfg = streamed
    table, _ = load(path)
    r = running(table)
    row = {int(t): i for i, t in enumerate(r["tick"])}
    sp = read_setpoints(path)
    last = {}
    for s in sp:
        if s["status"] == 0 and math.isnan(s["sender_t"]):
            last[int(s["tick"])] = float(s["position"])      # the newest of its tick
    checked = same = 0
    for tick, pos in last.items():
        i = row.get(tick)
        if i is None or r["flags"][i] & REF_CLIPPED:
            continue
        checked += 1
        same += r["target"][i] == pos
    # how many arrive depends on the sender's 1 ms sleeps on a loaded host (~800 idle, ~400
    # on a busy VM, 156 in one CI run): enough ticks to mean something, and every one of them exact
    assert checked > 100 and same == checked


def test_silence_holds_flagged_and_the_resume_stays_within_the_bounds(streamed):
    result, path, _, cfg = streamed
    table, _ = load(path)
    r = running(table)
    stale = (r["flags"] & REF_STALE) != 0
    assert int(np.sum(stale)) > 150                 # 0.5 s silent, 0.1 s timeout (less what pauses ate)
    assert int(Flag.REF_STALE) == REF_STALE
    # each silence (before the first setpoint, after the sine, after the last setpoint) is
    # flagged and holds still once braked to rest
    edges = np.flatnonzero(np.diff(np.r_[0, stale.astype(int), 0]))
    runs = list(zip(edges[::2], edges[1::2]))
    # none came for timeout_s (100 ticks) since tracking began (ticks, not rows: a skipped deadline skips one)
    assert len(runs) == 3 and r["tick"][runs[0][0]] - r["tick"][0] == 101
    for lo, hi in runs:
        assert np.ptp(r["target"][lo + 5:hi]) < 1e-12
    ticks = r["tick"].astype(np.int64)
    tgt = r["target"]
    ok = np.diff(ticks) == 1                        # consecutive ticks (a skipped deadline jumps ahead)
    v = np.diff(tgt)[ok] * cfg.loop.rate_hz
    assert np.max(np.abs(v)) <= cfg.controller.rate_limit * (1 + 1e-9)
    assert np.all(np.abs(tgt) <= 0.25)


# --- changes while running --------------------------------------------------------------------
@pytest.fixture(scope="module")
def changed(tmp_path_factory):
    path = tmp_path_factory.mktemp("set") / "set.mcap"
    cfg = make_cfg()
    ticks = {}

    def during(d, rig):
        ticks["kp"] = d.submit_changes(["controller.feedback.kp=0.5", "controller.gamma=0.3"]).wait(2.0)
        time.sleep(0.4)
        ticks["amplitude"] = d.submit_changes(["reference.amplitude=0.1"]).wait(2.0)
        for bad in (["loop.rate_hz=500"], ["reference.amplitude=-1"], ["reference.amplitude=0.1", "safety.max_error=2"]):
            try:
                d.submit_changes(bad)
            except ConfigError as exc:
                ticks.setdefault("refused", []).append(str(exc))
        time.sleep(2.8)                             # the blend (0.5 s) and one period of the sine (2 s)
        d.request_stop("test done")
    result, _ = run_with_rig(cfg, duration=None, log_path=path, during=during)
    return result, path, ticks


def test_changes_apply_at_a_tick_are_logged_and_verify(changed):
    result, path, ticks = changed
    assert result.exit_code == 0
    assert ticks["kp"] is not None and ticks["amplitude"] > ticks["kp"]
    assert len(ticks["refused"]) == 3 and "cannot change while running" in ticks["refused"][0]
    ev = {(e.key, e.tick): e for e in read_events(path)}
    assert ev[("controller.feedback.kp", ticks["kp"])].new == 0.5
    assert ev[("controller.gamma", ticks["kp"])].old is None and ev[("controller.gamma", ticks["kp"])].new == 0.3
    a = ev[("reference.amplitude", ticks["amplitude"])]
    assert (a.old, a.new) == (0.2, 0.1)
    _, res = verified(path)                          # the controller switched at the logged tick
    assert any("controller change" in n for n in res.notes)


def test_a_changed_reference_blends_in_without_a_jump(changed):
    result, path, ticks = changed
    table, _ = load(path)
    r = running(table)
    ok = np.diff(r["tick"].astype(np.int64)) == 1
    i = int(np.searchsorted(r["tick"], ticks["amplitude"]))
    # the reference moves by at most its own speed around the change (0.2 rad at 0.5 Hz: 0.63 rad/s)
    step = np.abs(np.diff(r["reference"]))[ok]
    assert np.max(step) < 1.5e-3
    assert (r["flags"][i] & int(Flag.REF_BLEND)) != 0
    after = r["reference"][i + 550:]                # past the blend: the new amplitude
    assert len(after) > 1900 and 0.2 - 2e-3 < np.ptp(after) < 0.2 + 1e-6


# --- what a change must not do --------------------------------------------------------------
def test_a_file_set_at_run_time_beyond_the_joint_limits_is_refused(tmp_path):
    big = tmp_path / "big.csv"
    big.write_text("t,position\n0,0\n1,0.25\n2,0.5\n")        # fits in [-0.6, 0.6] by its span, not from 0.3
    cfg = make_cfg("safety.joint_limits=[-0.6, 0.6]", "reference.kind=constant", "reference.offset=0.3")
    got = {}

    def during(d, rig):
        try:
            try:                                   # absolute (the offset stays 0.3): refused as it comes in
                d.submit_changes(["reference.kind=file", f"reference.path={big}"])
            except ConfigError as exc:
                got["absolute"] = str(exc)
            # placed where the reference is (offset null): refused at the tick it would apply
            p = d.submit_changes(["reference.kind=file", f"reference.path={big}", "reference.offset=null"])
            got["tick"], got["error"] = p.wait(2.0), p.error
            time.sleep(0.3)
        finally:
            d.request_stop("test done")
    result, _ = run_with_rig(cfg, duration=None, during=during)
    assert result.exit_code == 0 and result.fault is None
    assert "line 4" in got["absolute"] and "above the limit" in got["absolute"]
    assert got["tick"] is None and "joint_limits" in got["error"], got
    assert result.reference == "constant" and result.changes == []


def test_a_stream_changed_to_a_formula_never_steps_the_target(tmp_path):
    port = free_port()
    path = tmp_path / "s2f.mcap"
    cfg = make_cfg("reference.kind=stream", f"reference.port={port}", "reference.offset=0.0")
    got = {}

    def during(d, rig):
        try:
            play(d)
        finally:
            d.request_stop("test done")

    def play(d):
        with SetpointSender("127.0.0.1", port) as tx:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.6:                 # a ramp at 0.5 rad/s
                tx.send(0.5 * (time.monotonic() - t0))
                time.sleep(0.001)
            got["amp"] = d.submit_changes(["reference.amplitude=0.3"]).wait(2.0)   # unused by a stream
            while time.monotonic() - t0 < 0.9:
                tx.send(0.5 * (time.monotonic() - t0))
                time.sleep(0.001)
            got["const"] = d.submit_changes(["reference.kind=constant"]).wait(2.0)
        time.sleep(0.8)
    result, _ = run_with_rig(cfg, duration=None, log_path=path, during=during)
    assert result.exit_code == 0, result.fault
    table, res = verified(path)
    r = running(table)
    # the stream's re-run covers it up to the change of kind, through the amplitude change
    assert res.stream.checked == int(np.sum(r["tick"] < got["const"])) and res.stream.differing == 0
    ok = np.diff(r["tick"].astype(np.int64)) == 1
    # the target (what each command is computed for) moves by at most the velocity bound per tick
    assert np.max(np.abs(np.diff(r["target"]))[ok]) <= cfg.controller.rate_limit / cfg.loop.rate_hz * (1 + 1e-9)
    # the amplitude change left the stream playing: no second stream start, no hold
    starts = [e for e in read_events(path) if e.key == "reference.stream_start"]
    assert len(starts) == 1
    i = int(np.searchsorted(r["tick"], got["amp"]))
    # and it went on with the ramp (0.5 rad/s; the sender paused while its test thread waited)
    assert r["target"][i + 200] - r["target"][i] > 0.05


def test_a_flood_of_setpoints_is_taken_64_a_tick_and_bounded(tmp_path):
    port = free_port()
    path = tmp_path / "flood.mcap"
    cfg = make_cfg("reference.kind=stream", f"reference.port={port}", "reference.offset=0.0",
                   "safety.joint_limits=[-0.3, 0.3]")
    sent = {"n": 0}

    def during(d, rig):
        import random
        rng = random.Random(7)
        try:
            with SetpointSender("127.0.0.1", port, binary=True) as tx:
                end = time.monotonic() + 0.5
                while time.monotonic() < end:          # as fast as the socket takes them, random positions
                    tx.send(rng.uniform(-1e3, 1e3), rng.uniform(-1e5, 1e5))
                    sent["n"] += 1
            time.sleep(0.3)
        finally:
            d.request_stop("test done")
    result, _ = run_with_rig(cfg, duration=None, log_path=path, during=during)
    assert result.exit_code == 0 and result.fault is None, result.fault
    sp = read_setpoints(path)
    assert sent["n"] > 1000 and 0 < len(sp) <= sent["n"]
    per_tick = np.bincount(sp["tick"].astype(np.int64))
    assert per_tick.max() <= 64
    table, _ = verified(path)
    r = running(table)
    ok = np.diff(r["tick"].astype(np.int64)) == 1
    assert np.all(np.abs(r["target"]) <= 0.3)
    assert np.max(np.abs(np.diff(r["target"]))[ok]) <= cfg.controller.rate_limit / cfg.loop.rate_hz * (1 + 1e-9)
    assert np.all(np.abs(r["target_velocity"]) <= cfg.controller.rate_limit)
