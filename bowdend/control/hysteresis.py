"""Mode ``hysteresis``: the asymmetric backlash-like hysteresis model and its inverse.

The model (Su, Stepanenko, Svoboda & Leung, "Robust adaptive control of a class
of nonlinear systems with unknown backlash-like hysteresis", IEEE Trans. Autom.
Control 45(12), 2000), with direction-dependent parameters as Do, Tjahjowidodo,
Lau & Phee use for tendon-sheath / Bowden cables ("Nonlinear friction modelling
and compensation control of hysteresis phenomena for a pair of tendon-sheath
actuated surgical robots", Mech. Syst. Signal Process., 2015: an asymmetric
backlash hysteresis model whose inverse is the feedforward). Only that paper's
abstract was reachable from here; "asymmetric" is implemented as one (α, c, B)
per direction of motion::

    dw/dt = α_s |dv/dt| (c_s v − w) + B_s dv/dt,      s = up if dv/dt > 0, dn if < 0

v: motor position (the command), w: joint position, all joint-side rad. The model
is rate independent (divide by dv/dt), and on a monotone stretch of v it has the
exact solution, with d = w − c_s v and h_s = (c_s − B_s)/α_s::

    up:  d(v + Δ) = −h_up + (d + h_up) e^(−α_up Δ)        (w → c_up v − h_up)
    dn:  d(v − Δ) = +h_dn + (d − h_dn) e^(−α_dn Δ)        (w → c_dn v + h_dn)

so a tick is one ``exp``, exact for a command that moves monotonically within the
tick — no substeps, no integration error. The asymptotes are the backlash of
docs/control.md (Eqn 2): slope c, crossings c_r = h_up/c_up, c_l = −h_dn/c_dn.

Validity (checked by :meth:`HysteresisModel.violations`, enforced by
:func:`identify_hysteresis`):

1. α_s > 0, c_s > 0.
2. Orientation: the loop must lag (rising branch below the falling one),
   W = h_up + h_dn > 0 over the working range. Su et al.'s c > B is the symmetric
   special case (h > 0 on both sides).
3. Monotone output. Right after a reversal from the opposite asymptote at v₀ the
   slope is dw/dv = c_s − α_s (W + (c_dn − c_up) v₀) (either direction), and it
   only grows from there. So w is non-decreasing in v iff
   α_s (W + |c_dn − c_up| V) ≤ c_s for |v₀| ≤ V. Symmetric: 2(c − B) ≤ c, i.e.
   c/2 ≤ B < c. A model that breaks it moves the joint *backwards* after a
   reversal, which no cable does, and its inverse is not unique.
   Consequence: the sharpest valid corner is r = α W / c = 1, where the slope
   is 0 at the reversal and reaches 63 % of c one band width later; a sharp dead
   band (like the simulated cable's) is fitted as that rounded corner. Making α
   large does not sharpen the model into a backlash: d then relaxes to the new
   asymptote within 1/α, i.e. the output *drops by the band* at a reversal — a
   switch between the two asymptotes, not a dead band. The Su form is
   "backlash-like" only in its asymptotes.

The inverse (:func:`inverse_step`): given the model state (v, w) and the target,
move v in the target's direction until the model output reaches it; the scalar
equation c Δ − a (1 − e^(−αΔ)) = |Δw| is convex and increasing for a valid
model, solved by Newton from a bracket's upper end with a bisection safeguard.
The command then goes through the feedback correction, the rate limit and the
motor limits exactly as in ``adaptive.step``; the model state follows the
feedforward part of what was sent (command − correction), so a feedback
correction is not integrated a second time by the incremental inverse.

Nothing is adapted online: the parameters come from :func:`identify_hysteresis`
(an offline least-squares fit of a logged motor/joint record). Log the
equivalent backlash :meth:`HysteresisModel.asymptotes` in the m/c_r/c_l fields.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

from bowdend.control import adaptive as ad
from bowdend.control.feedback import FeedbackParams, FeedbackState, blocked_direction, feedback_step

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import ArrayLike

NEWTON_ITERATIONS = 60


@dataclass(frozen=True, slots=True)
class HysteresisModel:
    alpha_up: float
    c_up: float
    b_up: float
    alpha_dn: float
    c_dn: float
    b_dn: float
    lag_s: float = 0.0          # joint lag behind the motor found by the fit (informative: preview it)
    rms: float = math.nan       # fit residual, rad

    @property
    def h_up(self) -> float:
        return (self.c_up - self.b_up) / self.alpha_up

    @property
    def h_dn(self) -> float:
        return (self.c_dn - self.b_dn) / self.alpha_dn

    def asymptotes(self) -> tuple[float, float, float]:
        """The equivalent backlash (m, c_r, c_l): what to log in the m/c_r/c_l fields."""
        return 0.5 * (self.c_up + self.c_dn), self.h_up / self.c_up, -self.h_dn / self.c_dn

    def sharpness(self, v_span: float = 0.0) -> tuple[float, float]:
        """r_s = α_s (W + |c_dn − c_up| V) / c_s; validity needs r_s ≤ 1."""
        width = self.h_up + self.h_dn + abs(self.c_dn - self.c_up) * v_span
        return self.alpha_up * width / self.c_up, self.alpha_dn * width / self.c_dn

    def violations(self, v_span: float = 0.0) -> list[str]:
        """The validity conditions of the module docstring that fail for |v| ≤ v_span."""
        out = []
        if not (self.alpha_up > 0.0 and self.alpha_dn > 0.0):
            out.append("alpha must be > 0 in both directions")
        if not (self.c_up > 0.0 and self.c_dn > 0.0):
            out.append("c must be > 0 in both directions")
        if out:
            return out
        if self.h_up + self.h_dn - abs(self.c_dn - self.c_up) * v_span <= 0.0:
            out.append("the rising branch is not below the falling one (need h_up + h_dn > 0)")
        r_up, r_dn = self.sharpness(v_span)
        if r_up > 1.0 + 1e-12 or r_dn > 1.0 + 1e-12:
            out.append(f"output not monotone after a reversal (r_up={r_up:.3g}, r_dn={r_dn:.3g} > 1)")
        return out

    @classmethod
    def from_backlash(cls, m: float, c_r: float, c_l: float, r: float = 1.0) -> "HysteresisModel":
        """The symmetric-slope model with asymptotes (m, c_r, c_l) and corner sharpness r ≤ 1."""
        h_up, h_dn = m * c_r, -m * c_l
        alpha = r * m / (h_up + h_dn)
        return cls(alpha, m, m - alpha * h_up, alpha, m, m - alpha * h_dn)


def model_step(model: HysteresisModel, v: float, w: float, v_new: float) -> float:
    """Model output at ``v_new`` from (v, w), v moving monotonically: exact."""
    if v_new > v:
        c = model.c_up
        dss = -model.h_up
        return c * v_new + dss + (w - c * v - dss) * math.exp(-model.alpha_up * (v_new - v))
    if v_new < v:
        c = model.c_dn
        dss = model.h_dn
        return c * v_new + dss + (w - c * v - dss) * math.exp(-model.alpha_dn * (v - v_new))
    return w


def simulate(model: HysteresisModel, v: Sequence[float], w0: float) -> list[float]:
    """Model outputs for the input sequence ``v`` from w0 at v[0] (w[0] = w0)."""
    out = [w0] * len(v)
    w = w0
    for i in range(1, len(v)):
        w = model_step(model, v[i - 1], w, v[i])
        out[i] = w
    return out


def mid_band(model: HysteresisModel, v: float) -> float:
    """Halfway between the two asymptotes at v: where a cable at rest sits after a start."""
    return 0.5 * ((model.c_up * v - model.h_up) + (model.c_dn * v + model.h_dn))


def inverse_step(model: HysteresisModel, v: float, w: float, target: float) -> float:
    """The input v' that takes the model from (v, w) to output ``target``."""
    y = target - w
    if y > 0.0:
        s, c, alpha, h = 1.0, model.c_up, model.alpha_up, model.h_up
    elif y < 0.0:
        s, c, alpha, h = -1.0, model.c_dn, model.alpha_dn, model.h_dn
        y = -y
    else:
        return v
    a = s * (w - c * v) + h          # ≥ 0 inside the band
    lo, hi = 0.0, (y + (a if a > 0.0 else 0.0)) / c
    x = hi                             # convex g: Newton from the right never overshoots
    for _ in range(NEWTON_ITERATIONS):
        e = math.exp(-alpha * x)
        g = c * x - a * (1.0 - e) - y
        if g > 0.0:
            hi = x
        elif g < 0.0:
            lo = x
        else:
            break
        slope = c - a * alpha * e
        nxt = x - g / slope if slope > 0.0 else 0.5 * (lo + hi)
        if not lo < nxt < hi:
            nxt = 0.5 * (lo + hi)
        if nxt == x or hi - lo <= 1e-15 * (1.0 + abs(v)):
            break
        x = nxt
    return v + s * x


