"""Unit tests for the simulated Bowden-cable plant (bowdend.drivers.sim.plant)."""

from __future__ import annotations

import dataclasses
import math
import timeit

import numpy as np
import pytest

from bowdend.drivers.sim.plant import (
    BendSchedule,
    PlantParams,
    PlantState,
    band_scale,
    capstan_factor,
    equivalent_backlash,
    initial_state,
    params_from_mapping,
    step,
)

DT = 1e-3
#: the default rig without the drive lag and the compliance: x = command, y = u
NO_LAGS = dict(drive_tau=0.0, compliance_tau=0.0)


# --------------------------------------------------------------------------- helpers


def triangle(amplitude: float, speed: float, duration: float, dt: float = DT) -> np.ndarray:
    """Samples at t = dt, 2dt, ... of a triangle 0 → +A → −A → 0 … at |slope| = speed."""
    t = np.arange(1, int(round(duration / dt)) + 1) * dt
    phase = (t / (4.0 * amplitude / speed)) % 1.0
    return amplitude * np.where(
        phase < 0.25, 4.0 * phase, np.where(phase < 0.75, 2.0 - 4.0 * phase, 4.0 * phase - 4.0))


def run(params: PlantParams, commands, dt: float = DT, state: PlantState | None = None):
    """Step the plant over the commands; returns a dict of numpy columns."""
    s = initial_state(params) if state is None else state
    rows = []
    for c in commands:
        s = step(params, s, float(c), dt)
        rows.append((s.t, s.motor, s.play, s.z, s.joint, s.u_prev))
    a = np.array(rows)
    return dict(t=a[:, 0], motor=a[:, 1], play=a[:, 2], z=a[:, 3], joint=a[:, 4],
                u=a[:, 5], final=s)


def engaged_branch_fits(t, x, y, half_width: float):
    """Least-squares lines y = m (x − c) on each monotone branch of x, restricted to
    |x| < half_width (the engaged middle of a large triangle).

    Returns a time-ordered list of (t_mid, direction, m, c)."""
    dx = np.diff(x, prepend=x[0])
    fits = []
    for direction in (1, -1):
        idx = np.flatnonzero((np.sign(dx) == direction) & (np.abs(x) < half_width))
        for seg in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):
            if len(seg) < 20:
                continue
            slope, intercept = np.polyfit(x[seg], y[seg], 1)
            fits.append((float(t[seg].mean()), direction, float(slope), float(-intercept / slope)))
    return sorted(fits)


def loop_widths(fits):
    """Width c_r − c_l from each consecutive (rising, falling) pair of branch fits,
    as (t_mid, width, m_mean, c_r, c_l)."""
    out = []
    for a, b in zip(fits, fits[1:]):
        if a[1] == b[1]:
            continue
        rise, fall = (a, b) if a[1] == 1 else (b, a)
        out.append((0.5 * (a[0] + b[0]), rise[3] - fall[3], 0.5 * (rise[2] + fall[2]),
                    rise[3], fall[3]))
    return out


# ---------------------------------------------------------------------- ideal plant

IDEAL = PlantParams(kind="ideal", m=0.9, c_r=0.05, c_l=-0.03)


def _ideal_state(u: float) -> PlantState:
    z = u / IDEAL.m
    return PlantState(t=0.0, motor=0.1, play=0.1 - z, z=z, joint=u, u_prev=u)


def test_ideal_engaged_right():
    # v_r = u/m + c_r = 0.1/0.9 + 0.05 = 0.1611
    s = step(IDEAL, _ideal_state(0.1), 0.2, DT)
    assert s.joint == pytest.approx(0.9 * (0.2 - 0.05), abs=1e-15)
    assert s.motor == 0.2 and s.t == pytest.approx(DT)


def test_ideal_engaged_left():
    # v_l = u/m + c_l = 0.1111 − 0.03 = 0.0811
    s = step(IDEAL, _ideal_state(0.1), 0.05, DT)
    assert s.joint == pytest.approx(0.9 * (0.05 + 0.03), abs=1e-15)


@pytest.mark.parametrize("v", [0.0812, 0.12, 0.161])
def test_ideal_holds_inside_gap(v):
    s = step(IDEAL, _ideal_state(0.1), v, DT)
    assert s.joint == 0.1
    assert s.u_prev == 0.1


