"""The drive's own command watchdog, end to end on the simulated rig: bowdend configures
it over CAN, feeds it every tick, switches it off at a safe stop, and a host that goes
silent leaves a drive that stops by itself.

The rig serves on its own thread (as `bowdend sim` does), so its wall-clock watch runs.
Nothing here asserts timing: waits are bounded by generous deadlines only.
"""

from __future__ import annotations

import threading
import time

from bowdend.runtime import build
from bowdend.runtime.daemon import Daemon
from bowdend.drivers import odrive
from bowdend.drivers.sim.nodes import SIM_ENDPOINTS

from .conftest import make_cfg

IDS = (f"motor.watchdog_timeout_endpoint={SIM_ENDPOINTS[odrive.WATCHDOG_TIMEOUT_PATH]['id']}",
       f"motor.enable_watchdog_endpoint={SIM_ENDPOINTS[odrive.ENABLE_WATCHDOG_PATH]['id']}")
WATCHDOG = odrive.AxisError.WATCHDOG_TIMER_EXPIRED


class Rig:
    """A serving rig (thread) that outlives the daemons run against it."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.bus = build.open_bus(cfg)
        self.rig = build.sim_rig(cfg, self.bus)
        self.rig.start()

    def run(self, duration, during=None, cfg=None):
        cfg = cfg or self.cfg
        bus = build.open_bus(cfg)
        d = Daemon(cfg, bus, duration=duration)
        if during is not None:
            def wait_then(d=d):
                deadline = time.monotonic() + 60
                while d.result.running_ticks < 200 and d.phase.name != "DONE" and time.monotonic() < deadline:
                    time.sleep(0.01)
                during(d)
            threading.Thread(target=wait_then, daemon=True).start()
        try:
            return d, d.run()
        finally:
            bus.shutdown()

    def close(self):
        self.rig.stop()
        self.bus.shutdown()


def wait_for(cond, timeout=30.0):
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def test_configured_fed_and_switched_off_at_a_clean_stop():
    r = Rig(make_cfg(*IDS))
    try:
        d, res = r.run(1.0)
        m = r.rig.motor
        assert res.fault is None and res.drive_idle and res.running_ticks > 0
        assert m.sdo_writes[0] == (odrive.WATCHDOG_TIMEOUT_PATH, m.watchdog.timeout_s)
        assert abs(m.watchdog.timeout_s - 0.1) < 1e-6
        assert m.sdo_writes[1] == (odrive.ENABLE_WATCHDOG_PATH, True)
        assert m.sdo_writes[-1] == (odrive.ENABLE_WATCHDOG_PATH, False) and not m.watchdog_enabled
        assert m.watchdog.trips == 0 and m.axis_error == 0
    finally:
        r.close()


def test_a_silent_host_leaves_a_drive_that_stops_by_itself_then_a_new_run_clears_and_enables():
    # stop_timeout long: the daemon waits in STOPPING for the drive's IDLE, which only the
    # drive's own watchdog can bring, since every frame the host sends is dropped
    r = Rig(make_cfg(*IDS, "safety.stop_timeout=30"))
    try:
        def go_silent(d):
            for io in d.ios:
                io.send = lambda frames: None     # as if the process were gone: nothing reaches the bus
        d, res = r.run(30.0, during=go_silent)
        m = r.rig.motor
        assert m.watchdog.trips == 1 and m.watchdog.tripped_by == "wall"    # no SYNC came: the wall clock saw it
        assert m.axis_state == odrive.AxisState.IDLE and m.axis_error == WATCHDOG
        assert res.drive_idle, res                 # the host heard the drive's own heartbeat say IDLE
        assert "feedback stale" in res.fault or "WATCHDOG_TIMER_EXPIRED" in res.fault, res.fault
        assert m.watchdog_enabled                  # the switch-off never arrived: it stays armed
        # the operator starts a new run: the leftover WATCHDOG_TIMER_EXPIRED is cleared, the drive enabled
        d2, res2 = r.run(0.5)
        assert res2.fault is None and res2.running_ticks > 0 and d2.axis.motor.cleared_watchdog_error
        assert m.axis_error == 0 and not m.watchdog_enabled
    finally:
        r.close()


def test_commands_stopping_while_sync_goes_on_trips_on_sim_time_and_is_a_named_fault():
    r = Rig(make_cfg(*IDS))
    try:
        def stop_commanding(d):
            d.axis.motor.command_frames = lambda *a, **k: []
        d, res = r.run(30.0, during=stop_commanding)
        m = r.rig.motor
        assert m.watchdog.tripped_by == "sim"
        assert res.fault and "WATCHDOG_TIMER_EXPIRED" in res.fault, res.fault
        assert res.drive_idle
    finally:
        r.close()


def test_endpoint_ids_the_firmware_does_not_have_are_a_fault_before_enabling():
    r = Rig(make_cfg("motor.watchdog_timeout_endpoint=7", "motor.enable_watchdog_endpoint=8"))
    try:
        d, res = r.run(5.0)
        assert res.running_ticks == 0 and res.drive_idle
        assert "watchdog configuration failed" in res.fault and "no TxSdo reply" in res.fault
        assert r.rig.motor.axis_state == odrive.AxisState.IDLE       # never asked for closed loop
    finally:
        r.close()


def go_silent(d):
    for io in d.ios:
        io.send = lambda frames: None     # as if the process were gone: nothing reaches the bus


def test_cia402_silent_host_trips_the_drives_rpdo_deadline_on_its_own_clock():
    from bowdend.drivers.cia402 import State
    r = Rig(make_cfg("motor.protocol=cia402", "motor.host_heartbeat_ms=0", "safety.feedback_timeout=0.25",
                     "safety.stop_timeout=1"))
    try:
        d, res = r.run(30.0, during=go_silent)
        m = r.rig.motor
        wait_for(lambda: m.state is State.FAULT)
        assert m.rpdo_watch.tripped_by == "wall" and 0x8250 in m.emcy_sent      # EMCY RPDO timeout
        assert res.fault
    finally:
        r.close()


def test_cia402_host_heartbeat_lets_the_drives_consumer_quick_stop_a_silent_host():
    from bowdend.drivers import cia301
    from bowdend.drivers.cia402 import State
    cfg = make_cfg("motor.protocol=cia402", "motor.rpdo_timeout_ms=0",        # the heartbeat pair is the default
                   "safety.feedback_timeout=0.25", "safety.stop_timeout=1")
    r = Rig(cfg)
    try:
        d, res = r.run(1.0)
        m = r.rig.motor
        assert res.fault is None and res.running_ticks > 0 and d.axis.motor.host_heartbeats >= 5
        assert m.od[(0x1016, 1)] == 127 << 16 | 300                       # written at start-up
        d, res = r.run(30.0, during=go_silent)
        wait_for(lambda: m.connection_losses >= 1)
        # No SYNC comes, so the wall clock sees the silence; a VM pause longer than the consumer
        # time just before it can let the SYNC clock see a gap first: the drive reacts the same.
        assert 0x8130 in m.emcy_sent and m.consumer.tripped_by in ("wall", "sim")
        assert m.state is State.SWITCH_ON_DISABLED                         # 0x6007 = 3: quick stop
        assert m.nmt == cia301.NmtState.PRE_OPERATIONAL                    # 0x1029:01 = 0
    finally:
        r.close()


def test_mit_silent_host_leaves_the_actuator_limp_after_its_can_timeout():
    r = Rig(make_cfg("motor.protocol=mit", "motor.can_timeout_ms=100", "safety.stop_timeout=1"))
    try:
        d, res = r.run(30.0, during=go_silent)
        m = r.rig.motor
        wait_for(lambda: m.timeouts >= 1)
        assert m.watchdog.tripped_by == "wall" and m.motor_mode and m.command is None   # limp, in motor mode
    finally:
        r.close()


# --- out of the box (#15): no endpoint ids in the config; Get_Version and the firmware table ---------

def test_default_config_configures_the_watchdog_with_the_firmware_tables_ids():
    from bowdend.drivers import odrive_fw
    r = Rig(make_cfg())
    try:
        d, res = r.run(1.0)
        m = r.rig.motor
        fw = odrive_fw.lookup(d.axis.motor.firmware.hw_version, d.axis.motor.firmware.fw_version)
        assert res.fault is None and res.drive_idle and res.running_ticks > 0 and d.axis.motor.warnings == []
        assert [s.endpoint_id for s in d.axis.motor.watchdog_cfg.steps] == [fw.ids[odrive.WATCHDOG_TIMEOUT_PATH],
                                                                       fw.ids[odrive.ENABLE_WATCHDOG_PATH]]
        assert m.sdo_writes[:2] == [(odrive.WATCHDOG_TIMEOUT_PATH, m.watchdog.timeout_s),
                                    (odrive.ENABLE_WATCHDOG_PATH, True)]
        assert abs(m.watchdog.timeout_s - 0.1) < 1e-6 and d.axis.motor.encoder_msg_rate_ms == 1
        assert m.sdo_writes[-1] == (odrive.ENABLE_WATCHDOG_PATH, False) and m.watchdog.trips == 0
    finally:
        r.close()


def test_default_config_a_silent_host_leaves_a_drive_that_stops_by_itself():
    r = Rig(make_cfg("safety.stop_timeout=30"))
    try:
        d, res = r.run(30.0, during=go_silent)
        m = r.rig.motor
        assert m.watchdog.trips == 1 and m.axis_state == odrive.AxisState.IDLE and m.axis_error == WATCHDOG
        assert res.drive_idle, res
    finally:
        r.close()


def test_unknown_firmware_writes_nothing_and_warns():
    r = Rig(make_cfg())
    try:
        r.rig.motor.version = ((5, 2, 0), (0, 6, 9), False)       # a firmware the table does not hold
        d, res = r.run(0.5)
        m = r.rig.motor
        assert res.fault is None and res.running_ticks > 0 and res.drive_idle
        assert m.sdo_writes == [] and not m.watchdog_enabled
        assert len(d.axis.motor.warnings) == 1 and "firmware 0.6.9 is not in bowdend's endpoint table" in d.axis.motor.warnings[0]
    finally:
        r.close()


def test_a_drive_that_sends_estimates_every_10_ms_is_refused_for_a_1_khz_loop():
    r = Rig(make_cfg("sim.encoder_period_ms=10", "loop.rate_hz=1000"))
    try:
        d, res = r.run(5.0)
        m = r.rig.motor
        assert res.fault == ("odrive node 1 sends encoder estimates every 10 ms; the loop runs every 1 ms: "
                             "set axis0.config.can.encoder_msg_rate_ms = 1 or feedback: rtr"), res.fault
        assert res.running_ticks == 0 and m.axis_state == odrive.AxisState.IDLE and m.sdo_writes == []
    finally:
        r.close()
