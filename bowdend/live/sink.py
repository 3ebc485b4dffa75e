"""Live view: the tick records, decimated, served to Foxglove over its WebSocket protocol.

Why a server process and no thread: the 1 kHz loop must never wait for a viewer. The
loop calls :meth:`LiveSink.write` once per tick, after the command is sent; it compares
the record's deadline with the last one published and, once per ``1/live.rate_hz``
(default 100 Hz), CDR-encodes the record and writes it to the non-blocking pipe of a
server process (:mod:`bowdend.live.server`), a few µs on the loop thread and never a
wait. The ``foxglove-sdk`` server lives in that process because the SDK holds the GIL
~100 µs per message once a client subscribes; a publisher *thread* here cost the loop its
GIL share too (bench_live: p99 step_ns 164 → 251 µs with nobody connected). The server
queues per client and drops the oldest message for a client that does not read
(``message_backlog_size``); a full pipe drops the frame. So a slow, absent or stalled
viewer costs ticks nothing: records not published are counted as dropped, never queued.

Why the same topic, schema name and bytes as the MCAP log (:mod:`bowdend.log.schema`):
a Foxglove layout built on a live session then opens a recorded file unchanged, and a
test can match live messages to the log of the same run by ``tick``.

Why setpoints come in through the same child (``accept_setpoints``): Foxglove's Publish
panel needs the server it is connected to to accept client publishing; the child filters
and caps those messages (:mod:`bowdend.live.intake`) and writes each as a line on its
stdout. A reader thread here moves them into a bounded deque, and the loop takes them
with :meth:`LiveSink.poll_setpoints`, which decodes them like UDP datagrams
(``bowdend.stream.wire``), so they pass the stream's bounds like any other setpoint.

Why one channel per axis: with several axes the daemon hands each axis's record to
:meth:`LiveSink.write_axis` (axis 0 to :meth:`write`), and each goes out, decimated on its own
grid, on that axis's channel ``/bowdend/<name>/tick`` as the log names it; a one-axis config
keeps ``/bowdend/tick``. Foxglove setpoints then come per axis too (``/bowdend/<name>/setpoint``,
:func:`bowdend.live.intake.topic`), each to its axis's stream.

Why loopback by default: the Foxglove WebSocket protocol has no authentication, so
anyone who can reach the port sees the rig. Another host must be asked for explicitly
(``live.host``) and is logged as a warning.
"""

from __future__ import annotations

import collections
import ipaddress
import os
import socket
import subprocess
import threading
import time

from bowdend import child, events, extras
from bowdend.live import intake
from bowdend.live.server import MAX_CHANNELS, header
from bowdend.log import schema

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765

# Per-client outgoing buffer in the SDK server: ~1 s at the default rate. A client that
# stops reading loses its oldest messages beyond this; memory stays bounded.
BACKLOG = 128
START_TIMEOUT_S = 20.0     # the server process imports the SDK and binds
NEEDS = ("foxglove", "live", "the live view (run --live, live.enabled, live.accept_setpoints)")
# Setpoints read from the server process, waiting for the loop: 1/4 s at the default cap of
# 2 per tick at 1 kHz. A loop that does not poll loses the oldest (counted), memory bounded.
SETPOINT_QUEUE = 512


def tick_topic(name: str, multi: bool) -> str:
    """The live (and logged) tick channel of one axis: /bowdend/tick for a one-axis config."""
    return f"/bowdend/{name}/tick" if multi else schema.TOPIC


