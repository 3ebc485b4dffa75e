"""`bowdend scan`: list the nodes on a CAN bus before writing a config (the first command on a new rig).

Listens for --duration seconds and lists CANopen nodes (heartbeat, NMT state), ODrive axes
(heartbeat: axis state, error, procedure result) and every other id with its frame rate. With
--active it also asks, half way through: SDO upload of 0x1000 (device type) to CANopen nodes
1..127 and Get_Version to ODrive nodes 0..63, requests that read and change nothing. No NMT
command is ever sent, and no request goes to an id that an ODrive heard would take as a command
(docs/cli.md, "bowdend scan"). The requests take ~0.6 s of a bus: not on a bus a loop runs on.

Exit codes: 0 frames were heard; 1 nothing was heard (or the bus failed); 2 usage or config error.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import signal
import sys
import threading
import time
from typing import Any, Iterator, TextIO

import can

from bowdend.drivers import scan as scanlib
from bowdend.errors import EXIT_FAULT, EXIT_OK, BusError, UsageError

# Between two requests: a SocketCAN tx queue holds 10 frames by default, and 188 requests 2 ms apart
# (measured: 0.6 s for all 188) take at most half of a 125 kbit/s bus (a 1 Mbit/s bus: 7 %).
SEND_GAP_S = 0.002
SEND_RETRIES = 5        # a full tx queue (ENOBUFS) is waited out this many times, 10 ms each
MAX_ID_ROWS = 40        # the text lists the busiest ids (--json lists every one)
_ABSENT = frozenset({errno.ENODEV, errno.ENXIO, errno.ENOENT, errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT})


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scan", help="list the nodes on a CAN bus (heartbeats, NMT/axis state, other ids)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-i", "--interface", help="python-can interface, e.g. socketcan, pcan, slcan")
    p.add_argument("-c", "--channel", help="its channel, e.g. can0")
    p.add_argument("--bitrate", type=int, help="bitrate, for interfaces that set it (not socketcan)")
    p.add_argument("--config", metavar="FILE", help="scan every bus of this config instead")
    p.add_argument("--duration", type=float, default=1.0, help="seconds to listen per bus (default 1)")
    p.add_argument("--active", action="store_true",
                   help="half way through, send read-only requests (SDO upload 0x1000, ODrive Get_Version)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_scan)


def bus_args(args: argparse.Namespace) -> list[tuple[str, dict]]:
    """(name, python-can arguments) of every bus to scan."""
    if args.config:
        if args.interface or args.channel or args.bitrate:
            raise UsageError("give either --config or -i/--interface and -c/--channel, not both")
        from bowdend import config
        from bowdend.runtime import bustopo
        cfg = config.load(args.config)
        out: dict[str, tuple[str, dict]] = {}
        for ax in cfg.axes:
            for where, can_args in (("can", bustopo.motor_args(ax.cfg)), ("joint.can", bustopo.joint_args(ax.cfg))):
                name = f"{ax.name}.{where}" if cfg.multi else where
                out.setdefault(bustopo.bus_key(can_args), (name, dict(can_args)))
        return list(out.values())
    if not args.interface:
        raise UsageError("scan needs -i/--interface (and -c/--channel), or --config FILE")
    a: dict[str, Any] = {"interface": args.interface}
    if args.channel is not None:
        a["channel"] = args.channel
    if args.bitrate is not None:
        if args.bitrate <= 0:
            raise UsageError(f"--bitrate must be positive, got {args.bitrate}")
        a["bitrate"] = args.bitrate
    return [(f"{args.interface}:{args.channel}" if args.channel else args.interface, a)]


def open_bus(a: dict) -> can.BusABC:
    """can.Bus(**a); an interface that is not there is the operator's to fix (exit 2)."""
    try:
        return can.Bus(**a)
    except can.CanInterfaceNotImplementedError as exc:
        raise UsageError(f"python-can cannot use interface {a.get('interface')!r} here: {exc}") from None
    except OSError as exc:
        if exc.errno in _ABSENT or isinstance(exc.__cause__, OSError) and exc.__cause__.errno in _ABSENT:
            raise UsageError(f"no CAN interface {a.get('channel')} ({a.get('interface')}: "
                             f"{exc.strerror or exc})") from None
        raise BusError(f"cannot open CAN bus {a}: {exc}") from exc
    except TypeError as exc:
        raise UsageError(f"python-can {a.get('interface')} refused the arguments: {exc}") from None
    except Exception as exc:      # noqa: BLE001 - third-party constructors raise anything on bad input
        raise BusError(f"cannot open CAN bus {a}: {type(exc).__name__}: {exc}") from exc


