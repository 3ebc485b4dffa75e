"""The loop's buses: one FrameIO per CAN bus the axes name (bowdend.runtime.bustopo), the
routes of every axis on it, each axis's outgoing frames, and the SYNC each bus gets per tick."""

from __future__ import annotations

import collections
from typing import Any

import can

from bowdend.config import Config
from bowdend.drivers import cia301
from bowdend.drivers.base import EXTENDED
from bowdend.runtime.bustopo import bus_key, joint_args, motor_args
from bowdend.runtime.canio import FrameIO


class Buses:
    """Per bus: its FrameIO, the frames the axes put out this tick (each axis appends to its
    ``tx`` (its motor's bus) and ``jtx`` (its encoder's)) and its SYNC, sent last."""

    def __init__(self, cfg: Config, opened: dict[str, can.BusABC], fallback: can.BusABC, axes: list[Any],
                 log: Any) -> None:
        self.cfg, self.log = cfg, log
        keys: list[str] = []
        args: dict[str, dict] = {}
        routes: dict[str, dict] = {}
        sync_needed: dict[str, bool] = {}
        encoders: set[str] = set()
        for ax in axes:
            mk, jk = bus_key(motor_args(ax.cfg)), bus_key(joint_args(ax.cfg))
            m, j = ax.routes()
            for key, a, r, needs in ((mk, motor_args(ax.cfg), m, ax.motor.needs_sync),
                                     (jk, joint_args(ax.cfg), j, ax.encoder.needs_sync)):
                if key not in args:
                    keys.append(key)
                    args[key], routes[key], sync_needed[key] = a, {}, False
                routes[key].update(r)
                sync_needed[key] = sync_needed[key] or needs
            encoders.add(jk)
            ax.bus_keys = (mk, jk)
        # SYNC when a device needs it; also on every encoder's bus for the in-process simulated
        # rig (its time advances on SYNC) and with loop.sync: always (a rig simulated elsewhere).
        want = cfg.loop.sync == "always" or cfg.sim.enabled
        sync = cia301.encode_sync()
        self.ios: list[FrameIO] = []
        self.outs: list[list[can.Message]] = []      # per bus: the motors' frames, then
        self.jouts: list[list[can.Message]] = []     # the encoders' (today's order on a shared bus)
        self.syncs: list[list[can.Message]] = []
        self.bus_of: dict[str, can.BusABC] = {}
        index: dict[str, int] = {}
        for key in keys:
            bus = opened.get(key, fallback)
            self.bus_of[key] = bus
            index[key] = len(self.ios)
            self.ios.append(self._frame_io(bus, args[key], routes[key]))
            self.outs.append([])
            self.jouts.append([])
            self.syncs.append([sync] if sync_needed[key] or (want and key in encoders) else [])
        # per bus: (its FrameIO, the motors' frames, the encoders' frames, its SYNC)
        self._plan = list(zip(self.ios, self.outs, self.jouts, self.syncs))
        for ax in axes:
            mk, jk = ax.bus_keys
            ax.tx, ax.jtx, ax.motor_bus = self.outs[index[mk]], self.jouts[index[jk]], self.bus_of[mk]
        self.motor_io = self.ios[index[axes[0].bus_keys[0]]]
        self.shared = len(self.ios) == 1

    def _frame_io(self, bus: can.BusABC, can_args: dict, routes: dict) -> FrameIO:
        if can_args.get("interface") == "socketcan" and "can_filters" not in can_args:
            # Kernel-side filters: frames for other nodes never reach Python (error frames
            # still do: python-can's socketcan subscribes to them separately).
            bus.set_filters([{"can_id": i & ~EXTENDED, "can_mask": 0x1FFFFFFF, "extended": True} if i & EXTENDED
                             else {"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(routes)])
        return FrameIO(bus, routes, self.log, self.cfg.loop.rate_hz, self.cfg.safety.can_error_limit,
                       self.cfg.safety.send_error_limit)

    def send(self) -> None:
        """This tick's frames, bus by bus, every axis's back to back, each bus's SYNC last."""
        for io, out, jout, sync in self._plan:
            if jout:
                out += jout
                jout.clear()
            if sync:
                out += sync
            io.send(out)
            out.clear()

    def clear(self) -> None:
        """Drop the motor frames the axes put out this tick (a command the last guard refused)."""
        for out in self.outs:
            out.clear()

    def received(self) -> int:
        return self.ios[0].received if len(self.ios) == 1 else sum(io.received for io in self.ios)

    def total(self, name: str) -> Any:
        """A counter of every FrameIO summed (dicts merged)."""
        values = [getattr(io, name) for io in self.ios]
        if isinstance(values[0], dict):
            total: collections.Counter[str] = collections.Counter()
            for v in values:
                total.update(v)
            return dict(total)
        return sum(values)
