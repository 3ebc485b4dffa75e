"""The tension input: the DBC sensor adapter, its config, the feedforward in the pure
step, and the /bowdend/tension record codec.

Golden bytes: CABLE_TENSION in tests/data/bowden_rig.dbc is ``Tension : 0|16@1-
(0.01,0)`` (signed 16-bit little-endian, 0.01 N per unit) and ``TensionStatus :
16|8@1+``; so 12.34 N is raw 1234 = 0x04D2 → ``d2 04``, −1.5 N is raw −150 = 0xFF6A →
``6a ff``, status 1 ("Overload") → ``01``. Worked by hand from the DBC definition.
"""

from __future__ import annotations

import math
from pathlib import Path

import can
import pytest

from bowdend.runtime import build, bustopo
from bowdend import config
from bowdend.control import adaptive as ad
from bowdend.drivers import dbc
from bowdend.drivers.errors import MalformedFrame
from bowdend.drivers.sim.dbc_node import SimDbcSensor
from bowdend.errors import ConfigError
from bowdend.log import schema

RIG = str(Path(__file__).resolve().parents[1] / "data" / "bowden_rig.dbc")
SETTINGS = dbc.DbcSensorSettings(dbc=RIG, message="CABLE_TENSION", signal="Tension", fault_signal="TensionStatus")
TENSION = (f"tension={{protocol: dbc, dbc: {RIG}, message: CABLE_TENSION, signal: Tension, "
           "fault_signal: TensionStatus}")


def frame(data: bytes, *, rtr: bool = False) -> can.Message:
    return can.Message(arbitration_id=0x140, data=data, is_extended_id=False, is_remote_frame=rtr, dlc=len(data))


def test_sensor_decodes_the_golden_frames():
    s = dbc.DbcSensor(1.0, 0.0, SETTINGS)
    assert s.rx_ids == {0x140} and s.value is None and s.samples == 0
    s.on_frame(frame(bytes.fromhex("d20400")))
    assert s.value == pytest.approx(12.34) and s.samples == 1 and s.fault() is None
    s.on_frame(frame(bytes.fromhex("6aff01")))
    assert s.value == pytest.approx(-1.5)
    assert s.fault() == "dbc sensor CABLE_TENSION: TensionStatus = Overload"


def test_sensor_scale_and_offset_make_si():
    s = dbc.DbcSensor(9.80665, -2.0, SETTINGS)          # a sensor reporting kgf, with a tare
    s.on_frame(frame(bytes.fromhex("d20400")))
    assert s.value == pytest.approx(12.34 * 9.80665 - 2.0)


def test_simulated_sensor_sends_the_same_bytes_and_saturates():
    sim = SimDbcSensor(1.0, 0.0, SETTINGS)
    assert bytes(sim.sample(12.34)[0].data) == bytes.fromhex("d20400")
    sim.inject_fault(1)
    assert bytes(sim.sample(-1.5)[0].data) == bytes.fromhex("6aff01")
    sim.inject_fault(0)
    s = dbc.DbcSensor(1.0, 0.0, SETTINGS)
    s.on_frame(sim.sample(1e6)[0])
    assert s.value == pytest.approx(300.0)               # the DBC's range: a real cell saturates


@pytest.mark.parametrize("data,rtr", [(b"\xd2", False), (b"", True)])
def test_short_or_rtr_tension_frame_is_malformed(data, rtr):
    s = dbc.DbcSensor(1.0, 0.0, SETTINGS)
    with pytest.raises(MalformedFrame):
        s.on_frame(frame(data, rtr=rtr))
    assert s.samples == 0


def test_config_builds_the_sensor_and_counts_it_in_the_bus_load():
    cfg = config.override(config.load(None), [TENSION, "controller.tension_gain=0.001"])
    sensor = build.tension(cfg)
    assert isinstance(sensor, dbc.DbcSensor) and cfg.controller.tension_gain == 0.001
    without = config.load(None)
    assert build.tension(without) is None
    fps = [bustopo.load(bustopo.plan(c)[0], c)[1] for c in (cfg, without)]
    assert fps[0] == fps[1] + 1000     # one more frame per tick


@pytest.mark.parametrize("overrides,key,text", [
    (["controller.tension_gain=0.001"], "controller.tension_gain", "needs a tension sensor"),
    ([TENSION, "controller.tension_gain=0.001", "controller.mode=bouc-wen"], "controller.tension_gain",
     "not 'bouc-wen'"),
    ([TENSION.replace("signal: Tension", "signl: Tension")], "tension.signl", "did you mean 'signal'"),
    ([TENSION.replace("CABLE_TENSION", "CABLE_TENSON")], "tension", "not a message of the DBC"),
    (["tension={message: CABLE_TENSION}"], "tension.message", "set tension.protocol"),
    ([TENSION, "tension.newton_per_unit=0"], "tension.newton_per_unit", "must not be 0"),
])
def test_bad_tension_config_names_the_key(overrides, key, text):
    with pytest.raises(ConfigError) as e:
        config.override(config.load(None), overrides)
    assert key in str(e.value) and text in str(e.value)


def _params(gain: float, **kw) -> ad.ControllerParams:
    base = dict(mode=ad.Mode.FIXED, kappa=100.0, gamma=0.1, gamma_m=1.0, sigma0=0.1, m0_norm=10.0, m_min=0.1,
                m_max=10.0, initial=(0.05, 1.0, -0.05), delay_ticks=2, max_step=math.inf, tension_gain=gain)
    base.update(kw)
    return ad.ControllerParams(**base)


def test_feedforward_adds_gain_times_tension_before_the_limits():
    inp = ad.ControllerInput(0.0, 0.1, 1.0, 0.0, True, 20.0)
    _, off = ad.step(_params(0.0), ad.initial_state(_params(0.0), 0.0), inp)
    _, on = ad.step(_params(0.002), ad.initial_state(_params(0.002), 0.0), inp)
    assert on.command == pytest.approx(off.command + 0.002 * 20.0)
    # the motor position limit still holds with the feedforward on
    lim = _params(0.002, command_hi=off.command + 0.01)
    _, clamped = ad.step(lim, ad.initial_state(lim, 0.0), inp)
    assert clamped.command == pytest.approx(off.command + 0.01) and clamped.flags & ad.LIMITED


def test_tension_record_round_trips():
    rec = schema.TensionRecord(7, 123_456_789, -3.25)
    data = schema.encode_tension(rec)
    assert data[:4] == schema.CDR_HEADER and len(data) == 4 + schema.TENSION_DTYPE.itemsize
    assert schema.decode_tension(data) == rec
    assert schema.parse_schema_fields(schema.TENSION_SCHEMA_TEXT) == schema.TENSION_FIELDS
