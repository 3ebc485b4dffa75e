"""loop.prepare: the controller step run ahead in the spin window must change when work is
done, never what is sent. The same frames, arriving at the same points of each period
(early, in the spin before and after the step ran ahead, inside the idle guard, after the
deadline), must give the same commands bit for bit with prepare on and off."""

from __future__ import annotations

import random

import pytest

from bowdend.runtime import build
from bowdend.runtime.daemon import Daemon
from bowdend.log import schema

from .conftest import FakeClock, LockstepBus, RigSide, make_cfg
from .test_protocols import MOTORS

# Where in the period after its tick a reply lands (fraction of the period); the spin
# window is the last 20 % (loop.spin_us 200 at 1 kHz).
ARRIVALS = ((0.05, 0.5),    # long before the spin: the step is run ahead on it
            (0.85, 0.15),   # in the spin after an ahead step on stale data: run ahead again
            (0.96, 0.15),   # in the spin, too close to run ahead again: computed at the deadline
            (0.999, 0.1),   # inside the idle guard: the deadline's own drain takes it
            (1.3, 0.1))     # after the next deadline: that tick sees stale feedback


class DelayedBus(LockstepBus):
    """A lockstep bus whose rig replies reach the daemon at a seeded point of the period (FIFO)."""

    def __init__(self, fc: FakeClock, seed: int) -> None:
        super().__init__()
        self.fc = fc
        self.rng = random.Random(seed)
        self.daemon: Daemon | None = None
        self.sent: list[tuple[int, bytes]] = []
        self._release = {}

    def _release_at(self, tick: int) -> int:
        if tick not in self._release:       # the same draw for a tick in every run
            r, acc = self.rng.random(), 0.0
            for frac, p in ARRIVALS:
                acc += p
                if r < acc:
                    break
            t = self.daemon.ticker
            self._release[tick] = t.t0 + round((tick + frac) * t.period_ns)
        return self._release[tick]

    def send(self, msg, timeout=None) -> None:
        self.sent.append((msg.arbitration_id, bytes(msg.data)))
        super().send(msg)

    def deliver(self, msg) -> None:          # the rig's side
        tick = self.daemon.ticker.next_tick - 1
        self.rx.append((self._release_at(tick) if tick >= 0 else 0, msg))

    def recv(self, timeout=None):
        if self.rx and self.rx[0][0] <= self.fc.now:
            return self.rx.popleft()[1]
        return None

class Records:
    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def write(self, rec) -> None:
        # everything but the timing fields, which differ by design (repr: NaN == NaN)
        self.rows.append(tuple(repr(v) if isinstance(v, float) else v
                               for k, v in rec._asdict().items() if k not in ("wake_late_ns", "step_ns")))


def run(prepare: bool, seed: int, *overrides: str):
    cfg = make_cfg(f"loop.prepare={'true' if prepare else 'false'}", "safety.feedback_timeout=0.05", *overrides)
    fc = FakeClock()
    bus = DelayedBus(fc, seed)
    rig = build.sim_rig(cfg, RigSide(bus))
    bus.rig = rig
    rec = Records()
    d = Daemon(cfg, bus, duration=1.5, realtime=False, clock=fc.clock, sleep=fc.sleep, sinks=[rec])
    bus.daemon = d
    used = [0]
    built = d.axis.motor.prepared_frames

    def prepared_frames(token):
        used[0] += 1
        return built(token)
    d.axis.motor.prepared_frames = prepared_frames
    rig.boot()
    result = d.run()
    result.frames_built_ahead = used[0]
    return result, bus.sent, rec.rows


@pytest.mark.parametrize("protocol,mode", [("odrive", "adaptive"), ("odrive", "bouc-wen"), ("cia402", "adaptive"),
                                           ("cia402", "bouc-wen"), ("mit", "adaptive"), ("dbc", "adaptive")])
def test_prepare_sends_the_same_commands_bit_for_bit(protocol, mode):
    on, sent_on, rows_on = run(True, 7, *MOTORS[protocol], f"controller.mode={mode}")
    off, sent_off, rows_off = run(False, 7, *MOTORS[protocol], f"controller.mode={mode}")
    assert on.exit_code == 0 and off.exit_code == 0, (on.fault, off.fault)
    assert on.running_ticks > 1000
    # Every path was taken: most ticks used the step run ahead, some were computed at the deadline.
    assert 0.5 * on.running_ticks < on.prepared_ticks < 0.95 * on.running_ticks, on.prepared_ticks
    assert off.prepared_ticks == 0
    assert on.frames_built_ahead > 0.9 * on.prepared_ticks      # the drive's frames were built ahead too
    assert sent_on == sent_off
    assert rows_on == rows_off
    stale = [r for r in rows_on if r[-2] & int(schema.Flag.STALE_JOINT)]
    assert stale, "no tick saw stale feedback: the late arrivals did not happen"


def test_the_spin_widens_to_hold_the_steps_run_ahead_and_narrows_again():
    """loop.spin_us is the least: the steps of one cable fit in it and it stays; the steps of
    many (a slow prepare) widen it to their time + the guard + a wake-up margin, at most half
    the period; a VM pause inside a prepare is capped there, and the peak decays."""
    from bowdend.runtime import daemon as dmod
    cfg = make_cfg("loop.spin_us=200")
    bus = build.open_bus(cfg)
    try:
        d = Daemon(cfg, bus, duration=0.1, realtime=False)
        base = d.ticker.spin_ns
        assert base == 200_000
        d._widen_spin(30_000)                                # one cable: ~30 µs
        assert d.ticker.spin_ns == base
        d._widen_spin(250_000)                               # eight cables
        assert d.ticker.spin_ns == 250_000 + dmod.PREP_GUARD_NS + dmod.WAKE_MARGIN_NS
        d._widen_spin(40_000_000)                            # a 40 ms host pause mid-prepare
        assert d.ticker.spin_ns == d.period_ns // 2
        for _ in range(400):
            d._widen_spin(30_000)
        assert d.ticker.spin_ns == base
    finally:
        bus.shutdown()


def test_an_axis_is_not_started_in_the_spin_when_its_step_would_overrun_the_deadline():
    """The cut-off is the deadline less the guard, counted from before the spin's drain: an axis
    whose turn comes later is computed at the deadline (the same bit for bit, as tested above)."""
    from types import SimpleNamespace as NS

    from bowdend.runtime import daemon as dmod
    now = [10**9]

    class IO:
        def drain(self, tick):
            now[0] += 30_000                        # 30 µs of frames drained

    class Ax:
        def __init__(self):
            self.started = None

        def prepare(self, tick, rx, t):
            self.started = now[0]
            now[0] += 50_000                        # a 50 µs step
            return True
    axes = [Ax(), Ax()]
    spins: list = []
    d = NS(_now=NS(tick=0), ios=[IO()], phase=dmod.Phase.RUNNING, _stop_reason=None,
           inputs=NS(take_setpoints=lambda *a, **k: None), _rx_total=lambda: 0, _run_time_s=lambda t: 0.0,
           clock=lambda: now[0], axes=axes, _widen_spin=spins.append)
    deadline = now[0] + 120_000
    Daemon._idle(d, 5, 120_000)
    assert axes[0].started is not None and axes[1].started is None     # 80 µs in: past the 60 µs cut-off
    assert now[0] <= deadline and spins == [50_000]
