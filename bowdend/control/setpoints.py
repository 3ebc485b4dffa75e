"""Setpoints streamed by another program, played out on the loop's tick grid.

Pure and deterministic: fed the setpoints that arrived at a tick (their arrival is the
tick index, never a clock), it gives that tick's target θ_d(t_k + D) and reference θ_d(t_k).
So ``replay --verify`` can feed the logged setpoints back and get the same columns.

Why a play-out delay: the controller previews the reference by D ticks (control.md,
Eqn 8), and a stream has no future. A setpoint that arrives at tick a plays at tick
a + delay; with delay = D the target of tick k is the newest setpoint, and the reference
(what the joint is compared with) is the target D ticks earlier. delay 0 extrapolates
the newest setpoint D ticks ahead instead: less latency, overshoot at reversals.

Every target passes a bound: joint limits, velocity, acceleration. When it cannot be
followed within them (a jump, a resume after silence, a sender gone wild), a braking law
moves it there at the bounds, so the drive never sees a step.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any, NamedTuple, Sequence

# Tick flag bits of bowdend.log.schema.Flag (mirrored; the log layer is above this one).
REF_STALE = 1 << 9       # no setpoint within timeout: holding the last position
REF_CLIPPED = 1 << 10    # the target was bounded (joint limits, velocity, acceleration)
# Setpoint status bits of bowdend.log.schema.SetpointRecord.status.
GAP = 1                  # the sequence skipped before this setpoint
DROPPED = 2              # an old sequence number (reorder, duplicate): not used
CLIPPED = 4              # outside the joint limits: clipped
REORDER_WINDOW = 256     # a sequence this far behind the newest is a restarted sender, not a reorder
SEQ_MASK, SEQ_HALF = 0xFFFFFFFF, 1 << 31   # seq is a u32 that wraps
LEAK = 2e-4              # ticks per tick the sender-clock base creeps up (follows clock drift ≤ 200 ppm)


@dataclass(frozen=True)
class StreamParams:
    period_s: float
    preview_ticks: int          # D: the target is the reference D ticks ahead
    delay_ticks: int            # a setpoint plays this many ticks after it arrived
    timeout_ticks: int          # no setpoint for longer: hold, flagged
    max_velocity: float         # rad/s
    max_acceleration: float     # rad/s²
    lo: float = -math.inf       # joint limits, rad
    hi: float = math.inf
    offset: float | None = None  # θ_d = offset + position; None: relative to the first setpoint
    extrapolate_ticks: int = 20  # past the newest setpoint, go on at its velocity this long at most


class Sample(NamedTuple):
    """One tick's reference: (θ_d(t_k), θ̇_d(t_k), θ_d(t_k + D), θ̇_d(t_k + D), tick flags)."""
    reference: float
    reference_velocity: float
    target: float
    target_velocity: float
    flags: int


class _Point(NamedTuple):
    play: float                 # the tick it plays at
    position: float             # rad, absolute, within the limits
    velocity: float             # rad/s, NaN: not sent


class _Next(NamedTuple):
    """What a step would change (applied by commit)."""
    tick: int
    y: float
    v: float
    out_v: float
    points: list[_Point]
    last_seq: dict[int, int]
    last_arrival: int | None
    base: float | None
    offset: float | None
    prev: _Point | None
    statuses: list[int]
    counts: tuple[int, int, int, int]    # accepted, gaps, dropped, clipped setpoints


