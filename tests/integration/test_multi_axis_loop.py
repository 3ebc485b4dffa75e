"""Several cables in one loop on the simulated rig (issue 19): independent tracking, one
fault stopping every axis with the axis named, start-up all or none."""

from __future__ import annotations

import math

import pytest

from bowdend import config
from bowdend.drivers import odrive
from bowdend.runtime import bustopo, runner
from bowdend.runtime.daemon import Daemon

_n = iter(range(10**6))


def axes_yaml(n: int, buses: int = 1, extra: dict[int, str] | None = None, rate: int = 1000) -> str:
    ch = f"multi-{next(_n)}"
    lines = [f"can: {{interface: virtual, channel: {ch}-0}}", f"loop: {{rate_hz: {rate}}}",
             "sim: {enabled: true}", "log: {path: null}", "axes:"]
    for i in range(n):
        lines += [f"  - name: a{i}", f"    motor: {{protocol: odrive, node_id: {48 + i}, enable_timeout_s: 0.4}}",
                  f"    joint: {{protocol: cia406, node_id: {1 + i}}}",
                  f"    reference: {{kind: {'sine' if i % 2 == 0 else 'triangle'}, amplitude: {0.1 + 0.05 * i:.2f}, "
                  f"frequency: {0.4 + 0.15 * i:.2f}}}"]
        if i % buses:
            lines.append(f"    can: {{interface: virtual, channel: {ch}-{i % buses}}}")
        if extra and i in extra:
            lines.append(extra[i])
    return "\n".join(lines) + "\n"


def run_with_rigs(cfg, duration: float, before=None):
    """runner.run, with ``before(rig)`` between building the simulated rigs and the loop's start."""
    specs = bustopo.check(cfg)
    opened: list = []
    try:
        buses = runner.open_buses(cfg, specs, opened)
        rig = runner.sim_rigs(cfg, opened)
        if before is not None:
            before(rig)
        rig.boot()
        d = Daemon(cfg, opened[0], buses=buses, duration=duration, after_tick=rig.poll, realtime=False)
        return d, d.run(), rig
    finally:
        for bus in opened:
            bus.shutdown()


def rigs_of(rig):
    return getattr(rig, "rigs", [rig])


@pytest.mark.parametrize("n,buses,rate", [(2, 1, 1000), (2, 2, 1000), (4, 2, 500)])
def test_every_axis_tracks_its_own_reference(n, buses, rate):
    cfg = config.parse(axes_yaml(n, buses, rate=rate), "<test>")
    d, r, rig = run_with_rigs(cfg, 4.0)
    assert r.fault is None and r.drive_idle
    assert [ax.name for ax in d.axes] == [f"a{i}" for i in range(n)]
    for i, ax in enumerate(d.axes):
        amp = 0.1 + 0.05 * i
        s = ax.stats.summary()
        # a cable driven by another axis's commands (or its feedback mixed up) misses by ~amp
        assert s.rmse < 0.1 * amp, (ax.name, s.rmse)
        est = ax.estimates()
        assert est[1] > 0.01 and est[2] < -0.01          # each adapted to its own plant's gap
    assert len(rigs_of(rig)) == n and all(rr.syncs > 0 for rr in rigs_of(rig))


def test_a_fault_on_one_axis_stops_every_axis_and_names_it():
    # a1's joint limits are narrower than its reference: a fault while the others track
    cfg = config.parse(axes_yaml(3, extra={1: "    safety: {joint_limits: [-0.05, 0.05]}"}), "<test>")
    d, r, rig = run_with_rigs(cfg, 5.0)
    assert r.fault is not None and r.fault.startswith("axis a1: "), r.fault
    assert r.fault_axis == "a1"
    assert r.running_ticks > 0 and r.drive_idle
    assert r.exit_code == 1
    for rr in rigs_of(rig):            # every drive was told to stop, not only a1's
        assert rr.motor.axis_state == odrive.AxisState.IDLE
    assert r.running_ticks < 5000 * 0.9


def test_start_up_brings_every_axis_to_tracking_or_none():
    cfg = config.parse(axes_yaml(2), "<test>")

    enabled_a0 = []

    def break_second(rig):              # a1's drive ignores every request to change its state
        first, second = rigs_of(rig)
        state_id = odrive.arbitration_id(second.motor.node_id, odrive.Cmd.SET_AXIS_STATE)
        handle, handle0 = second.motor.handle, first.motor.handle

        def deaf(msg, motor_rad):
            return [] if msg.arbitration_id == state_id else handle(msg, motor_rad)

        def watch0(msg, motor_rad):
            out = handle0(msg, motor_rad)
            enabled_a0.append(first.motor.axis_state == odrive.AxisState.CLOSED_LOOP_CONTROL)
            return out
        second.motor.handle, first.motor.handle = deaf, watch0

    d, r, rig = run_with_rigs(cfg, 3.0, before=break_second)
    assert r.running_ticks == 0
    assert r.fault is not None and "axis a1" in r.fault and "closed-loop" in r.fault, r.fault
    assert r.fault_axis == "a1"
    assert r.drive_idle
    assert any(enabled_a0)              # a0 did enable, and was stopped with a1's fault
    for rr in rigs_of(rig):
        assert rr.motor.axis_state == odrive.AxisState.IDLE


