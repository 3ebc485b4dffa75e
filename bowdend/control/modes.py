"""Every controller mode behind one shape, so the loop and replay never branch on it.

A ``Controller`` bundles a mode's frozen params with its pure ``initial_state`` and
``step`` (same ``ControllerInput`` → ``ControllerOutput`` contract as
``adaptive.step``) and ``estimates(state) -> (m, c_r, c_l)``, what the log's m/c_r/c_l
fields carry for that mode (the backlash-equivalent asymptotes for the hysteresis
models).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable, NamedTuple

from bowdend.control import adaptive as ad
from bowdend.control import boucwen as bw
from bowdend.control import feedback as fbk
from bowdend.control import hysteresis as hy
from bowdend.control import lag as lagmod
from bowdend.control.backlash import Backlash

ADAPTIVE_FAMILY = ("none", "fixed", "direct", "adaptive")
MODES = ADAPTIVE_FAMILY + ("hysteresis", "bouc-wen")


@dataclass(frozen=True)
class Controller:
    mode: str
    params: Any
    initial_state: Callable[[Any, float], Any]
    step: Callable[[Any, Any, ad.ControllerInput], tuple[Any, ad.ControllerOutput]]
    estimates: Callable[[Any], tuple[float, ...]]     # (m, c_r, c_l)
    delay_ticks: int
    feedback: fbk.FeedbackParams = fbk.FeedbackParams()   # for the log's metadata
    # (preview, switch) s ahead of the tick's time, before the step (adaptive.horizon); None:
    # both delay_ticks periods
    horizon: Callable[[Any], tuple[float, float]] | None = None
    # the lag estimate in the state: (τ̂ s, transport ticks, D ticks, residual s); None: preview_s fixed
    lag: Callable[[Any], tuple[float, int, float, float] | None] | None = None
    lag_params: lagmod.LagParams | None = None   # a rival mode's own estimate (with_lag), for the metadata
    lag_gamma: float = 0.0                        # with_lag's gamma_delay


def adaptive_family(params: ad.ControllerParams, feedback: fbk.FeedbackParams) -> Controller:
    if not feedback.active:   # exactly adaptive.step: bit-identical to logs without feedback
        return Controller(params.mode.value, params, ad.initial_state, ad.step,
                          lambda s: tuple(Backlash.from_theta(s.theta)), params.delay_ticks,
                          horizon=lambda s: ad.horizon(params, s),
                          lag=(lambda s: ad.lag_estimate(params, s)) if params.lag is not None else None)
    return Controller(params.mode.value, params, fbk.adaptive_initial_state,
                      lambda p, s, i: fbk.adaptive_step(p, feedback, s, i),
                      lambda s: tuple(Backlash.from_theta(s.inner.theta)), params.delay_ticks, feedback,
                      horizon=lambda s: ad.horizon(params, s.inner),
                      lag=(lambda s: ad.lag_estimate(params, s.inner)) if params.lag is not None else None)


def hysteresis(params: hy.HysteresisParams) -> Controller:
    est = params.model.asymptotes()
    return Controller("hysteresis", params, hy.initial_state, hy.step, lambda s: est, params.delay_ticks,
                      params.feedback)


def bouc_wen(params: bw.BoucWenParams) -> Controller:
    return Controller("bouc-wen", params, bw.initial_state, bw.step, lambda s: bw.asymptotes(s.theta),
                      params.delay_ticks, params.feedback)


class LagWrapped(NamedTuple):
    """A rival mode's state with the drive-lag estimate beside it (with_lag)."""
    inner: Any
    lag: lagmod.LagState
    commands: tuple[float, ...]        # the commands sent, newest first (the estimate's input)


