"""`bowdend replay` and `bowdend identify` on fresh logs of the daemon against the simulated rig."""

from __future__ import annotations

import json
import subprocess
import warnings

import numpy as np
import pytest

from bowdend import cli
from bowdend.control.hysteresis import HysteresisModel
from bowdend.drivers.sim import plant as plant_mod
from bowdend.analysis.identify import identify
from bowdend.log.reader import read_ticks
from bowdend.log.schema import FIELD_NAMES, Phase
from bowdend.log.writer import write_log

from .conftest import FakeClock, LockstepBus, RigSide, bowdend_cmd, make_cfg, run_with_rig

MODES = ("none", "fixed", "direct", "adaptive")


def run_lockstep(cfg, duration, log_path):
    """The daemon and the simulated rig in one thread on a fake clock: every deadline is met
    and every sample is fresh, so the run is deterministic (and faster than real time)."""
    from bowdend.runtime import build
    from bowdend.runtime.daemon import Daemon
    bus = LockstepBus()
    rig = build.sim_rig(cfg, RigSide(bus))
    bus.rig = rig
    rig.boot()
    fc = FakeClock()
    d = Daemon(cfg, bus, duration=duration, log_path=log_path, realtime=False, clock=fc.clock, sleep=fc.sleep)
    return d.run(), rig


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """One fresh log per controller mode (1.5 s of tracking, constant 90° bend)."""
    d = tmp_path_factory.mktemp("logs")
    out = {}
    for mode in MODES:
        extra = ["controller.initial={m: 0.97, c_r: 0.05, c_l: -0.05}"] if mode == "fixed" else []
        cfg = make_cfg(f"controller.mode={mode}", "sim.plant.bend=90", *extra)
        result, _ = run_with_rig(cfg, duration=1.5 if mode != "adaptive" else 3.0, log_path=d / f"{mode}.mcap")
        assert result.exit_code == 0, result.fault
        out[mode] = d / f"{mode}.mcap"
    return out


@pytest.fixture(autouse=True)
def _keep_event_output(monkeypatch):
    """cli.main re-points structlog at the current (captured) stderr; keep the session's."""
    monkeypatch.setattr(cli.events, "configure", lambda *a, **k: None)


def replay(capsys, *args: str) -> tuple[int, str, str]:
    code = cli.main(["replay", *map(str, args)])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.mark.parametrize("mode", MODES)
def test_verify_passes_on_fresh_logs_of_every_mode(logs, capsys, mode):
    code, out, _ = replay(capsys, logs[mode], "--verify")
    assert code == 0, out
    assert "verify: OK" in out and f"({mode})" in out and "bit for bit" in out


def rewrite(path, t, recs, metadata):
    """The log ``t`` again with ``recs`` for its ticks, its /bowdend/preview rows as they were (the
    switch velocities and lag estimates --verify re-runs) and ``metadata``."""
    from bowdend.log.channels import read_preview
    from bowdend.log.schema import PreviewRecord
    rows = read_preview(t.path)
    by_tick = {int(r["tick"]): PreviewRecord(*(x.item() for x in r)) for r in rows}
    merged = []
    for rec in recs:
        merged.append(rec)
        if rec.tick in by_tick:
            merged.append(by_tick[rec.tick])
    write_log(path, merged, metadata=metadata, preview=bool(by_tick))


def test_verify_fails_naming_the_tick_of_an_altered_command(logs, tmp_path, capsys):
    t = read_ticks(logs["adaptive"])
    recs = [t.row(i) for i in range(len(t))]
    run = np.flatnonzero(t["phase"] == Phase.RUNNING)
    i = int(run[1234])
    recs[i] = recs[i]._replace(command=np.nextafter(recs[i].command, np.inf))   # one ulp
    bad = tmp_path / "altered.mcap"
    rewrite(bad, t, recs, t.metadata["bowdend"])
    code, out, _ = replay(capsys, bad, "--verify")
    assert code == 1
    assert f"first difference at tick {recs[i].tick}" in out and "command logged" in out
    code, out, _ = replay(capsys, bad, "--verify", "--json")
    assert code == 1 and json.loads(out)["verify"]["first_difference"]["tick"] == recs[i].tick


