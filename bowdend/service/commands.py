"""`bowdend status | stop | reconnect | set` and the service's sub-command registration."""


from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

from bowdend.service.control_socket import NotRunning, request
from bowdend.errors import DaemonError, UsageError
from bowdend.service.pidfile import holder, pid_path
from bowdend.service.paths import EXIT_OK, EXIT_FAULT, _not_running, socket_path
from bowdend.service.start import cmd_start
from bowdend.textfmt import counters, delay_line, estimate_cells, preview_cell, step_line, table
from bowdend.textfmt import number as _fmt


def axes_lines(axes: list[dict]) -> list[str]:
    """The per-axis table of a status of several axes: one row per axis (the faulting one marked)."""
    rows = [[str(a.get("name")), _fmt(a.get("rmse_10s"), ".3e"), *estimate_cells(a), preview_cell(a.get("delay")),
             str(a.get("reference") or ""), "FAULT" if a.get("fault") else ""] for a in axes]
    lines = [f"axes             {len(axes)} (RMSE of the last 10 s and estimates in rad)",
             *table(["axis", "RMSE 10 s", "m", "c_r", "c_l", "preview", "reference", ""], rows)]
    return lines


def _change_key(c: dict) -> str:
    return f"axis.{c['axis']}.{c.get('key')}" if c.get("axis") else str(c.get("key"))


def format_status(reply: dict) -> str:
    st = reply.get("status", {})
    if st.get("state") == "initializing":
        return f"state            initializing (pid {reply.get('pid')})"
    if st.get("state") == "faulted":
        return "\n".join([
            f"state            faulted (pid {reply.get('pid')}, session {st.get('session')}, "
            f"up {_fmt(st.get('uptime_s'), '.1f', ' s')})",
            f"fault            {st.get('fault')}",
            *([f"faulted axis     {st['fault_axis']} (every axis stopped)"] if st.get("fault_axis") else []),
            f"drive idle       {'yes' if st.get('drive_idle') else 'NO'}",
            f"log              {st.get('log') or '(none)'} (closed)",
            "next             bowdend reconnect (a new session: bus, drive, log) or bowdend stop",
        ])
    axes = st.get("axes") if isinstance(st.get("axes"), list) else None
    per_axis = axes_lines(axes) if axes else [
        f"estimates        m={_fmt(st.get('m'), '.4f')} c_r={_fmt(st.get('c_r'), '+.4f')} "
        f"c_l={_fmt(st.get('c_l'), '+.4f')} rad",
        *filter(None, [delay_line(st.get("delay"))]),
        f"RMSE last 10 s   {_fmt(st.get('rmse_10s'), '.3e', ' rad')}",
    ]
    lines = [
        f"state            {st.get('state')} (pid {reply.get('pid')}, up {_fmt(st.get('uptime_s'), '.1f', ' s')}"
        + (f", session {st['session']}" if st.get("session", 1) != 1 else "") + ")",
        f"ticks            {st.get('ticks')} ({st.get('running_ticks')} tracking), "
        f"missed deadlines {st.get('missed')}",
        step_line(st.get("step_ns_p50"), st.get("step_ns_p99"), st.get("loop_rate_hz")),
        *per_axis,
        f"faults           {st.get('fault') or 'none'}",
        f"log              {st.get('log') or '(none)'}",
    ]
    if st.get("realtime_refused"):
        lines.append(f"realtime refused {'; '.join(st['realtime_refused'])}")
    if st.get("malformed") or st.get("unknown_frames"):
        lines.append(f"frames skipped   malformed {st.get('malformed')}, unknown ids {st.get('unknown_frames')}")
    if st.get("reference") and not axes:
        lines.append(f"reference        {st['reference']}")
    if st.get("setpoints") and not axes:
        lines.append("setpoints        " + ", ".join(f"{k} {v}" for k, v in st["setpoints"].items()))
    for a in axes or []:
        if a.get("setpoints"):
            lines.append(f"setpoints        {a.get('name')}: {counters(a['setpoints'])}")
    for c in st.get("changes") or []:
        lines.append(f"changed          tick {c.get('tick')}: {_change_key(c)} {c.get('old')!r} -> {c.get('new')!r}")
    return "\n".join(lines)


def cmd_status(args: argparse.Namespace) -> int:
    sock = socket_path(args)
    if getattr(args, "watch", False):
        from bowdend.service.watch import watch
        try:
            watch(sock, interval=args.interval, timeout=args.timeout, count=args.count)
        except NotRunning as exc:
            raise _not_running(sock, str(exc)) from None
        return EXIT_OK
    try:
        reply = request(sock, {"cmd": "status"}, timeout=args.timeout)
    except NotRunning as exc:
        raise _not_running(sock, str(exc)) from None
    if not reply.get("ok"):
        raise DaemonError(f"status failed: {reply.get('error')}")
    print(json.dumps(reply, indent=2) if args.json else format_status(reply))
    return EXIT_OK


