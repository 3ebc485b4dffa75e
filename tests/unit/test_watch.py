"""`bowdend status --watch` against a stand-in control socket: what it shows, and that it
ends by itself when the daemon stops or goes away (an operator leaves it open)."""

from __future__ import annotations

import io
import json
import socket
import threading

import pytest

pytest.importorskip("rich")
from rich.console import Console  # noqa: E402

from bowdend.service.control_socket import NotRunning  # noqa: E402
from bowdend.service.watch import watch  # noqa: E402


class FakeDaemon(threading.Thread):
    """Answers `status` lines on a unix socket like ControlServer, from a list of replies;
    after the last one it closes the socket (the daemon exited)."""

    def __init__(self, path, statuses):
        super().__init__(daemon=True)
        self.path, self.statuses = str(path), list(statuses)
        self.srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.srv.bind(self.path)
        self.srv.listen()

    def run(self):
        for st in self.statuses:
            conn, _ = self.srv.accept()
            with conn:
                conn.makefile("rb").readline()
                conn.sendall(json.dumps({"ok": True, "pid": 4242, "status": st}).encode() + b"\n")
        self.srv.close()
        import os
        os.unlink(self.path)


def _st(i, **kw):
    return {"state": "running", "uptime_s": 1.0 + i, "ticks": 1000 * (i + 1), "running_ticks": 900 + 1000 * i,
            "missed": 0, "step_ns_p50": 41000, "step_ns_p99": 87000, "m": 1.05, "c_r": 0.012, "c_l": -0.011,
            "rmse_10s": 3.2e-3, "fault": None, **kw}


def _console():
    return Console(file=io.StringIO(), width=100, force_terminal=False, color_system=None)


def test_watch_shows_the_status_and_the_rate(tmp_path):
    sock = tmp_path / "b.sock"
    FakeDaemon(sock, [_st(0), _st(1), _st(2)]).start()
    con = _console()
    assert watch(sock, interval=0.01, count=3, console=con) == 3
    out = con.file.getvalue()
    for word in ("running", "pid 4242", "3000", "missed deadlines", "p99 87.0 µs", "m=1.0500",
                 "c_l=-0.0110", "3.200e-03 rad", "1000.0 Hz"):
        assert word in out, word


def test_watch_ends_when_the_daemon_stops_or_goes(tmp_path):
    sock = tmp_path / "b.sock"
    FakeDaemon(sock, [_st(0), _st(1, state="stopped", fault="joint feedback lost")]).start()
    con = _console()
    assert watch(sock, interval=0.01, console=con) == 2       # no count: it ends on "stopped"
    out = con.file.getvalue()
    assert "stopped" in out and "joint feedback lost" in out

    sock2 = tmp_path / "c.sock"
    FakeDaemon(sock2, [_st(0)]).start()
    con = _console()
    assert watch(sock2, interval=0.01, console=con) == 1      # then the socket is gone
    assert "daemon gone" in con.file.getvalue()


def test_watch_with_nothing_running_says_so(tmp_path):
    with pytest.raises(NotRunning):
        watch(tmp_path / "none.sock", interval=0.01, count=2, console=_console())


def test_watch_and_status_show_the_preview_and_its_estimate(tmp_path):
    from bowdend.service.commands import format_status
    delay = {"preview_s": 0.0281, "estimated": True, "transport_ticks": 2, "drive_lag_s": 0.0199,
             "residual_lag_s": 0.0066}
    sock = tmp_path / "b.sock"
    FakeDaemon(sock, [_st(0, delay=delay)]).start()
    con = _console()
    assert watch(sock, interval=0.01, count=1, console=con) == 1
    out = con.file.getvalue()
    text = format_status({"ok": True, "pid": 1, "status": _st(0, delay=delay)})
    for shown in (out, text):
        assert "28.1 ms (auto)" in shown and "drive lag 19.9 ms" in shown and "residual +6.6 ms" in shown
    fixed = format_status({"ok": True, "pid": 1, "status": _st(0, delay={"preview_s": 0.012, "estimated": False})})
    assert "12.0 ms (controller.preview_s fixed)" in fixed
