"""The daemon's unix control socket: `bowdend status`, `stop`, `reconnect` and `set` talk to it.

Protocol (stream socket, UTF-8): the client sends one JSON object on one line, the
server answers with one JSON object on one line. A connection may carry several
requests in turn; the server closes it after a ``stop`` reply, a malformed request,
on EOF or after 10 s without a complete request.

Limits (control_guard): a request line of at most 64 KiB and at most 32 ``[``/``{``
(anything else: an error line, connection closed); 16 connections at once (at the
limit a connection silent for 1 s makes room, else the new one gets
``{"ok": false, "busy": true, …}`` and is closed; the client retries); a client that
does not read its replies is not read from. An error in one connection ends that one
only; if the server thread dies anyway the service restarts it (5 times a minute at
most) or makes its safe stop.

==================================  ==========================================================
request                             reply
==================================  ==========================================================
``{"cmd": "status"}``               ``{"ok": true, "pid": N, "status": {…}}`` — the
                                    ``Daemon.status()`` snapshot (state, uptime_s, ticks,
                                    missed, step_ns_p50/p99, m, c_r, c_l, rmse_10s, fault,
                                    log, realtime_refused, …, ``session``), at most 0.1 s
                                    old; ``state`` is ``initializing`` before the loop
                                    exists, ``faulted`` while the service holds after a
                                    session's fault (then also ``drive_idle``); several
                                    axes: also ``axes`` (one entry per axis: name,
                                    rmse_10s, m, c_r, c_l, delay, reference, setpoints,
                                    fault) and ``fault_axis``
``{"cmd": "stop", "reason": "…"}``  sent only once the loop has ended (drive idle or its
                                    timeout, log closed): ``{"ok": true, "pid": N,
                                    "result": {…}}`` — the ``RunResult`` as in ``bowdend run
                                    --json`` (``drive_idle``, ``log_path``, ``fault``, …)
``{"cmd": "reconnect"}``            only while ``faulted``: a new session (bus opened
                                    again, drive enabled again) is started;
                                    ``{"ok": true, "pid": N, "session": n}`` at once, then
                                    ``status`` shows that session ``running`` or ``faulted``
``{"cmd": "set", "changes":         once the loop applied it at a tick boundary: ``{"ok": true,
["KEY=VALUE", …]}``                 "applied_tick": N, "changes": [{"key", "old", "new"}]}``;
                                    refused: ``{"ok": false, "error": "…", "exit": 2}``
                                    (control_set has the rules)
anything else                       ``{"ok": false, "error": "…"}``
==================================  ==========================================================

NaN and infinities are sent as ``null`` so any JSON parser reads the replies.
By hand: ``echo '{"cmd":"status"}' | socat - UNIX-CONNECT:/run/bowdend/bowdend.sock``.

All connections are served by one thread of their own, never the loop thread; the
status snapshot only reads attributes the loop replaces whole (no lock the loop
takes), is shared by the queries of 0.1 s and is taken while the loop sleeps between
ticks, so status queries do not delay ticks. ``stop`` calls ``request_stop`` (as
SIGTERM does) and parks its connection until :meth:`ControlServer.finish` hands over
the run's result.
"""

from __future__ import annotations

import grp
import os
import selectors
import socket
import stat
import threading
import time
from pathlib import Path
from typing import Any, Callable

from bowdend import events
from bowdend.service.control_client import NotRunning, request
from bowdend.service.control_conns import _Conn, clean, encode
from bowdend.service.control_guard import MAX_CONNS, BadRequest, RateLog, parse_request, short
from bowdend.service.control_pace import MIN_WORK_NS, pace, wait_for_idle_window
from bowdend.service.control_set import APPLY_TIMEOUT_S, SetRequests
from bowdend.errors import DaemonError

__all__ = ["ControlServer", "NotRunning", "clean", "encode", "request", "wait_for_idle_window"]

