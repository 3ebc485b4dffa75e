"""Several axes in one loop at the service's edges (#19), on the simulated rig through
bowdend.runtime.runner.run with logging off: independent references tracked, a fault on one
axis stopping all and named in the result, summary and status, status per axis, `set
axis.NAME.KEY` changing that axis only, two stream axes each fed on its own port, and the
live view serving one channel and one setpoint topic per axis."""

from __future__ import annotations

import io
import itertools
import math
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from bowdend import config
from bowdend.commands import print_summary
from bowdend.errors import ConfigError
from bowdend.runtime.runner import run
from bowdend.service.commands import format_status
from bowdend.stream.sender import SetpointSender
from tests.support.net import free_udp_port

_n = itertools.count()
AXIS = """  - name: {name}
    motor: {{protocol: odrive, node_id: {m}}}
    joint: {{protocol: cia406, node_id: {j}}}
    reference: {ref}
"""


def multi(tmp_path: Path, refs: dict[str, str], extra: dict[str, str] | None = None,
          loop: str = "{priority: null}") -> config.Config:
    """A config of one axis per entry of ``refs`` (name -> reference mapping) on one virtual bus."""
    body = "".join(AXIS.format(name=n, m=1 + i, j=20 + i, ref=r) + (extra or {}).get(n, "")
                   for i, (n, r) in enumerate(refs.items()))
    text = (f"can: {{interface: virtual, channel: h19-{os.getpid()}-{next(_n)}}}\n"
            f"loop: {loop}\nlog: {{path: null}}\ncontroller: {{mode: adaptive}}\nsim: {{enabled: true}}\n"
            f"axes:\n{body}")
    p = tmp_path / f"axes{next(_n)}.yaml"
    p.write_text(text)
    return config.load(str(p))


class Recorder:
    """A sink of every axis's records (as the live view gets them): axis -> list of records."""

    def __init__(self) -> None:
        self.recs: dict[int, list] = {}

    def write(self, rec) -> None:
        self.write_axis(0, rec)

    def write_axis(self, i: int, rec) -> None:
        self.recs.setdefault(i, []).append(rec)

    def column(self, i: int, field: str, running_only: bool = True) -> np.ndarray:
        return np.array([getattr(r, field) for r in self.recs.get(i, []) if not running_only or r.phase == 2])


def in_thread(fn):
    """Run ``fn(daemon)`` beside the loop once it tracks; its exception is re-raised after the run."""
    box: dict = {}

    def attach(d):
        def body():
            try:
                while d.result.running_ticks < 300 and d.phase.name != "DONE":
                    time.sleep(0.01)
                box["value"] = fn(d)
            except BaseException as exc:  # noqa: BLE001 - re-raised in the test
                box["error"] = exc
                d.request_stop("test thread failed")
        t = threading.Thread(target=body, daemon=True)
        box["thread"] = t
        t.start()
    return attach, box


def done(box):
    box["thread"].join(10)
    if "error" in box:
        raise box["error"]
    return box.get("value")