def with_lag(ctrl: Controller, lp: lagmod.LagParams, gamma_delay: float = 0.0) -> Controller:
    """``ctrl`` (hysteresis, bouc-wen: modes without Eqns 14-17) with preview_s auto: the drive's
    lag estimated from the motor as the adaptive family does (Eqn 14), the preview and the
    mode's own pairing set to the D it gives, round(D̂) ticks (the mode's regressor ring is
    trimmed to it; with ``gamma_delay`` > 0 an adapting mode's γ is min(γ, gamma_delay/D), as the
    adaptive family's). No residual lag, no switch horizon: those are the adaptive law's."""
    depth = lp.transports[-1]
    by_d: dict[int, Any] = {}

    def params_for(params: Any, d: int) -> Any:
        got = by_d.get(d)
        if got is None or got[0] is not params:
            changes: dict[str, Any] = {"delay_ticks": d}
            if gamma_delay > 0.0 and hasattr(params, "gamma"):
                changes["gamma"] = min(params.gamma, gamma_delay / d)
            got = by_d[d] = (params, replace(params, **changes))
        return got[1]

    def init(params: Any, motor: float) -> LagWrapped:
        return LagWrapped(ctrl.initial_state(params, motor), lagmod.initial(lp), ())

    def step(params: Any, s: LagWrapped, inp: ad.ControllerInput) -> tuple[LagWrapped, ad.ControllerOutput]:
        lag = lagmod.observe(lp, s.lag, inp.motor, inp.motor_fresh, s.commands)
        d = max(1, round(lagmod.delay_ticks(lag)))
        inner = s.inner
        history = getattr(inner, "history", None)
        if history is not None and len(history) > d:
            inner = replace(inner, history=history[len(history) - d:])
        inner, out = ctrl.step(params_for(params, d), inner, inp)
        return LagWrapped(inner, lag, ((out.command,) + s.commands)[:depth]), out

    def horizon(s: LagWrapped) -> tuple[float, float]:
        preview = lagmod.delay_ticks(s.lag) * lp.period_s
        return preview, preview

    def estimate(s: LagWrapped) -> tuple[float, int, float, float]:
        return lagmod.drive_lag_s(s.lag, lp.period_s), s.lag.n, lagmod.delay_ticks(s.lag), 0.0

    return replace(ctrl, initial_state=init, step=step, estimates=lambda s: ctrl.estimates(s.inner),
                   horizon=horizon, lag=estimate, lag_params=lp, lag_gamma=gamma_delay)


def make(mode: str, base: ad.ControllerParams, feedback: fbk.FeedbackParams,
         hysteresis_model: hy.HysteresisModel | None = None, bouc_wen_shape: dict | None = None) -> Controller:
    """The controller for ``mode``; ``base`` carries the shared settings (delay, rate and
    position limits, gain, initial backlash estimates)."""
    if mode in ADAPTIVE_FAMILY:
        return adaptive_family(base, feedback)
    common: dict[str, Any] = dict(delay_ticks=base.delay_ticks, max_step=base.max_step, command_lo=base.command_lo,
                  command_hi=base.command_hi, feedback=feedback)
    if mode == "hysteresis":
        if hysteresis_model is None:
            raise ValueError("mode hysteresis needs controller.hysteresis (from `bowdend identify --model hysteresis`)")
        rival = hysteresis(hy.HysteresisParams(model=hysteresis_model, **common))
    elif mode == "bouc-wen":
        shape = dict(bouc_wen_shape or {})
        m, c_r, c_l = Backlash.from_theta(base.initial)
        kw_min = shape.get("kw_min", 1e-3)
        rival = bouc_wen(bw.BoucWenParams(initial=bw.from_backlash(m, c_r, c_l, kw_min), gamma=base.gamma,
                                          **shape, **common))
    else:
        raise ValueError(f"unknown controller mode {mode!r}")
    return with_lag(rival, base.lag, base.gamma_delay) if base.lag is not None else rival


def carry_state(new: Controller, state: Any) -> Any:
    """``state`` of a running controller in the shape ``new`` steps (a change of gains at run
    time): the adaptive family keeps its estimates and last command whether the joint
    feedback is switched on (its integral starts at 0) or off."""
    if new.mode not in ADAPTIVE_FAMILY:
        return state
    wrapped = isinstance(state, fbk.AdaptiveFeedbackState)
    if new.feedback.active and not wrapped:
        return fbk.AdaptiveFeedbackState(state, fbk.FeedbackState())
    if not new.feedback.active and wrapped:
        return state.inner
    return state


__all__ = ["ADAPTIVE_FAMILY", "MODES", "Controller", "LagWrapped", "carry_state", "make", "replace", "with_lag"]
