"""The drive's lag estimated online (bowdend.control.lag, docs/control.md Eqn 14), on simulated
drives it was not built for: lags 0–40 ms, transports 1–4 ticks, speed limits, bad samples."""

from __future__ import annotations

import math

import pytest

from bowdend.control import lag
from bowdend.drivers.sim import plant as pm

T = 1e-3
Q14 = 2 * math.pi / 16384


def drive_run(tau: float, transport: int, seconds: float, vmax: float = 30.0, q: float = Q14,
              corrupt=None, params: lag.LagParams | None = None):
    """A first-order drive (the sim plant's drive, exact ZOH) sampled ``transport`` ticks after
    each command, fed a rate-limited sine plus a square (an inverse's side switch)."""
    pp = pm.PlantParams(drive_tau=tau, drive_max_vel=vmax)
    ps = pm.initial_state(pp, 0.0)
    p = params or lag.LagParams(T)
    st = lag.initial(p)
    cmds = [0.0] * 8                      # newest first
    pipe = [0.0] * (transport - 1)        # commands on their way to the drive
    history = []
    for k in range(int(seconds / T)):
        x = round(ps.motor / q) * q
        if corrupt is not None:
            x = corrupt(k, x)
        st = lag.update(p, st, x, tuple(cmds))
        t = k * T
        v = 0.3 * math.sin(2 * math.pi * 0.7 * t) + (0.04 if math.cos(2 * math.pi * 0.7 * t) > 0 else -0.04)
        v = min(max(v, cmds[0] - 0.01), cmds[0] + 0.01)
        cmds = [v] + cmds[:-1]
        pipe = pipe + [v]
        ps = pm.step(pp, ps, pipe.pop(0), T)      # v(k) is first seen in the sample of tick k + transport
        history.append(lag.drive_lag_s(st, T))
    return st, history


@pytest.mark.parametrize("tau", [0.0, 0.004, 0.012, 0.025, 0.040])
@pytest.mark.parametrize("transport", [1, 2, 3, 4])
def test_converges_to_the_drives_lag_and_transport(tau, transport):
    st, hist = drive_run(tau, transport, 3.0)
    assert st.n == transport
    assert lag.drive_lag_s(st, T) == pytest.approx(tau, abs=3e-4)
    # within one second from a start that assumed no lag at all
    assert all(abs(h - tau) < max(1e-3, 0.1 * tau) for h in hist[1000:])
    # the group delay a slow command sees: transport + τ/T − ½ (exact ZOH of a first-order lag)
    assert lag.delay_ticks(st) == pytest.approx(transport + (tau / T - 0.5 if tau else 0.0), abs=0.3)


def test_a_speed_limited_drive_still_gives_its_lag():
    st, _ = drive_run(0.015, 2, 4.0, vmax=2.5)
    assert lag.drive_lag_s(st, T) == pytest.approx(0.015, rel=0.1)


def test_bad_samples_are_down_weighted():
    """What passes the sample gate (which refuses a jump beyond the motor's max_velocity): a
    sample held over (the drive missed a cycle: no motion, then two ticks' worth) and spikes of
    a few counts."""
    held = {}

    def corrupt(k, x):
        if k % 50 == 1:
            return held.get(k - 1, x)                     # the previous tick's sample again
        held[k] = x
        return x + (4 * Q14 if k % 13 == 0 else 0.0)
    st, _ = drive_run(0.010, 2, 4.0, corrupt=corrupt)
    assert st.n == 2
    assert lag.drive_lag_s(st, T) == pytest.approx(0.010, rel=0.1)


def test_a_nan_sample_breaks_the_pair_and_nothing_else():
    p = lag.LagParams(T)
    st = lag.initial(p)
    st = lag.update(p, st, 0.1, (0.1,) * 4)
    after = lag.update(p, st, math.nan, (0.2,) * 4)
    assert math.isnan(after.x_prev) and after.spp == st.spp and after.beta == st.beta
    again = lag.update(p, after, 0.2, (0.2,) * 4)      # starts a new pair: no update from the gap
    assert again.spp == st.spp and again.x_prev == 0.2


def test_without_motion_the_start_value_is_kept():
    p = lag.LagParams(T, initial_lag_s=0.008, initial_transport=3)
    st = lag.initial(p)
    import random
    rng = random.Random(3)
    for k in range(3000):                      # at rest: an encoder count of noise only
        st = lag.update(p, st, Q14 * rng.choice((-1, 0, 0, 1)), (0.0,) * 4)
    assert st.n == 3 and lag.drive_lag_s(st, T) == pytest.approx(0.008, rel=1e-9)


def test_bounds_hold_for_any_input():
    p = lag.LagParams(T)
    st = lag.initial(p)
    import random
    rng = random.Random(5)
    for _ in range(5000):
        st = lag.update(p, st, rng.uniform(-5, 5), tuple(rng.uniform(-5, 5) for _ in range(4)))
        assert p.beta_min <= st.beta <= 1.0 and st.n in p.transports
        assert 0.0 <= lag.drive_lag_s(st, T) <= p.max_lag_s + 1e-12
    assert lag.delay_ticks(st) <= p.max_ticks


def test_a_command_that_was_not_finite_does_not_poison_the_fit():
    p = lag.LagParams(T)
    st, _ = drive_run(0.020, 2, 2.0)
    after = lag.update(p, st._replace(x_prev=0.1), 0.1001, (math.nan, 0.1, 0.1, 0.1))
    assert after.spp == st.spp and after.spy == st.spy and after.x_prev == 0.1001
    assert all(math.isfinite(a) for a in after.spp)
