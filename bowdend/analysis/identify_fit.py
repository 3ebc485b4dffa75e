"""The fitting maths of `bowdend identify` (docs/control.md, Eqn 2), on plain arrays: the
play operator, fractional delays, the drive's delay-and-lag response and the
least-squares fits of both. Kept apart from the log handling, the results and the
command (:mod:`bowdend.analysis.identify`, which re-exports every name here).
"""

from __future__ import annotations

import math
from types import ModuleType

import numpy as np

from bowdend.extras import require

MAX_FIT_SAMPLES = 60_000   # longer logs are decimated for the backlash fit (the operator is rate independent)
# scipy comes with bowdend[analysis]; these fits also make the what-if's plant (replay --set)
FITS = "fitting the plant (identify, replay --set/--plant fit)"


def _scipy(sub: str) -> ModuleType:
    """scipy.<sub>, imported only when a fit runs (CLI start-up), or the one-line UsageError."""
    return require(f"scipy.{sub}", "analysis", FITS)


# --- signal helpers ---------------------------------------------------------------------

def delayed(x: np.ndarray, d: float, at: np.ndarray | None = None, before: float | None = None) -> np.ndarray:
    """``x`` delayed by ``d`` ≥ 0 samples (fractional: linear interpolation), evaluated at
    sample indices ``at`` (default all); ``before`` (default ``x[0]``) is the value before the start."""
    n = len(x)
    k = (np.arange(n, dtype=np.float64) if at is None else at.astype(np.float64)) - d
    if before is None:
        return np.interp(k, np.arange(n, dtype=np.float64), x)
    return np.interp(k, np.arange(-1.0, n, dtype=np.float64), np.r_[before, x])


def play(x: np.ndarray, c_r: float, c_l: float, z0: float) -> np.ndarray:
    """Eqn 2 divided by m: z(k) = min(max(z(k−1), x(k) − c_r), x(k) − c_l)."""
    lo = (x - c_r).tolist()
    hi = (x - c_l).tolist()
    out = [0.0] * len(lo)
    z = z0
    for i in range(len(lo)):
        a = lo[i]
        if z < a:
            z = a
        else:
            b = hi[i]
            if z > b:
                z = b
        out[i] = z
    return np.array(out)


def quantum(values: np.ndarray) -> float:
    """The encoder step a column is quantised to (0.0 if it does not look quantised)."""
    u = np.unique(values[np.isfinite(values)])
    if len(u) < 3:
        return 0.0
    steps = np.diff(u)
    steps = steps[steps > 1e-9 * max(1.0, float(np.max(np.abs(u))))]     # not float rounding noise
    if not len(steps):
        return 0.0
    q = float(np.min(steps))
    r = (u - u[0]) / q
    return q if float(np.max(np.abs(r - np.round(r)))) < 1e-3 and len(u) < 0.9 * len(values) else 0.0


