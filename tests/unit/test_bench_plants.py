"""The plant matrix (tests/bench/plants.py) spans what issue 18 asks, every plant can follow its
reference, and the bench's closed loop (tests/bench/bench_plants.py) runs on either controller API."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import pytest

from bowdend.control import adaptive as ad
from tests.bench import bench_plants as bp
from tests.bench import plants as pm

RATE_LIMIT = 10.0       # rad/s: controller.rate_limit's default, the command's speed limit


def formula(kind: str) -> list[pm.Plant]:
    return [p for p in pm.PLANTS if p.ref.kind == kind]


def test_the_matrix_spans_the_issue() -> None:
    ps = pm.PLANTS
    assert len(ps) >= 12
    assert len({p.name for p in ps}) == len(ps)
    lags = [p.params.drive_tau for p in ps]
    assert min(lags) == 0.0 and max(lags) >= 0.02 and max(lags) <= 0.025
    bands = [p.band for p in ps]
    assert min(bands) == pytest.approx(0.02) and max(bands) == pytest.approx(0.3)
    bits = [p.joint_bits for p in ps]
    assert min(bits) == 12 and max(bits) == 17
    assert formula("sine") and formula("triangle") and formula("file")
    refs = formula("sine") + formula("triangle")
    freqs = [p.ref.frequency for p in refs]
    amps = [p.ref.amplitude for p in refs]
    assert min(freqs) == pytest.approx(0.1) and max(freqs) == pytest.approx(1.5)
    assert min(amps) == pytest.approx(0.05) and max(amps) == pytest.approx(0.5)
    assert any(not p.params.bend.constant and p.params.bend.t_end < pm.DURATION_S for p in ps)
    assert any(p.params.drive_max_vel < RATE_LIMIT for p in ps)
    assert any(abs(p.params.c_r90 + p.params.c_l90) > 0.01 for p in ps)            # asymmetric
    assert any(p.params.compliance_tau >= 0.01 for p in ps)
    assert any(p.params.roundness <= 4.0 for p in ps) and any(p.params.leak >= 0.1 for p in ps)
    example = pm.by_name("lag20-wide-12bit-tri")[0]                                 # the issue's own
    assert (example.params.drive_tau, example.joint_bits, example.ref.kind) == (0.020, 12, "triangle")
    assert (example.ref.amplitude, example.ref.frequency) == (0.3, 0.8) and example.band >= 0.2


@pytest.mark.parametrize("plant", pm.PLANTS, ids=lambda p: p.name)
def test_every_reference_is_feasible(plant: pm.Plant) -> None:
    v = pm.peak_velocity(plant.ref)
    assert 0.0 < v < 0.5 * min(plant.params.drive_max_vel, RATE_LIMIT)


def test_the_file_reference_repeats_and_starts_at_the_joint() -> None:
    spec = formula("file")[0].ref
    ref, peak = pm.reference_for(spec, 0.3)
    assert ref.at(0.0)[0] == pytest.approx(0.3)
    period = pm.trajectory(spec).period
    assert ref.at(0.37)[0] == pytest.approx(ref.at(0.37 + 5 * period)[0])     # repeated past its end
    assert ref.at(0.37 + 5 * period)[0] != pytest.approx(0.3, abs=1e-3)
    assert 1.0 < peak < 5.0


def test_unknown_plant_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown plant"):
        pm.by_name("lag20-wide-12bit-tri,nope")


def test_a_short_loop_of_mode_none_tracks_and_the_joint_moves() -> None:
    plant = pm.by_name("sim-default-14bit-sine")[0]
    ctrl = bp.controller("none", pm.peak_velocity(plant.ref))
    assert ctrl.mode == "none" and ctrl.delay_ticks == 2        # a new user's config: no preview
    run = bp.closed_loop(plant, ctrl, 2.0)
    assert len(run.errors) == 2000 and np.all(np.isfinite(run.errors))
    assert np.ptp(run.joint) > 0.2                               # a 0.2 rad sine: the joint swings
    rms = float(np.sqrt(np.mean(run.errors[1000:] ** 2)))
    assert 0.0 < rms < 0.1                                       # tracks, up to the dead band it ignores


def test_convergence_time() -> None:
    lag = np.full(1000, 0.010)
    lag[:300] = np.nan
    lag[500] = 0.02                                              # one excursion after settling
    assert bp.convergence_time(lag, 0.0105) == pytest.approx(0.501)
    assert math.isnan(bp.convergence_time(lag, 0.05))
    assert bp.convergence_time(np.full(10, 0.0004), 0.0) == 0.0  # within 1 ms of a zero lag


class _In(NamedTuple):              # the new ControllerInput's shape
    reference: float
    target: float
    target_velocity: float
    joint: float
    joint_fresh: bool
    tension: float = 0.0
    motor: float = 0.0
    motor_fresh: bool = False
    switch_velocity: float = 0.0


class _Out(NamedTuple):
    command: float
    error: float
    flags: int


class _Recorder:
    """A controller with the new ``horizon``: holds the motor, records what the loop gives it."""

    mode, delay_ticks = "fake", 2

    def __init__(self) -> None:
        self.params: Any = None
        self.inputs: list[Any] = []

    def initial_state(self, params: Any, motor: float) -> float:
        return motor

    def horizon(self, state: Any) -> tuple[float, float]:
        return 0.020, 0.035

    def step(self, params: Any, state: float, inp: Any) -> tuple[float, _Out]:
        self.inputs.append(inp)
        return state, _Out(state, inp.reference - inp.joint, 0)


def test_the_shim_uses_horizon_and_the_new_inputs(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bp, "INPUT", _In)
    monkeypatch.setattr(bp, "NEW_INPUT", True)
    plant = pm.by_name("sim-default-14bit-sine")[0]
    rec = _Recorder()
    bp.closed_loop(plant, rec, 0.1)
    joint0 = rec.inputs[0].joint
    ref, _ = pm.reference_for(plant.ref, joint0)
    k = 40
    inp = rec.inputs[k]
    assert inp.reference == ref.at(k * bp.T)[0]
    assert (inp.target, inp.target_velocity) == ref.at(k * bp.T + 0.020)
    assert inp.switch_velocity == ref.at(k * bp.T + 0.035)[1]
    assert inp.motor_fresh and inp.motor == pytest.approx(joint0, abs=2 * pm.quantum(14))   # aligned frame


def test_the_shim_without_horizon_previews_delay_ticks(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bp, "INPUT", ad.ControllerInput)
    monkeypatch.setattr(bp, "NEW_INPUT", False)
    plant = pm.by_name("sim-default-14bit-sine")[0]
    rec = _Recorder()
    rec.horizon = None          # type: ignore[assignment,method-assign]  # today's Controller has none
    bp.closed_loop(plant, rec, 0.05)
    ref, _ = pm.reference_for(plant.ref, rec.inputs[0].joint)
    assert isinstance(rec.inputs[10], ad.ControllerInput)
    assert rec.inputs[10].target == ref.at(10 * bp.T + 2 * bp.T)[0]
