"""The loop's buses: one FrameIO per CAN bus the axes name (bowdend.runtime.bustopo), the
routes of every axis on it, each axis's outgoing frames, and the SYNC each bus gets per tick.
With log.frames every FrameIO keeps what it received and sent, and each tick's frames go to the log."""

from __future__ import annotations

import collections
import json
import re
from typing import Any

import can

from bowdend.config import Config
from bowdend.drivers import cia301
from bowdend.drivers.base import EXTENDED
from bowdend.runtime.bustopo import bus_key, joint_args, motor_args
from bowdend.log.frames import MAX_PENDING, FrameBus
from bowdend.runtime.canio import FrameIO, SendTap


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
        self.bus_of: dict[str, Any] = {}          # a bus, or its SendTap with log.frames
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
        self.keys, self._args, self._axes = keys, args, axes
        self.recording = False          # log.frames: record_frames() was called
        self._frame_log: list[tuple[FrameIO, Any]] = []
        self._lost_told = False

    # --- log.frames ---------------------------------------------------------------------
    def frame_buses(self) -> list[FrameBus]:
        """The buses whose frames the log records (none without log.frames), in the loop's
        order: each named after its channel (``can0``), the python-can arguments as JSON."""
        if not self.cfg.log.frames:
            return []
        return [FrameBus(name, json.dumps(self._args[k], sort_keys=True, default=repr))
                for name, k in zip(bus_names([self._args[k] for k in self.keys]), self.keys)]

    def record_frames(self, writer: Any) -> None:
        """Record every bus's frames (the emergency stop's sends too) so that :meth:`log_frames`
        hands each tick's to ``writer.frame_port(i)``; nothing without log.frames."""
        if not self.cfg.log.frames or self.recording:
            return
        for i, io in enumerate(self.ios):
            io.record()
            self._frame_log.append((io, writer.frame_port(i)))
        for key in self.bus_of:
            io = self.ios[self.keys.index(key)]
            self.bus_of[key] = SendTap(io.bus, io)
        for ax in self._axes:
            ax.motor_bus = self.bus_of[ax.bus_keys[0]]
        self.recording = True

    def log_frames(self, tick: int, t_ns: int) -> None:
        """The frames every bus received and sent since the last call, one batch per bus, as
        tick ``tick`` (deadline ``t_ns``): after the tick's records, off the step's time."""
        for io, port in self._frame_log:
            rx, tx = io.rx_log, io.tx_log
            if rx or tx:
                port.write(tick, t_ns, rx, tx)
                rx.clear()              # type: ignore[union-attr]
                tx.clear()              # type: ignore[union-attr]
            if io.frames_lost and not self._lost_told:
                self._lost_told = True
                self.log.warning("can_frames_not_logged", frames=io.frames_lost, max_pending=MAX_PENDING,
                                 note="more frames between two ticks than the log keeps (a flood?)")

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


_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def bus_names(args: list[dict]) -> list[str]:
    """Names of buses for topics and candump: the channel (``can0``, ``dev_ttyACM0``), else
    ``bus<i>``; a name two buses share gets its bus's index (``can0-1``)."""
    channels = ["" if a.get("channel") is None else str(a["channel"]) for a in args]
    names = [_UNSAFE.sub("_", c).strip("_.") or f"bus{i}" for i, c in enumerate(channels)]
    out: list[str] = []
    for i, n in enumerate(names):
        if names.count(n) > 1 or n in out:
            n = f"{n}-{i}"
            while n in out or n in names:
                n += "_"
        out.append(n)
    return out
