"""Several simulated rigs (one per cable) on shared bus connections.

Each cable's SimRig keeps its own plant and nodes; the set holds one connection per bus and
hands every frame received on it to every rig on that bus, once. N rigs with a connection each
would make a python-can virtual bus copy every frame N times (and N threads or polls take
them): the simulation then costs the loop's machine more than the loop. Same interface as a
SimRig (boot, poll, serve, start, stop and the counters summed).
"""

from __future__ import annotations

import threading
import time
import can

from .rig import SERVE_POLL_S, SimRig


class RigSet:
    def __init__(self, rigs: list[SimRig]) -> None:
        if not rigs:
            raise ValueError("a rig set needs at least one rig")
        self.rigs = rigs
        self.buses: list[can.BusABC] = []
        self._on: dict[int, list[SimRig]] = {}
        for rig in rigs:
            for bus in (rig.bus, rig.joint_bus):
                if id(bus) not in self._on:
                    self.buses.append(bus)
                    self._on[id(bus)] = []
                if rig not in self._on[id(bus)]:
                    self._on[id(bus)].append(rig)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def _total(self, name: str) -> int:
        return sum(getattr(r, name) for r in self.rigs)

    @property
    def syncs(self) -> int:
        return self.rigs[0].syncs

    @property
    def malformed(self) -> int:
        return self._total("malformed")

    @property
    def rejected(self) -> int:
        return self._total("rejected")

    @property
    def receive_errors(self) -> int:
        return self._total("receive_errors")

    @property
    def send_errors(self) -> int:
        return self._total("send_errors")

    @property
    def last_error(self) -> str | None:
        return next((r.last_error for r in self.rigs if r.last_error), None)

    def boot(self) -> None:
        for rig in self.rigs:
            rig.boot()

    def poll(self) -> int:
        """Handle every frame queued on the buses, never waiting; returns how many."""
        n = 0
        for bus in self.buses:
            rigs = self._on[id(bus)]
            while (msg := bus.recv(timeout=0)) is not None:
                for rig in rigs:
                    rig.handle(msg, bus)
                n += 1
        return n

    def _serve_bus(self, bus: can.BusABC, stop: threading.Event) -> None:
        rigs = self._on[id(bus)]
        watched = [r for r in rigs if r.bus is bus and hasattr(r.motor, "watch")]
        while not stop.is_set():
            periods = [p for r in watched if (p := r.motor.watch_period_s)]    # type: ignore[attr-defined]
            msg = rigs[0]._receive(bus, min([SERVE_POLL_S, *periods]))
            if msg is not None:
                for rig in rigs:
                    rig.handle(msg, bus)
            now = time.monotonic()
            for rig in watched:
                rig._watch(rig.motor, now, msg is None)     # type: ignore[arg-type]

    def serve(self, stop: threading.Event | None = None) -> None:
        """Serve until ``stop`` is set: this thread takes the first bus, one thread each the others."""
        stop = stop or self._stop
        self.boot()
        others = [threading.Thread(target=self._serve_bus, args=(bus, stop), name="bowdend-sim-bus", daemon=True)
                  for bus in self.buses[1:]]
        for t in others:
            t.start()
        self._serve_bus(self.buses[0], stop)
        for t in others:
            t.join(timeout=2.0)

    def start(self) -> None:
        t = threading.Thread(target=self.serve, name="bowdend-sim", daemon=True)
        self._threads.append(t)
        t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=3.0)