def test_ideal_triangle_is_parallelogram():
    A, dv = 0.3, 1e-3  # 1 mrad per step
    cmd = triangle(A, dv / DT, 2.0 * 4 * A / (dv / DT))
    r = run(IDEAL, cmd)
    v, u = r["motor"], r["joint"]
    np.testing.assert_array_equal(v, cmd)  # ideal: no drive lag
    m, c_r, c_l = IDEAL.m, IDEAL.c_r, IDEAL.c_l
    A = v.max()  # the sampled peak
    assert v.min() == pytest.approx(-A)

    # every sample lies on a slanted side or on a horizontal (holding) side
    right = np.isclose(u, m * (v - c_r), atol=1e-12)
    left = np.isclose(u, m * (v - c_l), atol=1e-12)
    top = np.isclose(u, m * (A - c_r), atol=1e-12)
    bottom = np.isclose(u, m * (-A - c_l), atol=1e-12)
    settled = np.arange(len(v)) > int(2 * A / dv)  # after the first peak
    assert np.all((right | left | top | bottom)[settled])

    # the holding sides are c_r − c_l long (to one step), output constant on them
    seg_top = v[top & settled]
    seg_bottom = v[bottom & settled]
    assert seg_top.max() == pytest.approx(A) and seg_bottom.min() == pytest.approx(-A)
    hold = settled & ~right & ~left  # strictly inside the gap: the output is frozen
    assert np.ptp(u[hold & top]) < 1e-12 and (hold & top).sum() > 50
    assert np.ptp(u[hold & bottom]) < 1e-12 and (hold & bottom).sum() > 50
    assert seg_top.max() - seg_top.min() == pytest.approx(c_r - c_l, abs=dv)
    assert seg_bottom.max() - seg_bottom.min() == pytest.approx(c_r - c_l, abs=dv)

    # horizontal width at u = 0 and the slope of the slanted sides
    fits = engaged_branch_fits(r["t"], v, u, 0.15)
    widths = loop_widths(fits[1:])
    assert widths
    for _, width, slope, cr, cl in widths:
        assert width == pytest.approx(c_r - c_l, abs=1e-9)
        assert slope == pytest.approx(m, abs=1e-9)
        assert cr == pytest.approx(c_r, abs=1e-9)
        assert cl == pytest.approx(c_l, abs=1e-9)


def test_ideal_centred_start_and_equivalent_backlash():
    s = initial_state(IDEAL, 0.2)
    assert s.joint == pytest.approx(0.9 * (0.2 - 0.01))
    assert equivalent_backlash(IDEAL, 123.0) == (0.9, 0.05, -0.03)


# --------------------------------------------------------------------- bowden plant


@pytest.mark.parametrize("roundness, tol", [(200.0, 5e-4), (1000.0, 1.2e-4)])
def test_sharp_bowden_reproduces_ideal_backlash(roundness, tol):
    sharp = PlantParams(leak=0.0, roundness=roundness, **NO_LAGS)
    ideal = PlantParams(kind="ideal", m=0.97, c_r=0.055, c_l=-0.045)
    cmd = triangle(0.3, 0.2, 12.0)  # slow: 0.2 mrad per step, 2 cycles
    a, b = run(sharp, cmd), run(ideal, cmd)
    err = np.abs(a["joint"] - b["joint"])
    # error only in the rounded corner, shrinking like gap/roundness
    assert err.max() < tol
    assert np.median(err) < 1e-6


def test_rounded_default_is_not_the_ideal_backlash():
    # guard for the test above: with leak and n = 4 the corners differ visibly
    rounded = PlantParams(**NO_LAGS, leak=0.05, roundness=4.0)
    ideal = PlantParams(kind="ideal", m=0.97, c_r=0.055, c_l=-0.045)
    cmd = triangle(0.3, 0.2, 12.0)
    err = np.abs(run(rounded, cmd)["joint"] - run(ideal, cmd)["joint"])
    assert err.max() > 5e-3


