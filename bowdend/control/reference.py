"""Reference trajectories θ_d(t), θ̇_d(t) as pure functions of time.

Time is the tick's nominal time (tick index × period), never a clock read, so a
replay recomputes the same reference and a skipped tick simply jumps ahead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class Reference:
    kind: str            # sine | triangle | constant
    amplitude: float     # rad
    frequency: float     # Hz
    offset: float        # rad, added to the trajectory (the daemon fills it from the joint at start when unset)
    phase: float = 0.0   # rad

    def at(self, t: float) -> tuple[float, float]:
        """(θ_d, θ̇_d) at time t seconds after the start of RUNNING."""
        if self.kind == "constant":
            return self.offset, 0.0
        w = 2.0 * math.pi * self.frequency
        if self.kind == "sine":
            a = w * t + self.phase
            return self.offset + self.amplitude * math.sin(a), self.amplitude * w * math.cos(a)
        if self.kind == "triangle":
            # Same zero crossing and peak as the sine; slope 4·A·f.
            x = (self.frequency * t + self.phase / (2.0 * math.pi) + 0.25) % 1.0
            slope = 4.0 * self.amplitude * self.frequency
            if x < 0.5:
                return self.offset + self.amplitude * (4.0 * x - 1.0), slope
            return self.offset + self.amplitude * (3.0 - 4.0 * x), -slope
        raise ValueError(f"unknown reference kind {self.kind!r}")

    def peak_velocity(self) -> float:
        if self.kind == "constant":
            return 0.0
        if self.kind == "triangle":
            return 4.0 * self.amplitude * self.frequency
        return 2.0 * math.pi * self.frequency * self.amplitude


KINDS = ("sine", "triangle", "constant")


# --- sources: what the loop asks for θ_d each tick, whatever the reference is ---------------
REF_BLEND = 1 << 11      # bowdend.log.schema.Flag.REF_BLEND: a change is blending in


class Shifted:
    """A file's trajectory placed on the joint: θ_d(t) = offset + θ_file(t)."""

    __slots__ = ("inner", "offset")

    def __init__(self, inner: Any, offset: float) -> None:
        self.inner, self.offset = inner, offset

    def at(self, t: float) -> tuple[float, float]:
        p, v = self.inner.at(t)
        return self.offset + p, v


class Timed:
    """A reference that is a function of time (a formula, a file): the tick's sample is
    at(t) and at(t + preview). After a change anchored at t0 the jump between the old
    reference and the new one fades out over the blend time (quintic in position, with the
    velocity mismatch fading alike), so a change never steps the target; before t0 (the
    reference of the first D ticks, which lags the target) the whole offset applies."""

    def __init__(self, fn: Any, preview_s: float, *, end_s: float | None = None, t0: float = 0.0,
                 dp: float = 0.0, dv: float = 0.0, blend_s: float = 0.0) -> None:
        self.fn, self.preview_s, self.end_s = fn, preview_s, end_s
        self.t0, self.dp, self.dv = t0, dp, dv
        self.blend_s = blend_s if (dp or dv) else 0.0
        self._at = fn.at if not self.blend_s else self._blended

    def _blended(self, t: float) -> tuple[float, float]:
        p, v = self.fn.at(t)
        tau = t - self.t0
        if tau >= self.blend_s:
            return p, v
        if tau < 0.0:       # before the anchor (the reference lags the target it was): the offset whole
            return p + self.dp + self.dv * tau, v + self.dv
        tb = self.blend_s
        u = tau / tb
        w = 1.0 - u
        g = 1.0 - u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)         # 1 → 0, flat at both ends
        dg = -30.0 * u * u * w * w / tb
        h = tau * w * w * w                                            # 0 → 0, slope 1 → 0
        dh = w * w * (1.0 - 4.0 * u)
        return p + self.dp * g + self.dv * h, v + self.dp * dg + self.dv * dh

    def step(self, tick: int, t_s: float, arrived: Any,
             preview_s: float | None = None) -> tuple[tuple[float, float, float, float, int], None]:
        """``preview_s``: this tick's preview (the controller's estimate; None: the fixed one)."""
        at = self._at
        ref, ref_v = at(t_s)
        tgt, tgt_v = at(t_s + (self.preview_s if preview_s is None else preview_s))
        flags = REF_BLEND if self.blend_s and t_s - self.t0 < self.blend_s else 0
        return (ref, ref_v, tgt, tgt_v, flags), None

    def velocity_at(self, t_s: float) -> float:
        """θ̇_d(t_s): the future is known, so the side switch may look further ahead than the target."""
        return self._at(t_s)[1]

    def commit(self, token: Any, flags: int) -> None:
        pass

    def ended(self, t_s: float) -> bool:
        return self.end_s is not None and t_s >= self.end_s


def blend_time(dp: float, blend_s: float, max_velocity: float) -> float:
    """The blend lasts at least blend_s, and long enough that fading a jump of dp adds at
    most half the velocity bound (the quintic's peak slope is 1.875·dp/T)."""
    return max(blend_s, 3.75 * abs(dp) / max_velocity) if max_velocity > 0 else blend_s
