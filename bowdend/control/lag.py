"""The drive's lag, estimated online from the commands sent and the motor encoder read back.

Why: the preview of docs/control.md (Eqn 8) and the pairing of each error with the command
that aimed at it (Eqn 4) need the delay D between a command and its effect. A user does not
know their drive's position-loop lag, and with it wrong the lag's velocity-shaped error looks
like backlash to the adaptive law. The command → motor-encoder path is observable every tick,
so D is estimated while tracking (docs/control.md, "The drive's lag, found online", Eqn 14).

Model, per candidate transport n (ticks between a command and the first sample it shows in):

    x(k) − x(k−1) = β_n · (v(k−n) − x(k−1)) + r(k)           0 < β ≤ 1                 (14)

a first-order drive, exactly discretised (β = 1 − e^(−T/τ)); β = 1 is an ideal drive. One
scalar least-squares fit per n with exponential forgetting, so it follows a drive that
changes and forgets the start; samples with a large residual r (a speed-saturated drive, a
skipped deadline, a bad sample) are down-weighted (Huber weight with a winsorised scale),
so they cannot drag the estimate. A fit is used once it is excited and explains most of the
motion (a motor at rest, encoder noise only, would otherwise read as an ideal drive). The n
with the smallest residual wins. The delay the
controller uses is the model's low-frequency (group) delay, D̂ = n + (1 − β)/β ticks, what a
slowly varying command sees: x(t) ≈ v(t − D̂·T).

Pure functions of (params, state, sample), like the controller step that carries the state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

HUBER = 3.0          # residuals beyond HUBER·scale get the weight HUBER·scale/|r|
SCALE_S = 0.1        # the residual scale's own memory: short, so a bad first sample is soon forgotten
MIN_R2 = 0.75        # a fit must explain this share of the motor's motion (noise at rest explains ½)


@dataclass(frozen=True, slots=True)
class LagParams:
    period_s: float
    transports: tuple[int, ...] = (1, 2, 3, 4)    # candidate n, ticks
    initial_transport: int = 2                    # used until the motion says otherwise
    initial_lag_s: float = 0.0                    # the drive's lag assumed before the estimate
    memory_s: float = 2.0                         # forgetting time constant of the fit
    max_lag_s: float = 0.1                        # a position loop slower than this is not tracked
    min_excitation: float = 1e-4                  # rad²: Σ w·φ² a fit needs before it is used

    def __post_init__(self) -> None:
        if self.transports != tuple(range(1, len(self.transports) + 1)):
            raise ValueError(f"transports must be 1, 2, ..., N, got {self.transports}")
        if self.initial_transport not in self.transports:
            raise ValueError(f"initial_transport {self.initial_transport} is not among {self.transports}")

    @property
    def forget(self) -> float:
        return 1.0 - self.period_s / self.memory_s

    @property
    def beta_min(self) -> float:
        return -math.expm1(-self.period_s / self.max_lag_s)

    @property
    def max_ticks(self) -> int:
        """The longest delay D̂ can reach, in whole ticks (the regressor ring's length)."""
        return max(self.transports) + math.ceil(self.max_lag_s / self.period_s)


class LagState(NamedTuple):
    x_prev: float                      # the previous motor sample (NaN: none to pair with)
    syy: float
    spp: tuple[float, ...]             # per candidate: Σ w·φ²
    spy: tuple[float, ...]             #                Σ w·φ·y
    scale2: float                      # winsorised mean square of the residual
    n: int                             # the chosen transport
    beta: float                        # its β


def beta_of_lag(lag_s: float, period_s: float) -> float:
    return 1.0 if lag_s <= 0.0 else -math.expm1(-period_s / lag_s)


def initial(params: LagParams) -> LagState:
    z = (0.0,) * len(params.transports)
    return LagState(math.nan, 0.0, z, z, 0.0, params.initial_transport,
                    max(params.beta_min, beta_of_lag(params.initial_lag_s, params.period_s)))


def delay_ticks(state: LagState) -> float:
    """D̂ = n + (1 − β)/β: the delay of a slowly varying command, in (fractional) ticks."""
    return state.n + (1.0 - state.beta) / state.beta


def drive_lag_s(state: LagState, period_s: float) -> float:
    """τ̂ = −T/ln(1 − β), the drive's time constant (0: an ideal drive)."""
    return 0.0 if state.beta >= 1.0 else -period_s / math.log1p(-state.beta)


def observe(params: LagParams, state: LagState, motor: float, fresh: bool, commands: tuple[float, ...]) -> LagState:
    """One tick's motor sample: ``update`` when it is fresh and ``commands`` (newest first) go
    back far enough; a stale sample breaks the pair, an early one only starts it."""
    if not fresh:
        return state._replace(x_prev=math.nan)
    if len(commands) < params.transports[-1]:
        return state._replace(x_prev=motor)
    return update(params, state, motor, commands)


def update(params: LagParams, state: LagState, motor: float, commands: tuple[float, ...]) -> LagState:
    """One fresh motor sample ``motor`` = x(k); ``commands[i]`` = v(k−1−i), newest first (at
    least max(transports) of them). A NaN sample breaks the pair: the next one starts again."""
    x0 = state.x_prev
    if not math.isfinite(motor):
        return state._replace(x_prev=math.nan)
    if not math.isfinite(x0):
        return state._replace(x_prev=motor)
    ns = params.transports                 # 1, 2, ..., N (LagParams checks it)
    phis = [c - x0 for c in commands[:len(ns)]]
    for f in phis:                         # a command that was not finite (never sent) breaks the pair too
        if not math.isfinite(f):
            return state._replace(x_prev=motor)
    y = motor - x0
    k = state.n - 1
    r = y - state.beta * phis[k]
    r2 = r * r
    s2 = state.scale2
    lam = params.forget
    mu = params.period_s / SCALE_S
    if s2 > 0.0 and r2 > HUBER * HUBER * s2:
        w = HUBER * math.sqrt(s2 / r2)
        s2 += mu * (HUBER * HUBER - 1.0) * s2          # winsorised: an outlier counts as 3 σ
    else:
        w = 1.0
        s2 = s2 + mu * (r2 - s2) if s2 > 0.0 else r2
    wy = w * y
    syy = lam * state.syy + wy * y
    spp = tuple([lam * a + w * f * f for a, f in zip(state.spp, phis)])
    spy = tuple([lam * b + wy * f for b, f in zip(state.spy, phis)])
    best, best_res, cur_res = -1, math.inf, math.inf
    bmin, exc, r2min = params.beta_min, params.min_excitation, MIN_R2 * syy
    for i, a in enumerate(spp):
        if a < exc:
            continue
        b = spy[i]
        if b * b < r2min * a:
            continue
        beta = b / a
        beta = bmin if beta < bmin else (1.0 if beta > 1.0 else beta)
        res = syy - 2.0 * beta * b + beta * beta * a
        if res < best_res:
            best, best_res = i, res
        if i == k:
            cur_res = res
    n_new, beta_new = state.n, state.beta
    if best >= 0:
        # keep the current transport unless another explains the motion clearly better
        i = best if best == k or best_res < 0.9 * cur_res else k
        n_new = i + 1
        beta = spy[i] / spp[i]
        beta_new = bmin if beta < bmin else (1.0 if beta > 1.0 else beta)
    return LagState(motor, syy, spp, spy, s2, n_new, beta_new)