class Listener:
    """Receives into a Tally until a deadline or a stop request; a receive that raises is
    counted, never fatal."""

    def __init__(self, bus: can.BusABC, tally: scanlib.Tally, stop: threading.Event | None = None) -> None:
        self.bus, self.tally = bus, tally
        self.stop = stop or threading.Event()
        self.receive_errors = 0
        self.last_error: str | None = None

    def until(self, deadline: float) -> None:
        while (left := deadline - time.monotonic()) > 0 and not self.stop.is_set():
            try:
                msg = self.bus.recv(timeout=min(left, 0.05))
            except (can.CanError, OSError, ValueError, TypeError) as exc:
                self.receive_errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"[:200]
                time.sleep(min(0.01, max(left, 0.0)))
                continue
            if msg is not None:
                self.tally.feed(msg)

    def send(self, frames: list[can.Message]) -> tuple[int, int]:
        """Send each request, paced, draining the bus in between; (sent, failed)."""
        sent = failed = 0
        for frame in frames:
            if self.stop.is_set():
                break
            for attempt in range(SEND_RETRIES + 1):
                try:
                    self.bus.send(frame, timeout=0.01)
                    self.tally.sent(frame)      # recv runs on this thread: no echo comes before this
                    sent += 1
                    break
                except (can.CanError, OSError) as exc:
                    self.last_error = f"send: {type(exc).__name__}: {exc}"[:200]
                    if attempt == SEND_RETRIES:
                        failed += 1
                    else:
                        self.until(time.monotonic() + 0.01)
            self.until(time.monotonic() + SEND_GAP_S)
        return sent, failed


def scan_bus(bus: can.BusABC, duration: float, active: bool, stop: threading.Event | None = None) -> dict[str, Any]:
    """Listen on ``bus`` for ``duration`` s (asking half way through with ``active``) or until
    ``stop`` is set: the report of what was heard."""
    tally = scanlib.Tally()
    listener = Listener(bus, tally, stop)
    start = time.monotonic()
    end = start + duration
    probes_info: dict[str, Any] | None = None
    if active:
        listener.until(start + duration / 2)
        probes = scanlib.plan_probes(tally)
        tally.probed_canopen |= probes.canopen
        tally.probed_odrive |= probes.odrive
        sent, failed = listener.send(probes.frames)
        probes_info = {"sent": sent, "failed": failed, "skipped": probes.skipped}
        end = max(end, time.monotonic() + min(0.2, duration / 2))   # the last request gets its answer time
    listener.until(end)
    report = tally.report(time.monotonic() - start)
    report["receive_errors"] = listener.receive_errors
    if listener.last_error:
        report["last_error"] = listener.last_error
    if probes_info is not None:
        report["probes"] = probes_info
    return report


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[list[str]]:
    """Ctrl-C (SIGINT, SIGTERM, SIGHUP) ends the listening early and prints what was heard; the
    handlers before are restored after (the main thread only: signals go there)."""
    why: list[str] = []
    if threading.current_thread() is not threading.main_thread():
        yield why
        return

    def handler(signum: int, _frame: object) -> None:
        why.append(signal.Signals(signum).name)
        stop.set()
    sigs = [getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n)]
    old = {sig: signal.signal(sig, handler) for sig in sigs}
    try:
        yield why
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def cmd_scan(args: argparse.Namespace) -> int:
    buses = bus_args(args)
    results = []
    stop = threading.Event()
    with _stop_on_signals(stop) as why:
        for name, a in buses:
            if stop.is_set():
                break
            bus = open_bus(a)
            try:
                report = scan_bus(bus, args.duration, args.active, stop)
            finally:
                bus.shutdown()
            if why:
                report["interrupted"] = why[0]
            results.append({"bus": name, "args": {k: v for k, v in a.items()
                                                  if isinstance(v, (str, int, float, bool))}, **report})
    if args.json:
        print(json.dumps(results if args.config else results[0], indent=2))
    else:
        for r in results:
            print_report(r, sys.stdout)
    return EXIT_OK if any(r["frames"] for r in results) else EXIT_FAULT