def is_loopback(host: str) -> bool:
    """True when `host` only accepts connections from this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        try:    # a name: loopback only if every address it resolves to is
            infos = socket.getaddrinfo(host, None)
        except OSError:
            return False
        return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


class LiveSink:
    """A TickRecord sink for ``Daemon(sinks=[...])`` that serves the latest record to
    Foxglove clients at ``rate_hz``. ``port=0`` picks a free port (see :attr:`port`)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, rate_hz: float = 100.0,
                 *, name: str = "bowdend", accept_setpoints: bool = False,
                 setpoint_max_hz: float = 2000.0, axes: list[str] | None = None) -> None:
        """``axes``: the axis names of a config with several (one channel each); None: one axis."""
        if not rate_hz > 0:
            raise ValueError("rate_hz must be > 0")
        if accept_setpoints and not setpoint_max_hz > 0:
            raise ValueError("setpoint_max_hz must be > 0")
        if axes is not None and not 0 < len(axes) <= MAX_CHANNELS:
            raise ValueError(f"1 to {MAX_CHANNELS} axes")
        multi = axes is not None
        names = list(axes) if multi else ["axis0"]
        self.topics = [tick_topic(n, multi) for n in names]
        self.setpoint_topics = [intake.topic(n, multi) for n in names]
        self.host = host
        self.requested_port = port
        self.rate_hz = float(rate_hz)
        self.name = name
        self.written = 0          # records offered by the loop
        self.published = 0        # records handed to the server process
        self._period_ns = round(1e9 / self.rate_hz)
        self._next_ns: list[int | None] = [None] * len(names)   # per axis: when its next record goes out
        self._proc: subprocess.Popen | None = None
        self._fd: int | None = None
        self.pipe_full = 0        # frames dropped because the server process was behind
        self._clock_offset_ns = 0
        self.port: int | None = None
        # Foxglove setpoints (accept_setpoints): the loop's counters, then the child's
        self.accept_setpoints = bool(accept_setpoints)
        self.setpoint_max_hz = float(setpoint_max_hz)
        self.setpoints_received = 0       # messages the server process forwarded
        self.setpoints_dropped = 0        # lost to a full queue (the loop did not poll)
        self.setpoints_last_malformed: str | None = None
        self._decode_malformed = [0] * len(names)
        self._bad_lines = 0
        self._child_counts = dict.fromkeys(intake.COUNTERS, 0)
        self._setpoints: list[collections.deque[bytes]] = [collections.deque() for _ in names]
        self._seq = [0] * len(names)
        self._reader: threading.Thread | None = None
        self._wire = None

    # --- loop thread ------------------------------------------------------------------

    def write(self, rec: schema.TickRecord) -> None:
        """Called by the loop every tick with axis 0's record: one record per 1/rate_hz goes
        to the server process (a non-blocking pipe write), the rest are dropped. Never blocks."""
        self.write_axis(0, rec)

    def write_axis(self, i: int, rec: schema.TickRecord) -> None:
        """Axis ``i``'s record, as :meth:`write` (each axis decimated on its own grid); an axis
        this sink has no channel for is dropped. Never blocks, never raises."""
        self.written += 1
        nexts = self._next_ns
        if not 0 <= i < len(nexts):
            return
        t = rec[1]
        nxt = nexts[i]
        if nxt is not None and t < nxt:
            return
        # on the grid of the first record; after a gap, from now (no burst to catch up)
        nexts[i] = t + self._period_ns if nxt is None or t - nxt >= self._period_ns else nxt + self._period_ns
        if i:
            self._publish(rec, i)
        else:
            self._publish(rec)

    def poll_setpoints(self, max_n: int = 64, axis: int = 0) -> list:
        """Up to ``max_n`` Foxglove setpoints (``bowdend.stream.wire.Setpoint``) in arrival
        order. Never blocks, never raises: a message that does not decode is counted in
        :attr:`setpoints_malformed`. A message without ``"seq"`` gets this sink's own count
        of messages taken (from 0, per axis), so a lost one shows as a gap as on the UDP
        stream. ``axis``: whose topic they came on (several axes)."""
        if not 0 <= axis < len(self._setpoints):
            return []
        queue = self._setpoints[axis]
        if not queue:
            return []
        wire = self._wire
        out = []
        while queue and len(out) < max_n:
            data = queue.popleft()
            seq = self._seq[axis]
            self._seq[axis] = (seq + 1) & 0xFFFFFFFF
            try:
                out.append(wire.decode(data, seq=seq))
            except ValueError as exc:           # wire.Malformed is a ValueError
                self._decode_malformed[axis] += 1
                self.setpoints_last_malformed = str(exc) or type(exc).__name__
            except Exception as exc:  # noqa: BLE001 - network input must never stop the loop
                self._decode_malformed[axis] += 1
                self.setpoints_last_malformed = f"{type(exc).__name__}: {exc}"
        return out

    @property
    def setpoints_malformed(self) -> int:
        """Messages that are no setpoint: not decodable by the wire rules, or over
        ``intake.MAX_MESSAGE`` bytes (refused in the server process)."""
        return sum(self._decode_malformed) + self._child_counts["oversize"] + self._bad_lines

    def malformed_for(self, axis: int) -> int:
        """Axis ``axis``'s share of :attr:`setpoints_malformed`: what did not decode on its
        topic; axis 0 also carries what the server process refused before knowing the axis
        (oversize messages, unreadable lines)."""
        if not 0 <= axis < len(self._decode_malformed):
            return 0
        own = self._decode_malformed[axis]
        return own + (self._child_counts["oversize"] + self._bad_lines if axis == 0 else 0)

    @property
    def setpoints_ignored(self) -> int:
        """Client messages on any other topic or encoding than /bowdend/setpoint, json."""
        return self._child_counts["ignored"]

    @property
    def setpoints_limited(self) -> int:
        """Client messages over the rate cap (``setpoint_max_hz``), refused in the server process."""
        return self._child_counts["limited"]

    def _read_setpoints(self, stream) -> None:
        """Reader thread: the server process's lines until EOF (it ended)."""
        queues = self._setpoints
        for line in iter(stream.readline, b""):
            kind, value = intake.parse_line(line)
            if kind == "spa" and value[0] >= len(queues):
                kind = "?"                      # an axis this sink does not have
            if kind in ("sp", "spa"):
                axis, payload = (0, value) if kind == "sp" else value
                queue = queues[axis]
                if len(queue) >= SETPOINT_QUEUE:
                    queue.popleft()
                    self.setpoints_dropped += 1
                queue.append(payload)
                self.setpoints_received += 1
            elif kind == "stats":
                self._child_counts = value
            else:
                self._bad_lines += 1

    # --- lifecycle --------------------------------------------------------------------

    def start(self) -> LiveSink:
        """Start the server process; raises OSError if the port is taken, UsageError (naming
        ``bowdend[live]``) if the Foxglove SDK is not installed: checked here, not in the child."""
        extras.check(*NEEDS)
        log = events.get()
        if not is_loopback(self.host):
            log.warning("live_nonlocal_bind", host=self.host, port=self.requested_port,
                        note="the Foxglove WebSocket protocol has no authentication: "
                             "anyone who can reach this port sees the rig")
        args = ["--host", self.host, "--port", str(self.requested_port), "--name", self.name, "--backlog", str(BACKLOG)]
        if self.topics != [schema.TOPIC]:
            for t in self.topics:
                args += ["--topic", t]
        if self.accept_setpoints:
            from bowdend.stream import wire     # before the child: a missing decoder fails here
            self._wire = wire
            args += ["--accept-setpoints", repr(self.setpoint_max_hz)]
            if self.setpoint_topics != [intake.TOPIC]:
                for t in self.setpoint_topics:
                    args += ["--setpoint-topic", t]
        self._proc = proc = child.spawn("bowdend.live.server", *args)
        line = child.first_line(proc, START_TIMEOUT_S) or "no answer from the server process"
        if not line.startswith("ready "):
            self._reap()
            if line.startswith("error "):
                raise OSError(f"live view: {line[len('error '):]}")
            raise OSError(f"live view: cannot serve on {self.host}:{self.requested_port}: "
                          f"{line or 'the server process exited'}")
        self.port = int(line.split()[1])
        self._fd = proc.stdin.fileno()
        os.set_blocking(self._fd, False)        # a full pipe drops the frame, never waits
        # log_time like the MCAP writer: the monotonic t_ns shifted onto the wall clock
        self._clock_offset_ns = time.time_ns() - time.monotonic_ns()
        if self.accept_setpoints:
            self._reader = threading.Thread(target=self._read_setpoints, args=(proc.stdout,),
                                            name="live-setpoints", daemon=True)
            self._reader.start()
        log.info("live_start", host=self.host, port=self.port, rate_hz=self.rate_hz,
                 url=f"ws://{self.host}:{self.port}", pid=proc.pid,
                 accept_setpoints=self.accept_setpoints, topics=self.topics)
        return self

    def _reap(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None:
            child.reap(proc, 5.0)
            reader, self._reader = self._reader, None
            if reader is not None:
                reader.join(5.0)     # the child's exit is EOF on its stdout: the reader ends
            proc.stdout.close()

    def close(self) -> None:
        """Stop the server process (idempotent)."""
        self._fd = None
        if self._proc is not None:
            self._reap()            # EOF on its stdin ends the server
            events.get().info("live_stop", **self.stats())

    def __enter__(self) -> LiveSink:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def stats(self) -> dict[str, int]:
        """written: ticks offered; published: sent to the server; decimated: left out by design
        (live.rate_hz below the loop's); dropped: lost, frames a full pipe refused (the server
        process behind). With accept_setpoints also the setpoint counters (received, malformed,
        ignored, limited, dropped)."""
        written, published, lost = self.written, self.published, self.pipe_full
        out = {"written": written, "published": published, "decimated": max(0, written - published - lost),
               "dropped": lost}
        if self.accept_setpoints:
            out.update(setpoints_received=self.setpoints_received, setpoints_malformed=self.setpoints_malformed,
                       setpoints_ignored=self.setpoints_ignored, setpoints_limited=self.setpoints_limited,
                       setpoints_dropped=self.setpoints_dropped)
        return out

    @property
    def dropped(self) -> int:
        return self.stats()["dropped"]

    def _publish(self, rec: schema.TickRecord, channel: int = 0) -> None:
        if self._fd is None:
            return
        payload = schema.encode(rec)
        frame = header(len(payload), int(rec.t_ns) + self._clock_offset_ns, channel) + payload
        try:
            os.write(self._fd, frame)      # < PIPE_BUF: all of it or nothing
        except BlockingIOError:
            self.pipe_full += 1             # the server process is behind: drop this one
            return
        except OSError:                     # the server process died: stop offering
            self._fd = None
            events.get().warning("live_server_gone")
            return
        self.published += 1
