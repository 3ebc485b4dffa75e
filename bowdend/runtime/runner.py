"""Wiring for one foreground run: buses → (simulated rigs) → daemon → safe stop.

Shared by `bowdend run` and the service's `bowdend start --foreground`, so both
run exactly the same loop. The caller installs signal handlers; ``attach`` gets
the daemon before its loop starts (the service starts its socket and watchdog
threads there).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import can

from bowdend.config import Config
from bowdend.runtime import build, bustopo
from bowdend.runtime.daemon import Daemon, RunResult


def open_buses(cfg: Config, specs: list[bustopo.BusSpec], opened: list[can.BusABC]) -> dict[str, can.BusABC]:
    """Every bus the axes name, once each; each one opened is appended to ``opened`` at once
    (so the caller shuts down what did open when a later one fails)."""
    out: dict[str, can.BusABC] = {}
    for s in specs:
        bus = build.open_bus(cfg, s.args, key=s.where)
        opened.append(bus)
        out[s.key] = bus
    return out


def sim_rigs(cfg: Config, opened: list[can.BusABC]) -> list[Any]:
    """One simulated rig per axis (its own plant, its nodes on the axis's buses), each on bus
    connections of its own."""
    rigs = []
    for ax in cfg.axes:
        c = ax.cfg
        motor_bus = build.open_bus(cfg, bustopo.motor_args(c))
        opened.append(motor_bus)
        joint_bus = None
        if bustopo.bus_key(bustopo.joint_args(c)) != bustopo.bus_key(bustopo.motor_args(c)):
            joint_bus = build.open_bus(cfg, bustopo.joint_args(c))
            opened.append(joint_bus)
        rigs.append(build.sim_rig(c, motor_bus, joint_bus))
    return rigs


def _poll_all(polls: list[Callable[[], Any]]) -> Callable[[], None]:
    def poll() -> None:
        for p in polls:
            p()
    return poll


def run(cfg: Config, *, duration: float | None = None, log_path: str | Path | None = None,
        attach: Callable[[Daemon], None] | None = None, retention_glob: str | None = None,
        sinks: list | None = None) -> RunResult:
    specs = bustopo.check(cfg)      # a ConfigError here comes before any CAN traffic
    opened: list[can.BusABC] = []
    rigs: list[Any] = []
    try:
        buses = open_buses(cfg, specs, opened)
        if cfg.sim.enabled:
            rigs = sim_rigs(cfg, opened)
            for rig in rigs:
                if cfg.sim.schedule == "inline":
                    rig.boot()
                else:
                    rig.start()
        after_tick = None
        if rigs and cfg.sim.schedule == "inline":
            after_tick = rigs[0].poll if len(rigs) == 1 else _poll_all([rig.poll for rig in rigs])
        daemon = Daemon(cfg, opened[0], buses=buses, duration=duration, log_path=log_path,
                        retention_glob=retention_glob, sinks=sinks, after_tick=after_tick)
        if attach is not None:
            attach(daemon)
        return daemon.run()
    finally:
        for rig in rigs:
            rig.stop()
        for bus in opened:
            bus.shutdown()