class SetpointStream:
    """The play-out state of one axis. ``step(tick, t_s, arrived)`` computes a tick without
    changing anything (the loop may run it ahead in the spin); ``commit`` keeps it."""

    def __init__(self, params: StreamParams, position: float, velocity: float = 0.0,
                 history: Sequence[tuple[float, float]] = ()) -> None:
        self.p = params
        self.y, self.v, self.out_v = position, velocity, velocity     # the bounded target
        self.points: list[_Point] = []
        self.prev: _Point | None = None         # the last point the play head passed
        self.first_tick: int | None = None      # the stream's first tick
        self.last_seq: dict[int, int] = {}      # source id → its newest sequence number
        self.last_arrival: int | None = None
        self.base: float | None = None          # arrival − t/T of the least-delayed setpoint
        self.offset = params.offset
        d = max(1, params.preview_ticks)
        # targets of the last D ticks: the reference is the oldest of them (the target of tick k − D)
        self.ring: collections.deque[tuple[float, float]] = collections.deque(maxlen=d)
        for item in list(history)[-d:]:
            self.ring.append(item)
        while len(self.ring) < d:
            self.ring.appendleft(self.ring[0] if self.ring else (position, velocity))
        self.gaps = self.dropped = self.clipped = 0
        self.stale_ticks = self.clipped_ticks = 0
        self.accepted = 0

    # --- one tick ---------------------------------------------------------------------------
    def step(self, tick: int, t_s: float, arrived: Sequence[tuple[Any, int]],
             preview_s: float | None = None) -> tuple[Sample, _Next]:
        """``arrived``: (setpoint, source id) pairs; a setpoint has seq, position, velocity, t.
        ``preview_s`` is not used: a stream plays out with the delay it started with."""
        p = self.p
        points, prev = self.points, self.prev
        last_seq, last_arrival, base, offset = self.last_seq, self.last_arrival, self.base, self.offset
        seqs = None
        statuses: list[int] = []
        gaps = dropped = clipped = 0
        if arrived:
            points = list(points)
            seqs = dict(last_seq)
            for sp, src in arrived:
                status = 0
                seq = sp.seq
                prev_seq = seqs.get(src)             # each source numbers its own setpoints
                stale = last_arrival is None or tick - last_arrival > p.timeout_ticks
                if prev_seq is not None:
                    ahead = (seq - prev_seq) & SEQ_MASK  # modulo 2**32: a wrap is not a restart
                    if ahead == 0 or ahead > SEQ_HALF:
                        if (prev_seq - seq) & SEQ_MASK < REORDER_WINDOW and not stale:
                            statuses.append(DROPPED)
                            dropped += 1
                            continue
                        base = None                      # a restarted sender: its clock too
                    elif ahead > 1:
                        status |= GAP
                        gaps += ahead - 1
                if stale:
                    base = None                          # after a silence the sender's clock starts anew
                seqs[src] = seq
                if offset is None:
                    offset = self.y - sp.position       # the first setpoint is where the target is
                pos = offset + sp.position
                if not p.lo <= pos <= p.hi:
                    pos = min(max(pos, p.lo), p.hi)
                    status |= CLIPPED
                    clipped += 1
                play = float(tick + p.delay_ticks)
                t = sp.t
                if t == t:                                # the sender's clock removes network jitter
                    cand = tick - t / p.period_s
                    if base is None or last_arrival is None:
                        base = cand
                    else:
                        base = min(base + LEAK * (tick - last_arrival), cand)
                    play = min(play, max(float(tick), base + t / p.period_s + p.delay_ticks))
                while points and points[-1].play >= play:
                    points.pop()                          # a newer setpoint for the same time wins
                points.append(_Point(play, pos, sp.velocity))
                last_arrival = tick
                statuses.append(status)
        head = tick + p.preview_ticks                     # the target's time, in ticks
        flags = 0
        # Drop the points the play head has passed (keep the one it is after).
        i = 0
        while i + 1 < len(points) and points[i + 1].play <= head:
            i += 1
        if i:
            prev = points[i - 1]
            points = points[i:]
        start = self.first_tick if self.first_tick is not None else tick
        if not points or points[0].play > head:
            want, want_v = self.y, 0.0                    # nothing to play yet: hold
            if last_arrival is None and tick - start > p.timeout_ticks:
                flags |= REF_STALE                        # none ever came: a wrong port, a sender not started
        elif len(points) > 1:
            want, want_v = _between(points[0], points[1], head, p.period_s)
        else:
            # past the newest setpoint: go on at its velocity for a sender's interval at most,
            # then hold there (where a silence longer than timeout_s holds, flagged)
            a = points[0]
            va = a.velocity if a.velocity == a.velocity else _slope(prev, a, p.period_s)
            ahead = head - a.play
            if ahead >= p.extrapolate_ticks:
                ahead, want_v = p.extrapolate_ticks, 0.0
            else:
                want_v = va
            want = a.position + va * ahead * p.period_s
            if last_arrival is not None and tick - last_arrival > p.timeout_ticks:
                want_v = 0.0
                flags |= REF_STALE
        if (want >= p.hi and (want > p.hi or want_v > 0.0)) or (want <= p.lo and (want < p.lo or want_v < 0.0)):
            want, want_v = min(max(want, p.lo), p.hi), 0.0      # at or beyond a limit, outward: held there
            flags |= REF_CLIPPED
        y, v, out_v, bounded = _bound(self.y, self.v, want, want_v, p)
        if not p.lo <= y <= p.hi:             # never beyond, whatever the braking made of it
            y, v, out_v, bounded = min(max(y, p.lo), p.hi), 0.0, 0.0, True
        if bounded:
            flags |= REF_CLIPPED
        ref_y, ref_v = self.ring[0] if p.preview_ticks > 0 else (y, out_v)
        nxt = _Next(tick, y, v, out_v, points, seqs if seqs is not None else last_seq, last_arrival, base, offset,
                    prev, statuses,
                    (len(statuses) - dropped, gaps, dropped, clipped))
        return Sample(ref_y, ref_v, y, out_v, flags), nxt

    def commit(self, nxt: _Next, flags: int) -> None:
        self.y, self.v, self.out_v = nxt.y, nxt.v, nxt.out_v
        if self.first_tick is None:
            self.first_tick = nxt.tick
        self.points, self.prev = nxt.points, nxt.prev
        self.last_seq, self.last_arrival, self.base, self.offset = nxt.last_seq, nxt.last_arrival, nxt.base, nxt.offset
        if nxt.statuses:
            a, g, d, c = nxt.counts
            self.accepted += a
            self.gaps += g
            self.dropped += d
            self.clipped += c
        if flags:
            self.stale_ticks += bool(flags & REF_STALE)
            self.clipped_ticks += bool(flags & REF_CLIPPED)
        self.ring.append((nxt.y, nxt.out_v))

    def ended(self, t_s: float) -> bool:
        return False

    def velocity_at(self, t_s: float) -> float:
        """A stream's future beyond its target is not known: NaN (the switch uses the target's)."""
        return math.nan

    def counts(self) -> dict[str, int]:
        return {"setpoints": self.accepted, "gaps": self.gaps, "dropped": self.dropped,
                "clipped": self.clipped, "stale_ticks": self.stale_ticks, "clipped_ticks": self.clipped_ticks}