def test_capstan_band_ratio_180_over_90():
    mu = 0.15

    def f(theta):
        return (1.0 - np.exp(-mu * theta)) ** 2 / (mu * theta)

    expected = f(np.pi) / f(np.pi / 2)  # = 1.60220
    assert expected == pytest.approx(1.6022, abs=1e-4)
    assert band_scale(math.pi, mu) == pytest.approx(expected, rel=1e-12)
    assert capstan_factor(math.pi / 2, mu) == pytest.approx(f(np.pi / 2), rel=1e-12)

    p = PlantParams(bend=BendSchedule(90, 180, 0.0, 1.0))
    m90, r90, l90 = equivalent_backlash(p, 0.0)
    m180, r180, l180 = equivalent_backlash(p, 1.0)
    assert (r180 - l180) / (r90 - l90) == pytest.approx(expected, rel=1e-12)
    assert (m90, r90, l90) == pytest.approx((0.97, 0.055, -0.045))
    assert m180 == pytest.approx(0.93)
    assert r180 == pytest.approx(0.055 * expected)
    assert l180 == pytest.approx(-0.045 * expected)
    # mid-ramp: 135°
    m135, r135, _ = equivalent_backlash(p, 0.5)
    assert m135 == pytest.approx(0.95)
    assert r135 == pytest.approx(0.055 * f(0.75 * np.pi) / f(np.pi / 2))


def test_engaged_slope_is_m_after_long_motion():
    p = PlantParams(**NO_LAGS)
    r = run(p, np.linspace(0.0, 0.5, 500))
    assert r["final"].play == pytest.approx(p.c_r90, abs=1e-6)
    slope = np.diff(r["joint"][-50:]) / np.diff(r["motor"][-50:])
    np.testing.assert_allclose(slope, 0.97, rtol=1e-6)


@pytest.mark.parametrize("leak", [0.05, 0.2])
def test_leak_right_after_reversal(leak):
    p = PlantParams(leak=leak, **NO_LAGS)
    r = run(p, np.linspace(0.0, 0.5, 500))  # engaged right
    s = r["final"]
    dx = -1e-3
    s2 = step(p, s, s.motor + dx, DT)
    assert s2.joint - s.joint == pytest.approx(leak * 0.97 * dx, rel=0.02)
    # and the slope then rises through the band to m when engaged left
    r2 = run(p, s.motor + dx * np.arange(1, 400), state=s)
    slope = np.diff(r2["joint"]) / np.diff(r2["motor"])
    assert slope[0] == pytest.approx(leak * 0.97, rel=0.05)
    assert np.all(np.diff(slope) > -1e-9)
    assert slope[-1] == pytest.approx(0.97, rel=1e-3)


def test_no_leak_holds_after_reversal():
    p = PlantParams(leak=0.0, **NO_LAGS)
    s = run(p, np.linspace(0.0, 0.5, 500))["final"]
    s2 = step(p, s, s.motor - 1e-3, DT)
    assert abs(s2.joint - s.joint) < 1e-9


@pytest.mark.parametrize("dt", [1e-3, 2.5e-4])
def test_drive_lag_step_response(dt):
    p = PlantParams(drive_tau=0.010, drive_max_vel=math.inf)
    s = initial_state(p)
    motor = []
    for _ in range(int(round(0.05 / dt))):
        s = step(p, s, 0.1, dt)
        motor.append(s.motor)
    motor = np.array(motor)
    t = dt * np.arange(1, len(motor) + 1)
    np.testing.assert_allclose(motor, 0.1 * (1.0 - np.exp(-t / 0.010)), rtol=1e-9, atol=1e-14)
    # 63.2 % reached at t ≈ τ (to one step)
    t63 = t[np.argmax(motor >= 0.1 * (1.0 - math.exp(-1.0)) - 1e-15)]
    assert t63 == pytest.approx(0.010, abs=dt)


def test_drive_velocity_limit():
    p = PlantParams(drive_tau=0.010, drive_max_vel=30.0)
    s = initial_state(p)
    motor = [s.motor]
    for _ in range(500):
        s = step(p, s, 10.0, DT)
        motor.append(s.motor)
    vel = np.diff(motor) / DT
    assert vel.max() <= 30.0 * (1 + 1e-9)
    assert vel[:200] == pytest.approx(30.0, rel=1e-9)  # saturated while far away
    assert motor[-1] < 10.0  # 10 rad need at least 1/3 s at 30 rad/s
    # near the target the lag takes over again (no overshoot)
    s = initial_state(p)
    for _ in range(1000):
        s = step(p, s, 10.0, DT)
    assert 10.0 - 1e-6 < s.motor <= 10.0


