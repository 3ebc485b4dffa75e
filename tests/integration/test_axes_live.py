"""The live view of several axes (#19): one Foxglove channel per axis, /bowdend/<name>/tick,
each carrying only its axis's records, and a setpoint topic per axis whose messages reach
that axis only. A real server process and a WebSocket client on 127.0.0.1."""

from __future__ import annotations

import asyncio
import json
import struct
import time

import pytest

websockets = pytest.importorskip("websockets")
pytest.importorskip("foxglove")

from bowdend.live.sink import LiveSink  # noqa: E402
from bowdend.log import schema  # noqa: E402

from .test_live_setpoints import advertise, client_message, session, wait_for  # noqa: E402

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def _rec(tick: int, joint: float) -> schema.TickRecord:
    return schema.TickRecord(tick, time.monotonic_ns(), 0.1, 0.0, 0.1, 0.0, 0.1, 0.2, joint, 0.0, 1.0, 0.0, 0.0,
                             0, 1000, 0, 2)


async def _watch(port: int, topics: list[str], sink: LiveSink, seconds: float) -> tuple[dict, dict]:
    """Subscribe to ``topics``, feed the sink meanwhile, return ({topic: channel}, {topic: [records]})."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, max_size=None) as ws:
        channels: dict[str, dict] = {}
        while set(channels) != set(topics):
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        subs = {i + 1: channels[t] for i, t in enumerate(topics)}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sid, "channelId": ch["id"]} for sid, ch in subs.items()]}))
        await asyncio.sleep(0.3)
        got: dict[str, list] = {t: [] for t in topics}
        end = time.monotonic() + seconds
        tick = 0
        while time.monotonic() < end:
            tick += 1
            sink.write(_rec(tick, 1.0))            # axis 0: joint 1.0
            sink.write_axis(1, _rec(tick, 2.0))    # axis 1: joint 2.0
            try:
                msg = await asyncio.wait_for(ws.recv(), 0.002)
            except asyncio.TimeoutError:
                continue
            if isinstance(msg, bytes) and msg[0] == 0x01:
                sid, = struct.unpack_from("<I", msg, 1)
                got[subs[sid]["topic"]].append(schema.decode(msg[13:]))
        return channels, got


def test_each_axis_has_its_channel_with_its_records_only():
    with LiveSink(port=0, rate_hz=200, axes=["hip", "knee"]) as sink:
        channels, got = asyncio.run(_watch(sink.port, ["/bowdend/hip/tick", "/bowdend/knee/tick"], sink, 1.5))
    assert schema.TOPIC not in channels                 # several axes: no unnamed channel
    for t in got:
        assert channels[t]["schemaName"] == schema.SCHEMA_NAME and channels[t]["encoding"] == schema.MESSAGE_ENCODING
    hip, knee = got["/bowdend/hip/tick"], got["/bowdend/knee/tick"]
    assert len(hip) > 20 and len(knee) > 20, (len(hip), len(knee))
    assert {r.joint_position for r in hip} == {1.0} and {r.joint_position for r in knee} == {2.0}


def test_setpoints_published_on_one_axis_topic_reach_that_axis():
    async def script(ws):
        await ws.send(advertise((1, "/bowdend/hip/setpoint", "json"), (2, "/bowdend/knee/setpoint", "json"),
                                (3, "/bowdend/setpoint", "json")))
        await ws.send(client_message(2, b'{"position": -0.25}'))
        await ws.send(client_message(1, b'{"position": 0.5}'))
        await ws.send(client_message(2, b'{"position": -0.125}'))
        await ws.send(client_message(3, b'{"position": 9.0}'))        # no such topic with several axes

    with LiveSink(port=0, accept_setpoints=True, axes=["hip", "knee"]) as sink:
        _, seen = session(sink.port, script)
        wait_for(lambda: sink.setpoints_received == 3 and sink.setpoints_ignored == 1)
        hip, knee = sink.poll_setpoints(10, axis=0), sink.poll_setpoints(10, axis=1)
    assert [s.position for s in hip] == [0.5] and [s.position for s in knee] == [-0.25, -0.125]
    assert [s.seq for s in knee] == [0, 1]                 # each axis numbered on its own
    warnings = [m["message"] for m in seen if m["op"] == "status" and m["level"] == 1]
    assert any("/bowdend/hip/setpoint, /bowdend/knee/setpoint only" in w for w in warnings), seen


def test_live_sinks_of_a_config_of_several_axes(tmp_path):
    from bowdend import config
    from bowdend.commands import live_sinks
    from tests.support.net import free_udp_port
    ports = free_udp_port(), free_udp_port()
    p = tmp_path / "two.yaml"
    p.write_text("can: {interface: virtual, channel: h19-live}\nlive: {port: 0, accept_setpoints: true}\n"
                 "loop: {rate_hz: 500}\naxes:\n"
                 "  - {name: hip, motor: {protocol: odrive, node_id: 1}, joint: {protocol: cia406, node_id: 5},\n"
                 f"     reference: {{kind: stream, port: {ports[0]}}}}}\n"
                 "  - {name: knee, motor: {protocol: odrive, node_id: 2}, joint: {protocol: cia406, node_id: 6},\n"
                 f"     reference: {{kind: stream, port: {ports[1] if ports[1] != ports[0] else ports[0] + 1}}}}}\n")
    (sink,) = live_sinks(config.load(str(p)))
    try:
        assert sink.topics == ["/bowdend/hip/tick", "/bowdend/knee/tick"]
        assert sink.setpoint_max_hz == 2 * 2 * 500.0       # 2 per tick and axis
    finally:
        sink.close()
