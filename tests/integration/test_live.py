"""The live view as Foxglove sees it: a real WebSocket client against the daemon on the
simulated rig, with the MCAP log of the same run as the ground truth.

Why these tests: the live sink is only useful if a viewer gets the very records we log
(same topic, schema, bytes), and only acceptable if a viewer can never slow the loop —
including one that connects and then stops reading.
"""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import threading

import numpy as np
import pytest

websockets = pytest.importorskip("websockets")
pytest.importorskip("foxglove")

from bowdend.live.sink import LiveSink  # noqa: E402
from bowdend.log import schema  # noqa: E402
from bowdend.log.reader import read_ticks  # noqa: E402
from bowdend.log.schema import Phase  # noqa: E402

from .conftest import make_cfg, run_with_rig  # noqa: E402

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
SUB_ID = 7


async def _subscribe(ws) -> dict:
    """Read until the server advertises /bowdend/tick, subscribe to it, return the channel."""
    while True:
        msg = await asyncio.wait_for(ws.recv(), timeout=10)
        if isinstance(msg, str):
            op = json.loads(msg)
            if op["op"] == "advertise":
                ch = next((c for c in op["channels"] if c["topic"] == schema.TOPIC), None)
                if ch is not None:
                    await ws.send(json.dumps({"op": "subscribe",
                                              "subscriptions": [{"id": SUB_ID, "channelId": ch["id"]}]}))
                    return ch


def _message_data(frame: bytes) -> tuple[int, int, bytes]:
    """Foxglove WebSocket binary messageData: op 0x01, u32 subscription id, u64 log time, payload."""
    assert frame[0] == 0x01, f"unexpected binary opcode {frame[0]}"
    sub, log_time = struct.unpack_from("<IQ", frame, 1)
    return sub, log_time, frame[13:]


class Client(threading.Thread):
    """A WebSocket client on its own event loop: subscribes, then either reads every
    frame (`read=True`) or never reads again (`read=False`, a stalled viewer)."""

    def __init__(self, port: int, *, read: bool) -> None:
        super().__init__(daemon=True)
        self.port, self.read = port, read
        self.subscribed = threading.Event()
        self.release = threading.Event()        # stalled client: start reading now
        self.channel: dict | None = None
        self.subprotocol: str | None = None
        self.frames: list[bytes] = []
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:    # surfaced by the test
            self.error = exc
        finally:
            self.subscribed.set()

    async def _main(self) -> None:
        kw = {}
        if not self.read:
            # a small receive window and queue, so not reading really backs up to the server
            sock = socket.create_connection(("127.0.0.1", self.port))
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            kw = {"sock": sock, "max_queue": 1}
        async with websockets.connect(f"ws://127.0.0.1:{self.port}", subprotocols=SUBPROTOCOLS,
                                      max_size=None, **kw) as ws:
            self.subprotocol = ws.subprotocol
            self.channel = await _subscribe(ws)
            self.subscribed.set()
            if not self.read:
                while not self.release.is_set():
                    await asyncio.sleep(0.05)
            try:
                while True:
                    msg = await asyncio.wait_for(ws.recv(), timeout=5 if self.read else 1)
                    if isinstance(msg, bytes):
                        self.frames.append(msg)
            except (websockets.ConnectionClosed, asyncio.TimeoutError):
                pass    # the server stopped (end of run), or a stalled client drained


def _start(client: Client) -> Client:
    client.start()
    assert client.subscribed.wait(15)
    assert client.error is None, client.error
    return client


