"""One controller step: smooth/direct inverse backlash with the adaptive law (docs/control.md, Eqns 3-6).

A pure function of (params, state, input) → (state, output): no clock, no bus,
no logging, so the loop, the tests and ``bowdend replay --verify`` run the very
same arithmetic and a replay reproduces a rig's commands bit for bit.

Delay handling. A command sent at tick j only shows in a measurement read at
tick j + D (transport ticks of the bus plus the drive's position-loop lag).
So the command at tick j is computed for the reference at t_{j+D} (preview),
and the error read at tick k, e(k) = θ(k) − θ_d(t_k), is paired with the
regressor of the command that aimed at t_k, i.e. the one from tick k − D.
With D = 1 this is exactly the paper's e(k) / ω(k−1) pairing (docs/control.md, Eqns 7 and 8;
the order of one step: "One tick, in order" there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple

from bowdend.control import lag as lagmod
from bowdend.control.backlash import direct_switch, inverse, smooth_switch

# Output flag bits, identical to bowdend.log.schema.Flag (kept literal here so the
# pure core imports nothing from the logging package).
RATE_LIMITED = 1 << 2
PROJECTED = 1 << 4
ADAPT_SKIPPED = 1 << 5
LIMITED = 1 << 7        # command clamped into the motor position limits
DIVERGED = 1 << 8       # the update was not finite: the last good estimates were kept
MAX_HOLD_S = 0.3        # the crossing's hold assumed at most (Eqn 16)
LAG_SMEAR = 1.75        # a first-order drive stretches the crossing by about this many time constants


class Mode(str, Enum):
    NONE = "none"          # command = (previewed) reference
    FIXED = "fixed"        # smooth inverse, estimates held at their initial values
    DIRECT = "direct"      # non-smooth inverse (κ → ∞) with the adaptive law
    ADAPTIVE = "adaptive"  # smooth inverse with the adaptive law: the paper's controller


@dataclass(frozen=True, slots=True)
class ControllerParams:
    mode: Mode
    kappa: float                                   # s/rad, sharpness of the side switch
    gamma: float                                   # adaptation gain, 0 < γ < 1
    gamma_m: float                                 # Γ = diag(1, g_m, 1)
    sigma0: float                                  # σ-modification ceiling, < (1 − γ)/2
    m0_norm: float                                 # M₀: ‖Θ̂‖ above which leakage starts
    m_min: float                                   # projection: Θ̂₂ ≥ m_min (it divides)
    m_max: float                                   # projection: Θ̂₂ ≤ m_max
    initial: tuple[float, float, float]            # Θ̂(0) = (m c_r, m, m c_l)
    delay_ticks: int                               # D ≥ 1, see module docstring
    max_step: float                                # command rate limit, rad per tick (inf: off)
    command_lo: float = -math.inf                  # motor position limits, joint-side rad
    command_hi: float = math.inf
    tension_gain: float = 0.0                      # rad/N: command += gain · tension (Jeong et al.)
    # Added in #18; the defaults are the controller of older logs (they replay as they ran).
    period_s: float = 0.0                          # loop period T (the horizon's seconds)
    lag: lagmod.LagParams | None = None            # preview_s auto: D estimated online (Eqn 14)
    lead_share: float = 0.0                        # the switch leads by this share of the crossing time (Eqn 16)
    gamma_delay: float = 0.0                       # > 0: the gain is min(γ, gamma_delay/D) for the D in use
    lag_ticks: float = 0.0                         # the drive-lag part of a fixed D (preview_s · rate)
    residual_lo: float = 0.0                       # s: bounds of the adapted residual lag Θ̂₄ (Eqn 17);
    residual_hi: float = 0.0                       # both 0: not adapted
    gamma_residual: float = 0.1                    # Θ̂₄'s gain relative to γ: slower than Θ̂ (Eqn 17)

    @property
    def adapts(self) -> bool:
        return self.mode in (Mode.ADAPTIVE, Mode.DIRECT)

    @property
    def paired(self) -> bool:
        """Each regressor keeps the target it aimed at, and the update pairs by it (#18)."""
        return self.lag is not None or self.lead_share > 0.0

    @property
    def ring(self) -> int:
        """How many past regressors the state keeps: the longest delay the pairing can use."""
        if self.lag is None:
            return self.delay_ticks
        residual = math.ceil(self.residual_hi / self.period_s) if self.residual_hi > 0.0 else 0
        return max(self.delay_ticks, self.lag.max_ticks + residual + 1)


# State, input and output are made once per tick: NamedTuples, immutable like frozen
# dataclasses but built at tuple speed (0.4 vs 1.0 us each, hot, on these machines).
class ControllerState(NamedTuple):
    theta: tuple[float, float, float]
    command: float                                  # v sent at the previous tick
    side: float                                     # X_r of the previous tick
    # ω of the last D commands, oldest first; with params.paired each entry is
    # (X_r, −v, X_l, the target it aimed at, that target's velocity)
    history: tuple[tuple[float, ...], ...]
    lag: lagmod.LagState | None = None              # the drive's lag estimate (params.lag)
    residual: float = 0.0                           # Θ̂₄, s: the lag beyond the drive's (Eqn 17)


class ControllerInput(NamedTuple):
    reference: float        # θ_d(t_k)
    target: float           # θ_d(t_{k+D})
    target_velocity: float  # θ̇_d(t_{k+D})
    joint: float            # θ(k), rad
    joint_fresh: bool       # a new joint sample arrived since the previous tick
    tension: float = 0.0    # cable tension, N (0 without a sensor)
    motor: float = math.nan         # θ_m(k), aligned frame (the lag estimate's input)
    motor_fresh: bool = False
    switch_velocity: float = math.nan   # θ̇_d at the switch's horizon (NaN: target_velocity)


class ControllerOutput(NamedTuple):
    command: float
    error: float
    flags: int


def initial_state(params: ControllerParams, motor_position: float) -> ControllerState:
    """Start from where the motor is, so enabling the drive moves nothing."""
    lag = lagmod.initial(params.lag) if params.lag is not None else None
    return ControllerState(params.initial, motor_position, 0.5, (), lag)


def delay(params: ControllerParams, state: ControllerState) -> float:
    """The delay D in (fractional) ticks: estimated (Eqns 14, 17) or fixed (Eqn 7)."""
    return _delay(params, state.lag, state.residual)


def _delay(params: ControllerParams, lag: lagmod.LagState | None, residual: float) -> float:
    if lag is None:
        return float(params.delay_ticks)
    # the drive's D̂ plus the residual, never below the transport ticks, never beyond the ring
    d = lagmod.delay_ticks(lag) + (residual / params.period_s if residual else 0.0)
    return min(max(d, float(lag.n)), float(params.ring))


def lag_estimate(params: ControllerParams, state: ControllerState) -> tuple[float, int, float, float] | None:
    """(τ̂ s, transport ticks, D ticks in use, residual Θ̂₄ s) of the online estimate (None:
    preview_s is fixed)."""
    lag = state.lag
    if lag is None:
        return None
    return lagmod.drive_lag_s(lag, params.period_s), lag.n, delay(params, state), state.residual


def horizon(params: ControllerParams, state: ControllerState) -> tuple[float, float]:
    """(preview, switch) in seconds after the tick's time: where the loop evaluates the target
    (Eqn 8) and the velocity the side switch uses (Eqn 16). Known before the step: the loop
    asks for them, evaluates the reference, then steps."""
    d = delay(params, state)
    preview = d * params.period_s
    if params.lead_share <= 0.0 or not params.max_step < math.inf:
        return preview, preview
    # Eqn 16: a reversal reaches the motor after the transport ticks (a lag responds at once to a
    # turn); the joint then holds for the crossing, ≈ the band at the rate limit plus the lag's
    # smear; the switch leads so that a share of that hold falls before the reference turns.
    lag = state.lag
    if lag is not None:           # the drive's part: the residual (a compliance) delays both sides alike
        transport, lag_s = lag.n, max(0.0, lagmod.delay_ticks(lag) - lag.n) * params.period_s
    else:
        transport, lag_s = params.delay_ticks - round(params.lag_ticks), params.lag_ticks * params.period_s
    t1, t2, t3 = state.theta
    crossing = (t1 - t3) / t2 / params.max_step * params.period_s      # (ĉ_r − ĉ_l) at the rate limit
    hold = min(crossing + LAG_SMEAR * lag_s, MAX_HOLD_S)
    return preview, transport * params.period_s + params.lead_share * hold


def sigma(params: ControllerParams, norm: float) -> float:
    """Continuous switching σ-modification, docs/control.md, Eqn 5."""
    if norm <= params.m0_norm:
        return 0.0
    if norm <= 2.0 * params.m0_norm:
        return params.sigma0 * (norm / params.m0_norm - 1.0)
    return params.sigma0


def adapt(params: ControllerParams, theta: tuple[float, float, float],
          omega: tuple[float, ...], error: float,
          gamma: float | None = None) -> tuple[tuple[float, float, float], bool]:
    """Normalised gradient step with σ-modification, then projection (docs/control.md, Eqns 4-6).
    ``omega``: the regressor (its first three entries). Returns (Θ̂', projected)."""
    w1, w2, w3 = omega[0], omega[1], omega[2]
    g = (params.gamma if gamma is None else gamma) * error / (1.0 + w1 * w1 + w2 * w2 + w3 * w3)
    return _theta_step(params, theta, w1, w2, w3, g)


def _theta_step(params: ControllerParams, theta: tuple[float, float, float], w1: float, w2: float, w3: float,
                g: float) -> tuple[tuple[float, float, float], bool]:
    """Θ̂ − g·Γ·ω − σΘ̂ (g: the normalised gain times the error), then the projection of Eqn 6."""
    t1, t2, t3 = theta
    s = sigma(params, math.sqrt(t1 * t1 + t2 * t2 + t3 * t3))
    n1 = t1 - g * w1 - s * t1
    n2 = t2 - g * params.gamma_m * w2 - s * t2
    n3 = t3 - g * w3 - s * t3
    p1 = n1 if n1 >= 0.0 else 0.0
    p3 = n3 if n3 <= 0.0 else 0.0
    p2 = min(max(n2, params.m_min), params.m_max)
    return (p1, p2, p3), (p1 != n1 or p2 != n2 or p3 != n3)


def limit_command(previous: float, wanted: float, max_step: float, lo: float, hi: float) -> tuple[float, int]:
    """Rate limit (max_step per tick from the previous command), then the position limits
    (docs/control.md, Eqn 10). Shared by every mode so they all protect the motor the same way."""
    command, flags = wanted, 0
    if command > previous + max_step:
        command, flags = previous + max_step, RATE_LIMITED
    elif command < previous - max_step:
        command, flags = previous - max_step, RATE_LIMITED
    if command > hi:
        command, flags = hi, flags | LIMITED
    elif command < lo:
        command, flags = lo, flags | LIMITED
    return command, flags


def _adapted(params: ControllerParams, theta: tuple[float, float, float], omega: tuple[float, ...],
             error: float, gamma: float | None = None) -> tuple[tuple[float, float, float], int]:
    """Eqns 4-6, keeping the last good Θ̂ when the result is not finite."""
    new, projected = adapt(params, theta, omega, error, gamma)
    if math.isfinite(new[0]) and math.isfinite(new[1]) and math.isfinite(new[2]):
        return new, PROJECTED if projected else 0
    return theta, DIVERGED


def _command(params: ControllerParams, state: ControllerState, theta: tuple[float, float, float],
             inp: ControllerInput, velocity: float) -> tuple[float, float, int]:
    """(X_r, v, flags): Eqn 3 at the target with the switch at ``velocity``, then Eqns 9, 10."""
    if params.mode is Mode.NONE:
        x_r = 0.5
        wanted = inp.target
    else:
        if params.mode is Mode.DIRECT:
            x_r = direct_switch(velocity, state.side)
        else:
            x_r = smooth_switch(params.kappa, velocity)
        wanted = inverse(theta, inp.target, x_r)
    if params.tension_gain:
        # Tension feedforward: the cable's stretch under load, added before the limits.
        wanted += params.tension_gain * inp.tension
    command, limited = limit_command(state.command, wanted, params.max_step, params.command_lo, params.command_hi)
    return x_r, command, limited


def step(params: ControllerParams, state: ControllerState,
         inp: ControllerInput) -> tuple[ControllerState, ControllerOutput]:
    if params.paired:
        return _step_paired(params, state, inp)
    error = inp.joint - inp.reference
    flags = 0
    theta = state.theta
    history = state.history
    adapts = params.adapts
    if adapts:
        if inp.joint_fresh and len(history) >= params.delay_ticks and math.isfinite(error):
            theta, bits = _adapted(params, theta, history[0], error)
            flags |= bits
        else:
            flags |= ADAPT_SKIPPED

    x_r, command, limited = _command(params, state, theta, inp, inp.target_velocity)
    flags |= limited

    if adapts:
        history = history[1:] if len(history) >= params.delay_ticks else history
        history = history + ((x_r, -command, 1.0 - x_r),)
    return ControllerState(theta, command, x_r, history), ControllerOutput(command, error, flags)


def adapt_residual(params: ControllerParams, theta: tuple[float, float, float], residual: float,
                   entry: tuple[float, ...], error: float, gamma: float,
                   floor: float = -math.inf) -> tuple[tuple[float, float, float], float, int]:
    """Eqns 4-6 and 17 in one normalised step: the regressor is ω extended by the velocity the
    paired command aimed at, ω₄ = θ̇(aim), whose parameter is the lag left over, Θ₄ = the delay
    the drive's estimate does not hold (a compliant cable's, a bias of the fit). Returns (Θ̂',
    Θ̂₄', flags); Θ̂ is kept when the result is not finite. ``floor``: Θ̂₄ never takes the total
    delay below the transport ticks."""
    w1, w2, w3, w4 = entry[0], entry[1], entry[2], entry[4]
    g = gamma * error / (1.0 + w1 * w1 + w2 * w2 + w3 * w3 + w4 * w4)
    new, projected = _theta_step(params, theta, w1, w2, w3, g)
    n4 = residual - params.gamma_residual * g * w4
    p4 = min(max(n4, max(params.residual_lo, floor)), params.residual_hi)
    if not (math.isfinite(new[0]) and math.isfinite(new[1]) and math.isfinite(new[2]) and math.isfinite(p4)):
        return theta, residual, DIVERGED
    return new, p4, PROJECTED if (projected or p4 != n4) else 0


def _step_paired(params: ControllerParams, state: ControllerState,
                 inp: ControllerInput) -> tuple[ControllerState, ControllerOutput]:
    """The step of #18 (docs/control.md, Eqns 14-17): the lag estimated from the motor, each
    error paired with the target its command aimed at, the residual lag adapted with Θ̂, the
    side switch at its own horizon."""
    error = inp.joint - inp.reference
    flags = 0
    theta = state.theta
    residual = state.residual
    history = state.history
    n = len(history)
    lag = state.lag
    lp = params.lag
    if lag is not None and lp is not None:
        depth = lp.transports[-1]
        commands = tuple([-history[-i][1] for i in range(1, depth + 1)]) if n >= depth else ()
        lag = lagmod.observe(lp, lag, inp.motor, inp.motor_fresh, commands)
    d_float = _delay(params, lag, residual)
    d = max(1, round(d_float))
    if params.adapts:
        flags |= ADAPT_SKIPPED
        if inp.joint_fresh and n >= d:
            entry = history[n - d]
            aimed = inp.joint - entry[3]
            if math.isfinite(aimed):
                gamma = min(params.gamma, params.gamma_delay / d_float) if params.gamma_delay > 0.0 else params.gamma
                if params.residual_hi > params.residual_lo and lag is not None:
                    floor = (lag.n - lagmod.delay_ticks(lag)) * params.period_s
                    theta, residual, bits = adapt_residual(params, theta, residual, entry, aimed, gamma, floor)
                else:
                    theta, bits = _adapted(params, theta, entry, aimed, gamma)
                flags = (flags & ~ADAPT_SKIPPED) | bits

    velocity = inp.switch_velocity if inp.switch_velocity == inp.switch_velocity else inp.target_velocity
    x_r, command, limited = _command(params, state, theta, inp, velocity)
    flags |= limited

    history = history[1:] if n >= params.ring else history
    history = history + ((x_r, -command, 1.0 - x_r, inp.target, inp.target_velocity),)
    return (ControllerState(theta, command, x_r, history, lag, residual),
            ControllerOutput(command, error, flags))
