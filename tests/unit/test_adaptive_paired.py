"""The controller step of #18 (docs/control.md, Eqns 14-17): preview_s auto, pairing by the
target each command aimed at, the switch's own horizon, the residual lag; and that logs of the
earlier controller still replay as they ran."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import asdict

import pytest

from bowdend import config
from bowdend.control import adaptive as ad
from bowdend.control import modes
from bowdend.control.reference import Reference
from bowdend.drivers.sim import plant as pm
from bowdend.errors import ConfigError
from bowdend.log.metadata import rebuild
from bowdend.runtime import build

T = 1e-3
Q = 2 * math.pi / 16384


def cfg(*overrides: str) -> config.Config:
    return config.override(config.load(None), ["controller.preview_s=auto", *overrides])


def closed_loop(params: ad.ControllerParams, pp: pm.PlantParams, seconds: float, ref: Reference,
                use_horizon: bool = True):
    """The rig's timing (sample, then step the plant with the held command: transport 2)."""
    ps = pm.initial_state(pp, 0.0)
    st = ad.initial_state(params, round(ps.motor / Q) * Q)
    held = ps.motor
    rows = []
    for k in range(int(seconds / T)):
        y, x = round(ps.joint / Q) * Q, round(ps.motor / Q) * Q
        ps = pm.step(pp, ps, held, T)
        t = k * T
        preview, switch = ad.horizon(params, st) if use_horizon else (params.delay_ticks * T,) * 2
        r = ref.at(t)[0]
        tgt, tv = ref.at(t + preview)
        st, out = ad.step(params, st, ad.ControllerInput(r, tgt, tv, y, True, 0.0, x, True, ref.at(t + switch)[1]))
        held = out.command
        rows.append((out.error, out.flags, preview))
    return st, rows


def test_auto_is_the_default_and_a_number_still_fixes_it():
    base = config.load(None)
    assert config.ControllerConfig().preview_s == "auto" and base.controller.preview_s == "auto"
    assert build.controller_params(cfg()).lag is not None
    fixed = build.controller_params(config.override(base, ["controller.preview_s=0.015"]))
    assert fixed.lag is None and fixed.delay_ticks == 2 + 15


@pytest.mark.parametrize("bad", ["fast", "-0.1", "2", "[0.01]"])
def test_a_preview_that_is_neither_a_number_nor_auto_is_refused(bad):
    with pytest.raises(ConfigError, match="preview_s"):
        config.override(config.load(None), [f"controller.preview_s={bad}"])


def test_params_round_trip_through_the_logs_metadata():
    p = build.controller_params(cfg())
    assert rebuild(ad.ControllerParams, asdict(p)) == p
    old = {k: v for k, v in asdict(build.controller_params(config.load(None))).items()
           if k in ("mode", "kappa", "gamma", "gamma_m", "sigma0", "m0_norm", "m_min", "m_max", "initial",
                    "delay_ticks", "max_step", "command_lo", "command_hi", "tension_gain")}
    again = rebuild(ad.ControllerParams, old)            # a log written before #18
    assert not again.paired and again.lag is None and again.lead_share == 0.0


def test_params_of_older_logs_step_exactly_as_before():
    """With the fields #18 added at their defaults, step is the old arithmetic: no lag state, the
    3-entry regressors, the switch at the target's velocity whatever switch_velocity says."""
    p = dataclasses.replace(build.controller_params(config.load(None)), lag=None, lead_share=0.0,
                            residual_lo=0.0, residual_hi=0.0, gamma_delay=0.0)
    assert not p.paired
    st = ad.initial_state(p, 0.0)
    a = b = st
    for k in range(300):
        inp = ad.ControllerInput(0.1 * math.sin(k * 0.01), 0.1 * math.sin((k + 12) * 0.01), 0.1 * math.cos(k * 0.01),
                                 0.09 * math.sin((k - 3) * 0.01), True)
        a, oa = ad.step(p, a, inp)
        b, ob = ad.step(p, b, inp._replace(motor=5.0, motor_fresh=True, switch_velocity=-3.0))
        assert oa == ob and a == b and len(a.history[-1]) == 3 and a.lag is None