def test_ideal_drive_follows_command():
    p = PlantParams(drive_tau=0.0)
    s = step(p, initial_state(p), 0.37, DT)
    assert s.motor == 0.37


def test_compliance_lag():
    # engaged right, ideal drive: y follows u = m (x − c_r) through a first-order lag
    p = PlantParams(drive_tau=0.0, compliance_tau=0.003, leak=0.0, roundness=1000.0)
    s = run(p, np.linspace(0.0, 0.5, 500))["final"]
    s = run(p, [s.motor] * 200, state=s)["final"]  # settle
    y0 = s.joint
    s1 = run(p, [s.motor + 0.01] * 3, state=s)["final"]  # t = 3 ms = τ_c
    du = 0.97 * 0.01
    assert s1.u_prev - y0 == pytest.approx(du, rel=1e-6)
    # the ideal drive moves x (and so u) linearly over the 1 ms tick, then holds:
    # y(t) = du [1 − (τ/h)(e^(−(t−h)/τ) − e^(−t/τ))]
    tau, h, t = 0.003, DT, 3 * DT
    expected = du * (1 - tau / h * (math.exp(-(t - h) / tau) - math.exp(-t / tau)))
    assert s1.joint - y0 == pytest.approx(expected, rel=1e-6)
    # much later it has settled on u
    s2 = run(p, [s1.motor] * 100, state=s1)["final"]
    assert s2.joint == pytest.approx(s2.u_prev, abs=1e-12)


def test_result_independent_of_step_size():
    """1 ms steps vs ten 0.1 ms steps with the same held commands: substepping and the
    exact discretisations make the two agree closely."""
    p = PlantParams(bend=BendSchedule(90, 180, 0.5, 1.5), leak=0.05, roundness=4.0)
    coarse = 0.2 * np.sin(2 * np.pi * 0.5 * DT * np.arange(1, 2001)) + 0.05 * (
        np.arange(1, 2001) % 400 < 200)  # sine plus 50 mrad steps
    a = run(p, coarse, DT)
    b = run(p, np.repeat(coarse, 10), DT / 10)
    np.testing.assert_allclose(b["t"][9::10], a["t"], atol=1e-9)
    np.testing.assert_allclose(b["motor"][9::10], a["motor"], atol=1e-12)
    assert np.max(np.abs(b["joint"][9::10] - a["joint"])) < 2e-5


@pytest.mark.parametrize("target", [0.02, 0.04, 0.08, -0.06])
def test_rate_independent_play_one_tick_vs_many(target):
    """The dead band is a play operator: a jump of the (ideal) drive within one tick
    must end where the same path taken in 1000 small ticks ends. This needs the
    substeps: a single Heun step across a band-sized jump is off by up to 1e-2."""
    p = PlantParams(**NO_LAGS)
    s0 = initial_state(p)
    one = step(p, s0, target, DT)
    many = run(p, np.linspace(0.0, target, 1001)[1:], state=s0)["final"]
    assert one.play == pytest.approx(many.play, abs=1e-4)
    assert one.joint == pytest.approx(many.joint, abs=1e-4)


def test_large_jump_substeps_and_stays_in_band():
    p = PlantParams(**NO_LAGS)
    s = step(p, initial_state(p), 5.0, DT)  # ideal drive: 5 rad within one tick
    assert s.motor == 5.0
    assert s.play == pytest.approx(p.c_r90, abs=1e-6)
    assert s.joint == pytest.approx(0.97 * (5.0 - 0.055), abs=1e-5)


def test_invariants_random_commands():
    rng = np.random.default_rng(1)
    p = PlantParams(drive_tau=0.0, bend=BendSchedule(90, 180, 0.5, 1.5))
    s = initial_state(p)
    for k in range(2000):
        cmd = s.motor + rng.normal(0.0, 0.01)
        s2 = step(p, s, cmd, DT)
        m, c_r, c_l = equivalent_backlash(p, s2.t)
        assert c_l <= s2.play <= c_r
        assert s2.z == pytest.approx(s2.motor - s2.play, abs=1e-15)
        assert s2.u_prev == pytest.approx(m * s2.z, abs=1e-15)
        if not 0.5 <= s.t <= 1.5:  # play operator: output moves with the input (g >= 0)
            assert (s2.z - s.z) * (cmd - s.motor) >= -1e-15
        s = s2


