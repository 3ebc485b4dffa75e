"""Every controller mode behind one shape, so the loop and replay never branch on it.

A ``Controller`` bundles a mode's frozen params with its pure ``initial_state`` and
``step`` (same ``ControllerInput`` → ``ControllerOutput`` contract as
``adaptive.step``) and ``estimates(state) -> (m, c_r, c_l)``, what the log's m/c_r/c_l
fields carry for that mode (the backlash-equivalent asymptotes for the hysteresis
models).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable

from bowdend.control import adaptive as ad
from bowdend.control import boucwen as bw
from bowdend.control import feedback as fbk
from bowdend.control import hysteresis as hy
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
    # the lag estimate in the state: (τ̂ s, transport ticks, D ticks, residual s), None without one
    lag: Callable[[Any], tuple[float, int, float, float] | None] | None = None


def adaptive_family(params: ad.ControllerParams, feedback: fbk.FeedbackParams) -> Controller:
    if not feedback.active:   # exactly adaptive.step: bit-identical to logs without feedback
        return Controller(params.mode.value, params, ad.initial_state, ad.step,
                          lambda s: tuple(Backlash.from_theta(s.theta)), params.delay_ticks,
                          horizon=lambda s: ad.horizon(params, s), lag=lambda s: ad.lag_estimate(params, s))
    return Controller(params.mode.value, params, fbk.adaptive_initial_state,
                      lambda p, s, i: fbk.adaptive_step(p, feedback, s, i),
                      lambda s: tuple(Backlash.from_theta(s.inner.theta)), params.delay_ticks, feedback,
                      horizon=lambda s: ad.horizon(params, s.inner), lag=lambda s: ad.lag_estimate(params, s.inner))


def hysteresis(params: hy.HysteresisParams) -> Controller:
    est = params.model.asymptotes()
    return Controller("hysteresis", params, hy.initial_state, hy.step, lambda s: est, params.delay_ticks,
                      params.feedback)


def bouc_wen(params: bw.BoucWenParams) -> Controller:
    return Controller("bouc-wen", params, bw.initial_state, bw.step, lambda s: bw.asymptotes(s.theta),
                      params.delay_ticks, params.feedback)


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
        return hysteresis(hy.HysteresisParams(model=hysteresis_model, **common))
    if mode == "bouc-wen":
        shape = dict(bouc_wen_shape or {})
        m, c_r, c_l = Backlash.from_theta(base.initial)
        kw_min = shape.get("kw_min", 1e-3)
        return bouc_wen(bw.BoucWenParams(initial=bw.from_backlash(m, c_r, c_l, kw_min), gamma=base.gamma,
                                         **shape, **common))
    raise ValueError(f"unknown controller mode {mode!r}")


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


__all__ = ["ADAPTIVE_FAMILY", "MODES", "Controller", "carry_state", "make", "replace"]
