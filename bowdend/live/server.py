"""The Foxglove server of the live view, in a process of its own.

Why a process: with a subscribed client, ``foxglove.Channel.log`` spends 90-130 µs
(p99 300-400 µs) per message inside the SDK, holding the GIL, so a server in the
daemon's process stalled the 1 kHz loop whenever a publish fell on a tick
(bench_live: p99 step_ns 194 → 402 µs with one reading client). Here the SDK has a
GIL of its own; the daemon only writes each decimated record's CDR bytes to our
stdin, a pipe it never waits on.

Protocol, parent → child on stdin: frames of ``<I q>`` (payload length, log_time ns)
then the payload; the length word's top byte is the channel's index in ``--topic`` (0, the
one channel of a one-axis config, leaves the word the plain length), the low 24 bits the
length (a tick record is 140 bytes). Child → parent on stdout: one line, ``ready <port>`` once bound or
``error <message>``. EOF on stdin (the daemon stopped or died) ends the child.

With ``--accept-setpoints MAX_HZ`` (live.accept_setpoints) the server also advertises
Foxglove's ``clientPublish`` capability (encoding json) and forwards client messages on
``/bowdend/setpoint`` (or each ``--setpoint-topic``: one per axis of a config with several),
at most MAX_HZ per second, as further stdout lines (:mod:`bowdend.live.intake`). Without it
no capability is advertised and a client's publishing is refused by the SDK, as before.

    python -m bowdend.live.server --host H --port P [--name N] [--backlog K] [--accept-setpoints MAX_HZ]
        [--topic T ...] [--setpoint-topic T ...]
"""

from __future__ import annotations

import argparse
import struct
import sys

from bowdend import child
from bowdend.log import schema

HEADER = struct.Struct("<Iq")
CHANNEL_SHIFT = 24             # the length word: channel index << 24 | payload length
MAX_CHANNELS = 1 << (32 - CHANNEL_SHIFT)


def header(size: int, log_time: int, channel: int = 0) -> bytes:
    """A frame's header: ``size`` payload bytes for ``channel`` (its index in --topic)."""
    return HEADER.pack(channel << CHANNEL_SHIFT | size, log_time)


def read_exact(stream, n: int) -> bytes | None:
    """``n`` bytes, or None at EOF (a partial frame at EOF counts as EOF)."""
    buf = b""
    while len(buf) < n:
        chunk = stream.read(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


def channel_frames(stream):
    """(channel index, log_time_ns, payload) for every frame until EOF."""
    mask = (1 << CHANNEL_SHIFT) - 1
    while True:
        head = read_exact(stream, HEADER.size)
        if head is None:
            return
        word, log_time = HEADER.unpack(head)
        payload = read_exact(stream, word & mask)
        if payload is None:
            return
        yield word >> CHANNEL_SHIFT, log_time, payload


def frames(stream):
    """(log_time_ns, payload) for every frame until EOF (of any channel)."""
    for _, log_time, payload in channel_frames(stream):
        yield log_time, payload


def serve(host: str, port: int, name: str, backlog: int, stdin, stdout,
          setpoint_max_hz: float | None = None, topics: list[str] | None = None,
          setpoint_topics: list[str] | None = None) -> int:
    try:
        import foxglove
    except ModuleNotFoundError:     # the parent checks first (LiveSink.start); said on the first line anyway
        from bowdend.extras import message
        stdout.write(f"error {message('foxglove', 'live', 'its server process')}\n")
        stdout.flush()
        return 2
    ctx = foxglove.Context()
    # Kept referenced: if the Python object is collected the SDK stops advertising it.
    channels = [foxglove.Channel(
        t, message_encoding=schema.MESSAGE_ENCODING, context=ctx,
        schema=foxglove.Schema(name=schema.SCHEMA_NAME, encoding=schema.SCHEMA_ENCODING,
                               data=schema.SCHEMA_TEXT.encode())) for t in (topics or [schema.TOPIC])]
    intake = None
    kw: dict = {}
    if setpoint_max_hz is not None:
        from foxglove.websocket import Capability

        from bowdend.live.intake import ENCODING, SetpointIntake
        intake = SetpointIntake(stdout, setpoint_max_hz, setpoint_topics)
        kw = {"capabilities": [Capability.ClientPublish], "supported_encodings": [ENCODING],
              "server_listener": intake}
    try:
        server = foxglove.start_server(name=name, host=host, port=port, context=ctx,
                                       message_backlog_size=backlog, **kw)
    except Exception as exc:  # noqa: BLE001 - the SDK raises its own type for a failed bind
        stdout.write(f"error cannot serve on {host}:{port}: {exc}\n")
        stdout.flush()
        return 2
    stdout.write(f"ready {server.port}\n")
    stdout.flush()
    if intake is not None:
        intake.server = server
        intake.start()
    try:
        for index, log_time, payload in channel_frames(stdin):
            channel = channels[index] if index < len(channels) else None
            if channel is not None and channel.has_sinks():
                channel.log(payload, log_time=log_time)
    finally:
        for channel in channels:
            channel.close()
        server.stop()
        if intake is not None:
            intake.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", required=True)
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--name", default="bowdend")
    ap.add_argument("--backlog", type=int, default=128)
    ap.add_argument("--accept-setpoints", type=float, default=None, metavar="MAX_HZ",
                    help="accept client publishing on /bowdend/setpoint, at most MAX_HZ messages/s")
    ap.add_argument("--topic", action="append", default=None, help="a tick channel (one per axis; default "
                    f"{schema.TOPIC}); a frame's channel index is its place in this list")
    ap.add_argument("--setpoint-topic", action="append", default=None,
                    help="with --accept-setpoints: the setpoint topic of each axis, in order")
    args = ap.parse_args(argv)
    if args.topic and len(args.topic) > MAX_CHANNELS:
        ap.error(f"at most {MAX_CHANNELS} --topic")
    if args.accept_setpoints is not None and not args.accept_setpoints > 0:
        ap.error("--accept-setpoints must be > 0")
    child.lower_priority()
    return serve(args.host, args.port, args.name, args.backlog, sys.stdin.buffer, sys.stdout,
                 args.accept_setpoints, args.topic, args.setpoint_topic)


if __name__ == "__main__":
    raise SystemExit(main())