def _slope(prev: _Point | None, a: _Point, period_s: float) -> float:
    """The newest setpoint's velocity when the sender gave none: its slope from the one before."""
    if prev is None or a.play <= prev.play:
        return 0.0
    return (a.position - prev.position) / ((a.play - prev.play) * period_s)


def _between(a: _Point, b: _Point, head: float, period_s: float) -> tuple[float, float]:
    """θ, θ̇ between two setpoints: cubic Hermite when both carry a velocity, else linear."""
    span = b.play - a.play
    u = (head - a.play) / span
    h = span * period_s
    if a.velocity == a.velocity and b.velocity == b.velocity:
        u2, u3 = u * u, u * u * u
        pos = ((2 * u3 - 3 * u2 + 1) * a.position + (u3 - 2 * u2 + u) * h * a.velocity
               + (-2 * u3 + 3 * u2) * b.position + (u3 - u2) * h * b.velocity)
        vel = ((6 * u2 - 6 * u) * a.position / h + (3 * u2 - 4 * u + 1) * a.velocity
               + (-6 * u2 + 6 * u) * b.position / h + (3 * u2 - 2 * u) * b.velocity)
        return pos, vel
    return a.position + (b.position - a.position) * u, (b.position - a.position) / h


def _bound(y: float, v: float, want: float, want_v: float, p: StreamParams) -> tuple[float, float, float, bool]:
    """The next bounded target from (y, v) towards ``want``: the wanted value itself when
    reachable within the velocity and acceleration bounds, else a braking step that
    arrives without overshoot. Returns (y, v, velocity to report, bounded)."""
    T = p.period_s
    vmax, amax = p.max_velocity, p.max_acceleration
    dv_max = amax * T
    step_v = (want - y) / T
    if abs(step_v) <= vmax and abs(step_v - v) <= dv_max:
        if abs(want_v) > vmax:                      # a sender's velocity beyond the bound: reported bounded
            return want, step_v, math.copysign(vmax, want_v), True
        return want, step_v, want_v, False
    # The gap left at the end of this tick when moving with the target; closed at the speed
    # from which amax stops exactly on it (a margin of 10 %), or in this tick when it is small.
    e = want - y - want_v * T
    v_des = want_v + math.copysign(min(0.9 * math.sqrt(2.0 * amax * abs(e)), abs(e) / T), e)
    v_new = min(max(v_des, v - dv_max), v + dv_max)
    v_new = min(max(v_new, -vmax), vmax)
    y_new = y + v_new * T
    return y_new, v_new, v_new, True
