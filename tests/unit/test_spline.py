"""control.spline: scipy's CubicSpline at the knots, in numpy (the lean core has no scipy).

Checked two ways: against facts that need no scipy (a cubic is its own not-a-knot spline, the
tridiagonal solve against a dense solve), and against scipy itself where it is installed (the
test extra has it), to 1e-12 of the values' scale, for every boundary and the special sizes."""

from __future__ import annotations

import numpy as np
import pytest

from bowdend.control import spline
from bowdend.control.trajectory import Trajectory

BCS = ("clamped", "not-a-knot", "periodic")


def grid(rng: np.random.Generator, n: int) -> np.ndarray:
    """Knots with spacings within a factor 10 of each other, at a random scale (ms to s)."""
    return np.cumsum(rng.uniform(0.1, 1.0, n)) * 10 ** rng.uniform(-3, 1)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7, 8, 16, 33, 64, 129])
def test_tridiagonal_solve_against_a_dense_solve(n):
    rng = np.random.default_rng(n)
    a, c = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
    b = (np.abs(a) + np.abs(c) + rng.uniform(0.1, 2, n)) * rng.choice([-1, 1], n)   # dominant
    d = rng.normal(size=n)
    A = np.diag(b) + np.diag(a[1:], -1) + np.diag(c[:-1], 1)
    np.testing.assert_allclose(spline.solve_tridiagonal(a, b, c, d), np.linalg.solve(A, d), rtol=0, atol=1e-12)


def test_a_cubic_is_its_own_not_a_knot_spline():
    x = np.array([0.0, 0.3, 0.5, 1.1, 1.2, 2.0, 2.7])
    y = x ** 3 - 2.0 * x ** 2 + 0.5
    d1, d2 = spline.knot_derivatives(x, y, "not-a-knot")
    np.testing.assert_allclose(d1, 3 * x ** 2 - 4 * x, atol=1e-12)
    np.testing.assert_allclose(d2, 6 * x - 4, atol=1e-12)


def test_clamped_ends_are_at_rest_and_two_knots_are_a_line():
    x = np.array([0.0, 1.0, 2.5, 3.0])
    d1, _ = spline.knot_derivatives(x, np.array([0.0, 1.0, -1.0, 2.0]), "clamped")
    assert d1[0] == 0.0 and abs(d1[-1]) < 1e-15
    np.testing.assert_array_equal(spline.slopes(np.array([0.0, 2.0]), np.array([1.0, 5.0]), "not-a-knot"), [2.0, 2.0])
    np.testing.assert_array_equal(spline.slopes(np.array([0.0, 2.0]), np.array([1.0, 5.0]), "clamped"), [0.0, 0.0])


def test_periodic_sine_has_the_cosine_for_slope():
    x = np.linspace(0.0, 2 * np.pi, 201)
    y = np.sin(x)
    y[-1] = y[0]
    d1, d2 = spline.knot_derivatives(x, y, "periodic")
    np.testing.assert_allclose(d1, np.cos(x), atol=1e-7)
    np.testing.assert_allclose(d2[:-1], -np.sin(x[:-1]), atol=1e-3)
    assert d1[0] == pytest.approx(d1[-1], abs=1e-15)   # the last knot read on the last piece, as scipy does


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="bc must be"):
        spline.slopes(np.arange(3.0), np.zeros(3), "natural")
    with pytest.raises(ValueError, match="increase"):
        spline.slopes(np.array([0.0, 1.0, 1.0]), np.zeros(3), "clamped")
    with pytest.raises(ValueError, match="periodic"):
        spline.slopes(np.arange(3.0), np.array([0.0, 1.0, 2.0]), "periodic")


def _rel(got: np.ndarray, want: np.ndarray) -> float:
    """The largest difference, relative to the values' scale."""
    return float(np.max(np.abs(got - want)) / max(np.max(np.abs(want)), 1e-300))


