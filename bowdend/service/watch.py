"""`bowdend status --watch`: a terminal dashboard of the running daemon (rich).

Why over the control socket and not the live WebSocket: it needs nothing but the unix
socket `bowdend status` already uses (no network, no viewer), and the daemon answers a
status request from a cached snapshot taken in the loop's idle window, so polling a
few times a second does not disturb the ticks (see control_socket.ControlServer).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from bowdend.service.control_socket import NotRunning, request
from bowdend.errors import DaemonError
from bowdend.extras import require
from bowdend.textfmt import delay_line, estimate_cells, micros, preview_cell
from bowdend.textfmt import number as _f

DEFAULT_INTERVAL_S = 0.25
NEEDS = ("rich", "watch", "status --watch")     # module, extra, what (bowdend.extras)




def render(reply: dict | None, *, error: str | None = None, source: str = ""):
    """The dashboard for one status reply (a rich Table); `error` when the last poll failed."""
    Table = require("rich.table", *NEEDS[1:]).Table
    st = (reply or {}).get("status", {})
    table = Table(title=f"bowdend {source}".strip(), show_header=False, box=None, pad_edge=False)
    table.add_column("key", style="bold")
    table.add_column("value")
    state = st.get("state", "unknown")
    style = {"running": "green", "stopped": "yellow"}.get(state, "cyan")
    if st.get("fault"):
        style = "red"
    table.add_row("state", f"[{style}]{state}[/] (pid {(reply or {}).get('pid')}, "
                           f"up {_f(st.get('uptime_s'), '.1f', ' s')})")
    table.add_row("ticks", f"{st.get('ticks')} ({st.get('running_ticks')} tracking)")
    rate = st.get("rate_hz")
    table.add_row("rate", _f(rate, '.1f', ' Hz') if rate is not None else "n/a")
    missed = st.get("missed")
    table.add_row("missed deadlines", f"[{'red' if missed else 'green'}]{missed}[/]")
    table.add_row("step time", f"p50 {micros(st.get('step_ns_p50'))}  p99 {micros(st.get('step_ns_p99'))}")
    axes = st.get("axes") if isinstance(st.get("axes"), list) else None
    if axes:
        for a in axes:          # one row per axis: the faulting one in red
            cells = "  ".join([f"RMSE 10 s {_f(a.get('rmse_10s'), '.3e')}", "m={}  c_r={}  c_l={}".format(
                *estimate_cells(a)), preview_cell(a.get("delay")), str(a.get("reference") or "")])
            table.add_row(f"axis {a.get('name')}", f"[red]{cells}  FAULT[/]" if a.get("fault") else cells)
    else:
        table.add_row("estimates", f"m={_f(st.get('m'), '.4f')}  c_r={_f(st.get('c_r'), '+.4f')}  "
                                   f"c_l={_f(st.get('c_l'), '+.4f')} rad")
        line = delay_line(st.get("delay"))
        if line is not None:
            table.add_row("preview", line.split(None, 1)[1])
        table.add_row("RMSE last 10 s", _f(st.get("rmse_10s"), ".3e", " rad"))
    table.add_row("faults", f"[red]{st['fault']}[/]" if st.get("fault") else "none")
    if error:
        table.add_row("poll", f"[red]{error}[/]")
    return table


class _Rate:
    """Tick rate from successive replies (ticks / uptime between two polls)."""

    def __init__(self) -> None:
        self.prev: tuple[float, int] | None = None

    def update(self, st: dict) -> None:
        up, ticks = st.get("uptime_s"), st.get("ticks")
        if up is None or ticks is None:
            return
        if "rate_hz" not in st and self.prev is not None and up > self.prev[0]:
            st["rate_hz"] = (ticks - self.prev[1]) / (up - self.prev[0])
        self.prev = (up, ticks)


def watch(sock: str | Path, *, interval: float = DEFAULT_INTERVAL_S, timeout: float = 2.0,
          count: int | None = None, console=None,
          poll: Callable[..., dict] = request) -> int:
    """Refresh the dashboard every `interval` s until Ctrl-C, the daemon stops, or
    `count` polls. Returns the number of successful polls. A failed poll is shown and
    retried; a daemon that is gone ends the watch (NotRunning propagates if it never ran)."""
    Live = require("rich.live", *NEEDS[1:]).Live
    rate = _Rate()
    ok = 0
    polls = 0
    # the first poll before drawing: nothing running is an error message, not an empty table
    first: dict | None = poll(sock, {"cmd": "status"}, timeout=timeout)
    reply: dict | None = None
    with Live(render(first, source=str(sock)), console=console, refresh_per_second=max(1, int(1 / interval)),
              transient=False) as live:
        try:
            while count is None or polls < count:
                polls += 1
                error = None
                try:
                    reply, first = (first or poll(sock, {"cmd": "status"}, timeout=timeout)), None
                    if not reply.get("ok"):
                        error = f"status failed: {reply.get('error')}"
                    else:
                        ok += 1
                        rate.update(reply.get("status", {}))
                except NotRunning:
                    if reply is None:
                        raise
                    live.update(render(reply, error="daemon gone", source=str(sock)))
                    break
                except DaemonError as exc:
                    error = str(exc)
                live.update(render(reply, error=error, source=str(sock)))
                if reply and reply.get("status", {}).get("state") == "stopped":
                    break
                if count is None or polls < count:
                    time.sleep(interval)
        except KeyboardInterrupt:
            pass
    return ok
