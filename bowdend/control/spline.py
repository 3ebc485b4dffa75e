"""The cubic interpolating spline's derivatives at its knots, in numpy alone.

Why not scipy's ``CubicSpline``: a trajectory file (``reference.kind: file``) is read by
``run`` and ``check-config``, which the lean core (``pip install bowdend``, no scipy) runs.
This is the same spline: the same linear system for the slopes as
``scipy.interpolate.CubicSpline`` (its rows, its special cases for 2 and 3 knots, its
condensed periodic system), solved by cyclic reduction instead of LAPACK's banded LU, and
the second derivative read off the same cubic Hermite pieces. The results agree with scipy
to rounding (tests/unit/test_spline.py compares them to 1e-12 where scipy is installed).

Cyclic reduction is vectorised (log2 n numpy passes, no Python loop over the knots) and
stable on the diagonally dominant systems it is given: the not-a-knot end rows, which are
not dominant, are eliminated into their neighbours first.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BOUNDARIES", "knot_derivatives", "slopes", "solve_tridiagonal"]

BOUNDARIES = ("clamped", "not-a-knot", "periodic")


def solve_tridiagonal(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """x of ``a[i] x[i-1] + b[i] x[i] + c[i] x[i+1] = d[i]`` (a[0] and c[-1] are ignored), by
    cyclic reduction: the odd rows are folded into the even ones, the half-size system solved
    the same way, then the odd unknowns back-substituted. For diagonally dominant systems."""
    a = np.array(a, dtype=float)
    c = np.array(c, dtype=float)
    a[0] = 0.0
    c[-1] = 0.0
    return _reduce(a, np.asarray(b, dtype=float), c, np.asarray(d, dtype=float))


def _reduce(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    n = len(b)
    if n == 1:
        return d / b
    ae, be, ce, de = a[0::2], b[0::2], c[0::2], d[0::2]
    ao, bo, co, do = a[1::2], b[1::2], c[1::2], d[1::2]
    ne, no = len(be), len(bo)
    alpha = np.zeros(ne)                 # even row k: minus its left odd neighbour's share
    alpha[1:] = -ae[1:] / bo[:ne - 1]
    gamma = np.zeros(ne)                 # and its right odd neighbour's (none for a last even row)
    gamma[:no] = -ce[:no] / bo
    left_a = np.zeros(ne)
    left_a[1:] = ao[:ne - 1]
    left_c = np.zeros(ne)
    left_c[1:] = co[:ne - 1]
    left_d = np.zeros(ne)
    left_d[1:] = do[:ne - 1]
    right_a = np.zeros(ne)
    right_a[:no] = ao
    right_c = np.zeros(ne)
    right_c[:no] = co
    right_d = np.zeros(ne)
    right_d[:no] = do
    xe = _reduce(alpha * left_a, be + alpha * left_c + gamma * right_a, gamma * right_c,
                 de + alpha * left_d + gamma * right_d)
    x = np.empty(n)
    x[0::2] = xe
    nxt = np.zeros(no)                   # the even unknown right of each odd one (none past the end)
    nxt[:len(xe) - 1] = xe[1:]
    x[1::2] = (do - ao * xe[:no] - co * nxt) / bo
    return x


def slopes(x: np.ndarray, y: np.ndarray, bc: str) -> np.ndarray:
    """The first derivative at every knot of the C² cubic spline through (x, y), as
    ``CubicSpline(x, y, bc_type=bc)`` finds it. ``bc``: clamped (zero slope at both ends),
    not-a-knot, periodic (y[-1] must equal y[0])."""
    if bc not in BOUNDARIES:
        raise ValueError(f"bc must be one of {BOUNDARIES}, not {bc!r}")
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    n = len(x)
    if n < 2 or len(y) != n:
        raise ValueError("at least 2 knots, and as many values")
    dx = np.diff(x)
    if not np.all(dx > 0):
        raise ValueError("x must increase")
    if bc == "periodic" and y[-1] != y[0]:
        raise ValueError("periodic: y[-1] must equal y[0]")
    slope = np.diff(y) / dx
    if n == 2:                           # scipy: a straight line (clamped: zero slopes)
        return np.zeros(2) if bc == "clamped" else np.full(2, slope[0])
    if n == 3 and bc == "not-a-knot":    # both conditions are one: the parabola through the points
        A = np.array([[1.0, 1.0, 0.0], [dx[1], 2.0 * (dx[0] + dx[1]), dx[0]], [0.0, 1.0, 1.0]])
        rhs = np.array([2.0 * slope[0], 3.0 * (dx[0] * slope[1] + dx[1] * slope[0]), 2.0 * slope[1]])
        return np.linalg.solve(A, rhs)
    if n == 3 and bc == "periodic":
        return np.full(3, np.sum(slope / dx) / np.sum(1.0 / dx))
    # rows 1..n-2: dx[i] s[i-1] + 2 (dx[i-1] + dx[i]) s[i] + dx[i-1] s[i+1] = rhs[i]
    lower = np.zeros(n)
    diag = np.zeros(n)
    upper = np.zeros(n)
    rhs = np.zeros(n)
    lower[1:-1] = dx[1:]
    diag[1:-1] = 2.0 * (dx[:-1] + dx[1:])
    upper[1:-1] = dx[:-1]
    rhs[1:-1] = 3.0 * (dx[1:] * slope[:-1] + dx[:-1] * slope[1:])
    if bc == "periodic":
        return _periodic(dx, slope, lower, diag, upper, rhs)
    if bc == "clamped":
        s = np.zeros(n)
        s[1:-1] = solve_tridiagonal(lower[1:-1], diag[1:-1], upper[1:-1], rhs[1:-1])
        return s
    # not-a-knot, n >= 4. Row 0: dx[1] s0 + (x2 - x0) s1 = r0; row n-1: (x[-1] - x[-3]) s[-2] +
    # dx[-2] s[-1] = r[-1]. Row 1 minus row 0 and row n-2 minus row n-1 drop s0 and s[-1].
    d0, dn = x[2] - x[0], x[-1] - x[-3]
    r0 = ((dx[0] + 2.0 * d0) * dx[1] * slope[0] + dx[0] ** 2 * slope[1]) / d0
    rn = (dx[-1] ** 2 * slope[-2] + (2.0 * dn + dx[-1]) * dx[-2] * slope[-1]) / dn
    lo, di, up, r = lower[1:-1].copy(), diag[1:-1].copy(), upper[1:-1].copy(), rhs[1:-1].copy()
    di[0] = dx[0] + dx[1]
    r[0] -= r0
    di[-1] = dx[-2] + dx[-1]
    r[-1] -= rn
    s = np.empty(n)
    s[1:-1] = solve_tridiagonal(lo, di, up, r)
    s[0] = (r0 - d0 * s[1]) / dx[1]
    s[-1] = (rn - dn * s[-2]) / dx[-2]
    return s


def _periodic(dx: np.ndarray, slope: np.ndarray, lower: np.ndarray, diag: np.ndarray, upper: np.ndarray,
              rhs: np.ndarray) -> np.ndarray:
    """scipy's periodic case: n-1 unknowns (s[-1] = s[0]), a cyclic system condensed to n-2
    and two tridiagonal solves (the corner entries enter through the second)."""
    n = len(dx) + 1
    m = n - 2
    lo, di, up, r = lower[:m].copy(), diag[:m].copy(), upper[:m].copy(), rhs[:n - 1].copy()
    di[0] = 2.0 * (dx[-1] + dx[0])
    up[0] = dx[-1]
    r[0] = 3.0 * (dx[0] * slope[-1] + dx[-1] * slope[0])
    r[-1] = 3.0 * (dx[-1] * slope[-2] + dx[-2] * slope[-1])
    e = np.zeros(m)
    e[0] = -dx[0]
    e[-1] = -dx[-3]
    s1 = solve_tridiagonal(lo, di, up, r[:m])
    s2 = solve_tridiagonal(lo, di, up, e)
    last = (r[-1] - dx[-2] * s1[0] - dx[-1] * s1[-1]) / (2.0 * (dx[-1] + dx[-2]) + dx[-2] * s2[0] + dx[-1] * s2[-1])
    s = np.empty(n)
    s[:m] = s1 + last * s2
    s[m] = last
    s[-1] = s[0]
    return s


def knot_derivatives(x: np.ndarray, y: np.ndarray, bc: str) -> tuple[np.ndarray, np.ndarray]:
    """(first, second derivative) at every knot, as ``CubicSpline(x, y, bc_type=bc)(x, 1)`` and
    ``(x, 2)`` give them: each knot read on the piece that starts there, the last on the last."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    s = slopes(x, y, bc)
    dx = np.diff(x)
    slope = np.diff(y) / dx
    t = (s[:-1] + s[1:] - 2.0 * slope) / dx          # scipy's CubicHermiteSpline coefficients
    c0 = t / dx
    c1 = (slope - s[:-1]) / dx - t
    d1 = s.copy()
    d2 = np.empty(len(x))
    d2[:-1] = 2.0 * c1
    h = dx[-1]
    d1[-1] = (3.0 * c0[-1] * h + 2.0 * c1[-1]) * h + s[-2]
    d2[-1] = 6.0 * c0[-1] * h + 2.0 * c1[-1]
    return d1, d2