def test_one_sync_per_bus_per_tick():
    cfg = config.parse(axes_yaml(3, buses=2), "<test>")
    d, r, rig = run_with_rigs(cfg, 1.0)
    assert r.fault is None
    assert len(d.buses.ios) == 2
    assert [len(s) for s in d.buses.syncs] == [1, 1]
    # each rig counts the SYNCs of its own bus: one per tick, whatever the number of axes on it
    for rr in rigs_of(rig):
        assert abs(rr.syncs - r.ticks) <= 2, (rr.syncs, r.ticks)


def test_one_axis_config_keeps_one_bus_and_its_channel_names():
    cfg = config.load(None)
    assert not cfg.multi and [a.name for a in cfg.axes] == ["axis0"]
    cfg = config.override(cfg, ["log.path=null", f"can.channel=multi-one-{next(_n)}"])
    d, r, rig = run_with_rigs(cfg, 0.5)
    assert r.fault is None and len(d.buses.ios) == 1 and not math.isnan(r.step_ns_p50)


def test_a_file_reference_on_one_axis_ends_the_run_when_it_ends(tmp_path):
    csv = tmp_path / "knee.csv"
    csv.write_text("t,position\n" + "".join(f"{t / 100:.2f},{0.15 * math.sin(math.pi * t / 100):.6f}\n"
                                             for t in range(0, 151)))
    extra = {1: f"    reference: {{kind: file, path: {csv}, hold_s: 0.2}}"}
    text = axes_yaml(2, extra=extra).replace(
        "    reference: {kind: triangle, amplitude: 0.15, frequency: 0.55}\n    reference: {kind: file",
        "    reference: {kind: file")
    cfg = config.parse(text, "<test>")
    assert [a.cfg.reference.kind for a in cfg.axes] == ["sine", "file"]
    d, r, rig = run_with_rigs(cfg, 10.0)
    assert r.fault is None and r.drive_idle
    assert r.stop_reason.startswith("reference ended")
    # the file's 1.5 s and the 0.2 s hold, on the tick grid: not the 10 s of --duration (the ticks
    # run plus those a slow host skipped: the file plays by deadline, skipped ticks included)
    assert r.running_ticks <= 1900 and r.running_ticks + r.missed >= 1600, (r.running_ticks, r.missed)
    assert d.axes[1].stats.summary().rmse < 0.02 and d.axes[0].stats.summary().rmse < 0.02


def test_sigterm_mid_run_stops_every_axis_and_keeps_both_logs(tmp_path):
    import signal
    import subprocess
    import sys
    import time
    from bowdend.log import load
    cfg = tmp_path / "two.yaml"
    cfg.write_text(axes_yaml(2, buses=2).replace("log: {path: null}", f"log: {{path: {tmp_path / 'run.mcap'}}}"))
    p = subprocess.Popen([sys.executable, "-m", "bowdend.cli", "run", "-c", str(cfg), "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0 and "Traceback" not in err, err[-2000:]
    import json
    r = json.loads(out)
    assert r["drive_idle"] and r["running_ticks"] > 0 and "signal" in r["stop_reason"].lower()
    path = tmp_path / "run.mcap"
    assert load.axes(path) == ["a0", "a1"]
    n = [len(load.load(path, axis=a)[0]) for a in ("a0", "a1")]
    assert n[0] == n[1] == r["ticks"]        # every tick of both axes, up to the stop


def test_each_adapter_is_built_once_and_is_the_one_the_checks_saw(monkeypatch):
    """bustopo's start-up checks build every axis's adapters; the loop runs those same objects
    (an ODrive flat_endpoints file is read once, a plugin's constructor runs once)."""
    from bowdend.runtime import build
    made: dict[str, list] = {"motor": [], "encoder": []}
    for kind in made:
        real = getattr(build, kind)

        def counted(cfg, _real=real, _kind=kind):
            obj = _real(cfg)
            made[_kind].append(obj)
            return obj
        monkeypatch.setattr(build, kind, counted)
    seen: list = []
    cfg = config.parse(axes_yaml(2, 2), "<test>")
    runner.run(cfg, duration=0.5, attach=seen.append)      # a real-time run: how it ends is not the point
    assert len(made["motor"]) == len(made["encoder"]) == 2
    d = seen[0]
    assert [ax.motor for ax in d.axes] == made["motor"] and [ax.encoder for ax in d.axes] == made["encoder"]
