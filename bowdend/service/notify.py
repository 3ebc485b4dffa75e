"""sd_notify for systemd's ``Type=notify`` and its watchdog, in a few lines of our own.

The protocol (sd_notify(3)) is one datagram of ``KEY=VALUE`` lines to the unix socket
named by ``$NOTIFY_SOCKET`` (a leading '@' means the abstract namespace). Without
that variable every call is a no-op, so the same code runs under systemd, from a
shell and in the tests.

:class:`NotifyThread` is what the service starts in ``runner.run``'s ``attach``: it
watches the daemon from its own thread and tells systemd

- ``READY=1`` once, when the daemon is healthy for the first time (drive enabled,
  tracking, fresh feedback) — so ``systemctl start`` returns only when the rig runs;
- ``STATUS=…`` a one-line summary about every second (``systemctl status`` shows it);
- ``WATCHDOG=1`` every WatchdogSec/2, *only* while ``daemon.healthy()`` holds and the
  loop has ticked *and* both nodes have sent fresh samples since the last ping: a
  stalled loop, a dead bus, a silent node or a fault stops the pings, so systemd kills
  and restarts the service instead of an operator noticing;
- ``STOPPING=1`` once the safe stop begins.

It only reads attributes the loop thread replaces whole and never takes a lock the
loop thread takes, so it cannot delay a tick.
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time
from typing import Any, Mapping

from bowdend import events
from bowdend.service.control_socket import wait_for_idle_window
from bowdend.textfmt import number as _f

STATUS_EVERY_S = 1.0
POLL_S = 0.02          # how often the thread looks at the daemon (phase changes, due pings)


def socket_address(value: str | None) -> str | bytes | None:
    """``$NOTIFY_SOCKET`` → an AF_UNIX address; None when unset or not a unix socket
    (systemd may also hand out ``vsock:`` addresses, which we do not speak)."""
    if not value:
        return None
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    return None


def watchdog_interval_s(env: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """The watchdog timeout from ``$WATCHDOG_USEC`` (seconds), or None when systemd did
    not ask for pings. ``$WATCHDOG_PID``, when set, must be this process (as in
    sd_watchdog_enabled(3)): a child we spawned must not feed its parent's watchdog."""
    env = os.environ if env is None else env
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    wpid = env.get("WATCHDOG_PID")
    if wpid and wpid.strip() != str(os.getpid() if pid is None else pid):
        return None
    return usec / 1e6


class Notifier:
    """Sends sd_notify datagrams; silent no-op when there is no ``$NOTIFY_SOCKET``."""

    def __init__(self, address: str | None = None) -> None:
        raw = os.environ.get("NOTIFY_SOCKET") if address is None else address
        self.address = socket_address(raw)
        self._sock: socket.socket | None = None
        self._warned = False
        self.sent = 0

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, *lines: str) -> bool:
        """One datagram with ``lines``; False (and one warning) if it could not be sent."""
        if self.address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto("\n".join(lines).encode(), self.address)
            self.sent += 1
            return True
        except OSError as exc:
            if not self._warned:
                events.get().warning("sd_notify_failed", error=str(exc))
                self._warned = True
            return False

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None




def status_line(st: Mapping[str, Any]) -> str:
    """One line for ``STATUS=`` (what ``systemctl status`` prints under the unit)."""
    if st.get("fault"):
        return f"{st.get('state')}: FAULT {st['fault']}"
    axes = st.get("axes")
    if isinstance(axes, list) and axes:     # several axes: the worst of the last 10 s, named
        known = [a for a in axes if a.get("rmse_10s") is not None]
        worst = max(known, key=lambda a: a["rmse_10s"]) if known else axes[0]
        return (f"{st.get('state')} {_f(st.get('uptime_s'), '.0f')} s, ticks {st.get('ticks')}, "
                f"missed {st.get('missed')}, {len(axes)} axes, worst rmse(10 s) "
                f"{_f(worst.get('rmse_10s'), '.2e')} rad ({worst.get('name')})")
    return (f"{st.get('state')} {_f(st.get('uptime_s'), '.0f')} s, ticks {st.get('ticks')}, "
            f"missed {st.get('missed')}, rmse(10 s) {_f(st.get('rmse_10s'), '.2e')} rad, "
            f"m={_f(st.get('m'), '.3f')} c_r={_f(st.get('c_r'), '+.4f')} c_l={_f(st.get('c_l'), '+.4f')}")


class NotifyThread(threading.Thread):
    """Feeds systemd from the daemon's health; see the module docstring for the rules."""

    def __init__(self, daemon: Any, notifier: Notifier, watchdog_s: float | None,
                 status_every_s: float = STATUS_EVERY_S, poll_s: float = POLL_S,
                 clock=time.monotonic) -> None:
        super().__init__(name="bowdend-notify", daemon=True)
        self.d = daemon
        self.notifier = notifier
        self.ping_every = watchdog_s / 2 if watchdog_s else None
        self.status_every = status_every_s
        self.poll_s = min(poll_s, self.ping_every / 4) if self.ping_every else poll_s
        self.clock = clock
        self._halt = threading.Event()
        self.ready = False
        self.stopping = False
        self.pings = 0
        self._last_ping = -math.inf
        self._last_status = -math.inf
        self._at_ping: tuple = ()

    def _progress(self) -> tuple:
        """(ticks, then every device's sample count): each must have moved since the last
        ping. ``healthy()`` alone allows feedback up to ``safety.feedback_timeout`` old;
        this makes a silent node stop the pings at the next interval even when that
        timeout is long."""
        d = self.d
        return (d.result.ticks, *d.sample_counts())

    def _status(self) -> str:
        try:
            if self.d.phase.name != "DONE":
                wait_for_idle_window(self.d, 300_000)   # the snapshot costs ~0.2 ms of GIL: not during a tick
            return status_line(self.d.status())
        except Exception as exc:  # noqa: BLE001 - a status line must never kill the watchdog thread
            return f"status unavailable: {exc!r}"

    def step(self) -> None:
        """One look at the daemon: what the thread does every ``poll_s``."""
        now = self.clock()
        phase = self.d.phase.name
        healthy = self.d.healthy()
        if not self.ready and healthy and not self.stopping:
            self.ready = True
            self._last_status = now
            self.notifier.send("READY=1", "STATUS=" + self._status())
        if not self.stopping and phase in ("STOPPING", "DONE"):
            self.mark_stopping()
            return
        if (self.ping_every and self.ready and not self.stopping and healthy
                and now - self._last_ping >= self.ping_every):
            progress = self._progress()
            if all(a is None or a != b for a, b in zip(progress, self._at_ping)):
                self._at_ping = progress
                self._last_ping = now
                self.pings += 1
                self.notifier.send("WATCHDOG=1")
        if now - self._last_status >= self.status_every:
            self._last_status = now
            self.notifier.send("STATUS=" + self._status())

    def mark_stopping(self, why: str | None = None) -> None:
        """``STOPPING=1`` once (from this thread when it sees the phase, or from the
        service's main thread when the loop ended before the thread noticed)."""
        if self.stopping:
            return
        self.stopping = True
        reason = why or self.d.result.stop_reason or "stopping"
        self.notifier.send("STOPPING=1", f"STATUS=stopping: {reason}")

    def run(self) -> None:
        while not self._halt.wait(self.poll_s):
            try:
                self.step()
            except Exception as exc:  # noqa: BLE001 - log it; no pings follow, systemd reacts
                events.get().error("notify_thread_error", error=repr(exc))
                return

    def halt(self) -> None:
        self._halt.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout=2.0)
