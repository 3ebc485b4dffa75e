"""Setpoints published by Foxglove clients (a Publish panel, a script): the server child's
side, and the line protocol both sides of the pipe share.

Why a filter in the child: the Foxglove WebSocket protocol has no authentication, and the
SDK hands the listener every client channel whatever its topic or encoding (it does not
enforce ``supported_encodings``). So the child forwards only what can be a setpoint (topic
:data:`TOPIC`, encoding ``json``, at most :data:`MAX_MESSAGE` bytes, at most ``max_hz`` per
second), and everything else is counted, never passed on: a flooding or confused client
costs the daemon nothing beyond the cap. Decoding stays in the daemon
(``bowdend.stream.wire.decode``, the same rules as the UDP stream).

Child → parent lines on stdout, after ``ready <port>``:

    sp <base64 of the message payload>      one per forwarded message, in arrival order
    spa <i> <base64 of the payload>         the same for axis i > 0 of a config with several axes
    stats <JSON object of counters>         cumulative, sent when they changed (≤ 10 Hz) and at exit

Base64 because a Publish panel sends pretty-printed JSON (newlines in the payload).

With several axes each has its own topic, ``/bowdend/<name>/setpoint`` (:func:`topic`), and
a message goes to the stream of the axis whose topic it came on; the rate cap is one for all.
"""

from __future__ import annotations

import base64
import binascii
import json
import threading
import time
from typing import Any, TextIO

TOPIC = "/bowdend/setpoint"
ENCODING = "json"
MAX_MESSAGE = 512           # bytes, as bowdend.stream.wire.MAX_DATAGRAM: longer is malformed
STATS_PERIOD_S = 0.1
# The bucket holds this much time's worth of messages: a WebSocket over TCP delivers a
# sender's 1 kHz stream in clumps, which must not count as a flood.
BURST_S = 0.02
COUNTERS = ("forwarded", "ignored", "oversize", "limited")


def topic(name: str, multi: bool) -> str:
    """The setpoint topic of one axis: :data:`TOPIC` for a one-axis config, else /bowdend/<name>/setpoint."""
    return f"/bowdend/{name}/setpoint" if multi else TOPIC


def setpoint_line(payload: bytes, axis: int = 0) -> str:
    """The line that carries one client message for ``axis`` to the daemon."""
    b64 = base64.b64encode(payload).decode("ascii")
    return f"sp {b64}\n" if axis == 0 else f"spa {axis} {b64}\n"


def parse_line(line: bytes | str) -> tuple[str, Any]:
    """("sp", payload bytes) (axis 0), ("spa", (axis, payload bytes)), ("stats", dict) or
    ("?", the line) for anything else, including a line that does not parse: the reader
    counts it, never raises."""
    text = line.decode("ascii", errors="replace") if isinstance(line, bytes) else line
    kind, _, rest = text.strip().partition(" ")
    try:
        if kind == "sp":
            return "sp", base64.b64decode(rest, validate=True)
        if kind == "spa":
            index, _, b64 = rest.partition(" ")
            if index.isdigit() and 0 < int(index) < 1000:
                return "spa", (int(index), base64.b64decode(b64, validate=True))
        if kind == "stats":
            obj = json.loads(rest)
            if isinstance(obj, dict) and all(isinstance(obj.get(k), int) for k in COUNTERS):
                return "stats", {k: obj[k] for k in COUNTERS}
    except (binascii.Error, ValueError):
        pass
    return "?", text


class RateCap:
    """A token bucket: on average ``rate_hz`` messages per second, ``burst`` at once.
    Pure (the caller passes the time), so its arithmetic is tested on its own."""

    def __init__(self, rate_hz: float, burst: float) -> None:
        if not rate_hz > 0 or not burst >= 1:
            raise ValueError("rate_hz must be > 0 and burst >= 1")
        self.rate_hz = float(rate_hz)
        self.burst = float(burst)
        self._tokens = self.burst
        self._last: float | None = None

    def allow(self, now: float) -> bool:
        """True (and one token spent) if a message arriving at ``now`` (s) is within the cap."""
        if self._last is not None:
            self._tokens = min(self.burst, self._tokens + max(0.0, now - self._last) * self.rate_hz)
        self._last = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False


class SetpointIntake:
    """The ``foxglove.websocket.ServerListener`` of the server child when setpoints are
    accepted. Callbacks come on the SDK's threads; one lock orders the output lines."""

    def __init__(self, out: TextIO, max_hz: float, topics: list[str] | None = None) -> None:
        self.out = out
        self.topics = {t: i for i, t in enumerate(topics or [TOPIC])}     # topic -> axis index
        self.cap = RateCap(max_hz, max(1.0, max_hz * BURST_S))
        self.server: Any = None         # set once started: warnings go to the clients as status
        self.counts = dict.fromkeys(COUNTERS, 0)
        self._sent: dict[str, int] | None = None
        self._accepted: dict[tuple[int, int], int] = {}   # (client id, client channel id) -> axis
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None

    # --- ServerListener ---------------------------------------------------------------

    def on_client_advertise(self, client: Any, channel: Any) -> None:
        axis = self.topics.get(channel.topic)
        if axis is not None and channel.encoding == ENCODING:
            with self._lock:
                self._accepted[(client.id, channel.id)] = axis
            return
        if axis is not None:
            self._warn(f"bowdend: {channel.topic} takes encoding {ENCODING!r} only, not {channel.encoding!r}: ignored")
        else:
            self._warn(f"bowdend: client publishing is accepted on {', '.join(self.topics)} only; "
                       f"{channel.topic!r} ignored")

    def on_client_unadvertise(self, client: Any, client_channel_id: int) -> None:
        with self._lock:
            self._accepted.pop((client.id, client_channel_id), None)

    def on_message_data(self, client: Any, client_channel_id: int, data: bytes) -> None:
        with self._lock:
            axis = self._accepted.get((client.id, client_channel_id))
            if axis is None:
                self.counts["ignored"] += 1
            elif len(data) > MAX_MESSAGE:
                self.counts["oversize"] += 1
            elif not self.cap.allow(time.monotonic()):
                self.counts["limited"] += 1
            else:
                self.counts["forwarded"] += 1
                self._write(setpoint_line(bytes(data), axis))

    # --- stats ------------------------------------------------------------------------

    def flush_stats(self) -> None:
        """Write the counters if they changed since the last stats line."""
        with self._lock:
            if self.counts != self._sent:
                self._sent = dict(self.counts)
                self._write("stats " + json.dumps(self._sent, separators=(",", ":")) + "\n")

    def start(self) -> SetpointIntake:
        self._flusher = threading.Thread(target=self._flush_loop, name="setpoint-stats", daemon=True)
        self._flusher.start()
        return self

    def stop(self) -> None:
        """End the stats thread and send the final counters (after the server stopped)."""
        self._stop.set()
        if self._flusher is not None:
            self._flusher.join(1.0)
        self.flush_stats()

    def _flush_loop(self) -> None:
        while not self._stop.wait(STATS_PERIOD_S):
            self.flush_stats()

    def _write(self, text: str) -> None:
        try:
            self.out.write(text)
            self.out.flush()
        except (OSError, ValueError):   # the daemon is gone: stdin EOF ends us soon
            pass

    def _warn(self, message: str) -> None:
        server = self.server
        if server is None:
            return
        try:
            import foxglove
            server.publish_status(message, foxglove.StatusLevel.Warning)
        except Exception:  # noqa: BLE001 - a status is advice; never fail a callback for it
            pass
