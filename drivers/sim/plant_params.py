"""The simulated plant's parameters: the bend schedule, the validated parameter set and
its YAML-mapping parser (``sim.plant``), kept apart from the per-tick :func:`plant.step`.

Pure Python (``math`` and ``dataclasses`` only), like the plant it parameterises; the
model and the meaning of every field are described in :mod:`.plant`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any, ClassVar

_HALF_PI = 0.5 * math.pi
_DEG = math.pi / 180.0
_KINDS = ("bowden", "ideal")


def capstan_factor(theta: float, mu: float) -> float:
    """Capstan dead-band factor ``f(Θ) = (1 − e^(−μΘ))²/(μΘ)`` (Θ in rad, > 0)."""
    a = mu * theta
    e = -math.expm1(-a)
    return e * e / a


def band_scale(theta: float, mu: float) -> float:
    """Band width at bend ``Θ`` relative to the 90° band: ``f(Θ)/f(π/2)``."""
    return capstan_factor(theta, mu) / capstan_factor(_HALF_PI, mu)


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")


@dataclass(frozen=True)
class BendSchedule:
    """Cumulative sheath bending angle versus time: a linear ramp, constant outside.

    ``start_deg`` before ``t_start``, ``end_deg`` from ``t_end`` on, linear between.
    ``end_deg=None`` means ``end_deg = start_deg`` (a constant bend); the default is a
    constant 90°, equal to ``BendSchedule(90, 90, 0, 0)``. ``t_start == t_end`` with
    different angles is a step at ``t_start``.
    """

    start_deg: float = 90.0
    end_deg: float | None = None
    t_start: float = 0.0
    t_end: float = 0.0

    def __post_init__(self) -> None:
        end = self.start_deg if self.end_deg is None else self.end_deg
        for name, value in (("start_deg", self.start_deg), ("end_deg", end),
                            ("t_start", self.t_start), ("t_end", self.t_end)):
            _finite(f"bend.{name}", value)
        object.__setattr__(self, "start_deg", float(self.start_deg))
        object.__setattr__(self, "end_deg", float(end))
        object.__setattr__(self, "t_start", float(self.t_start))
        object.__setattr__(self, "t_end", float(self.t_end))
        if self.start_deg <= 0.0 or self.end <= 0.0:
            raise ValueError("bend angles must be > 0 deg (the capstan band vanishes at 0)")
        if self.t_end < self.t_start:
            raise ValueError(f"bend.t_end ({self.t_end}) < bend.t_start ({self.t_start})")

    @property
    def end(self) -> float:
        """end_deg as set up by __post_init__ (a number from then on; None in the field means start_deg)."""
        return self.start_deg if self.end_deg is None else self.end_deg

    @property
    def constant(self) -> bool:
        return self.start_deg == self.end_deg

    def angle_deg(self, t: float) -> float:
        """Bend angle in degrees at time ``t``."""
        if t < self.t_start:
            return self.start_deg
        if t >= self.t_end:
            return self.end
        return self.start_deg + (self.end - self.start_deg) * (
            (t - self.t_start) / (self.t_end - self.t_start))

    def angle(self, t: float) -> float:
        """Bend angle in rad at time ``t``."""
        return self.angle_deg(t) * _DEG


class _Derived:
    """Constants precomputed from PlantParams for the hot path (not a field)."""

    ideal: bool
    const: bool
    m: float
    c_r: float
    c_l: float
    s0: float
    m0: float
    s1: float
    m1: float
    t_start: float
    t_end: float
    th0: float
    dth_dt: float
    mu: float
    inv_f90: float
    m90: float
    drop_per_rad: float
    c_r90: float
    c_l90: float
    leak: float
    oml: float
    n: float
    tau_d: float
    vmax: float
    tau_c: float
    __slots__ = tuple(__annotations__)      # the names above, one list for mypy and for the slots


@dataclass(frozen=True)
class PlantParams:
    """Plant parameters; the defaults are the rounded, compliant cable at 90°.

    ``kind``: ``"bowden"`` or ``"ideal"``. Bowden fields: ``m90, slope_drop, c_r90,
    c_l90, mu, leak, roundness, drive_tau [s], drive_max_vel [rad/s],
    compliance_tau [s], bend``. Ideal fields: ``m, c_r, c_l``.
    """

    kind: str = "bowden"
    m90: float = 0.97
    slope_drop: float = 0.04
    c_r90: float = 0.055
    c_l90: float = -0.045
    mu: float = 0.15
    leak: float = 0.02
    roundness: float = 16.0
    drive_tau: float = 0.010
    drive_max_vel: float = 30.0
    compliance_tau: float = 0.003
    bend: BendSchedule = field(default_factory=BendSchedule)
    m: float = 1.0
    c_r: float = 0.05
    c_l: float = -0.05
    if TYPE_CHECKING:       # set by __post_init__, not a field (see there); ClassVar keeps mypy's dataclass
        _d: ClassVar[_Derived]  # plugin from taking it for one

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"kind must be one of {_KINDS}, got {self.kind!r}")
        if not isinstance(self.bend, BendSchedule):
            raise ValueError(f"bend must be a BendSchedule, got {type(self.bend).__name__}")
        for f in fields(self):
            if f.name in ("kind", "bend"):
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{f.name} must be a number, got {value!r}")
            object.__setattr__(self, f.name, float(value))
            if f.name != "drive_max_vel":
                _finite(f.name, value)
        if self.m <= 0.0:
            raise ValueError(f"m must be > 0, got {self.m}")
        if self.c_r < self.c_l:
            raise ValueError(f"c_r ({self.c_r}) must be >= c_l ({self.c_l})")
        if self.c_r90 <= self.c_l90:
            raise ValueError(f"c_r90 ({self.c_r90}) must be > c_l90 ({self.c_l90})")
        if self.mu <= 0.0:
            raise ValueError(f"mu must be > 0, got {self.mu}")
        if not 0.0 <= self.leak <= 1.0:
            raise ValueError(f"leak must be in [0, 1], got {self.leak}")
        if self.roundness <= 0.0:
            raise ValueError(f"roundness must be > 0, got {self.roundness}")
        if self.drive_tau < 0.0:
            raise ValueError(f"drive_tau must be >= 0, got {self.drive_tau}")
        if not self.drive_max_vel > 0.0:  # inf allowed, NaN rejected
            raise ValueError(f"drive_max_vel must be > 0 (inf: no limit), got {self.drive_max_vel}")
        if self.compliance_tau < 0.0:
            raise ValueError(f"compliance_tau must be >= 0, got {self.compliance_tau}")
        b = self.bend
        drop_per_rad = self.slope_drop / _HALF_PI
        for deg in (b.start_deg, b.end):
            if self.m90 - drop_per_rad * (deg * _DEG - _HALF_PI) <= 0.0:
                raise ValueError(f"slope m90 - slope_drop*(bend-90°)/90° is <= 0 at {deg}°")

        d = _Derived()
        d.ideal = self.kind == "ideal"
        d.m, d.c_r, d.c_l = self.m, self.c_r, self.c_l
        d.mu = self.mu
        d.inv_f90 = 1.0 / capstan_factor(_HALF_PI, self.mu)
        d.m90 = self.m90
        d.drop_per_rad = drop_per_rad
        d.const = b.constant
        d.t_start, d.t_end = b.t_start, b.t_end
        d.th0 = b.start_deg * _DEG
        d.dth_dt = ((b.end - b.start_deg) * _DEG / (b.t_end - b.t_start)
                    if b.t_end > b.t_start else 0.0)
        d.s0, d.m0 = _bend_at(d, b.start_deg * _DEG)
        d.s1, d.m1 = _bend_at(d, b.end * _DEG)
        d.c_r90, d.c_l90 = self.c_r90, self.c_l90
        d.leak = self.leak
        d.oml = 1.0 - self.leak
        d.n = self.roundness
        d.tau_d = self.drive_tau
        d.vmax = self.drive_max_vel
        d.tau_c = self.compliance_tau
        # Not a dataclass field: invisible to repr, ==, hash, fields(), asdict().
        object.__setattr__(self, "_d", d)


def _bend_at(d: _Derived, theta: float) -> tuple[float, float]:
    """(band scale, slope) at bend angle theta [rad]."""
    a = d.mu * theta
    e = -math.expm1(-a)
    return e * e / a * d.inv_f90, d.m90 - d.drop_per_rad * (theta - _HALF_PI)


def params_from_mapping(d: dict | None) -> PlantParams:
    """Build :class:`PlantParams` from a YAML mapping, e.g.
    ``{kind: bowden, bend: {start_deg: 90, end_deg: 180, t_start: 15, t_end: 25},
    drive_tau: 0.01}``. ``bend`` may also be a number (a constant angle in degrees).
    Missing keys take the defaults; ``None`` gives all defaults. An unknown key, or a
    value of the wrong type or range, raises ``ValueError`` naming the key."""
    if d is None:
        return PlantParams()
    if not hasattr(d, "items"):
        raise ValueError(f"plant config must be a mapping, got {type(d).__name__}")
    known = {f.name for f in fields(PlantParams)}
    kwargs: dict = {}
    for key, value in d.items():
        if key not in known:
            raise ValueError(f"unknown plant key {key!r} (known: {', '.join(sorted(known))})")
        if key == "kind":
            if not isinstance(value, str):
                raise ValueError(f"kind must be a string, got {value!r}")
            kwargs[key] = value
        elif key == "bend":
            kwargs[key] = _bend_from(value)
        else:
            kwargs[key] = _number(key, value)
    kind = kwargs.get("kind", PlantParams.kind)
    ideal_only = sorted(k for k in kwargs if k in _IDEAL_ONLY)
    if kind != "ideal" and ideal_only:   # silently ignored, they would simulate another plant than asked
        raise ValueError(f"{ideal_only[0]} is a key of kind ideal; the {kind} plant's are m90, c_r90, c_l90 "
                         f"(or set kind: ideal)")
    return PlantParams(**kwargs)


_IDEAL_ONLY = frozenset({"m", "c_r", "c_l"})


def _number(key: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{key} must be a number, got {value!r}")
    return float(value)


def _bend_from(value: Any) -> BendSchedule:
    if isinstance(value, BendSchedule):
        return value
    if value is None:
        return BendSchedule()
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return BendSchedule(float(value))
    if not hasattr(value, "items"):
        raise ValueError(f"bend must be a mapping or a number of degrees, got {value!r}")
    known = {f.name for f in fields(BendSchedule)}
    kwargs = {}
    for key, v in value.items():
        if key not in known:
            raise ValueError(
                f"unknown plant key 'bend.{key}' (known: {', '.join(sorted(known))})")
        if key == "end_deg" and v is None:
            continue
        kwargs[key] = _number(f"bend.{key}", v)
    return BendSchedule(**kwargs)