def test_foxglove_client_receives_the_logged_records(tmp_path):
    log = tmp_path / "live.mcap"
    cfg = make_cfg()
    with LiveSink(port=0, rate_hz=100) as sink:
        client = _start(Client(sink.port, read=True))
        result, _ = run_with_rig(cfg, 1.5, log_path=log, sinks=[sink])
    client.join(15)
    assert not client.is_alive() and client.error is None, client.error
    assert result.exit_code == 0

    assert client.subprotocol in SUBPROTOCOLS
    ch = client.channel
    # the same names as the MCAP log, so a layout made live opens the recording too
    assert (ch["topic"], ch["schemaName"], ch["encoding"], ch["schemaEncoding"]) == \
        (schema.TOPIC, schema.SCHEMA_NAME, schema.MESSAGE_ENCODING, schema.SCHEMA_ENCODING)
    assert schema.parse_schema_fields(ch["schema"]) == schema.FIELDS

    t = read_ticks(log)
    ticks = t["tick"].astype(np.int64)
    live = []
    for frame in client.frames:
        sub, _, payload = _message_data(frame)
        assert sub == SUB_ID
        live.append((schema.decode(payload), payload))
    # decimated (100 Hz of 1 kHz), yet a 1.5 s run gives many; each is a logged tick, bit for bit
    assert len(live) >= 20
    assert len(live) < len(ticks)
    assert len({r.tick for r, _ in live}) == len(live)
    running = 0
    for rec, payload in live:
        i = int(np.searchsorted(ticks, rec.tick))
        assert i < len(ticks) and ticks[i] == rec.tick, f"tick {rec.tick} not in the log"
        # compared as bytes: start-up ticks carry NaN (no reference yet), and NaN != NaN
        row = np.array([tuple(t[name][i] for name in schema.FIELD_NAMES)], dtype=schema.DTYPE)
        assert payload == schema.CDR_HEADER + row.tobytes(), f"tick {rec.tick} differs from the log"
        running += rec.phase == Phase.RUNNING
    assert running >= 10          # the viewer saw the tracking, not just start-up
    stats = sink.stats()
    assert stats["written"] == len(ticks) and stats["decimated"] > 0      # 1 kHz to 100 Hz: by design, not lost


def test_stalled_client_does_not_stop_the_loop(tmp_path):
    """A viewer that subscribes and never reads: the run ends normally with every tick,
    and the server dropped for that client instead of holding the loop."""
    log = tmp_path / "stall.mcap"
    cfg = make_cfg()
    duration = 2.0
    with LiveSink(port=0, rate_hz=1000) as sink:      # every tick offered: the most pressure
        client = _start(Client(sink.port, read=False))
        # in a thread, so a sink that blocks on the stalled socket fails this test instead of hanging it
        out: list = []
        runner = threading.Thread(target=lambda: out.append(run_with_rig(cfg, duration, log_path=log,
                                                                         sinks=[sink])), daemon=True)
        runner.start()
        runner.join(duration + 60)
        assert out, "the run did not end: the loop is blocked behind the stalled viewer"
        result, _ = out[0]
        published = sink.published
        client.release.set()        # now drain what the server kept for it
        client.join(30)
    assert client.error is None, client.error
    assert result.exit_code == 0 and result.stop_reason == "duration elapsed"

    t = read_ticks(log)
    run_ticks = t["tick"][t["phase"] == Phase.RUNNING].astype(np.int64)
    # the full tracking time by deadline index (some deadlines may be skipped on a loaded machine)
    assert run_ticks[-1] - run_ticks[0] >= duration * cfg.loop.rate_hz - 1
    assert not t.truncated and sink.written == len(t)
    assert published > 0
    # the server kept for the stalled client at most what was published (the rest dropped once its
    # buffer was full; on a slow host fewer ticks are published and all may fit)
    assert len(client.frames) <= published