def test_initial_state_centred_at_rest():
    p = PlantParams()
    s = initial_state(p, 0.3)
    assert s.t == 0.0 and s.motor == 0.3
    assert s.play == pytest.approx(0.005)
    assert s.joint == s.u_prev == pytest.approx(0.97 * (0.3 - 0.005))
    s2 = run(p, [0.3] * 100, state=s)["final"]  # at rest stays at rest
    assert (s2.motor, s2.play, s2.joint) == pytest.approx((s.motor, s.play, s.joint), abs=1e-15)
    assert s2.t == pytest.approx(0.1)
    # at a later time on a bend ramp it is centred in the band of that time
    pr = PlantParams(bend=BendSchedule(90, 180, 0, 10))
    sr = initial_state(pr, 0.0, t=10.0)
    m, c_r, c_l = equivalent_backlash(pr, 10.0)
    assert sr.play == pytest.approx(0.5 * (c_r + c_l))
    assert sr.joint == pytest.approx(-m * 0.5 * (c_r + c_l))


def test_step_is_pure():
    p = PlantParams()
    s = initial_state(p)
    a = step(p, s, 0.1, DT)
    b = step(p, s, 0.1, DT)
    assert a == b and a is not s
    assert s == initial_state(p)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.motor = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        step(p, s, 0.1, 0.0)
    with pytest.raises(ValueError):
        step(p, s, math.nan, DT)


# ----------------------------------------------------- loop width versus the bend


def test_equivalent_backlash_matches_measured_loop_at_90_and_180():
    """Full default rig (leak, n = 4, drive lag, compliance), slow large triangle:
    the engaged branches of joint versus motor give (m, c_r, c_l)."""
    for deg in (90.0, 180.0):
        p = PlantParams(bend=BendSchedule(deg))
        r = run(p, triangle(0.5, 0.2, 22.5))  # 2.25 cycles at 0.2 rad/s
        widths = loop_widths(engaged_branch_fits(r["t"], r["motor"], r["joint"], 0.2)[1:])
        assert len(widths) >= 3
        m, c_r, c_l = equivalent_backlash(p, r["t"][-1])
        for _, width, slope, cr, cl in widths:
            assert width == pytest.approx(c_r - c_l, rel=0.10)
            assert slope == pytest.approx(m, rel=0.10)
            assert cr == pytest.approx(c_r, rel=0.10)
            assert cl == pytest.approx(c_l, rel=0.10)


def test_bend_ramp_widens_loop_during_run():
    # large enough that the rounded n = 4 corner has died out on the fitted part
    # even at 180° (band 0.16 rad); 6 s per cycle
    A, speed = 0.6, 0.4
    p = PlantParams(bend=BendSchedule(90, 180, 12.0, 24.0))
    r = run(p, triangle(A, speed, 36.0))
    widths = loop_widths(engaged_branch_fits(r["t"], r["motor"], r["joint"], 0.2)[1:])
    t_mid = np.array([w[0] for w in widths])
    width = np.array([w[1] for w in widths])
    slope = np.array([w[2] for w in widths])
    before, after = width[t_mid < 12.0], width[t_mid > 24.0]
    assert len(before) >= 2 and len(after) >= 2
    _, r90, l90 = equivalent_backlash(p, 0.0)
    _, r180, l180 = equivalent_backlash(p, 36.0)
    assert before == pytest.approx(r90 - l90, rel=0.10)
    assert after == pytest.approx(r180 - l180, rel=0.10)
    assert after.mean() / before.mean() == pytest.approx(band_scale(math.pi, 0.15), rel=0.03)
    ramp = width[(t_mid > 9.0) & (t_mid < 27.0)]
    assert len(ramp) >= 4 and np.all(np.diff(ramp) > 0)  # widens during the ramp
    assert slope[t_mid < 12.0] == pytest.approx(0.97, rel=0.01)
    assert slope[t_mid > 24.0] == pytest.approx(0.93, rel=0.01)


