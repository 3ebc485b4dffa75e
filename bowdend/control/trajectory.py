"""A trajectory read from a file, as θ_d(t), θ̇_d(t) at any time: C² piecewise quintics.

Built once (numpy), evaluated every tick in plain Python floats: one bisect over the
knots and a Horner polynomial, so a tick pays O(log n) and allocates nothing but floats.
Every knot carries (θ, θ̇, θ̈) shared by the two segments that meet there, which is what makes
the curve C² across knots, across the repeat seam and into the hold after the end.

No I/O and no clock here: :mod:`bowdend.runtime.trajfile` reads the file and names it in errors.
"""

from __future__ import annotations

import math
from array import array
from bisect import bisect_right
from typing import Sequence

import numpy as np

from bowdend.control.spline import knot_derivatives

__all__ = ["MAX_ROWS", "Trajectory", "TrajectoryError", "fmt", "parse_csv", "parse_csv_lines"]

MAX_ROWS = 4_000_000        # > 1 h at 1 kHz; beyond that the file is not a trajectory for this loop
_DENSE = 32                 # points per segment of the dense check (a degree-5 polynomial: ample)
_CLOSED_TOL = 1e-9          # rad (rad/s): a last row this close to the first closes the loop itself
_COLUMNS = ("t", "position", "velocity")


class TrajectoryError(ValueError):
    """A bad trajectory; ``line`` is the 1-based line (or row / message) of the source that is
    to blame, None when no single one is. ``reason`` is the text without the line."""

    def __init__(self, reason: str, line: int | None = None, unit: str = "line") -> None:
        super().__init__(f"{unit} {line}: {reason}" if line is not None else reason)
        self.reason, self.line, self.unit = reason, line, unit


def _number(text: str, what: str, line: int) -> float:
    s = text.strip()
    try:
        if "_" in s:            # float() takes "1_0"; a CSV number does not
            raise ValueError
        x = float(s)
    except ValueError:
        raise TrajectoryError(f"{what} {_short(s)!r} is not a number", line) from None
    if not math.isfinite(x):
        raise TrajectoryError(f"{what} {s} is not finite", line)
    return x


def fmt(x: float) -> str:
    """A value for a message: 6 digits, and a rounding error of 0 printed as 0."""
    return f"{round(x, 12) + 0.0:.6g}"


def _short(s: str, n: int = 40) -> str:
    return s if len(s) <= n else s[:n] + "..."


def parse_csv(text: str) -> tuple[list[float], list[float], list[float] | None]:
    """(t, position, velocity or None) of a CSV with a header row ``t,position[,velocity]``.

    The header's names are matched case-insensitively in any order; ``#`` starts a comment,
    blank lines are skipped. Raises :class:`TrajectoryError` naming the line. The line numbers
    land in ``TrajectoryError.line``; :func:`parse_csv_lines` also gives each row's line.
    """
    t, p, v, _lines = parse_csv_lines(text)
    return t, p, v


def parse_csv_lines(text: str) -> tuple[list[float], list[float], list[float] | None, list[int]]:
    """:func:`parse_csv` plus the source line of each row (for the checks after the build)."""
    text = text.removeprefix("\ufeff")
    cols: list[str] | None = None
    header_line = 0
    t: list[float] = []
    p: list[float] = []
    v: list[float] = []
    lines: list[int] = []
    for n, raw in enumerate(text.splitlines(), start=1):
        body = raw.split("#", 1)[0].strip()
        if not body:
            continue
        fields = body.split(",")
        if cols is None:
            cols, header_line = _header(fields, n), n
            it, ip, iv = (cols.index(c) if c in cols else -1 for c in _COLUMNS)
            continue
        if len(fields) != len(cols):
            raise TrajectoryError(f"{len(fields)} values, the header (line {header_line}) has {len(cols)}: "
                                  f"{','.join(cols)}", n)
        if len(t) >= MAX_ROWS:
            raise TrajectoryError(f"more than {MAX_ROWS} rows", n)
        tn = _number(fields[it], "t", n)
        if t and not tn > t[-1]:
            raise TrajectoryError(f"t {fields[it].strip()} is not after the previous row's {t[-1]!r} "
                                  f"(line {lines[-1]}): t must increase", n)
        t.append(tn)
        p.append(_number(fields[ip], "position", n))
        if iv >= 0:
            v.append(_number(fields[iv], "velocity", n))
        lines.append(n)
    if cols is None:
        raise TrajectoryError("no header row: the first line must be t,position[,velocity]")
    if len(t) < 2:
        raise TrajectoryError(f"{len(t)} data row{'' if len(t) == 1 else 's'} after the header: at least 2 needed",
                              lines[-1] if lines else header_line)
    return t, p, (v if iv >= 0 else None), lines