def test_run_live_on_a_taken_port_is_a_usage_error_before_the_bus(tmp_path):
    """`bowdend run --live` when the port is taken: exit 2 with the address, no run, no log
    (a live view the user asked for and cannot get is not silently dropped)."""
    import subprocess

    from .conftest import bowdend_cmd
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = subprocess.run(bowdend_cmd("run", "--live", "--duration", "1", "--log", str(tmp_path / "x.mcap"),
                                       "--set", "loop.priority=null", "--set", f"live.port={port}"),
                           capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    assert f"127.0.0.1:{port}" in p.stderr and "loop_start" not in p.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_live_drop_in_verifies_and_grants_only_loopback_inet(tmp_path):
    """AF_INET only when the live view is on: the unit lacks it, live.conf adds it (loopback)."""
    import configparser
    import shutil
    import subprocess

    from .conftest import REPO
    conf = configparser.ConfigParser(strict=False, interpolation=None)
    conf.optionxform = str
    conf.read(REPO / "systemd" / "drop-ins" / "live.conf")
    assert conf["Service"]["RestrictAddressFamilies"] == "AF_INET"
    assert conf["Service"]["IPAddressAllow"] == "localhost" and conf["Service"]["IPAddressDeny"] == "any"
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str
    unit.read(REPO / "systemd" / "bowdend.service")
    assert "AF_INET" not in unit["Service"]["RestrictAddressFamilies"].split()
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze not installed (apt-get install -y --no-install-recommends systemd)")
    shutil.copy(REPO / "systemd" / "bowdend.service", tmp_path / "bowdend.service")
    (tmp_path / "bowdend.service.d").mkdir()
    shutil.copy(REPO / "systemd" / "drop-ins" / "live.conf", tmp_path / "bowdend.service.d" / "live.conf")
    p = subprocess.run([tool, "verify", "--man=no", str(tmp_path / "bowdend.service")],
                       capture_output=True, text=True, timeout=120)
    ours = [line for line in p.stderr.splitlines() if str(tmp_path) in line or "bowdend.service" in line]
    assert p.returncode == 0 and not ours, p.stderr


def test_server_process_frames_round_trip_and_end_at_eof():
    import io

    from bowdend.live.server import HEADER, frames
    payloads = [b"a" * 10, b"", b"xyz" * 50]
    buf = b"".join(HEADER.pack(len(p), 1000 + i) + p for i, p in enumerate(payloads))
    got = list(frames(io.BytesIO(buf + HEADER.pack(5, 9)[:-1])))     # a torn frame at EOF ends it
    assert got == [(1000 + i, p) for i, p in enumerate(payloads)]


def test_server_process_goes_away_when_the_daemon_is_killed(tmp_path):
    """The Foxglove server is a child process: after a SIGKILL of its parent it sees EOF on
    its pipe and exits, so no orphan keeps the port (a restarted daemon can bind it again)."""
    import os
    import signal
    import subprocess
    import sys
    import time
    code = ("import sys, time\n"
            "from bowdend.live.sink import LiveSink\n"
            "s = LiveSink(port=0, rate_hz=100).start()\n"
            "print('PIDS', s._proc.pid, s.port, flush=True)\n"
            "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        line = ""
        while not line.startswith("PIDS"):          # the events log shares stdout
            line = parent.stdout.readline()
            assert line, "the parent ended before it started the live view"
        child_pid, port = (int(x) for x in line.split()[1:])
        assert child_pid != parent.pid
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass                                   # it serves
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                os.kill(child_pid, 0)
            except ProcessLookupError:
                break
            if open(f"/proc/{child_pid}/stat").read().split()[2] == "Z":
                break                              # exited, not yet reaped by init
            time.sleep(0.05)
        else:
            pytest.fail("the live server outlived its killed parent")
        with socket.socket() as s:                 # the port is free again
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", port))
    finally:
        if parent.poll() is None:
            parent.kill()


def test_write_decimates_on_the_records_own_clock_without_bursts():
    """One record per 1/rate_hz of tick time is published; after a gap the next goes at
    once and the grid restarts there (no catch-up burst). No thread, no server needed."""
    sink = LiveSink(port=0, rate_hz=100)          # not started: _publish only counts
    sent = []
    sink._publish = sent.append
    rec = schema.TickRecord(0, 0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 1.0, 0.01, -0.01, 100, 200, 0, 2)
    for k in range(1000):                         # 1 s of 1 kHz ticks
        sink.write(rec._replace(tick=k, t_ns=k * 1_000_000))
    assert [r.tick for r in sent] == list(range(0, 1000, 10))
    sent.clear()
    sink.write(rec._replace(tick=5000, t_ns=5_000_000_000))     # after a 4 s pause
    for k in range(5001, 5030):
        sink.write(rec._replace(tick=k, t_ns=k * 1_000_000))
    assert [r.tick for r in sent] == [5000, 5010, 5020]
    assert sink.written == 1030
