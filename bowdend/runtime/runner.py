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
from bowdend.drivers.sim.rigset import RigSet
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


def sim_rigs(cfg: Config, opened: list[can.BusABC]) -> Any:
    """The simulated rig: one plant and its nodes per axis (a SimRig each), all on one
    connection per bus of their own (a RigSet when there are several)."""
    conns: dict[str, can.BusABC] = {}

    def conn(args: dict) -> can.BusABC:
        key = bustopo.bus_key(args)
        if key not in conns:
            conns[key] = build.open_bus(cfg, args)
            opened.append(conns[key])
        return conns[key]

    rigs = []
    for ax in cfg.axes:
        c = ax.cfg
        motor_bus, joint_bus = conn(bustopo.motor_args(c)), conn(bustopo.joint_args(c))
        rigs.append(build.sim_rig(c, motor_bus, None if joint_bus is motor_bus else joint_bus))
    return rigs[0] if len(rigs) == 1 else RigSet(rigs)


def run(cfg: Config, *, duration: float | None = None, log_path: str | Path | None = None,
        attach: Callable[[Daemon], None] | None = None, retention_glob: str | None = None,
        sinks: list | None = None) -> RunResult:
    specs = bustopo.check(cfg)      # a ConfigError here comes before any CAN traffic
    opened: list[can.BusABC] = []
    rig: Any = None
    try:
        buses = open_buses(cfg, specs, opened)
        if cfg.sim.enabled:
            rig = sim_rigs(cfg, opened)
            if cfg.sim.schedule == "inline":
                rig.boot()
            else:
                rig.start()
        inline = rig is not None and cfg.sim.schedule == "inline"
        daemon = Daemon(cfg, opened[0], buses=buses, duration=duration, log_path=log_path,
                        retention_glob=retention_glob, sinks=sinks, after_tick=rig.poll if inline else None,
                        adapters=bustopo.adapters(specs))
        if attach is not None:
            attach(daemon)
        return daemon.run()
    finally:
        if rig is not None:
            rig.stop()
        for bus in opened:
            bus.shutdown()