def cmd_stop(args: argparse.Namespace) -> int:
    sock = socket_path(args)
    try:
        reply = request(sock, {"cmd": "stop", "reason": "bowdend stop"}, timeout=args.timeout)
    except NotRunning as exc:
        pid = holder(pid_path(sock))
        if not pid:
            raise _not_running(sock, str(exc)) from None
        # Alive but deaf (socket removed by hand?): SIGTERM is the same safe stop.
        os.kill(pid, signal.SIGTERM)
        deadline = time.monotonic() + args.timeout
        while holder(pid_path(sock)) is not None:
            if time.monotonic() > deadline:
                raise DaemonError(f"sent SIGTERM to pid {pid}; it still runs after {args.timeout:g} s") from None
            time.sleep(0.05)
        print(f"stopped          pid {pid} by SIGTERM (its control socket did not answer; "
              f"drive state unknown here, see its log)")
        return EXIT_OK
    if not reply.get("ok"):
        raise DaemonError(f"stop failed: {reply.get('error')}")
    res = reply.get("result") or {}
    idle = bool(res.get("drive_idle"))
    print("\n".join([
        f"stopped          pid {reply.get('pid')}: {res.get('stop_reason')}",
        f"ticks            {res.get('ticks')} ({res.get('running_ticks')} tracking), "
        f"missed deadlines {res.get('missed')}",
        f"drive idle       {'yes' if idle else 'NO'}",
        f"log              {res.get('log_path') or '(none)'} (closed)",
    ] + ([f"FAULT            {res['fault']}"] if res.get("fault") else [])))
    if not idle:
        print("bowdend: the drive did not report idle after the stop", file=sys.stderr)
    return EXIT_OK if idle else EXIT_FAULT


def cmd_reconnect(args: argparse.Namespace) -> int:
    """Ask a faulted service for a new session; wait until it runs (0) or faults (1)."""
    sock = socket_path(args)
    try:
        reply = request(sock, {"cmd": "reconnect"}, timeout=5.0)
    except NotRunning as exc:
        raise _not_running(sock, str(exc)) from None
    if not reply.get("ok"):
        raise DaemonError(f"reconnect refused: {reply.get('error')}")
    session = reply.get("session")
    print(f"reconnecting      pid {reply.get('pid')}: session {session}")
    deadline = time.monotonic() + args.timeout
    while True:
        st = request(sock, {"cmd": "status"}, timeout=5.0).get("status", {})
        if st.get("session") == session and st.get("state") == "running":
            print(f"running          session {session}, log {st.get('log') or '(none)'}")
            return EXIT_OK
        if st.get("session") == session and st.get("state") == "faulted":
            print(f"bowdend: reconnect failed: {st.get('fault')} (still faulted: bowdend reconnect to try "
                  f"again, bowdend stop to end)", file=sys.stderr)
            return EXIT_FAULT
        if time.monotonic() > deadline:
            print(f"bowdend: session {session} is not running after {args.timeout:g} s "
                  f"(state {st.get('state')})", file=sys.stderr)
            return EXIT_FAULT
        time.sleep(0.1)


# Keys whose value is a path, typed relative to the caller's cwd (the service has its own):
# the same rule as `--set` (bowdend.config.CWD_PATH_KEYS), applied before sending.
CWD_PATH_KEYS = frozenset({"reference.path"})


def absolute_paths(assignments: list[str], cwd: Path | None = None) -> list[str]:
    """``KEY=VALUE`` with a relative path value made absolute against ``cwd`` (default:
    the working directory). The value is read as YAML, as the service will read it; one
    that does not parse is sent as it is, for the service to refuse with its reason."""
    out = []
    for a in assignments:
        key, sep, raw = a.partition("=")
        if not sep:
            raise UsageError(f"expected KEY=VALUE, got {a[:60]!r}")
        k = key.strip()
        if k in CWD_PATH_KEYS or (k.startswith("axis.") and k.split(".", 2)[-1] in CWD_PATH_KEYS):
            from bowdend import yamlsafe
            try:
                value = yamlsafe.load(raw)
            except yamlsafe.YamlInputError:
                value = None
            if isinstance(value, str) and value and not Path(value).is_absolute():
                a = f"{key}={json.dumps(str((cwd or Path.cwd()) / value))}"   # JSON strings are YAML
        out.append(a)
    return out