def test_verify_of_a_log_that_lost_preview_rows_says_so(logs, tmp_path):
    """A /bowdend/preview row the writer dropped (a full queue) leaves its tick's switch velocity
    unknown: that tick is not compared and the report says why; rows lost at a cut tail shorten
    what is checked."""
    from bowdend.analysis.verify import verify
    from bowdend.log import channels
    t = read_ticks(logs["adaptive"])
    run = t["tick"][t["phase"] == Phase.RUNNING].astype(np.int64)
    gone = {int(run[len(run) // 2])}
    real = channels.read_preview

    def without(path, ticks):
        rows = real(path)
        return rows[~np.isin(rows["tick"].astype(np.int64), sorted(ticks))]
    try:
        channels.read_preview = lambda path: without(path, gone)
        res = verify(t)
        assert any("dropped by the log writer" in n for n in res.notes)
        assert res.mismatch is None or res.mismatch.tick > min(gone)
        gone = set(run[-5:].tolist())
        res = verify(t)
        assert res.ok and res.checked == len(run) - 5 and any("the log was cut" in n for n in res.notes)
    finally:
        channels.read_preview = real


# ----------------------------------------------------- --verify of the rival modes and feedback

FB = "controller.feedback={kp: 0.3, ki: 30, limit: 0.15}"
HYST = HysteresisModel.from_backlash(0.97, 0.055, -0.045)
HYST_SET = "controller.hysteresis={" + ", ".join(
    f"{k}: {getattr(HYST, k)!r}" for k in ("alpha_up", "c_up", "b_up", "alpha_dn", "c_dn", "b_dn")) + "}"
RIVALS = {"hysteresis": ["controller.mode=hysteresis", HYST_SET], "bouc-wen": ["controller.mode=bouc-wen"],
          **{f"{m}+fb": [f"controller.mode={m}", FB] for m in MODES},
          "hysteresis+fb": ["controller.mode=hysteresis", HYST_SET, FB], "bouc-wen+fb": ["controller.mode=bouc-wen", FB]}


@pytest.fixture(scope="module")
def rival_logs(tmp_path_factory):
    """One short log per mode the backlash logs above do not cover: the hysteresis models,
    and every mode with joint feedback (runner.run on the embedded sim, as `bowdend run`)."""
    from bowdend.runtime import runner
    d = tmp_path_factory.mktemp("rivals")
    out = {}
    for label, sets in RIVALS.items():
        cfg = make_cfg(*sets, "sim.plant.bend=90", "log.path=null")
        path = d / (label.replace("+", "_") + ".mcap")
        result = runner.run(cfg, duration=1.0, log_path=path)
        assert result.exit_code == 0, result.fault
        out[label] = path
    return out


@pytest.mark.parametrize("label", list(RIVALS))
def test_verify_reruns_every_mode_and_feedback_bit_exactly(rival_logs, capsys, label):
    code, out, _ = replay(capsys, rival_logs[label], "--verify")
    assert code == 0, out
    assert "verify: OK" in out and f"({label})" in out and "bit for bit" in out


@pytest.mark.parametrize("label", ["hysteresis", "bouc-wen+fb", "adaptive+fb", "none+fb"])
@pytest.mark.parametrize("field", ["command", "c_r"])
def test_verify_of_a_rival_names_the_tick_altered_by_one_ulp(rival_logs, tmp_path, capsys, label, field):
    t = read_ticks(rival_logs[label])
    recs = [t.row(i) for i in range(len(t))]
    run = np.flatnonzero(t["phase"] == Phase.RUNNING)
    i = int(run[len(run) // 2])
    recs[i] = recs[i]._replace(**{field: float(np.nextafter(getattr(recs[i], field), np.inf))})
    bad = tmp_path / "altered.mcap"
    rewrite(bad, t, recs, t.metadata["bowdend"])
    code, out, _ = replay(capsys, bad, "--verify", "--json")
    assert code == 1
    first = json.loads(out)["verify"]["first_difference"]
    assert first["tick"] == recs[i].tick and list(first["fields"]) == [field]


@pytest.mark.parametrize("label,key,scale", [("adaptive+fb", "controller_feedback", "ki"),
                                             ("bouc-wen+fb", "controller", "gamma"),
                                             ("hysteresis", "controller", "model.b_up")])
def test_verify_re_runs_the_logged_parameters(rival_logs, tmp_path, capsys, label, key, scale):
    """The gains and model in the metadata are what verify runs: change one by 1 % and it fails."""
    t = read_ticks(rival_logs[label])
    meta = dict(t.metadata["bowdend"])
    raw = json.loads(meta[key])
    *path, last = scale.split(".")
    node = raw
    for part in path:
        node = node[part]
    node[last] *= 1.01
    meta[key] = json.dumps(raw)
    bad = tmp_path / "regained.mcap"
    rewrite(bad, t, [t.row(i) for i in range(len(t))], meta)
    code, out, _ = replay(capsys, bad, "--verify")
    assert code == 1 and "first difference at tick" in out


def test_verify_reruns_the_tension_feedforward_from_the_tension_channel(tmp_path, capsys):
    """controller.tension_gain: the tension fed forward is an input logged on /bowdend/tension;
    verify feeds it back (with feedback on too) and a changed gain in the metadata fails."""
    from pathlib import Path as _P

    from bowdend.runtime import runner
    rig = str(_P(__file__).resolve().parents[1] / "data" / "bowden_rig.dbc")
    tension = (f"tension={{protocol: dbc, dbc: {rig}, message: CABLE_TENSION, signal: Tension, "
               "fault_signal: TensionStatus}")
    log = tmp_path / "tension.mcap"
    result = runner.run(make_cfg(tension, "sim.plant.bend=90", "controller.mode=adaptive", FB,
                                 "controller.tension_gain=0.0004"), duration=1.0, log_path=log)
    assert result.exit_code == 0, result.fault
    code, out, _ = replay(capsys, log, "--verify")
    assert code == 0 and "verify: OK" in out and "(adaptive+fb)" in out, out
    t = read_ticks(log)
    meta = dict(t.metadata["bowdend"])
    raw = json.loads(meta["controller"])
    assert raw["tension_gain"] == 0.0004
    raw["tension_gain"] = 0.0
    meta["controller"] = json.dumps(raw)
    bad = tmp_path / "no-gain.mcap"
    rewrite(bad, t, [t.row(i) for i in range(len(t))], meta)
    code, out, _ = replay(capsys, bad, "--verify")
    assert code == 1 and "first difference at tick" in out


def test_rig_modes_bench_rows_are_replay_compare_rows(tmp_path, capsys):
    """bench_rig_modes computes its table with bowdend.analysis.compare.row: the same numbers as
    `replay --compare` on the run's log, and the bend and feedback it was asked for."""
    from tests.bench import bench_rig_modes
    row, path = bench_rig_modes.run_case("fixed", True, "bend", 1.0, tmp_path, None)
    assert row["exit_code"] == 0 and row["mode"] == "fixed+fb" and row["bend"] == "90→180"
    from bowdend import config
    logged = config.parse(read_ticks(path).metadata["bowdend"]["config"], "<log>")
    assert logged.sim.plant["bend"]["end_deg"] == 180 and logged.controller.feedback.ki == 30
    code, out, _ = replay(capsys, "--compare", path, "--json")
    assert code == 0
    again = json.loads(out)["rows"][0]
    for key in ("mode", "rmse", "peak", "rmse_last_half", "peak_last_half", "t_conv_s", "travel_rad"):
        assert again[key] == row[key] or (again[key] is None and row[key] != row[key]), key


def test_report_matches_the_run_summary_numbers(logs, capsys):
    code, out, _ = replay(capsys, logs["adaptive"], "--json")
    assert code == 0
    r = json.loads(out)
    t = read_ticks(logs["adaptive"])
    e = t["error"][t["phase"] == Phase.RUNNING]
    assert r["rmse"] == pytest.approx(float(np.sqrt(np.mean(e ** 2))), rel=1e-9)
    assert r["peak"] == pytest.approx(float(np.max(np.abs(e))))
    for key in ("rmse_last_half", "peak_last_half", "missed_deadlines", "windows", "m", "c_r", "c_l",
                "step_ns_p50", "step_ns_p99", "phases", "fault", "truncated", "duration_s", "ticks"):
        assert key in r
    assert r["phases"]["running"] == len(e) and r["fault"] is False and r["last_phase"] == "stopping"
    code, text, _ = replay(capsys, logs["adaptive"])
    assert code == 0
    for word in ("missed deadlines", "tracking RMSE", "last half", "estimates", "step time", " µs", "p99", "faults",
                 "window"):
        assert word in text


@pytest.mark.parametrize("frac", [0.1, 0.33, 0.5, 0.77, 0.97])
def test_truncated_logs_are_read_up_to_the_cut(logs, tmp_path, capsys, frac):
    data = logs["adaptive"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * frac)])
    code, out, err = replay(capsys, cut, "--verify")
    assert code == 0, out + err
    assert "Traceback" not in out + err
    assert "TRUNCATED: recovered" in out and "warning" in out
    code, out, _ = replay(capsys, cut, "--json")
    r = json.loads(out)
    assert r["truncated"] and 0 <= r["recovered_ticks"] < len(read_ticks(logs["adaptive"]))


def test_a_folder_gives_one_row_per_log(logs, tmp_path, capsys):
    folder = logs["none"].parent
    code, out, _ = replay(capsys, folder, "--verify")
    assert code == 0
    lines = out.strip().splitlines()
    assert len(lines) == 1 + len(MODES) and "verify" in lines[0]
    assert all(line.rstrip().endswith("ok") for line in lines[1:])
    code, out, _ = replay(capsys, folder, "--json")
    assert [r["mode"] for r in json.loads(out)["logs"]] == sorted(MODES)


def test_plot_and_csv(logs, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    png, csv = tmp_path / "fig.png", tmp_path / "ticks.csv"
    code, _, err = replay(capsys, logs["adaptive"], "--plot", png, "--csv", csv)
    assert code == 0
    assert f"wrote {csv} (CSV, " in err and f"wrote {png} (plot)" in err      # says where it wrote
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 50_000
    header = csv.read_text().splitlines()[0]
    assert header.split(",") == list(FIELD_NAMES)


def test_usage_errors_exit_2(tmp_path, capsys, logs):
    (tmp_path / "junk.mcap").write_bytes(b"no")
    for args in ([tmp_path / "missing.mcap"], [tmp_path / "junk.mcap"], [logs["none"], "--plot", "x.pdf"],
                 [logs["adaptive"], "--set", "controller.gama=0.2"], [tmp_path, "--csv", "x.csv"]):
        code, out, err = replay(capsys, *args)
        assert code == 2, (args, out, err)
        assert "Traceback" not in err


def test_verify_chains_through_rotated_parts(tmp_path, capsys):
    """A run rotated into several files: each part continues the controller state of the one
    before it; a part alone (its predecessors gone) is reported as not verifiable, exit 1."""
    cfg = make_cfg("log.rotate_s=0.6")
    result, _ = run_lockstep(cfg, 2.0, tmp_path / "run.mcap")
    parts = [p for p in result.log_files if len(read_ticks(p))]
    assert len(parts) >= 3
    code, out, _ = replay(capsys, tmp_path, "--verify", "--json")
    assert code == 0
    rows = {r["file"].rsplit("/", 1)[-1]: r["verify"] for r in json.loads(out)["logs"]}
    assert rows["run.mcap"]["ok"] and rows["run.mcap"]["continued_from"] is None
    assert rows["run-0001.mcap"]["ok"] and rows["run-0001.mcap"]["continued_from"] == "run.mcap"
    assert sum(v["checked"] for v in rows.values()) == result.running_ticks
    code, out, _ = replay(capsys, tmp_path / "run-0002.mcap", "--verify")     # chains by itself
    assert code == 0 and "continuing the controller state of run-0001.mcap" in out
    alone = tmp_path / "alone"
    alone.mkdir()
    (alone / "run-0002.mcap").write_bytes((tmp_path / "run-0002.mcap").read_bytes())
    code, out, _ = replay(capsys, alone / "run-0002.mcap", "--verify")
    assert code == 1 and "CANNOT VERIFY" in out and "starts mid-run" in out


# ------------------------------------------------------------------------------ what-if

def _whatif(capsys, path, *args):
    code, out, err = replay(capsys, path, "--json", *args)
    assert code == 0, err
    return json.loads(out)["whatif"]


def test_whatif_on_the_sim_plant_reproduces_the_run(logs, capsys):
    """Same settings, the rig's own plant and timing: the offline loop tracks like the rig did."""
    w = _whatif(capsys, logs["adaptive"], "--plant", "sim")
    logged, model = w["logged"], w["model_logged_settings"]
    assert w["changed_params"] == {} and model == w["model_whatif"]
    # on a loaded machine the rig skips deadlines and reads stale samples, the model does not
    assert 0.5 < model["rmse"] / logged["rmse"] < 2.0
    assert model["m"] == pytest.approx(logged["m"], rel=0.02)
    assert model["c_r"] == pytest.approx(logged["c_r"], rel=0.15)
    assert model["c_l"] == pytest.approx(logged["c_l"], rel=0.15)


@pytest.mark.parametrize("mode", ["none", "adaptive"])
def test_whatif_on_the_sim_plant_is_the_rig_bit_for_bit(tmp_path, mode):
    """A lockstep run (the rig answers each frame at once, a fake clock: no skipped deadline, no
    stale sample) with the bend changing during the run: the offline loop on the rig's plant,
    with the rig's timing, quantisation and float32 fields, reproduces every logged joint,
    motor and command value exactly. A model one tick early or late fails at once."""
    from bowdend.analysis import whatif
    from bowdend.analysis.verify import verify
    cfg = make_cfg(f"controller.mode={mode}", "sim.plant.bend={start_deg: 90, end_deg: 180, t_start: 0.5, t_end: 1.5}")
    result, _ = run_lockstep(cfg, 2.0, tmp_path / "ls.mcap")
    assert result.exit_code == 0 and result.missed == 0
    t = read_ticks(tmp_path / "ls.mcap")
    assert verify(t).ok
    model = whatif.run(t, [], "sim").baseline
    run = t["phase"] == Phase.RUNNING
    assert len(model) == int(run.sum()) == 2001
    for name in ("joint_position", "motor_position", "command", "m", "c_r", "c_l"):
        assert model[name].tobytes() == t[name][run].tobytes(), name


def test_whatif_settings_change_the_outcome(logs, capsys):
    none = _whatif(capsys, logs["adaptive"], "--plant", "sim", "--set", "controller.mode=none")
    assert none["changed_params"]["mode"] == ["adaptive", "none"]
    assert none["model_whatif"]["rmse"] > 5 * none["model_logged_settings"]["rmse"]   # no compensation
    gamma = _whatif(capsys, logs["adaptive"], "--set", "controller.gamma=0.3")       # plant fit (default)
    assert gamma["plant"] == "fit" and gamma["changed_params"]["gamma"][1] == 0.3
    assert gamma["plant_model"]["m"] == pytest.approx(0.97, rel=0.05)
    assert gamma["model_logged_settings"]["rmse"] < 3 * gamma["logged"]["rmse"]


def test_whatif_table_and_plot(logs, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    code, out, _ = replay(capsys, logs["adaptive"], "--set", "controller.gamma=0.3", "--plant", "sim",
                          "--plot", tmp_path / "wi.png")
    assert code == 0
    assert "logged (rig)" in out and "model, what-if settings" in out and "gamma 0.5 -> 0.3" in out
    assert (tmp_path / "wi.png").stat().st_size > 50_000


# ---------------------------------------------------------------------------- identify

def _equivalent_in_log_frame(cfg, table):
    """The plant's (m, c_r, c_l) in the logged motor frame: the motor zero was aligned to the
    joint at start (plant motor at 0), which shifts both crossings by the aligned position."""
    m, c_r, c_l = plant_mod.equivalent_backlash(plant_mod.params_from_mapping(cfg.sim.plant), 0.0)
    first = int(np.flatnonzero(table["phase"] == Phase.ENABLING)[0])
    offset = float(table["motor_position"][first])
    return m, c_r + offset, c_l + offset


def test_identify_live_recovers_the_ideal_plant_within_2_percent(tmp_path):
    log = tmp_path / "sweep.mcap"
    p = subprocess.run(bowdend_cmd("identify", "--live", "--duration", "3", "--frequency", "0.5", "--log", str(log),
                                   "--set", f"can.channel=identify-{id(tmp_path)}", "--set", "loop.priority=null",
                                   "--set", "sim.plant.kind=ideal"),
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    out = __import__("yaml").safe_load(p.stdout)["controller"]
    assert out["initial"]["m"] == pytest.approx(1.0, rel=0.02)
    assert out["initial"]["c_r"] == pytest.approx(0.05, rel=0.02)
    assert out["initial"]["c_l"] == pytest.approx(-0.05, rel=0.02)
    assert 0.0 <= out["preview_s"] < 0.002          # the ideal plant has no drive lag
    t = read_ticks(log)
    cfg = json.loads(t.metadata["bowdend"]["controller"])
    assert cfg["mode"] == "none"


def test_identify_recovers_the_simulated_rig_within_10_percent(tmp_path):
    cfg = make_cfg("controller.mode=none", "reference.kind=triangle", "reference.frequency=0.5",
                   "sim.plant.bend=90")
    result, _ = run_lockstep(cfg, 4.0, tmp_path / "rig.mcap")
    assert result.exit_code == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        table = read_ticks(tmp_path / "rig.mcap")
    ident = identify(table)
    m, c_r, c_l = _equivalent_in_log_frame(cfg, table)
    assert ident.m == pytest.approx(m, rel=0.10)
    assert ident.c_r == pytest.approx(c_r, rel=0.10)
    assert ident.c_l == pytest.approx(c_l, rel=0.10)
    assert ident.c_r - ident.c_l == pytest.approx(c_r - c_l, rel=0.10)
    assert ident.preview_s == pytest.approx(0.010, abs=0.001)          # the simulated drive's 10 ms lag
    assert ident.drive_tau_s == pytest.approx(0.010, rel=0.05)


def test_identify_lockstep_ideal_plant_is_exact(tmp_path):
    cfg = make_cfg("controller.mode=none", "reference.kind=triangle", "reference.frequency=0.5",
                   "sim.plant.kind=ideal", "controller.preview_s=0")    # the clean ramp identify expects
    result, _ = run_lockstep(cfg, 3.0, tmp_path / "ideal.mcap")
    ident = identify(read_ticks(tmp_path / "ideal.mcap"))
    assert (ident.m, ident.c_r, ident.c_l) == pytest.approx((1.0, 0.05, -0.05), rel=0.005)
    # 2 transport ticks and no lag, to within what a ~1-count-per-tick ramp on 14-bit encoders resolves
    assert ident.motor_delay_s == pytest.approx(0.002, abs=1e-4) and ident.drive_tau_s < 5e-4
    assert ident.joint_delay_s < 1e-3 and ident.preview_s < 5e-4


# ------------------------------------------------------------- damaged and foreign logs (#15)

def _first_chunk(data: bytes) -> tuple[int, int]:
    """(offset, record length) of the first Chunk record."""
    import struct
    pos = 8
    while True:
        op, ln = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            return pos, 9 + ln
        pos += 9 + ln


def test_a_damaged_log_is_exit_4_with_the_ticks_lost_and_the_rest_reported(logs, tmp_path, capsys):
    data = bytearray(logs["adaptive"].read_bytes())
    pos, ln = _first_chunk(bytes(data))
    data[pos + ln // 2] ^= 0x10                   # one flipped bit in the first chunk
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    full = read_ticks(logs["adaptive"])
    code, out, err = replay(capsys, bad, "--json")
    assert code == 4, out + err
    r = json.loads(out)
    assert r["damaged"] and r["damaged_chunks"] == 1
    (d,) = r["damage"]
    assert d["after_tick"] is None and d["messages"] > 0
    assert r["recovered_ticks"] == len(full) - d["messages"] > 0       # every other chunk is read
    assert d["before_tick"] == int(full["tick"][d["messages"]])
    code, out, _ = replay(capsys, bad)
    assert code == 4 and "DAMAGED: 1 damaged chunk(s) skipped" in out and f"{d['messages']} ticks lost" in out
    code, out, err = replay(capsys, bad, "--verify")
    assert code == 4 and "CANNOT VERIFY: the log is damaged" in out, out
    assert "Traceback" not in out + err
    code, out, _ = replay(capsys, logs["adaptive"], "--verify")     # the intact log: still 0
    assert code == 0 and "log              complete" in out


def test_a_folder_with_a_damaged_log_says_so(logs, tmp_path, capsys):
    folder = tmp_path / "mixed"
    folder.mkdir()
    data = bytearray(logs["fixed"].read_bytes())
    pos, ln = _first_chunk(bytes(data))
    data[pos + ln - 20] ^= 0xFF
    (folder / "a.mcap").write_bytes(bytes(data))
    (folder / "b.mcap").write_bytes(logs["direct"].read_bytes())
    code, out, _ = replay(capsys, folder, "--verify")
    assert code == 4
    rows = out.strip().splitlines()[1:3]
    assert "damaged" in rows[0] and "cannot (damaged)" in rows[0] and rows[1].rstrip().endswith("ok")


def test_a_foreign_mcap_is_refused_with_exit_2(tmp_path, capsys):
    from mcap.writer import Writer
    chatter = tmp_path / "chatter.mcap"
    with open(chatter, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="a ROS 2 recorder")
        sid = w.register_schema(name="std_msgs/msg/String", encoding="ros2msg", data=b"string data")
        cid = w.register_channel(topic="/chatter", message_encoding="cdr", schema_id=sid)
        for i in range(50):
            w.add_message(cid, 1000 * i, b"\x00\x01\x00\x00\x06\x00\x00\x00hello\x00", 1000 * i, i)
        w.finish()
    for extra in ([], ["--verify"], ["--json"]):
        code, out, err = replay(capsys, chatter, *extra)
        assert code == 2, out + err
        assert "not a bowdend log" in err and "/chatter (std_msgs/msg/String)" in err
        assert "Traceback" not in err and "complete" not in out


def test_a_closed_stdout_is_quiet(logs):
    """`bowdend replay LOG | head -1`: the first line, no traceback."""
    cmd = " ".join(bowdend_cmd("replay", str(logs["adaptive"]), "--window", "0.1")) + " | head -1"
    p = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], capture_output=True, text=True, timeout=120)
    assert p.stdout.startswith("file ") and len(p.stdout.splitlines()) == 1
    assert "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr
    big = " ".join(bowdend_cmd("replay", str(logs["adaptive"]), "--json", "--window", "0.1")) + " | head -c 10"
    p = subprocess.run(["bash", "-c", big], capture_output=True, text=True, timeout=120)
    assert "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr


def test_compare_with_a_damaged_log_is_exit_4(logs, tmp_path, capsys):
    data = bytearray(logs["direct"].read_bytes())
    pos, ln = _first_chunk(bytes(data))
    data[pos + ln // 2] ^= 0x04
    bad = tmp_path / "direct-bad.mcap"
    bad.write_bytes(bytes(data))
    code, out, _ = replay(capsys, "--compare", logs["fixed"], bad)
    assert code == 4 and "damaged" in out and "direct-bad.mcap" in out
    code, _, _ = replay(capsys, "--compare", logs["fixed"], logs["direct"])
    assert code == 0