def _node_rows(nodes: list[dict]) -> list[list[str]]:
    rows = []
    for n in nodes:
        hz = f"{n['heartbeat_hz']:.3g} Hz" if n.get("heartbeat_hz") else "-"
        if n["protocol"] == "canopen":
            state = n["state"] or "no heartbeat"
            if n.get("boot_up_seen"):
                state += " (boot-up seen)"
            detail = ""
            if n.get("device_type"):
                detail = f"device type {n['device_type']} (CiA {n['profile']})"
            elif "device_type" in n:
                detail = "answers SDO (segmented upload of 0x1000)"
            elif "sdo_abort" in n:
                detail = f"answers SDO: abort {n['sdo_abort']}"
            rows.append(["CANopen", str(n["node_id"]), state, "", hz, detail])
        else:
            err = ", ".join(n.get("errors") or []) or ("none" if n.get("axis_state") else "")
            parts = []
            if n.get("axis_state"):
                parts.append(f"procedure {n['procedure_result']}" + (", trajectory done" if n["trajectory_done"]
                                                                       else ""))
            if "version" in n:
                v = n["version"]
                parts.append(f"fw {v['fw']}{' unreleased' if v['unreleased'] else ''}, hw {v['hw']}")
            rows.append(["ODrive", str(n["node_id"]), n.get("axis_state") or "no heartbeat", err, hz,
                         "; ".join(parts)])
    return rows


def print_report(r: dict[str, Any], out: TextIO) -> None:
    from bowdend.textfmt import table
    lines = [f"bus {r['bus']}: {r['frames']} frames in {r['window_s']:.2f} s"
             + (f", {r['error_frames']} error frames" if r["error_frames"] else "")
             + (f", {r['receive_errors']} receive errors ({r.get('last_error')})" if r["receive_errors"] else "")
             + (f" (stopped early by {r['interrupted']})" if r.get("interrupted") else "")]
    if not r["frames"]:
        hint = " (a virtual bus is heard only inside one process)" if r["args"].get("interface") == "virtual" else ""
        lines.append(f"  nothing heard{hint}")
    if r["nodes"]:
        lines.append("nodes")
        lines += table(["protocol", "node", "state", "error", "heartbeat", "detail"], _node_rows(r["nodes"]))
    if r["ids"]:
        lines.append("ids")
        shown = r["ids"]
        if len(shown) > MAX_ID_ROWS:
            busiest = sorted(shown, key=lambda i: -i["frames"])[:MAX_ID_ROWS]
            shown = [i for i in shown if i in busiest]
        rows = [[i["id"], str(i["frames"]) + (f" ({i['rtr']} RTR)" if i["rtr"] else ""), f"{i['hz']:.3g} Hz",
                 str(i["dlc"]), i["owner"] or "unknown"] for i in shown]
        lines += table(["id", "frames", "rate", "dlc", "from"], rows)
        if len(shown) < len(r["ids"]):
            lines.append(f"  and {len(r['ids']) - len(shown)} more ids, fewer frames each (--json lists every one)")
    if r["untracked_frames"]:
        lines.append(f"  and {r['untracked_frames']} frames of more 29-bit ids than the {scanlib.MAX_EXTENDED} tracked")
    p = r.get("probes")
    if p is not None:
        lines.append(f"active: {p['sent']} requests sent, {p['failed']} failed"
                     + (f", {len(p['skipped'])} not sent:" if p["skipped"] else ""))
        lines += [f"  {s}" for s in p["skipped"]]
    print("\n".join(lines), file=out)