def test_bend_change_keeps_relative_play():
    p = PlantParams(bend=BendSchedule(90, 180, 0.0, 0.0 + 1e-9), **NO_LAGS)
    s = PlantState(t=-DT, motor=0.0, play=0.055, z=-0.055, joint=-0.97 * 0.055,
                   u_prev=-0.97 * 0.055)  # engaged right at 90°
    s2 = step(p, s, 0.0, 2 * DT)  # the bend steps to 180° within this step
    _, c_r, _ = equivalent_backlash(p, s2.t)
    assert s2.play == pytest.approx(c_r)


# ------------------------------------------------------------------------- config


def test_params_from_mapping():
    p = params_from_mapping({
        "kind": "bowden",
        "bend": {"start_deg": 90, "end_deg": 180, "t_start": 15, "t_end": 25},
        "drive_tau": 0.01, "leak": 0, "drive_max_vel": float("inf"),
    })
    assert p.bend == BendSchedule(90.0, 180.0, 15.0, 25.0)
    assert p.drive_tau == 0.01 and p.leak == 0.0 and isinstance(p.leak, float)
    assert p.drive_max_vel == math.inf
    assert p.m90 == 0.97  # default kept
    assert params_from_mapping(None) == PlantParams()
    assert params_from_mapping({}) == PlantParams()
    assert params_from_mapping({"bend": 120}).bend == BendSchedule(120, 120, 0, 0)
    ideal = params_from_mapping({"kind": "ideal", "m": 1, "c_r": 0.05, "c_l": -0.05})
    assert equivalent_backlash(ideal, 0.0) == (1.0, 0.05, -0.05)


@pytest.mark.parametrize("mapping, key", [
    ({"drive_tua": 0.01}, "drive_tua"),
    ({"bend": {"start_deg": 90, "t_stop": 3}}, "bend.t_stop"),
    ({"leak": "a lot"}, "leak"),
    ({"drive_tau": True}, "drive_tau"),
    ({"leak": 1.5}, "leak"),
    ({"kind": "rope"}, "kind"),
    ({"c_r90": -0.05}, "c_r90"),
    ({"roundness": 0}, "roundness"),
    ({"bend": {"t_start": 5, "t_end": 1}}, "t_end"),
    ({"bend": "90deg"}, "bend"),
])
def test_params_from_mapping_rejects(mapping, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        params_from_mapping(mapping)


def test_bend_schedule():
    assert BendSchedule() == BendSchedule(90, 90, 0, 0)
    assert BendSchedule(45).end_deg == 45.0
    b = BendSchedule(90, 180, 15, 25)
    assert (b.angle_deg(0), b.angle_deg(20), b.angle_deg(99)) == (90.0, 135.0, 180.0)
    assert b.angle(25) == pytest.approx(math.pi)
    with pytest.raises(ValueError):
        BendSchedule(0.0)


def test_params_hashable_and_replace():
    p = PlantParams()
    assert hash(p) == hash(PlantParams())
    q = dataclasses.replace(p, bend=BendSchedule(180))
    assert equivalent_backlash(q, 0.0)[0] == pytest.approx(0.93)
    assert "_d" not in dataclasses.asdict(p)


# --------------------------------------------------------------------------- cost


def test_step_cost_report():
    """Prints µs per step (dt = 1 ms) for the default rig; not an assertion."""
    results = {}
    for name, p in (("bowden", PlantParams()),
                    ("bowden+ramp", PlantParams(bend=BendSchedule(90, 180, 0.0, 1e6))),
                    ("ideal", PlantParams(kind="ideal"))):
        cmds = [0.2 * math.sin(math.pi * DT * k) for k in range(20000)]

        def go(p=p, cmds=cmds):
            s = initial_state(p)
            for c in cmds:
                s = step(p, s, c, DT)

        best = min(timeit.repeat(go, number=1, repeat=5))
        results[name] = best / len(cmds) * 1e6
    print("\nplant.step cost, dt = 1 ms: " + ", ".join(
        f"{k} {v:.2f} us/step" for k, v in results.items()))


@pytest.mark.parametrize("key", ["m", "c_r", "c_l"])
def test_an_ideal_plants_key_on_the_bowden_plant_is_refused_not_ignored(key):
    # c_r on the bowden plant was silently ignored: the rig simulated another gap than asked
    with pytest.raises(ValueError, match=f"{key} is a key of kind ideal"):
        params_from_mapping({key: 0.05})
    assert getattr(params_from_mapping({"kind": "ideal", key: 0.05}), key) == 0.05
