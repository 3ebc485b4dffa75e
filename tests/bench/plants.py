"""The plant matrix of issue 18: simulated cables nobody tuned the controller to.

Each :class:`Plant` is a ``drivers.sim.plant.PlantParams`` (the cable and its drive), a
reference, and the encoders' resolution. The matrix spans what the issue asks: drive lag
0–25 ms, dead band (c_r90 − c_l90) 0.02–0.3 rad, compliance and corner rounding (roundness,
leak), asymmetric bands, bends that change during a 40 s run, joint encoders of 12–17 bits,
motors slower than the 10 rad/s command rate limit, sine and triangle references at
0.1–1.5 Hz and 0.05–0.5 rad, and the gait file (``tests/data/gait.csv``, repeated).

Every plant is meant to be physically plausible: the reference's peak velocity stays well
under the motor's speed limit and the command rate limit (the motor must be able to follow
the reference; the dead band's jump is the controller's problem, not the plant's), slopes
near 1, compliance a few ms, bands a few degrees up to a wide, sticky sheath. The bend
schedules use absolute times: they change inside a run of ``DURATION_S`` (the bench's
default) and the last half sees the end of the change.

Importable by tests (no side effects): ``PLANTS``, ``by_name``, ``reference_for``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bowdend.control.reference import Reference, Shifted
from bowdend.control.trajectory import Trajectory, parse_csv
from drivers.sim.plant import BendSchedule, PlantParams

DURATION_S = 40.0
GAIT_CSV = Path(__file__).resolve().parents[1] / "data" / "gait.csv"


@dataclass(frozen=True)
class RefSpec:
    """A formula reference (``sine`` / ``triangle``: amplitude rad, frequency Hz) or ``file``
    (``path``, played ``time_scale`` times slower, repeated so it covers any run)."""

    kind: str
    amplitude: float = 0.0
    frequency: float = 0.0
    path: Path | None = None
    time_scale: float = 1.0

    def describe(self) -> str:
        if self.kind == "file":
            name = self.path.name if self.path else "?"
            return f"file {name}" + (f" ×{self.time_scale:g} slower" if self.time_scale != 1.0 else "") + ", repeat"
        return f"{self.kind} {self.amplitude:g} rad {self.frequency:g} Hz"


@dataclass(frozen=True)
class Plant:
    name: str
    params: PlantParams
    ref: RefSpec
    joint_bits: int
    motor_bits: int = 14
    note: str = ""

    @property
    def band(self) -> float:
        """Dead-band width at 90° (rad)."""
        return self.params.c_r90 - self.params.c_l90


def trajectory(spec: RefSpec) -> Trajectory:
    """The file as the product loads it (bowdend.runtime.trajfile.load): times scaled by
    time_scale, velocities divided by it, repeat on."""
    if spec.path is None:
        raise ValueError("a file reference needs a path")
    t, p, v = parse_csv(spec.path.read_text(encoding="utf-8"))
    tt = [x * spec.time_scale for x in t]
    vv = None if v is None else [x / spec.time_scale for x in v]
    return Trajectory.from_samples(tt, p, vv, repeat=True)


def reference_for(spec: RefSpec, joint0: float) -> tuple[Any, float]:
    """(reference with ``.at(t) -> (θ_d, θ̇_d)``, its peak velocity), placed where the joint
    starts as the product places it (formula: offset = joint; file: joint − first point)."""
    if spec.kind == "file":
        traj = trajectory(spec)
        return Shifted(traj, joint0 - traj.first), float(traj.peak_velocity())
    r = Reference(spec.kind, spec.amplitude, spec.frequency, joint0)
    return r, r.peak_velocity()


def peak_velocity(spec: RefSpec) -> float:
    return reference_for(spec, 0.0)[1]


def _p(**kw: Any) -> PlantParams:
    return PlantParams(**kw)


def _sym(band: float, skew: float = 0.0) -> dict[str, float]:
    """c_r90, c_l90 of a band of ``band`` rad; ``skew`` moves its centre off 0."""
    return {"c_r90": 0.5 * band + skew, "c_l90": -0.5 * band + skew}


_GAIT = RefSpec("file", path=GAIT_CSV)
_GAIT_SLOW = RefSpec("file", path=GAIT_CSV, time_scale=2.0)

PLANTS: tuple[Plant, ...] = (
    Plant("lag20-wide-12bit-tri",
          _p(drive_tau=0.020, leak=0.003, roundness=40.0, compliance_tau=0.003, **_sym(0.24)),
          RefSpec("triangle", 0.3, 0.8), 12, note="the issue's example: wide sticky sheath, sharp corners"),
    Plant("ideal-drive-narrow-17bit-sine",
          _p(drive_tau=0.0, compliance_tau=0.0, leak=0.0, roundness=32.0, **_sym(0.02)),
          RefSpec("sine", 0.1, 1.0), 17, note="no drive lag, no compliance, 0.02 rad band"),
    Plant("sim-default-14bit-sine",
          _p(), RefSpec("sine", 0.2, 0.5), 14, note="drivers.sim.plant defaults (10 ms), no preview given"),
    Plant("lag6-mild-15bit-sine",
          _p(drive_tau=0.006, compliance_tau=0.002, **_sym(0.08)),
          RefSpec("sine", 0.25, 0.7), 15, note="the issue's milder cable, 6 ms"),
    Plant("lag15-mild-16bit-tri",
          _p(drive_tau=0.015, compliance_tau=0.003, **_sym(0.12)),
          RefSpec("triangle", 0.2, 0.6), 16, note="the issue's milder cable, 15 ms"),
    Plant("lag25-band30-14bit-sine-0.1hz",
          _p(drive_tau=0.025, leak=0.01, roundness=24.0, **_sym(0.30)),
          RefSpec("sine", 0.5, 0.1), 14, note="longest lag, widest band, slowest and largest reference"),
    Plant("compliant15-13bit-sine-1.2hz",
          _p(drive_tau=0.008, compliance_tau=0.015, **_sym(0.06)),
          RefSpec("sine", 0.15, 1.2), 13, note="soft cable: 15 ms compliance"),
    Plant("rounded-leaky-14bit-tri",
          _p(drive_tau=0.012, leak=0.15, roundness=2.0, compliance_tau=0.004, **_sym(0.15)),
          RefSpec("triangle", 0.25, 0.4), 14, note="round corners (n = 2), 15 % leak"),
    Plant("asym-bend90-180-15bit-sine",
          _p(drive_tau=0.010, c_r90=0.09, c_l90=-0.02, bend=BendSchedule(90.0, 180.0, 15.0, 25.0)),
          RefSpec("sine", 0.2, 0.6), 15, note="asymmetric band whose centre moves as the bend grows 90→180°"),
    Plant("bend180-60-fast-14bit-sine",
          _p(drive_tau=0.010, slope_drop=0.06, bend=BendSchedule(180.0, 60.0, 24.0, 25.0), **_sym(0.10)),
          RefSpec("sine", 0.2, 0.9), 14, note="the sheath straightened within 1 s at 24 s"),
    Plant("slowmotor3-lag10-14bit-sine",
          _p(drive_tau=0.010, drive_max_vel=3.0, **_sym(0.10)),
          RefSpec("sine", 0.1, 1.0), 14, note="a 3 rad/s motor: the band's jump is speed limited"),
    Plant("slowmotor5-lag18-12bit-tri",
          _p(drive_tau=0.018, drive_max_vel=5.0, leak=0.01, **_sym(0.20)),
          RefSpec("triangle", 0.4, 0.5), 12, note="5 rad/s motor, wide band, coarse joint encoder"),
    Plant("fast-small-17bit-sine-1.5hz",
          _p(drive_tau=0.004, compliance_tau=0.002, **_sym(0.04)),
          RefSpec("sine", 0.05, 1.5), 17, note="smallest, fastest reference"),
    Plant("large-1.5hz-lag8-16bit-sine",
          _p(drive_tau=0.008, drive_max_vel=20.0, **_sym(0.05)),
          RefSpec("sine", 0.3, 1.5), 16, note="the fastest reference: 2.8 rad/s peak"),
    Plant("gait-file-lag12-14bit",
          _p(drive_tau=0.012, compliance_tau=0.005, **_sym(0.10)),
          _GAIT, 14, note="tests/data/gait.csv, 2.7 rad/s peak"),
    Plant("gait-file-slow-lag22-wide-13bit",
          _p(drive_tau=0.022, roundness=8.0, leak=0.03, **_sym(0.20, 0.02)),
          _GAIT_SLOW, 13, note="the gait at half speed on a long-lag, wide, off-centre band"),
)


def by_name(names: str | None) -> tuple[Plant, ...]:
    """The plants named in a comma-separated list (all when None/empty); ValueError on an unknown name."""
    if not names:
        return PLANTS
    table = {p.name: p for p in PLANTS}
    out = []
    for n in names.split(","):
        n = n.strip()
        if n not in table:
            raise ValueError(f"unknown plant {n!r} (known: {', '.join(table)})")
        out.append(table[n])
    return tuple(out)


def quantum(bits: int) -> float:
    """One count of a ``bits``-bit encoder over a turn (rad)."""
    return 2.0 * math.pi / (1 << bits)
