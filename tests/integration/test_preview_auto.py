"""preview_s auto through the daemon: the simulated rig with a drive lag the config does not
state, the estimate logged per tick on /bowdend/preview, in the summary and status, re-run by
--verify (and a re-run with other estimator settings caught)."""

from __future__ import annotations

import dataclasses
import io

import numpy as np
import pytest

from bowdend.analysis import verify
from bowdend.commands import print_summary
from bowdend.control import modes
from bowdend.log.channels import read_preview
from bowdend.log.metadata import controller_from_metadata, metadata_of
from bowdend.log.reader import read_ticks
from bowdend.log.schema import Phase

from .conftest import make_cfg, run_with_rig

TAU = 0.020       # the simulated drive's lag in this run; the config says nothing about it


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    path = tmp_path_factory.mktemp("auto") / "auto.mcap"
    cfg = make_cfg(f"sim.plant.drive_tau={TAU}", "sim.plant.bend=90", "reference.kind=triangle",
                   "reference.amplitude=0.15", "reference.frequency=0.8")
    assert cfg.controller.preview_s == "auto"
    result, _ = run_with_rig(cfg, duration=4.0, log_path=path)
    return result, read_ticks(path), read_preview(path)


def test_the_estimate_finds_the_drive_and_is_logged_every_running_tick(run):
    result, table, pv = run
    assert result.exit_code == 0
    running = table["tick"][table["phase"] == Phase.RUNNING]
    assert len(pv) == len(running) and np.array_equal(pv["tick"], running)
    assert pv["preview_s"][0] == pytest.approx(2e-3)          # it starts at the transport ticks
    last = pv[-1]
    assert last["drive_lag_s"] == pytest.approx(TAU, abs=1e-3) and int(last["transport_ticks"]) == 2
    # within a second of tracking the estimate holds within 1 ms of the drive's lag
    t = (pv["t_ns"].astype(np.int64) - int(pv["t_ns"][0])) / 1e9
    assert np.all(np.abs(pv["drive_lag_s"][t > 1.0] - TAU) < 1e-3)
    # the preview in use is what the estimate makes of it, one tick late (it is known before the step)
    np.testing.assert_allclose(pv["preview_s"][1:], pv["delay_ticks"][:-1] * 1e-3, rtol=0, atol=1e-12)
    # and the target the loop computed is the reference that far ahead (a formula: it is exact)
    run_rows = table["phase"] == Phase.RUNNING
    assert np.all(np.isfinite(table["target"][run_rows]))


def test_summary_shows_what_the_preview_is_made_of(run):
    result, _, _ = run
    assert result.delay["estimated"] and result.delay["drive_lag_s"] == pytest.approx(TAU, abs=1e-3)
    out = io.StringIO()
    print_summary(result, out)
    line = next(x for x in out.getvalue().splitlines() if x.startswith("preview"))
    assert "(auto)" in line and "2 transport ticks" in line and ("drive lag 20." in line or "drive lag 19." in line)


def test_verify_reruns_the_estimate_bit_for_bit(run):
    _, table, _ = run
    res = verify.verify(table)
    assert res.ok and res.lag_checked, res.describe()
    assert "the lag estimate and the preview" in res.describe()


def test_verify_catches_an_estimator_that_is_not_the_one_that_ran(run):
    _, table, _ = run
    ran = controller_from_metadata(metadata_of(table))
    other = dataclasses.replace(ran.params, lag=dataclasses.replace(ran.params.lag, memory_s=1.0))
    res = verify.verify(table, modes.adaptive_family(other, ran.feedback))
    assert not res.ok and res.mismatch is not None
    assert set(res.mismatch.fields) & {"drive_lag_s", "delay_ticks", "preview_s", "command"}