# --- the controller mode -------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class HysteresisParams:
    model: HysteresisModel
    delay_ticks: int                               # D: the target is θ_d(t_{k+D}), as adaptive.step
    max_step: float                                # rad per tick (inf: off)
    command_lo: float = -math.inf
    command_hi: float = math.inf
    feedback: FeedbackParams = field(default_factory=FeedbackParams)


@dataclass(frozen=True, slots=True)
class HysteresisState:
    command: float              # sent at the previous tick
    v: float                    # model input: the feedforward part of what was sent
    w: float                    # model output at v
    fb: FeedbackState = FeedbackState()
    blocked: int = 0


def initial_state(params: HysteresisParams, motor_position: float) -> HysteresisState:
    """Start where the motor is (nothing moves), the model cable centred in its band."""
    return HysteresisState(motor_position, motor_position, mid_band(params.model, motor_position))


def step(params: HysteresisParams, state: HysteresisState,
         inp: ad.ControllerInput) -> tuple[HysteresisState, ad.ControllerOutput]:
    error = inp.joint - inp.reference
    flags = 0
    fb, corr = feedback_step(params.feedback, state.fb, error, inp.joint_fresh, state.blocked)
    model = params.model
    feedforward = inverse_step(model, state.v, state.w, inp.target)
    if not math.isfinite(feedforward):
        feedforward = state.v
        flags |= ad.DIVERGED
    wanted = feedforward + corr
    previous = state.command
    command, limited = ad.limit_command(previous, wanted, params.max_step, params.command_lo, params.command_hi)
    flags |= limited
    v = command - corr
    w = model_step(model, state.v, state.w, v)
    new = HysteresisState(command, v, w, fb, blocked_direction(wanted, command))
    return new, ad.ControllerOutput(command, error, flags)