@pytest.mark.parametrize("tau", [0.0, 0.006, 0.020])
def test_the_preview_follows_the_drive_it_finds(tau):
    p = build.controller_params(cfg())
    pp = pm.PlantParams(drive_tau=tau)
    st, rows = closed_loop(p, pp, 4.0, Reference("sine", 0.2, 0.5, 0.0))
    assert rows[0][2] == pytest.approx(2 * T)            # it starts at the transport ticks
    est = ad.lag_estimate(p, st)
    assert est is not None
    lag_s, n, d, residual = est
    assert n == 2 and lag_s == pytest.approx(tau, abs=5e-4)
    assert rows[-1][2] == pytest.approx(d * T, abs=1e-5)   # the preview is the delay in use
    # the residual (the plant's 3 ms compliance, a fit's bias) stays within its bounds
    assert p.residual_lo <= residual <= p.residual_hi


def test_auto_beats_a_preview_left_at_zero_on_an_unseen_lag():
    """The issue's complaint: with a 20 ms drive and no preview given, the lag looked like backlash."""
    pp = pm.PlantParams(drive_tau=0.020, c_r90=0.1, c_l90=-0.1)
    ref = Reference("triangle", 0.3, 0.8, 0.0)
    auto, _ = closed_loop(build.controller_params(cfg()), pp, 20.0, ref)
    zero = build.controller_params(config.override(config.load(None), ["controller.preview_s=0"]))
    _, rows_zero = closed_loop(zero, pp, 20.0, ref, use_horizon=False)
    _, rows_auto = closed_loop(build.controller_params(cfg()), pp, 20.0, ref)

    def rmse(rows):
        e = [r[0] for r in rows[len(rows) // 2:]]
        return math.sqrt(sum(x * x for x in e) / len(e))
    assert rmse(rows_auto) * 3 < rmse(rows_zero)
    assert ad.lag_estimate(build.controller_params(cfg()), auto)[0] == pytest.approx(0.020, abs=1e-3)


def test_the_switch_leads_by_a_share_of_the_crossing():
    p = build.controller_params(cfg("controller.rate_limit=5"))
    st = ad.initial_state(p, 0.0)._replace(theta=(0.1, 1.0, -0.1))    # a 0.2 rad band: 40 ms at 5 rad/s
    preview, switch = ad.horizon(p, st)
    assert preview == pytest.approx(2 * T)
    assert switch == pytest.approx(2 * T + p.lead_share * 0.2 / 5.0)
    fixed = build.controller_params(config.override(config.load(None), ["controller.preview_s=0.010"]))
    preview_f, switch_f = ad.horizon(fixed, ad.initial_state(fixed, 0.0)._replace(theta=(0.1, 1.0, -0.1)))
    assert preview_f == pytest.approx(12 * T)
    assert switch_f == pytest.approx(2 * T + fixed.lead_share * (0.2 / 10.0 + ad.LAG_SMEAR * 0.010))


def test_modes_controller_exposes_horizon_and_lag_with_feedback_too():
    c = build.controller(cfg("controller.feedback={kp: 0.1, ki: 5}"))
    st = c.initial_state(c.params, 0.0)
    assert c.horizon is not None and c.lag is not None
    assert c.horizon(st)[0] == pytest.approx(2 * T)
    assert c.lag(st)[1] == 2
    assert modes.carry_state(c, st) is st
    fixed = build.controller(config.override(config.load(None), ["controller.mode=bouc-wen", "controller.preview_s=0.01"]))
    assert fixed.horizon is None and fixed.lag is None and fixed.delay_ticks == 12


def test_a_rival_mode_gets_the_drives_lag_too_and_pairs_by_it():
    """modes.with_lag: bouc-wen with preview_s auto estimates D from the motor (Eqn 14), previews
    by it and runs its own law with round(D̂) (and γ ≤ 2/D)."""
    c = build.controller(cfg("controller.mode=bouc-wen"))
    assert c.lag_params is not None and c.horizon is not None
    pp = pm.PlantParams(drive_tau=0.012)
    ref = Reference("sine", 0.2, 0.5, 0.0)
    ps = pm.initial_state(pp, 0.0)
    st = c.initial_state(c.params, ps.motor)
    held, errs = ps.motor, []
    for k in range(6000):
        y, x = round(ps.joint / Q) * Q, round(ps.motor / Q) * Q
        ps = pm.step(pp, ps, held, T)
        preview, _ = c.horizon(st)
        tgt, tv = ref.at(k * T + preview)
        st, out = c.step(c.params, st, ad.ControllerInput(ref.at(k * T)[0], tgt, tv, y, True, 0.0, x, True))
        held = out.command
        errs.append(out.error)
    lag_s, n, d, _ = c.lag(st)
    assert n == 2 and lag_s == pytest.approx(0.012, abs=5e-4)
    assert len(st.inner.history) == round(d)                 # its regressor ring follows the estimate
    assert c.horizon(st)[0] == pytest.approx(d * T)
    tail = errs[3000:]
    assert math.sqrt(sum(e * e for e in tail) / len(tail)) < 0.02     # it tracks (none: ~0.05 rad)


@pytest.mark.parametrize("tau, residual", [(0.0, 0.0), (0.010, 0.0), (0.010, 0.004), (0.020, -0.003)])
def test_the_error_is_paired_with_the_target_aimed_at_round_d_ticks_ago(tau, residual):
    """Eqn 4 with the estimated D: the entry of tick k − round(D̂) is the one whose target the error
    is taken against (a joint exactly there moves no estimate; one tick off, it does)."""
    from bowdend.control import lag as lagmod
    p = build.controller_params(cfg())
    beta = lagmod.beta_of_lag(tau, T)
    st = ad.initial_state(p, 0.0)
    st = st._replace(lag=st.lag._replace(beta=beta, n=2), residual=residual,
                     history=tuple((1.0, -0.01 * j, 0.0, 0.01 * j, 0.5) for j in range(p.ring)))
    d = round(lagmod.delay_ticks(st.lag) + residual / T)
    aimed = st.history[len(st.history) - d][3]
    for joint, moves in ((aimed, False), (aimed + 0.01, True)):
        inp = ad.ControllerInput(0.0, 0.0, 0.5, joint, True)            # motor not fresh: D̂ stays
        new, out = ad.step(p, st, inp)
        assert (new.theta != st.theta) == moves
        assert not out.flags & ad.ADAPT_SKIPPED


def test_the_delay_stays_between_the_transport_and_the_regressor_ring():
    """Found in review: a residual left from an earlier estimate could take D below zero (a negative
    gain and preview), and a slow drive plus the residual beyond the ring (the pairing never found
    its regressor: adaptation stopped for good)."""
    from bowdend.control import lag as lagmod
    p = build.controller_params(cfg())
    st = ad.initial_state(p, 0.0)
    low = st._replace(lag=st.lag._replace(n=1, beta=1.0), residual=-0.015)
    assert ad.delay(p, low) == 1.0 and ad.horizon(p, low)[0] == pytest.approx(T)
    high = st._replace(lag=st.lag._replace(beta=p.lag.beta_min), residual=p.residual_hi)
    assert lagmod.delay_ticks(high.lag) + p.residual_hi / T <= p.ring       # the ring holds the longest D
    hist = tuple((1.0, -0.01, 0.0, 0.01, 0.5) for _ in range(p.ring))
    out = ad.step(p, high._replace(history=hist), ad.ControllerInput(0.0, 0.0, 0.5, 0.02, True))[1]
    assert not out.flags & ad.ADAPT_SKIPPED