def count_reversals(x: np.ndarray, threshold: float) -> int:
    """Direction changes of ``x`` by more than ``threshold`` (a hysteresis on the extremes)."""
    if len(x) < 2:
        return 0
    count, direction, anchor = 0, 0, float(x[0])
    for v in x[:: max(1, len(x) // 20_000)].tolist():
        if direction >= 0 and v < anchor - threshold:
            count += direction > 0
            direction, anchor = -1, v
        elif direction <= 0 and v > anchor + threshold:
            count += direction < 0
            direction, anchor = 1, v
        elif (direction > 0 and v > anchor) or (direction < 0 and v < anchor):
            anchor = v
    return count


# --- the fits ---------------------------------------------------------------------------

def drive_response(command: np.ndarray, d: float, a: float, x0: float) -> np.ndarray:
    """motor(k) = motor(k−1) + a·(command(k − d) − motor(k−1)), motor(−1) = x0: a pure
    delay of ``d`` samples then the first-order lag of a drive's position loop,
    ``a = 1 − exp(−T/τ)`` (a = 1: no lag)."""
    lfilter = _scipy("signal").lfilter
    u = delayed(command, d, before=x0)        # the drive held x0 before the first command
    return lfilter([a], [1.0, a - 1.0], u, zi=[(1.0 - a) * x0])[0]


def lag_tau(a: float, period_s: float) -> float:
    """τ (s) of the lag coefficient a = 1 − exp(−T/τ)."""
    return 0.0 if a >= 1.0 else -period_s / math.log1p(-a)


def fit_motor_delay(command: np.ndarray, motor: np.ndarray, max_delay: float,
                    fresh: np.ndarray | None = None) -> tuple[float, float, float]:
    """(d samples, a, RMS residual) of motor ≈ drive_response(command, d, a); only the
    samples where ``fresh`` is true (a new motor sample arrived) count in the residual."""
    least_squares = _scipy("optimize").least_squares
    ok = np.isfinite(command) & np.isfinite(motor)
    c, x = command[ok], motor[ok]
    use = np.ones(len(c), dtype=bool) if fresh is None else np.asarray(fresh, dtype=bool)[ok]
    x0 = float(x[0])

    def res(p: np.ndarray) -> np.ndarray:
        return (drive_response(c, float(p[0]), float(p[1]), x0) - x)[use]
    best = None
    for d in np.arange(0.0, math.floor(max_delay) + 1.0):
        for tau in (0.0, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0):
            a = 1.0 if tau == 0.0 else -math.expm1(-1.0 / tau)
            cost = float(np.mean(res(np.array([d, a])) ** 2))
            if best is None or cost < best[0]:
                best = (cost, d, a)
    assert best is not None
    _, d0, a0 = best
    sol = least_squares(res, [d0, min(a0, 0.999)], bounds=([max(0.0, d0 - 2.0), 1e-4], [d0 + 2.0, 1.0]),
                        x_scale=[1.0, 0.1], diff_step=[1e-3, 1e-4])
    return float(sol.x[0]), float(sol.x[1]), float(np.sqrt(np.mean(sol.fun ** 2)))


def fit_backlash(motor: np.ndarray, joint: np.ndarray,
                 max_delay: float) -> tuple[float, float, float, float, float]:
    """(m, c_r, c_l, d_j in samples, RMS residual) of joint(k) ≈ m·B(motor(k − d_j))."""
    least_squares = _scipy("optimize").least_squares
    n = len(motor)
    step = max(1, math.ceil(n / MAX_FIT_SAMPLES))
    at = np.arange(0, n, step)
    y = joint[at]
    z0_joint = float(joint[0])

    def model(m: float, c_r: float, c_l: float, d: float) -> np.ndarray:
        return m * play(delayed(motor, d, at), c_r, c_l, z0_joint / m)

    def initial(d: float) -> tuple[float, float, float]:
        xs = delayed(motor, d, at)
        m = 1.0
        for _ in range(3):      # the branches satisfy x − y/m ∈ [c_l, c_r]
            band = xs - y / m
            c_r, c_l = (float(v) for v in np.percentile(band, [99.5, 0.5]))
            span = float(np.ptp(xs)) - (c_r - c_l)
            m = float(np.ptp(y)) / span if span > 0 else 1.0
        return m, c_r, c_l

    # Coarse scan of whole-sample delays, then a joint fit of all four parameters.
    best = None
    for d in np.arange(0.0, math.floor(max_delay) + 1.0):
        m, c_r, c_l = initial(float(d))
        cost = float(np.mean((model(m, c_r, c_l, float(d)) - y) ** 2))
        if best is None or cost < best[0]:
            best = (cost, m, c_r, c_l, float(d))
    assert best is not None
    _, m0, cr0, cl0, d0 = best
    span = float(np.ptp(motor)) + 1.0
    lo = [0.02, -span, -span, 0.0]
    hi = [50.0, span, span, max(max_delay, 1e-9)]
    p0 = np.clip([m0, cr0, cl0, d0], np.array(lo) + 1e-12, np.array(hi) - 1e-12)
    width = max(cr0 - cl0, 1e-4)
    sol = least_squares(lambda p: model(*p) - y, p0, bounds=(lo, hi),
                        x_scale=[0.1, 0.1 * width, 0.1 * width, 1.0], diff_step=[1e-4, 1e-3, 1e-3, 1e-2])
    m, c_r, c_l, d = (float(v) for v in sol.x)
    return m, c_r, c_l, d, float(np.sqrt(np.mean(sol.fun ** 2)))