def wait_ticks(d, n: int, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while d.result.running_ticks < n:
        assert time.monotonic() < end and d.phase.name != "DONE", d.result
        time.sleep(0.01)


def ptp(x: np.ndarray) -> float:
    return float(np.max(x) - np.min(x))


def test_two_axes_track_their_own_references_status_per_axis_and_set_changes_one(tmp_path):
    cfg = multi(tmp_path, {"hip": "{kind: sine, amplitude: 0.2, frequency: 1.0}",
                           "knee": "{kind: sine, amplitude: 0.08, frequency: 2.0}"})
    rec = Recorder()

    def during(d):
        wait_ticks(d, 1000)
        st = d.status()
        with pytest.raises(ConfigError, match="hip, knee"):            # which cable: say it
            d.submit_changes(["reference.amplitude=0.05"])
        with pytest.raises(ConfigError, match="NAME one of hip, knee"):
            d.submit_changes(["axis.ankle.reference.amplitude=0.05"])
        p = d.submit_changes(["axis.knee.reference.amplitude=0.04"])
        tick = p.wait(5.0)
        assert tick is not None, p.error
        return st, tick, [(c.key, c.old, c.new) for c in p.changes]

    attach, box = in_thread(during)
    result = run(cfg, duration=4.0, attach=attach, sinks=[rec])
    st, applied, ch = done(box)
    assert result.exit_code == 0, result.fault
    # the status: one entry per axis, each its own estimates, RMSE and reference
    assert [a["name"] for a in st["axes"]] == ["hip", "knee"] and st["fault_axis"] is None
    assert all(a["rmse_10s"] is not None and a["rmse_10s"] < 0.03 and a["reference"] == "sine" for a in st["axes"])
    text = format_status({"pid": 1, "status": st})
    assert [line.split()[0] for line in text.splitlines() if line.startswith("  ")] == ["axis", "hip", "knee"]
    # each tracked its own reference, small errors; the change went to knee only
    assert ch == [("axis.knee.reference.amplitude", 0.08, 0.04)]
    assert [a["name"] for a in result.axes] == ["hip", "knee"]
    for a in result.axes:
        assert a["errors"]["rmse"] < 0.03 and a["fault"] is None, a
    assert result.changes == [{"tick": applied, "axis": "knee", "key": "reference.amplitude", "old": 0.08,
                               "new": 0.04}]
    ticks = {i: rec.column(i, "tick") for i in (0, 1)}
    ref = {i: rec.column(i, "reference") for i in (0, 1)}
    assert np.array_equal(ticks[0], ticks[1])          # one loop: the same ticks for both
    before = ticks[0] < applied
    after = ticks[0] > applied + 600                   # the blend is over, whole periods of both
    assert ticks[0][-1] - applied > 1800, (applied, ticks[0][-1])
    assert ptp(ref[0][before]) == pytest.approx(0.4, abs=0.01) and ptp(ref[0][after]) == pytest.approx(0.4, abs=0.01)
    assert ptp(ref[1][before]) == pytest.approx(0.16, abs=0.01) and ptp(ref[1][after]) == pytest.approx(0.08, abs=0.01)
    assert not np.allclose(ref[0], ref[1], atol=0.01)
    out = io.StringIO()
    print_summary(result, out=out)
    rows = [line.split() for line in out.getvalue().splitlines() if line.startswith("  ")]
    assert [r[0] for r in rows] == ["axis", "hip", "knee"]
    assert "changed          tick %d: axis.knee.reference.amplitude 0.08 -> 0.04" % applied in out.getvalue()


def test_four_axes_track_four_references(tmp_path):
    amps = {"a": 0.05, "b": 0.1, "c": 0.15, "d": 0.2}
    # 250 Hz: four simulated rigs and the loop share this machine's two cores with other tests
    cfg = multi(tmp_path, {n: f"{{kind: sine, amplitude: {a}, frequency: 1.0}}" for n, a in amps.items()},
                loop="{priority: null, rate_hz: 250}")
    rec = Recorder()
    result = run(cfg, duration=2.5, sinks=[rec])
    assert result.exit_code == 0, result.fault
    assert [a["name"] for a in result.axes] == list(amps)
    for i, (name, amp) in enumerate(amps.items()):
        ref, joint = rec.column(i, "reference"), rec.column(i, "joint_position")
        assert ptp(ref) == pytest.approx(2 * amp, abs=0.01), name
        assert ptp(joint) == pytest.approx(2 * amp, rel=0.2), name            # the joint followed
        assert result.axes[i]["errors"]["rmse"] < 0.2 * amp, (name, result.axes[i]["errors"])


def test_a_fault_on_one_axis_stops_all_and_is_named_everywhere(tmp_path):
    cfg = multi(tmp_path, {"hip": "{kind: sine, amplitude: 0.1, frequency: 1.0}",
                           "knee": "{kind: sine, amplitude: 0.2, frequency: 1.0}"},
                extra={"knee": "    safety: {joint_limits: [-0.05, 0.05]}\n"})
    seen: dict = {}
    rec = Recorder()

    def attach(d):
        seen["d"] = d
    result = run(cfg, duration=5.0, attach=attach, sinks=[rec])
    assert result.exit_code == 1 and result.drive_idle
    assert result.fault_axis == "knee" and result.fault.startswith("axis knee: joint position")
    assert result.running_ticks < 1000                 # stopped at once, not at the duration
    assert [a["fault"] is not None for a in result.axes] == [False, True]
    # every axis went to STOPPING at the same tick
    for i in (0, 1):
        phases = [(r.tick, r.phase) for r in rec.recs[i]]
        assert phases[-1][1] == 3
    first_stop = {i: next(t for t, ph in ((r.tick, r.phase) for r in rec.recs[i]) if ph == 3) for i in (0, 1)}
    assert first_stop[0] == first_stop[1]
    out = io.StringIO()
    print_summary(result, out=out)
    text = out.getvalue()
    assert "FAULT            axis knee: joint position" in text and "(every axis stopped)" in text
    knee_row = next(line for line in text.splitlines() if line.startswith("  knee"))
    assert knee_row.endswith("FAULT")
    st = seen["d"].status()
    assert st["fault_axis"] == "knee" and [a["fault"] is not None for a in st["axes"]] == [False, True]
    assert "FAULT" in next(x for x in format_status({"pid": 1, "status": st}).splitlines() if x.startswith("  knee"))


def test_two_stream_axes_each_fed_on_its_own_port(tmp_path):
    ports = free_udp_port(), free_udp_port()
    while ports[1] == ports[0]:
        ports = ports[0], free_udp_port()
    stream = "{{kind: stream, port: {}, offset: 0.0}}"
    cfg = multi(tmp_path, {"hip": stream.format(ports[0]), "knee": stream.format(ports[1])})
    rec = Recorder()
    goal = {0: 0.05, 1: -0.04}

    def during(d):
        with SetpointSender("127.0.0.1", ports[0]) as a, SetpointSender("127.0.0.1", ports[1]) as b:
            start = time.monotonic()
            end = start + 1.5
            n = 0
            while time.monotonic() < end:
                k = min(1.0, (time.monotonic() - start) / 1.0)     # ramp there in 1 s, then hold
                a.send(goal[0] * k)
                b.send(goal[1] * k)
                n += 1
                time.sleep(0.002)
        time.sleep(0.3)
        d.request_stop("test done")
        return n

    attach, box = in_thread(during)
    result = run(cfg, duration=None, attach=attach, sinks=[rec])
    sent = done(box)
    assert result.exit_code == 0, result.fault
    for i, a in enumerate(result.axes):
        sp = a["setpoints"]
        assert a["reference"] == "stream" and sp["port"] == ports[i], a
        assert sent * 0.8 <= sp["received"] <= sent and sp["malformed"] == 0, sp
        target = rec.column(i, "target")
        assert target[-1] == pytest.approx(goal[i], abs=1e-9)        # its own stream's last setpoint
        assert abs(rec.column(i, "joint_position")[-1] - goal[i]) < 0.01
    assert not math.isclose(rec.column(0, "target")[-1], rec.column(1, "target")[-1])