SUN_PATH_MAX = 107          # sockaddr_un.sun_path, less the terminating NUL
DRAIN_ROUNDS = 4            # non-blocking selects per poll: accept, read, answer in one window
SNAPSHOT_MAX_AGE_S = 0.1    # status snapshots are shared by the queries of the next 100 ms


class ControlServer(SetRequests):
    """Owns the listening socket; ``status`` comes from the attached daemon, ``stop``
    goes to ``on_stop`` (the service forwards it to ``Daemon.request_stop``).

    One thread serves every connection with a selector (no thread per query: each
    would cost the loop GIL time). While the loop runs, that thread wakes only in the
    loop's idle window, every ``POLL_S`` (control_pace), never on a socket event in
    the middle of a tick. A status snapshot is computed at most every
    ``SNAPSHOT_MAX_AGE_S``, shared by all queries of that time, also in an idle window
    (:func:`wait_for_idle_window`). The price is latency: a reply takes up to
    ``POLL_S`` longer.

    No client can take the thread down (control_guard has the limits): an error in one
    connection ends that connection only. If the thread dies anyway it keeps the
    listening socket (clients wait in its backlog) and records ``crash``;
    control_guard.Supervisor then calls :meth:`restart`."""

    def __init__(self, path: str | Path, on_stop: Callable[[str], None], *,
                 group: str | None = None, on_reconnect: Callable[[], dict] | None = None,
                 apply_timeout_s: float = APPLY_TIMEOUT_S) -> None:
        self.path = Path(path)
        if len(os.fsencode(self.path)) > SUN_PATH_MAX:
            raise DaemonError(f"control socket path too long for a unix socket (max {SUN_PATH_MAX} bytes): "
                              f"{self.path}")
        self.on_stop = on_stop
        self.on_reconnect = on_reconnect
        self.group = group
        self.daemon: Any = None
        self.session = 1
        self.faulted: Any = None        # the RunResult the service holds on, between sessions
        self.result: Any = None
        self.crash: str | None = None   # why the server thread last died (None: it did not)
        self._done = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._closing = False
        self._listening = False
        self._listener_closed = threading.Event()
        self._conns: dict[int, _Conn] = {}
        self._reserve: int | None = None    # an fd given up to answer "busy" when the process is out of fds
        self._paused_until = 0.0
        self._cache: bytes | None = None    # the encoded reply line of the last snapshot
        self._cache_ns = 0
        self.served = 0
        self.snapshots = 0
        self.window_misses = 0      # snapshots taken without finding an idle window in time
        self._work_ns = 0           # how long the last status snapshot took (sizes the window)
        self.log = events.get()
        self._rate_log = RateLog()
        self._init_sets(apply_timeout_s)

    # --- life cycle (main thread) ------------------------------------------------------
    def bind(self) -> None:
        """Bind and listen. Mode 0600 (owner only), or 0660 with ``group`` owning it so
        that group's members may query and stop. The umask gives the socket its mode
        as bind creates it (never wider, not even for a moment), and nothing after bind
        follows a symlink: bind itself refuses any name that exists."""
        mode = 0o660 if self.group else 0o600
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o777 & ~mode)
        try:
            s.bind(os.fspath(self.path))
        except OSError as exc:
            s.close()
            raise DaemonError(f"cannot bind control socket {self.path}: {exc}") from exc
        finally:
            os.umask(old)
        try:
            if self.group:
                os.chown(self.path, -1, grp.getgrnam(self.group).gr_gid, follow_symlinks=False)
            if not stat.S_ISSOCK(os.lstat(self.path).st_mode):
                raise OSError(f"{self.path} was replaced after bind")
        except (OSError, KeyError) as exc:
            s.close()
            raise DaemonError(f"cannot set owner/mode of control socket {self.path}: {exc}") from exc
        s.listen(MAX_CONNS)
        s.setblocking(False)
        self._sock = s
        self._listening = True

    @property
    def thread(self) -> threading.Thread | None:
        return self._thread

    def start(self) -> None:
        self.crash = None
        self._thread = threading.Thread(target=self._run, name="bowdend-control", daemon=True)
        self._thread.start()

    def shutting_down(self) -> bool:
        """The service is ending the server itself (its thread ending is no crash)."""
        return self._closing or self._done.is_set()

    def restart(self) -> None:
        """A new server thread after a crash; binds again if the listener is gone."""
        if self.shutting_down():
            return
        sock_ok = self._sock is not None and self._sock.fileno() >= 0 and self._listening
        try:
            sock_ok = sock_ok and stat.S_ISSOCK(os.lstat(self.path).st_mode)
        except OSError:
            sock_ok = False
        if not sock_ok:
            if self._sock is not None:
                self._sock.close()
            try:
                if stat.S_ISSOCK(os.lstat(self.path).st_mode):
                    self.path.unlink()     # ours: we hold the PID file's lock
            except FileNotFoundError:
                pass
            self.bind()
        self._cache = None
        self.start()

    def attach(self, daemon: Any, session: int = 1) -> None:
        """A new session's daemon (status comes from it from now on)."""
        self.daemon, self.session, self.faulted, self._cache = daemon, session, None, None

    def set_faulted(self, result: Any) -> None:
        """The session ended on a fault and the service holds: status says ``faulted``."""
        self.faulted, self._cache = result, None

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"x", socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL)
        except OSError:
            pass

    def close_listener(self) -> None:
        """No new connections: unlink the path first so a new `bowdend start` sees none
        running, then stop listening. Connections already accepted are still answered."""
        self._closing = True
        self.log.info("control_socket_closed", requests=self.served, snapshots=self.snapshots,
                      window_misses=self.window_misses, last_snapshot_us=round(self._work_ns / 1e3),
                      refused=dict(self._rate_log.counts))
        try:
            if self._sock is not None and stat.S_ISSOCK(os.lstat(self.path).st_mode):
                self.path.unlink()
        except OSError:
            pass
        self._wake()
        if self._thread is not None and self._thread.is_alive():
            self._listener_closed.wait(timeout=2.0)
        elif self._sock is not None:
            self._sock.close()
            self._listening = False

    def finish(self, result: Any, wait_s: float = 5.0) -> None:
        """Hand the run's result to every parked ``stop``, wait for their replies, end."""
        self.result = result
        self._done.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=wait_s)

    # --- the server thread ----------------------------------------------------------------
    def _run(self) -> None:
        assert self._sock is not None
        sel = selectors.DefaultSelector()
        try:
            self._serve(sel)
        except BaseException as exc:  # noqa: BLE001 - recorded for the supervisor, which restarts us
            self.crash = short(exc, 300)
            self.log.error("control_server_crashed", error=self.crash)
        finally:
            for c in list(self._conns.values()):
                self._drop(sel, c)
            if self._reserve is not None:
                os.close(self._reserve)
                self._reserve = None
            if self.crash is None or self.shutting_down():
                if self._listening:
                    self._sock.close()
                    self._listening = False
                self._listener_closed.set()
            sel.close()

    def _serve(self, sel: selectors.BaseSelector) -> None:
        assert self._sock is not None
        if self._listening:
            sel.register(self._sock, selectors.EVENT_READ, None)
        sel.register(self._wake_r, selectors.EVENT_READ, None)
        try:
            self._reserve = os.open(os.devnull, os.O_RDONLY | os.O_CLOEXEC)
        except OSError:
            self._reserve = None
        paused = False
        while True:
            if self._closing and self._listening:
                if not paused:
                    sel.unregister(self._sock)
                self._sock.close()
                self._listening = False
                self._listener_closed.set()
            if self._done.is_set():
                self._poll_sets(sel, final=True)
                self._answer_parked(sel)
                if not any(c.outbuf for c in self._conns.values()):
                    return
            if self._listening:
                if self._paused_until and not paused:
                    sel.unregister(self._sock)
                    paused = True
                elif paused and time.monotonic() >= self._paused_until:
                    sel.register(self._sock, selectors.EVENT_READ, None)
                    paused, self._paused_until = False, 0.0
            timeout = self._pace()
            for _ in range(DRAIN_ROUNDS if timeout == 0 else 1):
                ready = sel.select(timeout=timeout)
                if not ready:
                    break
                for key, mask in ready:
                    if key.fileobj is self._wake_r:
                        self._wake_r.recv(4096)
                    elif key.fileobj is self._sock:
                        if not paused and self._listening and not self._paused_until:
                            self._accept(sel)
                    elif key.fd in self._conns:
                        c = self._conns[key.fd]
                        try:
                            self._io(sel, c, mask)
                        except Exception as exc:  # noqa: BLE001 - one connection's error ends that one only
                            self.log.error("control_connection_error", error=short(exc, 200))
                            self._drop(sel, c)
            self._expire(sel)
            self._poll_sets(sel)

    def _pace(self) -> float:
        return pace(self.daemon, self._done.is_set() or self._closing)

    # --- requests -------------------------------------------------------------------------
    def _handle(self, c: _Conn, line: bytes) -> None:
        self.served += 1
        try:
            req = parse_request(line)
        except BadRequest as exc:
            self._rate_log("control_request_rejected", error=str(exc))
            c.outbuf += encode({"ok": False, "error": str(exc)})
            c.close_after = True
            return
        cmd = req.get("cmd")
        try:
            self._dispatch(c, cmd, req)
        except Exception as exc:  # noqa: BLE001 - a failing request must not take the server down
            self.log.error("control_request_failed", cmd=short(cmd), error=short(exc, 200))
            c.outbuf += encode({"ok": False, "error": f"internal error: {short(exc, 200)}"})

    def _dispatch(self, c: _Conn, cmd: Any, req: dict) -> None:
        if cmd == "status":
            c.outbuf += self._status_reply()
        elif cmd == "stop":
            reason = str(req.get("reason") or "stop requested over the control socket")[:200]
            self.log.info("stop_requested", via="control socket", reason=reason)
            self.on_stop(reason)
            c.parked = True               # answered by _answer_parked once the loop has ended
            c.inbuf = bytearray()
        elif cmd == "reconnect" and self.on_reconnect is not None:
            reply = self.on_reconnect()
            self.log.info("reconnect_requested", via="control socket", ok=reply.get("ok"),
                          session=reply.get("session"), error=reply.get("error"))
            c.outbuf += encode({"pid": os.getpid(), **reply})
        elif cmd == "set":
            self._set(c, req, stopping=self._done.is_set() or self._closing)
        else:
            c.outbuf += encode({"ok": False, "error": f"unknown command {short(cmd, 60)} (expected 'status', "
                                                      f"'stop', 'reconnect' or 'set')"})

    def _status_reply(self) -> bytes:
        d = self.daemon
        if d is None:
            return encode({"ok": True, "pid": os.getpid(), "status": {"state": "initializing"}})
        now = time.monotonic_ns()
        if self._done.is_set() or self._cache is None or now - self._cache_ns > SNAPSHOT_MAX_AGE_S * 1e9:
            if not self._done.is_set():
                # Overrunning into the loop's spin costs nothing until the spin is nearly over
                # (the loop waits at most one switch interval for the GIL): ask for the work time.
                need = min(max(MIN_WORK_NS, self._work_ns), int(0.5 * getattr(d, "period_ns", 1_000_000)))
                if not wait_for_idle_window(d, need):
                    self.window_misses += 1
            t0 = time.monotonic_ns()
            st = d.status()
            st["session"] = self.session
            held = self.faulted
            if held is not None:
                st.update(state="faulted", fault=held.fault, drive_idle=held.drive_idle, log=held.log_path)
            if self._done.is_set():
                st["state"] = "stopped"
            self._cache = encode({"ok": True, "pid": os.getpid(), "status": st})
            self._cache_ns = t0
            self._work_ns = time.monotonic_ns() - t0
            self.snapshots += 1
        return self._cache
