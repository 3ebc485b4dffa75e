"""The loop's side of the bus: non-blocking drain and send, with every bad thing
counted by kind and turned into a fault reason past its threshold.

SocketCAN error frames (linux/can/error.h) are classified: bus-off is a fault at
once; error-passive and warnings are logged once and counted; any error frames
beyond ``error_limit`` per second are a fault. Sends that fail (ENOBUFS, interface
down) are counted; ``send_limit`` consecutive failures are a fault. Malformed
frames and unknown ids are counted and skipped, never raised.
"""

from __future__ import annotations

import collections
import time
from typing import Any, Callable

import can

from bowdend.drivers.base import route_key_of
from bowdend.drivers.errors import MalformedFrame
from bowdend.log.frames import MAX_PENDING

MAX_DRAIN = 256          # frames handled per tick at most, so a flood cannot stall the loop

# linux/can/error.h
CAN_ERR_BUSOFF = 0x040
CAN_ERR_CRTL = 0x004
CAN_ERR_RESTARTED = 0x100
CRTL_RX_PASSIVE, CRTL_TX_PASSIVE = 0x10, 0x20
CRTL_RX_WARNING, CRTL_TX_WARNING = 0x04, 0x08
CRTL_OVERFLOW = 0x01 | 0x02


def classify_error_frame(msg: can.Message) -> str:
    cid = msg.arbitration_id
    if cid & CAN_ERR_BUSOFF:
        return "bus_off"
    if cid & CAN_ERR_CRTL and len(msg.data) > 1:
        d1 = msg.data[1]
        if d1 & (CRTL_RX_PASSIVE | CRTL_TX_PASSIVE):
            return "error_passive"
        if d1 & CRTL_OVERFLOW:
            return "controller_overflow"
        if d1 & (CRTL_RX_WARNING | CRTL_TX_WARNING):
            return "error_warning"
    if cid & CAN_ERR_RESTARTED:
        return "restarted"
    return "error_frame"


def _ignore(msg: can.Message) -> None:
    return None


class SendTap:
    """The bus as the emergency stop sends on it (``ax.motor_bus``) with log.frames: each send
    that went out joins its FrameIO's ``tx_log``. Everything else is the bus's own."""

    __slots__ = ("bus", "io")

    def __init__(self, bus: can.BusABC, io: FrameIO) -> None:
        self.bus, self.io = bus, io

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)         # a send that raised put nothing on the bus
        log = self.io.tx_log
        if log is not None:
            log.append((time.monotonic_ns(), msg))

    def __getattr__(self, name: str) -> Any:
        return getattr(self.bus, name)


class FrameIO:
    def __init__(self, bus: can.BusABC, routes: dict[int, Callable[[can.Message], None]], log,
                 rate_hz: float, error_limit: int, send_limit: int) -> None:
        self.bus = bus
        self.routes = dict(routes)
        self.log = log
        self.ticks_per_s = max(1, round(rate_hz))
        self.error_limit = error_limit
        self.send_limit = send_limit
        self.received = 0
        self.handled = 0
        self.unknown = 0
        self.malformed: collections.Counter[str] = collections.Counter()
        self.bus_errors: collections.Counter[str] = collections.Counter()
        self.send_errors = 0
        self.receive_errors = 0
        self.fault: str | None = None
        self._send_run = 0
        self._recv_run = 0
        self._window_errors = 0
        self._window_tick = 0
        self._warned: set[str] = set()
        # log.frames (record()): what was received and sent since the log took them last
        self.rx_log: list[can.Message] | None = None
        self.tx_log: list[tuple[int, can.Message]] | None = None
        self.frames_lost = 0

    def record(self) -> None:
        """Keep every frame received (``rx_log``) and every send that went out (``tx_log``:
        (monotonic ns right after the send, frame)) until the log takes them; beyond MAX_PENDING
        each they are counted in ``frames_lost``. Without it the loop pays one test per call."""
        if self.rx_log is None:
            self.rx_log, self.tx_log = [], []

    def _trim(self, log: list) -> None:
        """Keep the first MAX_PENDING frames of a log the writer has not taken; count the rest."""
        self.frames_lost += len(log) - MAX_PENDING
        del log[MAX_PENDING:]

    def _raise_fault(self, reason: str) -> None:
        if self.fault is None:
            self.fault = reason

    def send(self, frames: list[can.Message]) -> None:
        log = self.tx_log
        if log is not None and len(log) > MAX_PENDING:
            self._trim(log)
        for f in frames:
            # Interfaces that echo our own frames (udp_multicast) must not count them as unknown.
            self.routes.setdefault(route_key_of(f), _ignore)
            try:
                self.bus.send(f, timeout=0)
                if log is not None:
                    log.append((time.monotonic_ns(), f))
                self._send_run = 0
            except (can.CanError, OSError) as exc:
                self.send_errors += 1
                self._send_run += 1
                if self._send_run == 1:
                    self.log.warning("can_send_failed", error=str(exc), arbitration_id=hex(f.arbitration_id))
                if self._send_run >= self.send_limit:
                    self._raise_fault(f"{self._send_run} consecutive CAN send failures: {exc}")

    def drain(self, tick: int) -> int:
        """Handle what is there, up to MAX_DRAIN frames; returns how many were taken."""
        if tick - self._window_tick >= self.ticks_per_s:
            self._window_tick, self._window_errors = tick, 0
        recv, routes, log = self.bus.recv, self.routes, self.rx_log
        if log is not None and len(log) > MAX_PENDING:     # a flood, or a long safe stop
            self._trim(log)
        for n in range(MAX_DRAIN):
            try:
                msg = recv(timeout=0)
                self._recv_run = 0
            except (can.CanError, OSError) as exc:
                self.receive_errors += 1
                self._recv_run += 1
                if self._recv_run == 1:
                    self.log.warning("can_receive_failed", error=str(exc))
                if self._recv_run >= self.send_limit:
                    self._raise_fault(f"{self._recv_run} consecutive CAN receive failures: {exc}")
                return n
            if msg is None:
                return n
            self.received += 1
            if log is not None:
                log.append(msg)
            if msg.is_error_frame:
                self._on_error_frame(msg)
                continue
            handler = routes.get(route_key_of(msg))
            if handler is None:
                self.unknown += 1
                continue
            try:
                handler(msg)
                self.handled += 1
            except MalformedFrame as exc:
                self.malformed[exc.kind] += 1
            except Exception as exc:  # noqa: BLE001 - a decoder that chokes on a frame never stops the loop
                self.malformed["decode_error"] += 1
                if "decode_error" not in self._warned:
                    self._warned.add("decode_error")
                    self.log.error("frame_decode_error", error=repr(exc), can_id=hex(msg.arbitration_id),
                                   data=bytes(msg.data).hex())
        return MAX_DRAIN

    def _on_error_frame(self, msg: can.Message) -> None:
        kind = classify_error_frame(msg)
        self.bus_errors[kind] += 1
        self._window_errors += 1
        if kind not in self._warned:
            self._warned.add(kind)
            self.log.warning("can_bus_error", kind=kind, can_id=hex(msg.arbitration_id), data=bytes(msg.data).hex())
        if kind == "bus_off":
            self._raise_fault("CAN controller is bus-off")
        elif self._window_errors > self.error_limit:
            self._raise_fault(f"{self._window_errors} CAN error frames within 1 s (limit {self.error_limit})")