def _value(v: Any) -> str:
    return v if isinstance(v, str) and v else json.dumps(v)


def format_set(reply: dict) -> str:
    tick = reply.get("applied_tick")
    return "\n".join(f"applied at tick {tick}: {ch.get('key')} {_value(ch.get('old'))} -> {_value(ch.get('new'))}"
                     for ch in reply.get("changes") or [])


def cmd_set(args: argparse.Namespace) -> int:
    """Change whitelisted keys of the running service: 0 applied, 2 refused (nothing
    changed), 1 no service (as ``status``) or not applied in time."""
    sock = socket_path(args)
    changes = absolute_paths(args.changes)
    try:
        reply = request(sock, {"cmd": "set", "changes": changes}, timeout=args.timeout)
    except NotRunning as exc:
        raise _not_running(sock, str(exc)) from None
    if not reply.get("ok"):
        if reply.get("exit") == 2:
            raise UsageError(f"set refused, nothing changed: {reply.get('error')}")
        raise DaemonError(f"set failed: {reply.get('error')}")
    print(json.dumps(reply, indent=2) if args.json else format_set(reply))
    return EXIT_OK


def add_parser(subparsers: argparse._SubParsersAction, sock_help: str = "control socket") -> None:
    """The ``set`` sub-command (register adds it beside stop)."""
    p = subparsers.add_parser("set", help="change whitelisted config keys of the running service at a tick "
                                          "boundary (exit 0 applied, 2 refused: nothing changed)")
    p.add_argument("changes", nargs="+", metavar="KEY=VALUE", help="e.g. reference.amplitude=0.1; with several "
                   "axes axis.NAME.reference.amplitude=0.1 (a controller key without axis.NAME: every axis); a "
                   "relative reference.path is taken from the current directory")
    p.add_argument("--socket", help=sock_help)
    p.add_argument("--json", action="store_true", help="the reply as JSON")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the change to take effect")
    p.set_defaults(func=cmd_set)


# --- CLI -----------------------------------------------------------------------------------
def register(subparsers: argparse._SubParsersAction) -> None:
    """Add start/status/stop/reconnect/set to the bowdend CLI (called by cli._register_modules)."""
    sock_help = ("control socket (default: $BOWDEND_SOCKET, $RUNTIME_DIRECTORY/bowdend.sock or "
                 "/run/bowdend/bowdend.sock); the PID file is beside it")
    st = subparsers.add_parser("start", help="run the loop as a service (detached unless --foreground)")
    st.add_argument("-c", "--config", help="YAML config (default: the embedded simulated rig)")
    st.add_argument("--foreground", action="store_true", help="do not detach (what the systemd unit runs)")
    st.add_argument("--socket", help=sock_help)
    st.add_argument("--socket-group", help="make the socket 0660 and owned by this group (default: 0600)")
    st.add_argument("--duration", type=float, help="seconds of tracking, then a safe stop")
    st.add_argument("--log", help="MCAP log path (overrides log.path; {time} is expanded)")
    st.add_argument("--no-log", action="store_true", help="do not write an MCAP log")
    st.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    st.add_argument("--output", help="detached: file for the daemon's stdout/stderr (default: bowdend.out "
                                     "beside the socket)")
    st.add_argument("--start-timeout", type=float, help="detached: seconds to wait for the loop to run "
                                                        "(default: startup + enable timeouts + 15 s)")
    st.set_defaults(func=cmd_start)

    s = subparsers.add_parser("status", help="state of the running daemon")
    s.add_argument("--socket", help=sock_help)
    s.add_argument("--json", action="store_true", help="the reply as JSON")
    s.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the answer")
    s.add_argument("--watch", action="store_true", help="terminal dashboard, refreshed until Ctrl-C (rich)")
    s.add_argument("--interval", type=float, default=0.25, help="--watch: seconds between refreshes")
    s.add_argument("--count", type=int, help="--watch: stop after this many refreshes")
    s.set_defaults(func=cmd_status)

    p = subparsers.add_parser("stop", help="safe stop; waits until the drive is idle and the log closed")
    p.add_argument("--socket", help=sock_help)
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the stop to finish")
    p.set_defaults(func=cmd_stop)

    add_parser(subparsers, sock_help)

    r = subparsers.add_parser("reconnect", help="after a fault (state faulted): open the bus again and run a new "
                                                "session; waits until it runs (exit 0) or faults again (exit 1)")
    r.add_argument("--socket", help=sock_help)
    r.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the new session to run")
    r.set_defaults(func=cmd_reconnect)

