"""The simulated rig: the plant plus its CAN nodes on one python-can bus.

Time in the rig advances on SYNC: each SYNC from the daemon latches the encoder
samples (sample, then step) and moves the plant by the elapsed number of loop
periods, measured from the SYNC timestamps and rounded, so a daemon that skips
ticks sees a plant that kept moving, while a VM pause that freezes both sides
changes nothing. Runs in its own thread (``start``), alone (``serve``), or
inline: ``poll`` handles whatever is queued without blocking, called by the
host's loop in its idle time after each tick (``sim.schedule: inline``). Inline,
the rig never wakes mid-tick to take the GIL from the loop (a thread blocked in
``recv`` is woken by every ``send`` and does), and its replies are queued before
the next tick, as a drive replying within one period would have them.

Serving (``start``/``serve``, e.g. ``bowdend sim``), the rig also gives a motor node
that has a ``watch(now, idle)`` method (a drive-side command watchdog) the wall
clock after every receive: a killed host sends no SYNC, so sim time stops, yet the
drive must notice the silence. ``poll`` (inline) never does: there the host's own
loop is alive by construction.

Bad input never stops the rig: a frame a node's decoder refuses (MalformedFrame) is
counted in ``malformed``; one that makes a decoder raise anything else in ``rejected``
(``last_error`` says what); a receive that raises (python-can's udp_multicast raises
CanOperationError on a datagram that is not a packed can.Message) in
``receive_errors``; a reply that cannot be sent in ``send_errors``. Each is skipped.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable
from typing import Any, cast

import can

from .. import cia301
from ..base import SimJointNode, SimMotorNode, WatchedSimNode
from ..errors import MalformedFrame
from . import plant as plant_mod

MAX_CATCH_UP = 1000   # periods the plant may advance on one SYNC after a long gap
SERVE_POLL_S = 0.05   # receive timeout of the serve loop (shorter when a node watches the wall clock)


class SimRig:
    def __init__(self, bus: can.BusABC, period_s: float, plant: plant_mod.PlantParams,
                 motor: SimMotorNode, joint: SimJointNode, joint_bus: can.BusABC | None = None,
                 tension: Any = None, tension_n_per_rad: float = 500.0) -> None:
        self.bus = bus
        self.joint_bus = joint_bus if joint_bus is not None else bus   # the encoder may sit on a bus of its own
        self._lock = threading.Lock()
        self.period_s = period_s
        self.plant = plant
        self.state = plant_mod.initial_state(plant, 0.0)
        self.motor = motor
        self.joint = joint
        self.tension = tension                  # a simulated sensor node, or None (on the motor's bus)
        self.tension_n_per_rad = tension_n_per_rad
        self.syncs = 0
        self.malformed = 0          # frames a node's decoder refused (MalformedFrame)
        self.rejected = 0           # frames that made a node's code raise anything else
        self.receive_errors = 0     # bus.recv raised (e.g. a datagram that is no CAN frame)
        self.send_errors = 0        # a reply could not be sent
        self.last_error: str | None = None
        self._last_sync_ts: float | None = None
        self._last_motor = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def handle(self, msg: can.Message, source: can.BusABC | None = None) -> None:
        """One frame from ``source`` (default: the motor's bus). Nodes only hear their own bus."""
        source = self.bus if source is None else source
        with self._lock:
            try:
                if msg.arbitration_id == cia301.SYNC_ID and not msg.is_extended_id and not msg.is_remote_frame:
                    self._on_sync(msg)
                motor = self.motor.handle(msg, self.state.motor) if source is self.bus else []
                joint = self.joint.handle(msg) if source is self.joint_bus else []
            except MalformedFrame:
                self.malformed += 1
                return
            except Exception as exc:    # noqa: BLE001 - a simulated device never dies of a frame
                self.rejected += 1
                self.last_error = f"{type(exc).__name__}: {exc}"[:200]
                return
        if motor:
            self._send(self.bus, motor)
        if joint:
            self._send(self.joint_bus, joint)

    def _send(self, bus: can.BusABC, frames: Iterable[can.Message]) -> None:
        for frame in frames:
            try:
                bus.send(frame)
            except (can.CanError, OSError) as exc:
                self.send_errors += 1
                self.last_error = f"send: {type(exc).__name__}: {exc}"[:200]

    def _on_sync(self, msg: can.Message) -> None:
        self.syncs += 1
        t = self.state.t
        vel = (self.state.motor - self._last_motor) / self.period_s
        self._send(self.bus, self.motor.sample(t, self.state.motor, vel))
        self._send(self.joint_bus, self.joint.sample(t, self.state.joint))
        if self.tension is not None:
            self._send(self.bus, self.tension.sample(self.tension_now()))
        steps = 1
        ts = msg.timestamp or 0.0
        if self._last_sync_ts is not None and ts > self._last_sync_ts:
            steps = min(max(1, round((ts - self._last_sync_ts) / self.period_s)), MAX_CATCH_UP)
        self._last_sync_ts = ts if ts else None
        self._last_motor = self.state.motor
        command = self.motor.command_rad(self.state.motor)
        for _ in range(steps):
            self.state = plant_mod.step(self.plant, self.state, command, self.period_s)

    def tension_now(self) -> float:
        """The simulated cable tension, N: stiffness × the play's distance from the middle of
        the gap, + pulling right, − pulling left, ~0 in the dead band's middle."""
        _m, c_r, c_l = plant_mod.equivalent_backlash(self.plant, self.state.t)
        return self.tension_n_per_rad * (self.state.play - 0.5 * (c_r + c_l))

    def boot(self) -> None:
        self._send(self.bus, self.motor.boot_frames())
        self._send(self.joint_bus, self.joint.boot_frames())

    def poll(self) -> int:
        """Handle every frame queued on the rig's buses, never waiting; returns how many."""
        n = 0
        for bus in (self.bus,) if self.joint_bus is self.bus else (self.bus, self.joint_bus):
            while (msg := bus.recv(timeout=0)) is not None:
                self.handle(msg, bus)
                n += 1
        return n

    def _watch(self, node: WatchedSimNode, now: float, idle: bool) -> None:
        with self._lock:
            frames = node.watch(now, idle)
        self._send(self.bus, frames)

    def _receive(self, bus: can.BusABC, timeout: float) -> can.Message | None:
        """One frame, or None on a timeout or on a receive that raised (counted, skipped)."""
        try:
            return bus.recv(timeout=timeout)
        except (can.CanError, OSError, ValueError, TypeError) as exc:
            self.receive_errors += 1
            self.last_error = f"recv: {type(exc).__name__}: {exc}"[:200]
            return None

    def _serve_bus(self, bus: can.BusABC, stop: threading.Event) -> None:
        watched = cast(WatchedSimNode, self.motor) if bus is self.bus and hasattr(self.motor, "watch") else None
        while not stop.is_set():
            period = watched.watch_period_s if watched is not None else None
            msg = self._receive(bus, min(SERVE_POLL_S, period) if period else SERVE_POLL_S)
            if msg is not None:
                self.handle(msg, bus)
            if watched is not None:
                self._watch(watched, time.monotonic(), msg is None)

    def serve(self, stop: threading.Event | None = None) -> None:
        """Serve until ``stop`` is set (the encoder's own bus, if any, on a second thread)."""
        stop = stop or self._stop
        self.boot()
        second = None
        if self.joint_bus is not self.bus:
            second = threading.Thread(target=self._serve_bus, args=(self.joint_bus, stop),
                                      name="bowdend-sim-joint", daemon=True)
            second.start()
        self._serve_bus(self.bus, stop)
        if second is not None:
            second.join(timeout=2.0)

    def start(self) -> None:
        self._thread = threading.Thread(target=self.serve, name="bowdend-sim", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