def _header(fields: list[str], line: int) -> list[str]:
    cols = [f.strip().lower() for f in fields]
    for c in cols:
        if c not in _COLUMNS:
            hint = " (the header row t,position[,velocity] comes first)" if _looks_numeric(c) else ""
            raise TrajectoryError(f"unknown column {_short(c)!r}: expected t, position and optionally velocity{hint}",
                                  line)
        if cols.count(c) > 1:
            raise TrajectoryError(f"column {c!r} appears twice", line)
    for c in ("t", "position"):
        if c not in cols:
            raise TrajectoryError(f"missing column {c!r}: the header must name t and position", line)
    return cols


def _looks_numeric(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _quintic(h: np.ndarray, p0: np.ndarray, v0: np.ndarray, a0: np.ndarray,
             p1: np.ndarray, v1: np.ndarray, a1: np.ndarray) -> np.ndarray:
    """Coefficients c0..c5 (in u = t - t_i) of the quintics matching (θ, θ̇, θ̈) at both ends."""
    dp = p1 - p0
    h2 = h * h
    c3 = (20.0 * dp - (8.0 * v1 + 12.0 * v0) * h - (3.0 * a0 - a1) * h2) / (2.0 * h2 * h)
    c4 = (-30.0 * dp + (14.0 * v1 + 16.0 * v0) * h + (3.0 * a0 - 2.0 * a1) * h2) / (2.0 * h2 * h2)
    c5 = (12.0 * dp - 6.0 * (v1 + v0) * h - (a0 - a1) * h2) / (2.0 * h2 * h2 * h)
    return np.stack([p0, v0, 0.5 * a0, c3, c4, c5], axis=1)


def _seam_length(t: np.ndarray, p: np.ndarray, v: np.ndarray | None) -> float:
    """The seam's duration: at least one (median) sample interval; long enough that its mean
    speed is at most half the file's peak speed and its change of velocity no faster than the
    file's peak acceleration (finite differences of the samples)."""
    dt = np.diff(t)
    fd = np.diff(p) / dt
    vel = v if v is not None else np.concatenate([fd[:1], 0.5 * (fd[1:] + fd[:-1]), fd[-1:]])
    seam = float(np.median(dt))
    v_ref = float(np.max(np.abs(vel)))
    if v_ref > 0.0:
        seam = max(seam, 2.0 * abs(float(p[0] - p[-1])) / v_ref)
    a_ref = float(np.max(np.abs(np.diff(vel) / dt)))
    if a_ref > 0.0:
        seam = max(seam, abs(float(vel[0] - vel[-1])) / a_ref)
    return seam


class Trajectory:
    """θ(t), θ̇(t) of a file's samples (without the offset: the caller adds it)."""

    __slots__ = ("first", "last", "duration", "period", "repeat", "_starts", "_coef", "_end", "_lines",
                 "_seam", "_scan", "_unit")

    def __init__(self, knots: np.ndarray, coef: np.ndarray, *, repeat: bool, duration: float,
                 lines: Sequence[int] | None, seam: bool, last: float, unit: str) -> None:
        if not (np.all(np.isfinite(coef)) and math.isfinite(float(knots[-1]))):
            raise TrajectoryError("the interpolation is not finite (times or positions too large)")
        self.repeat = repeat
        self.duration = duration
        self.period = float(knots[-1])
        self._end = self.period
        self._starts = knots[:-1].tolist()          # a list: bisect's fastest sequence
        self._coef = array("d")                     # 6 doubles a segment, no float objects held
        self._coef.frombytes(np.ascontiguousarray(coef, dtype=float).tobytes())
        self.first = float(coef[0, 0])
        self.last = last
        self._lines = list(lines) if lines is not None else None
        self._seam = seam
        self._unit = unit
        self._scan: tuple[np.ndarray, ...] | None = None

    @classmethod
    def from_samples(cls, t: Sequence[float], position: Sequence[float], velocity: Sequence[float] | None = None,
                     *, repeat: bool = False, lines: Sequence[int] | None = None, unit: str = "line") -> Trajectory:
        """C² interpolation of the samples, t shifted so the first is at 0. Positions only: a
        cubic spline; with velocities: quintic Hermite with accelerations from a spline of the
        velocities. Not repeat: zero velocity and acceleration at both ends (a smooth hold).
        Repeat: periodic, a seam joins the last sample back to the first (unless the last sample
        already equals the first: then its time is the period). ``lines``: each sample's source
        line (``unit`` says what the number counts in messages: line, tick, message)."""
        tt = np.asarray(t, dtype=float)
        pp = np.asarray(position, dtype=float)
        vv = None if velocity is None else np.asarray(velocity, dtype=float)
        n = len(tt)
        if n < 2 or len(pp) != n or (vv is not None and len(vv) != n):
            raise TrajectoryError("at least 2 samples, with as many positions (and velocities) as times")
        if lines is not None and len(lines) != n:
            raise ValueError("lines must give one line per sample")
        for name, arr in (("t", tt), ("position", pp), ("velocity", vv)):
            if arr is not None and not np.all(np.isfinite(arr)):
                i = int(np.flatnonzero(~np.isfinite(arr))[0])
                raise TrajectoryError(f"{name} is not finite", None if lines is None else lines[i], unit)
        bad = np.flatnonzero(np.diff(tt) <= 0.0)
        if len(bad):
            raise TrajectoryError("t must increase", None if lines is None else lines[int(bad[0]) + 1], unit)
        tt = tt - tt[0]
        duration = float(tt[-1])
        seam = False
        if repeat:
            closed = n > 2 and abs(pp[-1] - pp[0]) <= _CLOSED_TOL and (vv is None or abs(vv[-1] - vv[0]) <= _CLOSED_TOL)
            if closed:
                pp = pp.copy()
                pp[-1] = pp[0]
                if vv is not None:
                    vv = vv.copy()
                    vv[-1] = vv[0]
            else:
                seam = True
                tt = np.append(tt, tt[-1] + _seam_length(tt, pp, vv))
                pp = np.append(pp, pp[0])
                if vv is not None:
                    vv = np.append(vv, vv[0])
        # The cubic spline's derivatives at the knots (control.spline: scipy's CubicSpline, in numpy)
        if vv is None:
            vel, acc = knot_derivatives(tt, pp, "periodic" if repeat else "clamped")
        else:
            vel = vv.copy()
            if not repeat:
                vel[0] = vel[-1] = 0.0
            acc = knot_derivatives(tt, vel, "periodic" if repeat else "not-a-knot")[0]
        if repeat:
            vel[-1], acc[-1] = vel[0], acc[0]       # exactly periodic: the seam's far end is the start
        else:
            vel[0] = vel[-1] = 0.0
            acc[0] = acc[-1] = 0.0
        coef = _quintic(np.diff(tt), pp[:-1], vel[:-1], acc[:-1], pp[1:], vel[1:], acc[1:])
        return cls(tt, coef, repeat=repeat, duration=duration, lines=lines, seam=seam, last=float(pp[-1]),
                   unit=unit)

    # ------------------------------------------------------------------ the tick's path
    def at(self, t: float) -> tuple[float, float]:
        """(θ, θ̇) at t s after the start. Before 0: the first point at rest; after the end:
        repeat wraps, else the last point at rest."""
        if not t > 0.0:                 # also NaN
            return self.first, 0.0
        if t >= self._end:
            if not self.repeat:
                return self.last, 0.0
            t %= self._end
        starts = self._starts
        i = bisect_right(starts, t) - 1
        u = t - starts[i]
        c = self._coef
        k = 6 * i
        c1, c2, c3, c4, c5 = c[k + 1], c[k + 2], c[k + 3], c[k + 4], c[k + 5]
        return (c[k] + u * (c1 + u * (c2 + u * (c3 + u * (c4 + u * c5)))),
                c1 + u * (2.0 * c2 + u * (3.0 * c3 + u * (4.0 * c4 + u * 5.0 * c5))))

    # ------------------------------------------------------------------ checks (dense)
    def _dense(self) -> tuple[np.ndarray, ...]:
        """Per segment: min θ, argmin u, max θ, argmax u, max |θ̇|, its u (sampled densely)."""
        if self._scan is None:
            starts = np.asarray(self._starts, dtype=float)
            knots = np.append(starts, self._end)
            coef = np.frombuffer(self._coef, dtype=float).reshape(-1, 6)
            s = np.linspace(0.0, 1.0, _DENSE + 1)
            out = [np.empty(len(starts)) for _ in range(6)]
            step = 1 << 15
            for a in range(0, len(starts), step):
                b = min(a + step, len(starts))
                c = coef[a:b]
                u = np.diff(knots[a:b + 1])[:, None] * s
                pos = c[:, 5:6]
                for j in (4, 3, 2, 1, 0):
                    pos = c[:, j:j + 1] + u * pos
                vel = 5.0 * c[:, 5:6]
                for j in (4, 3, 2, 1):
                    vel = j * c[:, j:j + 1] + u * vel
                rows = np.arange(b - a)
                lo, hi, vx = pos.argmin(1), pos.argmax(1), np.abs(vel).argmax(1)
                for o, val in zip(out, (pos[rows, lo], u[rows, lo], pos[rows, hi], u[rows, hi],
                                        np.abs(vel[rows, vx]), u[rows, vx])):
                    o[a:b] = val
            self._scan = tuple(out)
        return self._scan

    def extremes(self) -> tuple[float, float]:
        """(min θ, max θ) of the interpolant, between the samples too."""
        d = self._dense()
        return float(d[0].min()), float(d[2].max())

    def peak_velocity(self) -> float:
        return float(self._dense()[4].max())

    def locate(self, which: str) -> tuple[float, int | None]:
        """("min" | "max" | "velocity") -> (the value, the nearest source line)."""
        d = self._dense()
        col = {"min": 0, "max": 2, "velocity": 4}[which]
        i = int(d[col].argmin() if which == "min" else d[col].argmax())
        return float(d[col][i]), self._line_near(i, float(d[col + 1][i]))

    def _line_near(self, seg: int, u: float) -> int | None:
        if self._lines is None:
            return None
        h = (self._starts[seg + 1] if seg + 1 < len(self._starts) else self._end) - self._starts[seg]
        k = seg + (1 if u > 0.5 * h else 0)
        return self._lines[k] if k < len(self._lines) else self._lines[0]    # the seam's end is the start

    def _where(self, seg: int) -> str:
        return " (in the repeat seam from the last row back to the first)" if self._seam and \
            seg == len(self._starts) - 1 else ""

    def check(self, lo: float | None, hi: float | None, vmax: float, offset: float = 0.0) -> None:
        """Raise :class:`TrajectoryError` at the earliest place where offset + θ leaves [lo, hi]
        or |θ̇| exceeds vmax (None: that bound is not checked), naming the nearest source line."""
        mn, umn, mx, umx, vabs, uv = self._dense()
        tol = 1e-9 * max(1.0, abs(vmax)) if math.isfinite(vmax) else 0.0
        found: list[tuple[int, str, float]] = []
        if lo is not None and (bad := np.flatnonzero(offset + mn < lo - 1e-12)).size:
            i = int(bad[0])
            found.append((i, f"position {fmt(offset + mn[i])} rad is below the limit {lo:g} rad", float(umn[i])))
        if hi is not None and (bad := np.flatnonzero(offset + mx > hi + 1e-12)).size:
            i = int(bad[0])
            found.append((i, f"position {fmt(offset + mx[i])} rad is above the limit {hi:g} rad", float(umx[i])))
        if (bad := np.flatnonzero(vabs > vmax + tol)).size:
            i = int(bad[0])
            found.append((i, f"velocity {fmt(vabs[i])} rad/s exceeds the limit {vmax:g} rad/s", float(uv[i])))
        if found:
            seg, reason, u = min(found, key=lambda f: f[0])
            raise TrajectoryError(reason + self._where(seg), self._line_near(seg, u), self._unit)