@pytest.mark.parametrize("bc", BCS)
def test_equal_to_scipy(bc):
    interpolate = pytest.importorskip("scipy.interpolate")
    rng = np.random.default_rng(20)
    sizes = [2, 3, 4, 5, 6, 7, 8, 9, 31, 32, 33, 1000, 4097] + list(rng.integers(10, 400, 200))
    for n in sizes:
        x = grid(rng, int(n))
        y = rng.normal(size=int(n)) * 10 ** rng.uniform(-2, 2)
        if bc == "periodic":
            y[-1] = y[0]
        ref = interpolate.CubicSpline(x, y, bc_type=bc)
        d1, d2 = spline.knot_derivatives(x, y, bc)
        if bc == "clamped" and n == 2:      # at rest at both knots: 0, to the rounding of the end's read-off
            scale = abs(y[1] - y[0]) / (x[1] - x[0])
            np.testing.assert_allclose(d1, ref(x, 1), rtol=0, atol=1e-13 * scale)
            continue
        assert _rel(d1, ref(x, 1)) < 1e-12, (n, "first")
        assert _rel(d2, ref(x, 2)) < 1e-12, (n, "second")


def _trajectory_with_scipy(t, p, v, repeat):
    """The coefficients of Trajectory.from_samples as built before control.spline (scipy)."""
    from scipy.interpolate import CubicSpline
    from bowdend.control import trajectory as tr
    tt, pp = np.asarray(t, float) - t[0], np.asarray(p, float)
    vv = None if v is None else np.asarray(v, float)
    if repeat:
        tt = np.append(tt, tt[-1] + tr._seam_length(tt, pp, vv))
        pp = np.append(pp, pp[0])
        vv = None if vv is None else np.append(vv, vv[0])
    if vv is None:
        s = CubicSpline(tt, pp, bc_type="periodic" if repeat else "clamped")
        vel, acc = s(tt, 1), s(tt, 2)
    else:
        vel = vv.copy()
        if not repeat:
            vel[0] = vel[-1] = 0.0
        acc = CubicSpline(tt, vel, bc_type="periodic" if repeat else "not-a-knot")(tt, 1)
    if repeat:
        vel[-1], acc[-1] = vel[0], acc[0]
    else:
        vel[0] = vel[-1] = acc[0] = acc[-1] = 0.0
    return tr._quintic(np.diff(tt), pp[:-1], vel[:-1], acc[:-1], pp[1:], vel[1:], acc[1:])


def _dense(coef: np.ndarray, knots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """θ and θ̇ of the quintic pieces at 17 points of each segment."""
    u = np.diff(knots)[:, None] * np.linspace(0.0, 1.0, 17)
    pos = sum(coef[:, j:j + 1] * u ** j for j in range(6))
    vel = sum(j * coef[:, j:j + 1] * u ** (j - 1) for j in range(1, 6))
    return pos, vel


@pytest.mark.parametrize("repeat", [False, True])
@pytest.mark.parametrize("with_velocity", [False, True])
def test_trajectory_is_the_one_scipy_built(repeat, with_velocity):
    pytest.importorskip("scipy.interpolate")
    rng = np.random.default_rng(7)
    for n in (2, 3, 4, 5, 50, 2000):
        t = np.cumsum(rng.uniform(0.5e-3, 1.5e-3, n))
        p = np.cumsum(rng.normal(scale=1e-3, size=n))
        v = rng.normal(size=n) if with_velocity else None
        traj = Trajectory.from_samples(t, p, v, repeat=repeat)
        knots = np.append(traj._starts, traj.period)
        got = _dense(np.frombuffer(traj._coef, dtype=float).reshape(-1, 6), knots)
        want = _dense(_trajectory_with_scipy(t, p, v, repeat), knots)
        for g, w in zip(got, want):
            assert np.max(np.abs(g - w)) <= 1e-12 * max(np.max(np.abs(w)), 1e-12), n