# --- offline identification ------------------------------------------------------------

def _model_from(p: Sequence[float] | np.ndarray, v_span: float) -> HysteresisModel:
    """p = (c_up, c_dn, W, s, r_up, r_dn) → the model with h_up = W(½ + s), h_dn = W(½ − s)
    and sharpness r_s (valid for r_s ≤ 1). |c_dn − c_up| is smoothed from above
    (√(Δc²V² + (10⁻³W)²)): the validity margin stays, and the fit's finite differences do
    not straddle a kink at c_up = c_dn (where the solver otherwise stalls)."""
    c_up, c_dn, width, shift, r_up, r_dn = (float(x) for x in p)
    h_up, h_dn = width * (0.5 + shift), width * (0.5 - shift)
    span = width + math.sqrt(((c_dn - c_up) * v_span) ** 2 + (1e-3 * width) ** 2)
    a_up, a_dn = r_up * c_up / span, r_dn * c_dn / span
    return HysteresisModel(a_up, c_up, c_up - a_up * h_up, a_dn, c_dn, c_dn - a_dn * h_dn)


def identify_hysteresis(motor: "ArrayLike", joint: "ArrayLike", dt: float, max_lag_s: float = 0.005,
                        max_samples: int = 5000, enforce_valid: bool = True) -> HysteresisModel:
    """Fit the model to a logged record: joint(k) ≈ w(motor(k − L)) (scipy least squares).

    ``motor``, ``joint``: joint-side rad, one sample per tick of ``dt`` s (non-finite
    samples are dropped), e.g. a run in mode none. The whole-tick lag L ≤ ``max_lag_s``
    (the cable's compliance, a few ms; a longer window lets a delay stand in for a
    corner the model cannot make) is scanned with quick fits, then refined at the
    best. The record is decimated to ``max_samples`` (the model is rate independent,
    so decimation only loses what happens between two kept samples). Bounds keep every
    candidate valid when ``enforce_valid`` (r ≤ 1, W > 0, c > 0); otherwise r ≤ 5.
    The record should hold several full reversals of the working stroke.

    On a cable whose dead band is sharper than the model's sharpest valid corner the
    fit has no good optimum: it trades a steeper c for a wider W along a shallow
    valley (the asymptotes are then never reached within the stroke and stop meaning
    "the backlash"). ``rms`` says how well it fits; compare it with the play-operator
    fit of ``bowdend identify``.
    """
    import numpy as np

    from bowdend.extras import require
    scipy_optimize = require("scipy.optimize", "analysis", "the hysteresis fit (identify --model hysteresis)")
    least_squares = scipy_optimize.least_squares

    x_all = np.asarray(motor, dtype=np.float64)
    y_all = np.asarray(joint, dtype=np.float64)
    ok = np.isfinite(x_all) & np.isfinite(y_all)
    x_all, y_all = x_all[ok], y_all[ok]
    if len(x_all) < 100:
        raise ValueError("identify_hysteresis needs at least 100 finite samples")
    v_span = float(np.max(np.abs(x_all)))
    r_max = 1.0 if enforce_valid else 5.0

    def data(lag: int, samples: int) -> tuple[list[float], np.ndarray]:
        n = len(x_all) - lag
        stride = max(1, math.ceil(n / samples))
        return x_all[:n][::stride].tolist(), y_all[lag:][::stride]

    def guess(xs: list[float], ys: np.ndarray) -> np.ndarray:
        xa = np.asarray(xs)
        m = 1.0
        for _ in range(3):          # on the branches x − y/m spans the band
            band = xa - ys / m
            c_r, c_l = (float(q) for q in np.percentile(band, [99.0, 1.0]))
            span = float(np.ptp(xa)) - (c_r - c_l)
            m = float(np.ptp(ys)) / span if span > 0.0 else 1.0
        width = max(m * (c_r - c_l), 1e-5)
        return np.array([m, m, width, 0.5 * m * (c_r + c_l) / width, 0.8, 0.8])

    def residual(p: np.ndarray, xs: list[float], ys: np.ndarray) -> np.ndarray:
        model = _model_from(p, v_span)
        w0 = min(max(float(ys[0]), model.c_up * xs[0] - model.h_up), model.c_dn * xs[0] + model.h_dn)
        return np.asarray(simulate(model, xs, w0)) - ys

    def fit(lag: int, samples: int, evals: int, p0: np.ndarray | None = None) -> tuple[float, np.ndarray]:
        xs, ys = data(lag, samples)
        start = guess(xs, ys) if p0 is None else p0
        big = 10.0 * (float(np.ptp(ys)) + 1.0)
        lo = np.array([1e-3, 1e-3, 1e-6, -5.0, 1e-3, 1e-3])
        hi = np.array([50.0, 50.0, big, 5.0, r_max, r_max])
        start = np.clip(start, lo + 1e-9, hi - 1e-9)
        sol = least_squares(residual, start, bounds=(lo, hi), args=(xs, ys), method="dogbox",
                            x_scale=[0.1, 0.1, 0.1 * start[2], 0.1, 0.1, 0.1], max_nfev=evals)
        return float(np.sqrt(np.mean(sol.fun ** 2))), sol.x

    max_lag = int(round(max_lag_s / dt))
    coarse = [fit(lag, min(max_samples, 2000), 100) for lag in range(0, max_lag + 1)]
    lag = int(np.argmin([c[0] for c in coarse]))
    rms, p = fit(lag, max_samples, 400, coarse[lag][1])
    m = _model_from(p, v_span)
    return HysteresisModel(m.alpha_up, m.c_up, m.b_up, m.alpha_dn, m.c_dn, m.b_dn, lag * dt, rms)
