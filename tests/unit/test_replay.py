"""bowdend replay: metrics against hand-computed values, the report, --verify on synthetic
logs made with the pure controller, CSV, plots, truncated files, the stored regression logs."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from bowdend.runtime import build
from bowdend import config
from bowdend.control import adaptive as ad
from bowdend.control import metrics
from bowdend.control.backlash import Backlash, backlash_step
from bowdend.runtime.daemon import log_metadata
from bowdend.errors import UsageError
from bowdend.log.reader import read_ticks
from bowdend.log.schema import FIELD_NAMES, Flag, Phase, TickRecord
from bowdend.log.writer import write_log
from bowdend.analysis.replay import analyse, load, write_csv
from bowdend.analysis.verify import params_from_metadata, verify

DATA = Path(__file__).resolve().parents[1] / "data"
STORED_LOGS = sorted(DATA.glob("replay-*.mcap"))


# --------------------------------------------------------------------------- metrics

def test_summarize_hand_computed():
    # 100 ticks of +0.3 rad then 100 ticks of −0.4 rad: RMSE √((100·0.09 + 100·0.16)/200) = √0.125.
    e = np.r_[np.full(100, 0.3), np.full(100, -0.4)]
    s = metrics.summarize(e)
    assert s.ticks == 200
    assert s.rmse == pytest.approx(math.sqrt(0.125), rel=1e-12)
    assert s.peak == pytest.approx(0.4)
    assert s.rmse_last_half == pytest.approx(0.4, rel=1e-12)
    assert s.peak_last_half == pytest.approx(0.4)
    # the same numbers as the loop's tick-by-tick feed
    rs = metrics.RunningStats()
    for x in e:
        rs.add(float(x))
    loop = rs.summary()
    for name in ("ticks", "rmse", "peak", "rmse_last_half", "peak_last_half"):
        assert getattr(loop, name) == pytest.approx(getattr(s, name), rel=1e-12)   # summation order only


def test_summarize_empty_is_nan():
    s = metrics.summarize(np.zeros(0))
    assert s.ticks == 0 and math.isnan(s.rmse) and math.isnan(s.peak_last_half)


def test_missed_deadlines_counts_jumps_in_tick():
    assert metrics.missed_deadlines(np.array([0, 1, 2, 5, 6, 8])) == 3      # 3, 4 and 7 skipped
    assert metrics.missed_deadlines(np.array([7])) == 0
    assert metrics.missed_deadlines(np.arange(10, dtype=np.uint64)) == 0


def test_window_stats_hand_computed():
    t = np.array([0.0, 0.5, 1.0, 1.5, 3.2])
    e = np.array([3.0, -4.0, 1.0, -1.0, 2.0])
    starts, counts, rmse, peak = metrics.window_stats(t, e, 1.0)
    assert starts.tolist() == [0.0, 1.0, 3.0]           # the empty window 2–3 s is left out
    assert counts.tolist() == [2, 2, 1]
    np.testing.assert_allclose(rmse, [math.sqrt(12.5), 1.0, 2.0])
    assert peak.tolist() == [4.0, 1.0, 2.0]
    with pytest.raises(ValueError):
        metrics.window_stats(t, e, 0.0)


def test_percentiles():
    assert metrics.percentiles(np.arange(101), (50.0, 99.0)) == (50.0, 99.0)
    assert all(math.isnan(x) for x in metrics.percentiles(np.zeros(0)))


# ------------------------------------------------------------- synthetic logs (pure)

def _cfg(*sets: str) -> config.Config:
    return config.override(config.load(None), list(sets))


def synthetic_run(mode: str = "adaptive", ticks: int = 1500, gap_at: int | None = None,
                  stale_every: int = 0) -> tuple[list[TickRecord], dict[str, str]]:
    """Records as the daemon makes them: the pure controller against an ideal backlash seen
    two ticks late, with a few STARTING/ENABLING/STOPPING ticks around RUNNING."""
    cfg = _cfg(f"controller.mode={mode}", "controller.preview_s=0")
    params = build.controller_params(cfg)
    ref = build.reference(cfg, 0.0)
    plant = Backlash(1.0, 0.05, -0.05)
    T = cfg.period_s
    recs = []
    u = 0.0
    sent = [0.0, 0.0]           # commands in flight: a command is seen two ticks later
    k_abs = 0
    for k in range(5):          # STARTING, ENABLING: hold at 0
        recs.append(TickRecord(k_abs, k_abs * 10**6, math.nan, math.nan, math.nan, math.nan, 0.0, 0.0, 0.0,
                               math.nan, 1.0, 0.0, 0.0, 100, 5000, int(Flag.HOLD), 0 if k < 2 else 1))
        k_abs += 1
    state = ad.initial_state(params, 0.0)
    run0 = k_abs
    for k in range(ticks):
        if gap_at is not None and k == gap_at:
            k_abs += 3          # three skipped deadlines
        t = (k_abs - run0) * T
        r, rv = ref.at(t)
        tg, tv = ref.at(t + params.delay_ticks * T)
        motor = sent[0]
        u = backlash_step(plant, motor, u)
        joint = round(u / 1e-4) * 1e-4
        fresh = not (stale_every and k % stale_every == 3)
        state, out = ad.step(params, state, ad.ControllerInput(r, tg, tv, joint, fresh))
        sent = [sent[1], out.command]
        th = state.theta
        flags = out.flags | (0 if fresh else int(Flag.STALE_JOINT))
        recs.append(TickRecord(k_abs, k_abs * 10**6, r, rv, tg, tv, out.command, motor, joint, out.error,
                               th[1], th[0] / th[1], th[2] / th[1], 100 + k % 7, 100_000 + k, flags, int(Phase.RUNNING)))
        k_abs += 1
    for _ in range(3):
        recs.append(recs[-1]._replace(tick=k_abs, t_ns=k_abs * 10**6, flags=int(Flag.HOLD), phase=int(Phase.STOPPING)))
        k_abs += 1
    return recs, log_metadata(cfg, params)


def write(path: Path, recs: list[TickRecord], meta: dict[str, str], **kw) -> Path:
    write_log(path, recs, metadata=meta, **kw)
    return path


@pytest.mark.parametrize("mode", ["none", "fixed", "direct", "adaptive"])
def test_verify_passes_on_a_consistent_log(tmp_path, mode):
    recs, meta = synthetic_run(mode, gap_at=700, stale_every=50)
    table = read_ticks(write(tmp_path / "ok.mcap", recs, meta))
    res = verify(table)
    assert res.ok, res.describe()
    assert res.checked == 1500 and res.mode == mode
    assert "identical bit for bit" in res.describe()


@pytest.mark.parametrize("field,delta", [("command", 1e-12), ("m", 1e-15), ("c_l", -1e-9), ("error", 1e-13)])
def test_verify_names_the_first_altered_tick(tmp_path, field, delta):
    recs, meta = synthetic_run("adaptive")
    i = 5 + 900                                   # RUNNING tick #900
    recs[i] = recs[i]._replace(**{field: getattr(recs[i], field) + delta})
    res = verify(read_ticks(write(tmp_path / "bad.mcap", recs, meta)))
    assert not res.ok
    assert res.mismatch.tick == recs[i].tick and res.mismatch.running_index == 900
    assert field in res.mismatch.fields
    assert f"tick {recs[i].tick}" in res.describe()
    # verify feeds the logged *inputs*: an altered output shows at its own tick only
    assert res.differing == 1


def test_verify_flags_a_wrong_stale_flag(tmp_path):
    recs, meta = synthetic_run("adaptive")
    i = 5 + 400
    recs[i] = recs[i]._replace(flags=recs[i].flags | int(Flag.STALE_JOINT))   # the logged input lies
    res = verify(read_ticks(write(tmp_path / "stale.mcap", recs, meta)))
    assert not res.ok and res.mismatch.running_index == 400


def test_verify_hints_at_dropped_records(tmp_path):
    recs, meta = synthetic_run("adaptive")
    del recs[5 + 600]                              # a record the writer dropped: a jump in tick
    res = verify(read_ticks(write(tmp_path / "drop.mcap", recs, meta)))
    assert not res.ok and res.mismatch.after_gap
    assert "dropped" in res.describe()


def test_verify_with_no_running_tick(tmp_path):
    recs, meta = synthetic_run("adaptive", ticks=0)
    res = verify(read_ticks(write(tmp_path / "idle.mcap", recs, meta)))
    assert res.ok and res.checked == 0 and "nothing to verify" in res.describe()


def test_params_from_metadata_round_trip_and_errors():
    cfg = _cfg("controller.rate_limit=5")
    params = build.controller_params(cfg)
    meta = log_metadata(cfg, params)
    assert params_from_metadata(meta) == params
    p = json.loads(meta["controller"])
    p["max_step"] = "inf"
    assert params_from_metadata({**meta, "controller": json.dumps(p)}).max_step == math.inf
    # a field added later with a default is filled for older logs
    defaults = {f.name for f in dataclasses.fields(ad.ControllerParams) if f.default is not dataclasses.MISSING}
    older = {k: v for k, v in p.items() if k not in defaults}
    assert params_from_metadata({"controller": json.dumps(older)}).max_step == math.inf
    with pytest.raises(UsageError, match="no 'controller' metadata"):
        params_from_metadata({})
    with pytest.raises(UsageError, match="missing"):
        params_from_metadata({"controller": json.dumps({"mode": "none"})})
    with pytest.raises(UsageError, match="unknown"):
        params_from_metadata({"controller": json.dumps({**p, "new_gain": 1.0})})


def test_log_metadata_is_written_and_read_back_by_one_module():
    from bowdend.analysis import verify as verify_mod
    from bowdend.control import feedback as fbk
    from bowdend.control import modes
    from bowdend.log import metadata as md
    cfg = _cfg("controller.rate_limit=5")
    params = build.controller_params(cfg)
    fb = fbk.FeedbackParams(kp=0.5, ki=2.0, dt=cfg.period_s)
    ctl = modes.adaptive_family(params, fb)
    meta = log_metadata(cfg, ctl)
    assert meta == md.written(config_text=cfg.text, config_source=cfg.source, period_s=cfg.period_s,
                              mode=ctl.mode, params=params, feedback=fb)
    assert tuple(meta) == tuple(k for k in md.KEYS if k != "controller_lag") and all(
        isinstance(v, str) for v in meta.values())
    rival = build.controller(config.override(cfg, ["controller.mode=bouc-wen"]))   # preview_s auto
    rmeta = log_metadata(cfg, rival)
    assert tuple(rmeta) == tuple(k for k in md.KEYS if k != "controller_feedback")
    back = md.controller_from_metadata(rmeta)
    assert back.lag_params == rival.lag_params and back.lag_gamma == rival.lag_gamma and back.params == rival.params
    for bad in ("[1]", "{", '{"params": {}}', '{"params": 3}', '{"params": {"period_s": 0.001}, "gamma_delay": "x"}'):
        with pytest.raises(UsageError, match="controller_lag"):   # a crafted log: an error, no traceback
            md.controller_from_metadata({**rmeta, "controller_lag": bad})
    assert md.mode_of(meta) == params.mode.value and md.mode_label(meta) == params.mode.value + "+fb"
    again = md.controller_from_metadata(meta)
    assert again.params == params and again.feedback == fb and again.mode == ctl.mode
    assert "controller_feedback" not in log_metadata(cfg, params)        # feedback off: not written
    # the readers keep their old home
    assert verify_mod.controller_from_metadata is md.controller_from_metadata
    assert verify_mod.period_s is md.period_s and verify_mod.metadata_of is md.metadata_of


# ---------------------------------------------------------------------- the report

def test_analyse_report(tmp_path):
    recs, meta = synthetic_run("adaptive", gap_at=700)
    recs[-2] = recs[-2]._replace(flags=recs[-2].flags | int(Flag.FAULT))
    table = read_ticks(write(tmp_path / "r.mcap", recs, meta))
    r = analyse(table, window_s=0.5)
    run = [x for x in recs if x.phase == Phase.RUNNING]
    e = np.array([x.error for x in run])
    assert r["ticks"] == len(recs) and r["running_ticks"] == 1500
    assert r["missed_deadlines"] == 3 and r["missed_deadlines_running"] == 3
    assert r["duration_s"] == pytest.approx((recs[-1].tick + 1) * 1e-3)
    assert r["tracking_s"] == pytest.approx(1.503)
    assert r["rmse"] == pytest.approx(float(np.sqrt(np.mean(e ** 2))), rel=1e-12)
    assert r["peak"] == pytest.approx(float(np.max(np.abs(e))))
    assert (r["m"], r["c_r"], r["c_l"]) == (run[-1].m, run[-1].c_r, run[-1].c_l)
    assert r["phases"] == {"starting": 2, "enabling": 3, "running": 1500, "stopping": 3}
    assert r["last_phase"] == "stopping"
    assert r["fault"] and r["fault_ticks"] == 1 and r["first_fault_phase"] == "stopping"
    assert r["step_ns_p50"] == pytest.approx(float(np.percentile([x.step_ns for x in recs], 50)))
    # windows: 0.5 s each over 1.503 s of tracking; the skipped ticks leave 500 - 3 in the second
    assert [w["ticks"] for w in r["windows"]] == [500, 497, 500, 3]
    assert r["windows"][0]["rmse"] == pytest.approx(float(np.sqrt(np.mean(e[:500] ** 2))))
    assert not r["truncated"] and r["warnings"] == []


def test_csv_export_round_trips(tmp_path):
    recs, meta = synthetic_run("direct", ticks=300)
    table = read_ticks(write(tmp_path / "c.mcap", recs, meta))
    write_csv(table, tmp_path / "c.csv")
    lines = (tmp_path / "c.csv").read_text().splitlines()
    assert lines[0].split(",") == list(FIELD_NAMES) and len(lines) == len(recs) + 1
    back = np.genfromtxt(tmp_path / "c.csv", delimiter=",", names=True)
    for name in ("command", "joint_position", "m", "c_r"):
        assert back[name].tobytes() == table[name].astype(np.float64).tobytes()   # %.17g round-trips
    assert back["tick"].astype(np.int64).tolist() == table["tick"].astype(np.int64).tolist()


def test_truncated_file_reads_at_every_cut(tmp_path):
    recs, meta = synthetic_run("adaptive", ticks=3000)
    data = write(tmp_path / "full.mcap", recs, meta, chunk_size=16 * 1024).read_bytes()
    cut = tmp_path / "cut.mcap"
    seen = set()
    for frac in (0.02, 0.2, 0.37, 0.5, 0.81, 0.999):
        cut.write_bytes(data[: int(len(data) * frac)])
        table, notes = load(cut)
        r = analyse(table, notes=notes)
        assert r["truncated"] and r["recovered_ticks"] == len(table) <= len(recs)
        assert any("recovered" in n for n in notes)
        if len(table):
            assert table["tick"].tolist() == [x.tick for x in recs[: len(table)]]
            assert verify(table).ok            # a prefix of a log still verifies
        seen.add(len(table))
    assert len(seen) >= 5 and min(seen) < len(recs) // 4   # the cuts fell into different chunks


def test_load_rejects_what_is_not_a_log(tmp_path):
    with pytest.raises(UsageError, match="no such file"):
        load(tmp_path / "missing.mcap")
    (tmp_path / "x.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(UsageError, match="not a bowdend log"):
        load(tmp_path / "x.mcap")


def test_plot_png_and_svg(tmp_path):
    pytest.importorskip("matplotlib")
    from bowdend.analysis import plots
    recs, meta = synthetic_run("adaptive", ticks=800)
    table = read_ticks(write(tmp_path / "p.mcap", recs, meta))
    png = plots.save(table, tmp_path / "out.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    fig = plots.figure(table)
    titles = [ax.get_title() for ax in fig.axes]
    assert any("Tracking error" in t for t in titles) and any("Input–output loop" in t for t in titles)
    assert any("Slope estimate" in t for t in titles) and any("Crossing estimates" in t for t in titles)
    assert all(ax.get_ylabel() for ax in fig.axes)           # every panel (and the colour bar) has units
    svg = plots.save(table, tmp_path / "out.svg")
    assert b"<svg" in svg.read_bytes()[:500]


# ---------------------------------------------- stored rig logs: a regression of determinism

@pytest.mark.parametrize("path", STORED_LOGS, ids=[p.name for p in STORED_LOGS])
def test_stored_logs_still_verify(path):
    """Logs recorded with an earlier bowdend (tests/data/replay_logs.md): this controller must
    recompute their commands bit for bit. A failure here means adaptive.step's arithmetic
    changed: intended changes re-record the logs (see replay_logs.md) and say so."""
    assert path.stat().st_size < 300_000
    with warnings.catch_warnings():
        warnings.simplefilter("error")            # the stored logs are complete, every chunk CRC right
        table = read_ticks(path, validate_crc=True)
    assert not table.damage and table.has_tick_channel and not table.truncated
    res = verify(table)
    assert res.ok, res.describe()
    assert res.checked > 500


def test_stored_logs_cover_three_modes():
    modes = set()
    for p in STORED_LOGS:
        modes.add(json.loads(read_ticks(p).metadata["bowdend"]["controller"])["mode"])
    assert modes == {"adaptive", "direct", "fixed"}
